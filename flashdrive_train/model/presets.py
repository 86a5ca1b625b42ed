"""Model presets are YAML files in ``conf/model/`` (the Hydra ``model`` group); this reads them."""

from __future__ import annotations

from omegaconf import OmegaConf

from ..paths import CONF_DIR
from .config import VLAConfig

PRESET_DIR = CONF_DIR / "model"


def preset_names() -> list[str]:
    return sorted(p.stem for p in PRESET_DIR.glob("*.yaml"))


def load_preset(name: str) -> VLAConfig:
    path = PRESET_DIR / f"{name}.yaml"
    if not path.is_file():
        raise ValueError(f"unknown model preset '{name}'; choose one of {preset_names()}")
    return VLAConfig(**OmegaConf.to_container(OmegaConf.load(path), resolve=True))
