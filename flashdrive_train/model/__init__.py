"""The Alpamayo-layout VLA, written once for training and inference."""

from .checkpoint import load_vla, overlay_vla, read_vla_config, save_vla
from .config import VLAConfig
from .loading import load_vlm
from .presets import load_preset
from .vla import AlpamayoVLA

__all__ = [
    "AlpamayoVLA",
    "VLAConfig",
    "load_preset",
    "load_vla",
    "load_vlm",
    "overlay_vla",
    "read_vla_config",
    "save_vla",
]
