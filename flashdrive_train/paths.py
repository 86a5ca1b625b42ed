"""Where the package's config trees live, from a source checkout or an installed wheel."""

from __future__ import annotations

from pathlib import Path

_PKG = Path(__file__).resolve().parent


def _find(name: str) -> Path:
    for candidate in (_PKG / name, _PKG.parent / name):  # wheel (force-included), then checkout
        if candidate.is_dir():
            return candidate
    raise FileNotFoundError(f"cannot find the '{name}' directory next to {_PKG}")


CONF_DIR = _find("conf")
RECIPES_DIR = _find("recipes")
