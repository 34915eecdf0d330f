"""The per-frame work of the node, shared with the synchronous bag replay so both give the same outputs.

No threads and no rclpy node here: messages in, messages out. ``process`` decodes the image, starts the
track on a pending ROI or updates it, and builds the Detection2DArray (header copied from the image) and,
when asked, the enhanced crop and the debug picture with the same header.
"""
from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field

import numpy as np
from sensor_msgs.msg import CompressedImage, Image
from vision_msgs.msg import Detection2DArray

from mambatrack_ros.log_throttle import LogThrottle
from mambatrack_ros.pipeline.inputs import DEFAULT_MAX_PROMPT_CHARS, check_box, check_prompt, fit_box
from mambatrack_ros.pipeline.overlay import draw_overlay
from mambatrack_ros.tracking.options import TrackerConfig
from mambatrack_ros.tracking.tracker import Tracker, TrackResult, TrackState
from mambatrack_ros.types import Box
from msg_adapters import frame_of, header_of, rgb_to_image, stamp_ns
from msg_adapters.cdr import CompressedImageView, ImageView
from msg_adapters.detections import make_detections

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class PipelineOutput:
    detections: Detection2DArray
    enhanced: Image | None
    debug: Image | None
    result: TrackResult | None
    """None while not started (idle)."""
    stamp_ns: int
    track_id: str
    started: bool
    """This frame (re)started the track from a ROI."""
    timings_ms: dict[str, float] = field(default_factory=dict)
    """``decode``, ``track`` and ``outputs`` in milliseconds."""


class TrackingPipeline:
    """Tracker plus message conversion. Not thread-safe: one caller (the node's worker, or the replay loop)."""

    def __init__(self, tracker_config: TrackerConfig, initial_box: Box | None = None, prompt: str = "",
                 max_prompt_chars: int = DEFAULT_MAX_PROMPT_CHARS, tracker: Tracker | None = None,
                 scale_16bit: tuple[int, int] | None = None, tracks_before: int = 0) -> None:
        """``tracks_before``: tracks an earlier pipeline of the same node started, so that ids go on from there."""
        self.tracker = tracker if tracker is not None else Tracker(tracker_config)
        self.max_prompt_chars = max_prompt_chars
        self.scale_16bit = scale_16bit
        """How 16-bit images become 8-bit: a fixed range of counts, or None for each frame's own
        (`msg_adapters.parse_scale_16bit`)."""
        self._pending_box: Box | None = None if initial_box is None else check_box(initial_box, "initial ROI")
        self._serial = tracks_before
        self._throttle = LogThrottle()  # a publisher repeating one bad ROI at the camera's rate warns once a while
        if prompt:
            self.on_prompt(prompt)

    @property
    def track_id(self) -> str:
        """Changes at every (re)start, so consumers can tell one track from the next; '' before the first."""
        return str(self._serial) if self._serial else ""

    @property
    def tracks_started(self) -> int:
        """Tracks started so far, those of ``tracks_before`` included."""
        return self._serial

    @property
    def prompt(self) -> str:
        return self.tracker.prompt

    @property
    def state(self) -> TrackState:
        return self.tracker.state

    @property
    def device(self) -> str:
        return self.tracker.device

    def on_prompt(self, text: str) -> bool:
        """Set the language prompt (encoded once, template kept); False when it is the current one.

        Raises InputError for an empty, over-long or non-printable prompt.
        """
        prompt = check_prompt(text, self.max_prompt_chars)
        if prompt == self.tracker.prompt:
            return False
        self.tracker.set_prompt(prompt)
        return True

    def on_roi(self, box: Box) -> None:
        """Start or restart on ``box`` with the next frame. Raises InputError for a malformed box."""
        self._pending_box = check_box(box)

    def reset(self) -> None:
        """Stop tracking (idle) and forget a pending ROI; the prompt stays."""
        self._pending_box = None
        self.tracker.reset()

    def warm_up(self) -> None:
        """Run the network once at each batch size it will use and stay idle (prompt and pending ROI kept), so
        a node pays for the one-off set-up while loading, not on its first frame or first loss.
        """
        if self.tracker.state is TrackState.IDLE:
            self.tracker.warm_up()

    def reconfigure(self, config: TrackerConfig) -> None:
        """Apply a new tracker configuration; raises (and changes nothing) when it cannot."""
        self.tracker.reconfigure(config)

    def process(self, image_msg: Image | CompressedImage | ImageView | CompressedImageView,
                want_enhanced: bool = False, want_debug: bool = False) -> PipelineOutput:
        """One frame (a message, or a msg_adapters.cdr view of a serialized one).

        Raises msg_adapters.ImageFormatError for an image that cannot be decoded.
        """
        t0 = time.perf_counter()
        frame = frame_of(image_msg, self.scale_16bit)
        t1 = time.perf_counter()
        result, started = self._track(frame, want_enhanced)
        t2 = time.perf_counter()
        header = header_of(image_msg)
        showing = result is not None and result.state is TrackState.TRACKING
        detections = make_detections(header, result.box if showing else None,
                                     result.score if showing else 0.0, self.prompt, self.track_id)
        enhanced = None
        if want_enhanced and result is not None and result.enhanced_crop is not None:
            enhanced = rgb_to_image(result.enhanced_crop, header)
        debug = None
        if want_debug:
            picture = draw_overlay(frame, None if result is None else result.box, str(self.state),
                                   None if result is None else result.score, self.prompt, self.track_id,
                                   bool(result is not None and result.enhanced),
                                   () if result is None else result.searched,
                                   0.0 if result is None else result.coverage)
            debug = rgb_to_image(picture, header)
        t3 = time.perf_counter()
        timings = {"decode": (t1 - t0) * 1e3, "track": (t2 - t1) * 1e3, "outputs": (t3 - t2) * 1e3}
        return PipelineOutput(detections, enhanced, debug, result, stamp_ns(header), self.track_id, started, timings)

    def _warn(self, text: str) -> None:
        line = self._throttle.line(text)
        if line is not None:
            log.warning(line)

    def _track(self, frame: np.ndarray, want_enhanced: bool) -> tuple[TrackResult | None, bool]:
        if self._pending_box is not None:
            box, self._pending_box = self._pending_box, None
            fitted = fit_box(box, frame.shape[1], frame.shape[0])
            if fitted is None:
                self._warn("ROI {} lies outside the {}x{} image; ignored, the track goes on unchanged".format(
                    tuple(round(v, 1) for v in box), frame.shape[1], frame.shape[0]))
            else:
                self._serial += 1
                return self.tracker.initialize(frame, fitted), True
        if self.tracker.state is TrackState.IDLE:
            return None, False
        if (frame.shape[1], frame.shape[0]) != self.tracker.frame_size:
            # The box is in the old image's pixels; scaling it would guess at the new field of view.
            log.warning("image size changed from %dx%d to %dx%d during track %s: the track ends, idle until the next "
                        "ROI", *self.tracker.frame_size, frame.shape[1], frame.shape[0], self.track_id)
            self.tracker.reset()
            return None, False
        return self.tracker.update(frame, want_enhanced=want_enhanced), False
