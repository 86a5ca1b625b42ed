"""The engine behind AlpaSim's driver: settings, one streaming state per simulation session, and the
``BaseTrajectoryModel`` subclass built over whichever interface module it is given.

``model_class(api)`` takes the module that defines AlpaSim's interface types
(``alpasim_driver.models.base`` in ``plugin``; a test double in the tests), so this module never
imports AlpaSim. The engine is built as ``eval`` builds a row's (``Engine.load`` with the same export
checks and engine settings); the plugin only turns AlpaSim's inputs into the engine's window
(``convert``) and its output into AlpaSim's ``ModelPrediction``.

AlpaSim's model interface carries no session id: ``PredictionInput`` has none and the driver tells a
model nothing when a session starts or ends. Streaming needs both, so ``serve`` runs AlpaSim's own
driver with a service that hands each batch's session ids to ``FlashDriveModel.sessions`` and calls
``end_session`` from ``close_session``. Without streaming, calls are independent and need no id.
"""

from __future__ import annotations

import logging
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from types import ModuleType
from typing import Any

import numpy as np
import torch
from omegaconf import MISSING, OmegaConf
from omegaconf.errors import OmegaConfBaseException

from ...data.windows import Window, WindowSpec
from ...inference.engine import Engine, StepOutput, Switches
from ...paths import CONF_DIR
from .convert import InputError, window_from_inputs

log = logging.getLogger(__name__)

DEFAULTS = CONF_DIR / "integrations" / "alpasim_driver.yaml"


@dataclass
class AdaptiveSettings:
    num_steps: int = MISSING
    reuse: list[int] = MISSING


@dataclass
class EngineSettings:
    num_steps: int | None = MISSING
    adaptive: AdaptiveSettings = field(default_factory=AdaptiveSettings)
    compile_mode: str = MISSING
    quant_group_size: int = MISSING
    cache_bucket: int = MISSING
    noise_temperature: float = MISSING
    max_new_tokens: int = MISSING

    @property
    def guidance_weight(self) -> None:
        """No guidance row runs in AlpaSim (``build_engine`` refuses one): it passes no navigation text."""
        return None


@dataclass
class DriverSettings:
    """Types only; the values live in ``conf/integrations/alpasim_driver.yaml`` and the user's file."""

    base: str = MISSING
    backbone: str | None = MISSING
    dtype: str | None = MISSING
    streaming_ft: str | None = MISSING
    drafter: str | None = MISSING
    switches: dict[str, Any] = MISSING  # bools, and quant a mode name
    engine: EngineSettings = field(default_factory=EngineSettings)
    num_samples: int = MISSING


