"""The words every part shares: a box, the enhancer's modes, the runtimes (stdlib only, so any module may import it)."""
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
