"""The multi-scale temporal denoising network (Milef & Kalantari 2021, Sec. 2)."""

from .channels import INPUT_CHANNELS, OUTPUT_CHANNELS, input_channels
from .network import MultiScaleDenoiser, NetworkConfig, ScaleOutput, load_checkpoint, save_checkpoint

__all__ = [
    "INPUT_CHANNELS", "OUTPUT_CHANNELS", "input_channels",
    "MultiScaleDenoiser", "NetworkConfig", "ScaleOutput", "load_checkpoint", "save_checkpoint",
]
