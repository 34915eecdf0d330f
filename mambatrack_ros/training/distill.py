"""Feature distillation from NanoTrack: real-image features the scarce real footage cannot teach alone.

The teacher is the NanoTrack v2 backbone (ONNX, run by OpenCV's DNN module, as ``cv2.TrackerNano`` runs
it). It maps a 128x128 template to 8x8 and a 256x256 search crop to 16x16 features: the same grids as
our patch-16 tokens, so no resampling is needed. A 1x1 projection of the student's tokens after one
encoder layer is pulled towards the teacher's features by cosine distance, per token.

The teacher sees the **daylight** crop and the student the crop it trains on (darkened, maybe enhanced),
so the student learns night features that agree with day features. Pairs with no daylight original
(generated night flights) are left out: the teacher never saw night renders.
"""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from mambatrack_ros.evaluation.trackers import nanotrack_files


class NanoTrackTeacher:
    """The frozen NanoTrack backbone; RGB uint8 crops in, ``[B, C, F, F]`` float features out."""

    def __init__(self, folder: str | Path) -> None:
        backbone, _ = nanotrack_files(folder)
        self.path = backbone
        self._net = cv2.dnn.readNetFromONNX(str(backbone))
        probe = self._features(np.zeros((128, 128, 3), np.uint8))
        self.channels = int(probe.shape[0])

    def _features(self, crop: np.ndarray) -> np.ndarray:
        # The exported graph takes one image at a time: BGR, 0-255, no normalisation (cv2.TrackerNano).
        blob = np.ascontiguousarray(crop[:, :, ::-1].transpose(2, 0, 1)[None], dtype=np.float32)
        self._net.setInput(blob)
        return self._net.forward()[0]

    def __call__(self, crops: Tensor) -> Tensor:
        """``crops`` ``[B, H, W, 3]`` uint8 RGB -> ``[B, C, H/16, W/16]``."""
        feats = [self._features(c) for c in crops.cpu().numpy()]
        return torch.from_numpy(np.stack(feats))


class FeatureDistillation(nn.Module):
    """Projection and loss; ``capture`` is fed the encoder's token stream after layer ``layer``."""

    def __init__(self, teacher: NanoTrackTeacher, embed_dim: int, layer: int) -> None:
        super().__init__()
        self.teacher, self.layer = teacher, layer
        self.proj = nn.Linear(embed_dim, teacher.channels)
        self.tokens: Tensor | None = None

    def attach(self, encoder_layers: nn.ModuleList) -> None:
        """Keep the stream (residual + hidden, the pre-norm form's running sum) after the chosen layer."""
        if not 0 <= self.layer < len(encoder_layers):
            raise ValueError(f"distillation layer {self.layer} out of range: the encoder has "
                             f"{len(encoder_layers)} layers (0..{len(encoder_layers) - 1})")

        def keep(module: nn.Module, args: tuple, output: tuple[Tensor, Tensor]) -> None:
            hidden, residual = output
            self.tokens = hidden + residual

        encoder_layers[self.layer].register_forward_hook(keep)

    def loss(self, template_day: Tensor, search_day: Tensor, use: Tensor) -> Tensor:
        """Mean cosine distance over the tokens of the pairs in ``use`` (the last forward's tokens)."""
        if self.tokens is None:
            raise RuntimeError("FeatureDistillation.loss before a forward through the attached encoder")
        tokens, self.tokens = self.tokens, None
        if not use.any():
            return tokens.sum() * 0.0  # keeps the graph (and DDP) the same on batches without day crops
        idx = use.nonzero().flatten()
        with torch.no_grad():
            target = torch.cat([self.teacher(template_day[idx]).flatten(2),
                                self.teacher(search_day[idx]).flatten(2)], dim=2).transpose(1, 2)
        student = self.proj(tokens[idx.to(tokens.device)])
        if student.shape != target.shape:
            raise ValueError(f"student tokens {tuple(student.shape)} do not match the teacher's grid "
                             f"{tuple(target.shape)}: distillation needs 128/256 crops at patch 16")
        return (1.0 - F.cosine_similarity(student, target.to(student.device), dim=-1)).mean()
