"""The MambaTrack network in pure PyTorch (no ROS). See docs/ARCHITECTURE.md for the contract."""
from .checkpoint import CheckpointError, load_checkpoint, load_mamba_lm_weights, load_vim_weights, save_checkpoint
from .losses import generate_heatmap, tracking_loss
from .mambatrack import MambaTrack, build_model
from .presets import PRESETS, ModelConfig, get_preset

__all__ = ["CheckpointError", "load_checkpoint", "load_mamba_lm_weights", "load_vim_weights", "save_checkpoint",
           "generate_heatmap", "tracking_loss",
           "MambaTrack", "build_model", "PRESETS", "ModelConfig", "get_preset"]
