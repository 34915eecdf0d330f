# Parameters of the mambatrack node (standard ROS 2 parameter file):
#   mambatrack_node --ros-args --params-file params/mambatrack.yaml
# Every value is validated at start and on `ros2 param set`; a bad value is rejected with the reason.
# The names, defaults and accepted values are those of mambatrack_ros/tracking/options.py (the tracker's) and
# mambatrack_ros/node/params.py (the node's own); test/test_options.py checks this file against them.
/**:  # every node this file is given to, in any namespace (a key 'mambatrack:' matches /mambatrack only)
  ros__parameters:
    # Model
    checkpoint: tiny            # shipped weights by name (tiny) or a path to a .pt file
    preset: ""                  # when set, the checkpoint must hold this preset (paper | tiny)
    device: auto                # auto (CUDA when present) | cpu | cuda | cuda:N
    runtime: auto               # auto | torch | onnxruntime: what runs the network around its scans on the CPU (auto = onnxruntime when installed)
    # Low-light enhancer (MLLE), decided per frame from the search crop's brightness
    enhance_mode: auto          # auto | always | never
    enhance_threshold: 0.25     # mean crop brightness in [0, 1] below which `auto` enhances
    # Lost target: `lost_frames` consecutive frames under `score_threshold`
    score_threshold: 0.3        # [0, 1]
    lost_frames: 5              # >= 1
    score_relative: 0.0         # [0, 1], also a miss under this share of the track's own confident score; 0 = off
    # Crops and box (sides as multiples of the target side)
    template_factor: 2.0        # > 0
    search_factor: 4.0          # > 0
    lost_search_factor: 6.0     # > 0 and >= search_factor: the wider search while lost
    min_box_size: 4.0           # > 0, smallest box side in pixels
    size_rate: 1.0              # share of a predicted box-size change applied per frame, (0, 1]; 1 = undamped
    size_calibration: 1.0       # [0, 1], reported sizes scaled by (first box / first prediction)^this; 0 = off
    # While lost, search the whole frame: windows per frame (0 = off); a candidate needs redetect_threshold
    # (or score_threshold if higher) and the same again on redetect_confirm_frames more frames
    redetect_windows: 2         # >= 0, windows per frame while lost; 0 = off
    redetect_interval: 1        # >= 1, after a full sweep, windows only on every N-th lost frame
    redetect_crops: 2           # >= 0, most crops a lost frame searches; 1 = a tracked frame's cost; 0 = no cap
    redetect_threshold: 0.5     # [0, 1], the score a window needs to become a candidate
    redetect_confirm_frames: 1  # >= 1, frames a candidate must score again
    # Inputs
    image_reliability: best_effort   # best_effort (matches any camera) | reliable (lossless bag playback)
    subscribe_compressed: false      # also subscribe to image/compressed
    scale_16bit: auto                # 16-bit images (thermal, mono16, rgb16) to 8-bit: auto (each frame's 1st-99th percentile) | full (0-65535) | LO,HI counts
    initial_roi: [0.0, 0.0, 0.0, 0.0]  # x, y, w, h in pixels to start on the first frame; all zero = none
    initial_prompt: ""               # prompt until one arrives on the `prompt` topic
    max_prompt_length: 1000          # characters, >= 1
    # Outputs (debug and enhanced images are only computed while someone subscribes)
    publish_debug_image: true
    publish_enhanced_image: true
    enabled: true
    diagnostics_period: 1.0     # seconds, >= 0.1
    # CPU threads of the worker (torch intra-op, onnxruntime, OpenCV); 0 = 1, which ran 1.2-1.5x faster
    # than 2 on 2 cores (the network's ops are small). More need OMP_WAIT_POLICY=PASSIVE, which the node
    # sets unless told otherwise. Only read at start.
    threads: 0                  # >= 0
