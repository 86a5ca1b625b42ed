"""The ``alpasim.models`` entry point: ``FlashDriveModel`` over AlpaSim's own interface types.

Importing this module imports ``alpasim_driver`` (AlpaSim's driver package, present wherever AlpaSim's
driver loads plugins); nothing else in flashdrive_train imports it. Register it in the environment
that runs AlpaSim's driver (docs/closed_loop.md):

    [project.entry-points."alpasim.models"]
    flashdrive = "flashdrive_train.integrations.alpasim.plugin:FlashDriveModel"
"""

from __future__ import annotations

from alpasim_driver.models import base as _api

from .driver import model_class

FlashDriveModel = model_class(_api)

__all__ = ["FlashDriveModel"]