def load_settings(path: str | Path) -> DriverSettings:
    """The settings file AlpaSim's ``model.checkpoint_path`` names, over the defaults; an unknown key,
    a wrong type or a missing export is refused naming the file and the key."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(
            f"AlpaSim model.checkpoint_path={str(path)!r}: expected a YAML file of this plugin's settings "
            f"(keys as in {DEFAULTS})"
        )
    try:
        cfg = OmegaConf.merge(
            OmegaConf.structured(DriverSettings), OmegaConf.load(DEFAULTS), OmegaConf.load(path)
        )
        settings: DriverSettings = OmegaConf.to_object(cfg)
    except OmegaConfBaseException as err:
        raise ValueError(f"{path}: {err}") from err  # OmegaConf names the key (full_key)
    switches = Switches.parse(settings.switches)  # names an unknown switch
    for on, key in ((switches.streaming, "streaming_ft"), (switches.speculative, "drafter")):
        if on and getattr(settings, key) is None:
            what = "streaming" if key == "streaming_ft" else "speculative"
            raise ValueError(f"{path}: switches.{what}=true needs {key} (an export folder), got null")
    if settings.num_samples < 1:
        raise ValueError(f"{path}: num_samples={settings.num_samples}: expected >= 1")
    return settings


def build_engine(settings: DriverSettings, device: str | torch.device) -> Engine:
    """The engine ``eval`` would build for a row with these switches: the same export checks first."""
    from ...inference.rows import RowExports, engine_config, row_engine
    from ...model.base import Base

    switches = Switches.parse(settings.switches)
    if switches.guidance:
        # AlpaSim's Alpamayo wrappers encode its route command as None and build the prompt without
        # navigation text (alpamayo_base._encode_command, create_message): no route span to remove
        raise ValueError(
            "switches.guidance=true: AlpaSim gives Alpamayo no navigation text (its wrappers drop the "
            "route command), so there is no route span to guide with; set guidance false"
        )
    base = Base.resolve(settings.base, backbone=settings.backbone).check()
    ft = Path(settings.streaming_ft) if switches.streaming else None
    drafter = Path(settings.drafter) if switches.speculative else None
    exports = RowExports.check(base, ft, drafter)
    ecfg = engine_config(settings.engine, settings.engine.max_new_tokens)
    return row_engine(base, switches, ecfg, exports, device=device, dtype=settings.dtype)


def headings_from_rotations(rot: torch.Tensor) -> np.ndarray:
    """(T,) yaw angles in radians (the rig frame at t0) of rotations [T, 3, 3]: the heading the
    action space integrated, as AlpaSim's Alpamayo wrapper takes it from the model's rotations.
    Finite differences of the positions would flip it by pi at standstill or creeping in reverse."""
    r = rot.detach().cpu().double()
    return torch.atan2(r[:, 1, 0], r[:, 0, 0]).numpy()


def flow_noise(seed: int, num_samples: int, num_waypoints: int) -> torch.Tensor:
    """[K, waypoints, 2] flow-matching draws of one call, from AlpaSim's ``inference_seed`` (the
    session's seed plus the call's count), so a rerun of a session draws the same noise."""
    return torch.randn(num_samples, num_waypoints, 2, generator=torch.Generator().manual_seed(int(seed)))


class FlashDriveDriver:
    """An engine whose streaming sessions are AlpaSim's simulation sessions."""

    def __init__(self, engine: Engine, num_samples: int = 1) -> None:
        self.engine, self.num_samples = engine, num_samples
        w = engine.model.cfg.window
        self.spec = WindowSpec.from_config(w)  # the dataset's 10 Hz grid: frames, history, future
        self.cameras: tuple[str, ...] = tuple(w.cameras)
        self._last_frames: dict[str, np.ndarray] = {}  # each session's previous frame timestamps

    @property
    def sessions(self) -> list[str]:
        """Sessions holding a streaming state."""
        return sorted(self.engine.sessions)

    def window(self, camera_images: Any, ego_pose_history: Sequence[Any]) -> Window:
        s = self.spec
        return window_from_inputs(
            camera_images,
            ego_pose_history,
            cameras=self.cameras,
            num_frames=s.num_frames,
            num_history_steps=s.num_history_steps,
            num_future_steps=s.num_future_steps,
            step_us=s.step_us,
        )

    def step(self, session_id: str | None, window: Window, seed: int) -> StepOutput:
        """One engine step for ``session_id``'s newest window; streaming continues that session's cache
        when the window is its previous one moved on by one frame, and starts over otherwise."""
        if self.engine.switches.streaming:
            if session_id is None:
                raise InputError(
                    "the streaming engine needs AlpaSim's session id, which AlpaSim's model interface "
                    "does not pass: run the driver as `python -m flashdrive_train.integrations.alpasim.serve`"
                )
            session = self.engine.session(session_id)
            last = self._last_frames.get(session_id)
            ts = window.frame_timestamps
            if session.steps and not (last.shape == ts.shape and np.array_equal(last[:, 1:], ts[:, :-1])):
                log.warning(
                    "session %s: frames %s do not follow the previous call's %s by one frame; "
                    "streaming starts over with a full prefill",
                    session_id,
                    ts[:, -1].tolist(),
                    last[:, -1].tolist(),
                )
                session.reset()
            self._last_frames[session_id] = ts.copy()
        noise = flow_noise(seed, self.num_samples, self.engine.model.n_waypoints)
        return self.engine.step(window, noise, session=session_id)

    def end_session(self, session_id: str) -> None:
        """Drop a finished session's cache (a session never seen is no error: it had none)."""
        self.engine.end_session(session_id)
        self._last_frames.pop(session_id, None)

    def coc_text(self, ids: list[int]) -> str:
        return self.engine.builder.prompts.tok.decode(ids)


