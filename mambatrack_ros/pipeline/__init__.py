"""Messages in, messages out: the per-frame work the live node and the bag replay share (no rclpy node here).

`tracking.TrackingPipeline` (decode, track, build the outputs), `inputs` (the checks of prompts and ROIs,
`InputError`) and `overlay` (the debug picture).
"""
from mambatrack_ros.pipeline.inputs import DEFAULT_MAX_PROMPT_CHARS, InputError, check_box, check_prompt, fit_box
from mambatrack_ros.pipeline.tracking import PipelineOutput, TrackingPipeline

__all__ = ["DEFAULT_MAX_PROMPT_CHARS", "InputError", "PipelineOutput", "TrackingPipeline", "check_box",
           "check_prompt", "fit_box"]
