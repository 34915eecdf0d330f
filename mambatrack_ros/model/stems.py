"""Visual stems: what turns an RGB crop in [0, 1] into the stride-16 feature map the Vim layers read.

Two stems, one contract (``forward(img) -> (B, embed_dim, H/16, W/16)``, input normalisation inside):

* ``patch``: Vim-S's 16x16 patch embedding (the paper's), ImageNet mean/std first; key ``proj``.
* ``nanotrack_v3``: the MobileNetV3-small backbone of NanoTrack v3 (HonglinChu/SiamTrackers, Apache-2.0),
  trained for tracking on GOT-10k, LaSOT, VID, YouTube-BB, COCO and DET, then a 1x1 conv + BN to the tokens.
  The keys match the upstream state dict (``features.N...``, and ``neck.N...`` = its ``neck.downsample``), so
  ``load_nanotrack_stem`` copies the file as is. Upstream skips that neck layer when its input and output
  widths are equal (96 and 96), so the file holds it untrained (BN at 0 / 1): here it is the stem's own
  learned projection. Upstream feeds raw BGR 0-255 crops; the conversion happens here, in one place.

``PixelwiseMatch`` is the matching aid for small training sets: the cosine similarity of every search
position to every template position (NanoTrack's pixel-wise correlation), projected onto the search tokens.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from numpy._core.multiarray import scalar
from torch import Tensor, nn

from .weights_io import CheckpointError, load_into, state_dict_from

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)

# NanoTrack v3's inverted-residual blocks (mobilenetv3_small_v3): kernel, expansion, out, SE, hard-swish, stride.
NANOTRACK_V3_BLOCKS = (
    (3, 1.0, 16, True, False, 2),
    (3, 4.5, 24, False, False, 2),
    (3, 3.67, 24, False, False, 1),
    (5, 4.0, 40, True, True, 2),
    (5, 6.0, 40, True, True, 1),
    (5, 6.0, 40, True, True, 1),
    (5, 3.0, 48, True, True, 1),
    (5, 3.0, 48, True, True, 1),
    (5, 6.0, 96, True, True, 1),
)
NANOTRACK_V3_CHANNELS = 96


class PatchStem(nn.Module):
    """Non-overlapping 16x16 patches (timm/Vim ``PatchEmbed``) after ImageNet normalisation."""

    def __init__(self, patch: int, dim: int) -> None:
        super().__init__()
        self.proj = nn.Conv2d(3, dim, kernel_size=patch, stride=patch)
        self.register_buffer("mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1), persistent=False)

    def forward(self, img: Tensor) -> Tensor:
        return self.proj((img - self.mean) / self.std)


def _divisible(value: float, divisor: int = 8) -> int:
    """MobileNet's channel rounding (to a multiple of 8, never more than 10 % down)."""
    rounded = max(divisor, int(value + divisor / 2) // divisor * divisor)
    return rounded + divisor if rounded < 0.9 * value else rounded


class SqueezeExcite(nn.Module):
    def __init__(self, channels: int) -> None:
        super().__init__()
        hidden = _divisible(channels // 4)
        self.fc = nn.Sequential(nn.Linear(channels, hidden), nn.ReLU(inplace=True), nn.Linear(hidden, channels),
                                nn.Hardsigmoid())

    def forward(self, x: Tensor) -> Tensor:
        return x * self.fc(x.mean(dim=(2, 3)))[:, :, None, None]


class InvertedResidual(nn.Module):
    """MobileNetV3 block; the layer order (and so the ``conv.K`` indices) follows upstream exactly."""

    def __init__(self, cin: int, hidden: int, cout: int, kernel: int, stride: int, se: bool, hswish: bool) -> None:
        super().__init__()
        self.identity = stride == 1 and cin == cout
        act = nn.Hardswish if hswish else nn.ReLU
        depthwise = [nn.Conv2d(hidden, hidden, kernel, stride, (kernel - 1) // 2, groups=hidden, bias=False),
                     nn.BatchNorm2d(hidden)]
        excite = SqueezeExcite(hidden) if se else nn.Identity()
        project = [nn.Conv2d(hidden, cout, 1, bias=False), nn.BatchNorm2d(cout)]
        if cin == hidden:
            layers = [*depthwise, act(inplace=True), excite, *project]
        else:
            expand = [nn.Conv2d(cin, hidden, 1, bias=False), nn.BatchNorm2d(hidden), act(inplace=True)]
            layers = [*expand, *depthwise, excite, act(inplace=True), *project]
        self.conv = nn.Sequential(*layers)

    def forward(self, x: Tensor) -> Tensor:
        return x + self.conv(x) if self.identity else self.conv(x)


class RunningStatsBatchNorm(nn.Module):
    """A pretrained part whose BatchNorms always use their running statistics, in training mode too: tracking
    batches are small and half of them are darkened, and the statistics were learned upstream on millions of
    real crops.
    """

    def train(self, mode: bool = True) -> "RunningStatsBatchNorm":
        super().train(mode)
        for module in self.modules():
            if isinstance(module, nn.BatchNorm2d):
                module.eval()
        return self


class NanoTrackStem(RunningStatsBatchNorm):
    """NanoTrack v3 backbone + a 1x1 projection: a 128 template -> 8x8, a 256 search -> 16x16, 96 channels.

    Its BatchNorms always use their running statistics (`RunningStatsBatchNorm`).
    """

    def __init__(self) -> None:
        super().__init__()
        layers: list[nn.Module] = [nn.Sequential(nn.Conv2d(3, 16, 3, 2, 1, bias=False), nn.BatchNorm2d(16),
                                                 nn.Hardswish(inplace=True))]
        cin = 16
        for kernel, expansion, cout, se, hswish, stride in NANOTRACK_V3_BLOCKS:
            layers.append(InvertedResidual(cin, _divisible(cin * expansion), cout, kernel, stride, se, hswish))
            cin = cout
        self.features = nn.Sequential(*layers)
        self.neck = nn.Sequential(nn.Conv2d(cin, NANOTRACK_V3_CHANNELS, 1, bias=False),
                                  nn.BatchNorm2d(NANOTRACK_V3_CHANNELS))
        self.register_buffer("to_bgr255", torch.tensor([2, 1, 0]), persistent=False)
        with torch.no_grad():  # a fresh stem starts at unit scale for 0-255 input; pretrained files overwrite it
            self.features[0][1].running_var.fill_(255.0 ** 2)

    def backbone(self, img: Tensor) -> Tensor:
        """Upstream's backbone output (what its ONNX export computes), before the neck."""
        return self.features(img.index_select(1, self.to_bgr255) * 255.0)

    def forward(self, img: Tensor) -> Tensor:
        return self.neck(self.backbone(img))


class PixelwiseMatch(nn.Module):
    """Cosine similarity of each search position to each template position -> a token offset.

    Brightness and contrast cancel in the cosine, which is what a night crop changes most.
    """

    def __init__(self, template_tokens: int, dim: int) -> None:
        super().__init__()
        self.proj = nn.Linear(template_tokens, dim)

    def forward(self, feat_z: Tensor, feat_x: Tensor) -> Tensor:
        """feat_z (B, C, Hz, Wz), feat_x (B, C, Hx, Wx) -> (B, Hx * Wx, dim)."""
        z = F.normalize(feat_z.flatten(2), dim=1)
        x = F.normalize(feat_x.flatten(2), dim=1)
        return self.proj(torch.bmm(x.transpose(1, 2), z))


def build_stem(name: str, stride: int, dim: int) -> nn.Module:
    if name == "patch":
        return PatchStem(stride, dim)
    if name == "nanotrack_v3":
        return NanoTrackStem()
    raise ValueError(f"unknown visual stem {name!r}; choose patch or nanotrack_v3")


def load_nanotrack_stem(stem: NanoTrackStem, path: str | Path) -> None:
    """Copy NanoTrack v3's ``backbone.*`` and ``neck.downsample.*`` weights (``nanotrackv3.pth``) into ``stem``.

    The head (``ban_head.*``) is not used. A v2 file (48 channels) or any other file fails with the
    mismatched keys named.
    """
    mapped = {}
    for key, value in upstream_state(path).items():
        if key.startswith("backbone."):
            mapped[key.removeprefix("backbone.")] = value
        elif key.startswith("neck.downsample."):
            mapped["neck." + key.removeprefix("neck.downsample.")] = value
    if not mapped:
        raise CheckpointError(f"{path}: no 'backbone.*' keys; is this a NanoTrack v3 state dict?")
    load_into(stem, mapped, path, "NanoTrack v3 backbone and neck into the visual stem")


def upstream_state(path: str | Path) -> dict[str, Tensor]:
    """The tensors of a NanoTrack ``.pth`` (its ``state_dict``), with a DataParallel ``module.`` prefix removed:
    what both loaders of upstream's parts (the stem here, the head in ``ban.py``) map from.
    """
    state = state_dict_from(_read_upstream(path), path, keys=("state_dict", "model"))
    return {key.removeprefix("module."): value for key, value in state.items()}


def _read_upstream(path: str | Path) -> object:
    """Upstream's .pth also pickles its epoch (a numpy scalar) and optimiser: allow just those numpy types,
    so no other code can run from the file.
    """
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: file not found")
    allowed = [(scalar, "numpy.core.multiarray.scalar"), np.dtype, *_NUMPY_DTYPES]
    try:
        with torch.serialization.safe_globals(allowed):
            return torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises several unrelated types for a corrupt or foreign file
        raise CheckpointError(f"{path}: not a PyTorch state dict ({type(exc).__name__}: {exc})") from exc


_NUMPY_DTYPES = (np.dtypes.Float64DType, np.dtypes.Float32DType, np.dtypes.Int64DType, np.dtypes.Int32DType)
