"""The words every part shares: a box, the enhancer's modes, the runtimes, the generic prompt.

Stdlib only, so any module may import it.
"""
from __future__ import annotations

import enum

Box = tuple[float, float, float, float]
"""``(x, y, w, h)``: top-left corner and size in pixels of the full source frame (OTB / UAV123 convention)."""


class EnhanceMode(enum.StrEnum):
    """When the low-light enhancer runs: ``auto`` (the search crop is dark), ``always`` or ``never``."""

    AUTO = "auto"
    ALWAYS = "always"
    NEVER = "never"


ENHANCE_MODES = tuple(m.value for m in EnhanceMode)

RUNTIMES = ("auto", "torch", "onnxruntime")
"""What runs the network's convolutional parts on the CPU (``model.onnx_parts``): ``auto`` = onnxruntime when it is
installed, else torch; ``onnxruntime`` = the same, with a warning when it cannot."""

GENERIC_PROMPT = "the target"
"""The prompt of a target with no description: training gives it to every pair without one, and the tracker
encodes it for an empty prompt, so the network always sees a language feature of the kind it was trained on
(its language-free path, H_t = 1, is never trained)."""
