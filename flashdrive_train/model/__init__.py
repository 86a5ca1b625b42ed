"""The Alpamayo-layout VLA, written once for training and inference."""

from .base import Base, load_vla
from .checkpoint import save_vla
from .config import VLAConfig
from .loading import load_vlm
from .presets import load_preset
from .vla import AlpamayoVLA

__all__ = [
    "AlpamayoVLA",
    "Base",
    "VLAConfig",
    "load_preset",
    "load_vla",
    "load_vlm",
    "save_vla",
]