class FlashDriveModelBase:
    """The project's engine (any switches, a base, a streaming_ft overlay, a drafter) as an AlpaSim
    driver model, less AlpaSim's own base class, which ``model_class`` adds; ``api`` is the module
    holding AlpaSim's interface types. ``model.checkpoint_path`` names the plugin's settings file."""

    api: ModuleType | Any

    @classmethod
    def from_config(
        cls,
        model_cfg: Any,
        device: torch.device,
        camera_ids: list[str],
        context_length: int | None,
        output_frequency_hz: int,
    ) -> FlashDriveModelBase:
        # output_frequency_hz is the driver's decision rate; waypoints come at the model's own rate,
        # which the driver reads from output_frequency_hz (the property), as for Alpamayo's wrappers
        settings = load_settings(model_cfg.checkpoint_path)
        driver = FlashDriveDriver(build_engine(settings, device), settings.num_samples)
        return cls(driver, camera_ids, context_length)

    def __init__(
        self,
        driver: FlashDriveDriver,
        camera_ids: Sequence[str] | None = None,
        context_length: int | None = None,
    ) -> None:
        self.driver = driver
        if camera_ids is not None and set(camera_ids) != set(driver.cameras):
            raise ValueError(
                f"AlpaSim inference.use_cameras={sorted(camera_ids)}: the engine's model takes the "
                f"cameras {sorted(driver.cameras)}"
            )
        if context_length is not None and context_length != driver.spec.num_frames:
            raise ValueError(
                f"AlpaSim inference.context_length={context_length}: the engine's model takes "
                f"{driver.spec.num_frames} frames per camera"
            )
        self._batch_sessions: list[str] | None = None

    @property
    def camera_ids(self) -> list[str]:
        return list(self.driver.cameras)

    @property
    def context_length(self) -> int:
        return self.driver.spec.num_frames

    @property
    def output_frequency_hz(self) -> int:
        return 1_000_000 // self.driver.spec.step_us

    def _encode_command(self, command: Any) -> None:
        return None  # as Alpamayo's wrappers: the model reads navigation from its context

    @contextmanager
    def sessions(self, session_ids: Sequence[str]) -> Iterator[None]:
        """The session id of each input of the ``predict_batch`` call made inside (``serve``)."""
        self._batch_sessions = list(session_ids)
        try:
            yield
        finally:
            self._batch_sessions = None

    def end_session(self, session_id: str) -> None:
        self.driver.end_session(session_id)

    def predict_session(self, session_id: str | None, prediction_input: Any) -> Any:
        """``predict`` for one simulation session's input."""
        self._validate_cameras(prediction_input.camera_images)
        try:
            window = self.driver.window(prediction_input.camera_images, prediction_input.ego_pose_history)
            out = self.driver.step(session_id, window, prediction_input.inference_seed)
        except InputError as err:
            raise self.api.ModelInputValidationError(str(err)) from err
        xy = out.xyz[0, :, :2].detach().cpu().double().numpy()
        text = self.driver.coc_text(out.coc)
        ms = ", ".join(f"{k} {1e3 * v:.1f}" for k, v in out.latency.items())
        log.info("FlashDriveModel session %s (%s ms) chain-of-causation: %s", session_id, ms, text)
        return self.api.ModelPrediction(
            trajectory_xy=xy,
            headings=headings_from_rotations(out.rot[0]),
            reasoning_text=text,
        )

    def predict(self, prediction_input: Any) -> Any:
        return self.predict_batch([prediction_input])[0]

    def predict_batch(self, prediction_inputs: list[Any]) -> list[Any]:
        ids = self._batch_sessions or [None] * len(prediction_inputs)
        if len(ids) != len(prediction_inputs):
            raise ValueError(f"{len(prediction_inputs)} inputs for {len(ids)} session ids")
        return [self.predict_session(s, x) for s, x in zip(ids, prediction_inputs, strict=True)]


def model_class(api: ModuleType | Any) -> type:
    """AlpaSim's ``BaseTrajectoryModel`` subclass serving the engine, over ``api`` (the module that
    defines ``BaseTrajectoryModel``, ``ModelPrediction``, ``PredictionInput`` and
    ``ModelInputValidationError``: ``alpasim_driver.models.base``). The engine's methods come first in
    the method order, so they implement AlpaSim's abstract ones."""
    return type("FlashDriveModel", (FlashDriveModelBase, api.BaseTrajectoryModel), {"api": api})
