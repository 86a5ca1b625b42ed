"""The closed_loop job's loop (``jobs.closed_loop.run_row``) with every engine row on the tiny stand-in:
each drives the world, scores finite metrics, plans once per step and leaves its warm-up steps out of
the latency; rows with the same math drive the same path; the report draws the paths and latency."""

from __future__ import annotations

import copy
import dataclasses

import numpy as np
import pytest
import torch
from helpers.models import builder_for, make_model

from flashdrive_train.data.windows import WindowSpec
from flashdrive_train.data.world import SyntheticWorldConfig
from flashdrive_train.inference.engine import STAGES, SWITCHES, Engine, EngineConfig, Switches
from flashdrive_train.jobs.closed_loop import paths_figure, run_row
from flashdrive_train.model.drafter import Drafter, drafter_config_for
from flashdrive_train.model.init import init_weights
from flashdrive_train.sim import ClosedLoopConfig

SPEC = WindowSpec()
EPISODES = [(2, 20)]  # seed 2 (urban), from pose 20 (tests/test_sim.py's recorded state)
STEPS, MAX_NEW = 2, 4
ROWS = {  # conf/closed_loop.yaml's rows: the baseline, each technique, all (compile: slow on CPU)
    "baseline": Switches(),
    "streaming": Switches(streaming=True),
    "speculative": Switches(speculative=True),
    "adaptive_steps": Switches(adaptive_steps=True),
    "fused": Switches(fused=True),
    "all": Switches(streaming=True, speculative=True, adaptive_steps=True, fused=True),
}


@pytest.fixture(scope="module")
def parts():
    model = make_model(layers=2)
    for part in (model.expert, model.action_in_proj, model.action_out_proj):
        init_weights(part)  # a smooth expert, as tests/test_engine.py's: rounding does not blow up
    torch.manual_seed(1)
    drafter = Drafter(drafter_config_for(model.cfg, block_size=4)).eval()
    wc = model.cfg.window
    wcfg = SyntheticWorldConfig(image_height=wc.image_height, image_width=wc.image_width)
    return model, builder_for(model), drafter, wcfg


def drive(parts, sw: Switches, dtype=torch.float32, warmup: int = 1, wrap=None):
    model, builder, drafter, wcfg = parts
    engine = Engine(
        copy.deepcopy(model).to(dtype),
        builder,
        sw,
        EngineConfig(max_new_tokens=MAX_NEW),
        copy.deepcopy(drafter).to(dtype) if sw.speculative else None,
    )
    engine = wrap(engine) if wrap else engine
    g = torch.Generator().manual_seed(0)
    noise = torch.randn(len(EPISODES), STEPS, 1, model.n_waypoints, 2, generator=g).to(dtype)
    return run_row(engine, EPISODES, wcfg, SPEC, ClosedLoopConfig(), STEPS, noise, warmup)


@pytest.mark.parametrize("name", list(ROWS))
def test_every_engine_row_drives_the_loop(parts, name):
    """contract: every engine row (the baseline, each technique, all but compile) drives a closed-loop
    episode: one plan per step, the ego moves, every metric and every stage's latency is finite."""
    summary, traces = drive(parts, ROWS[name])
    (trace,) = traces
    assert len(trace.plans) == STEPS and len(trace.ego_xy) == STEPS + 1
    assert all(np.isfinite(p).all() for _, _, p in trace.plans)
    assert np.linalg.norm(trace.ego_xy[-1] - trace.ego_xy[0]) > 0.5
    assert all(np.isfinite(v) for v in summary["metrics"].values()), summary["metrics"]
    lat = summary["latency_s"]
    assert set(lat) == {*STAGES, "total"} and all(np.isfinite(v) and v > 0 for v in lat.values())


@pytest.mark.slow  # torch.compile on CPU: tens of seconds
@pytest.mark.parametrize(
    "sw",
    [Switches(compile=True), Switches(**{s: True for s in SWITCHES if s not in ("quant", "guidance")})],
    ids=Switches.label,
)
def test_compiled_rows_drive_the_loop(parts, sw):
    """contract: the compile row and conf's `all` row (every switch) drive the loop with finite metrics."""
    summary, (trace,) = drive(parts, sw)
    assert len(trace.plans) == STEPS and all(np.isfinite(v) for v in summary["metrics"].values())


@pytest.mark.parametrize("switch", ["fused", "speculative"])
def test_rows_with_the_same_math_drive_the_same_path(parts, switch):
    """contract: fused and speculative rows compute the baseline's trajectory (tests/test_engine.py, in
    fp64), so in the loop they drive the baseline's path and plans and score its metrics."""
    torch.set_default_dtype(torch.float64)  # the autouse fixture restores it
    (base, (a,)), (other, (b,)) = (drive(parts, sw, torch.float64) for sw in (Switches(), ROWS[switch]))
    np.testing.assert_allclose(b.ego_xy, a.ego_xy, atol=1e-9, rtol=0)
    for (_, _, pa), (_, _, pb) in zip(a.plans, b.plans, strict=True):
        np.testing.assert_allclose(pb, pa, atol=1e-9, rtol=0)
    assert base["metrics"] == pytest.approx(other["metrics"], abs=1e-9)


class SlowFirstStep:
    """An engine whose first step of an episode reports 1 s per stage (compilation), later ones 1 ms."""

    def __init__(self, engine: Engine):
        self.engine, self.k = engine, 0

    def reset(self) -> None:
        self.engine.reset()
        self.k = 0

    def step(self, window, noise):
        out = self.engine.step(window, noise)
        out = dataclasses.replace(out, latency={s: 1.0 if self.k == 0 else 1e-3 for s in STAGES})
        self.k += 1
        return out


def test_warmup_steps_are_left_out_of_the_latency(parts):
    """contract: the first closed_loop.warmup steps of an episode drive the car but their latency
    (compilation) is not in the row's latency."""
    summary, _ = drive(parts, Switches(), warmup=1, wrap=SlowFirstStep)
    assert summary["latency_s"]["total"] == pytest.approx(len(STAGES) * 1e-3)
    summary, _ = drive(parts, Switches(), warmup=0, wrap=SlowFirstStep)
    assert summary["latency_s"]["total"] == pytest.approx(len(STAGES) * (1.0 + 1e-3) / 2)


def test_warmup_must_leave_a_scored_step(parts):
    """contract: closed_loop.warmup >= steps would score no latency: refused, naming the keys."""
    with pytest.raises(ValueError, match=r"closed_loop.warmup=2: expected 0 <= warmup < closed_loop.steps=2"):
        drive(parts, Switches(), warmup=STEPS)


def test_paths_figure_draws_every_row(parts, tmp_path):
    """contract: the paths PNG is written for the rows' episodes (the road, route, paths)."""
    _, traces = drive(parts, Switches())
    png = paths_figure({"baseline": traces, "again": traces}, 4, tmp_path / "paths.png")
    assert png.is_file() and png.stat().st_size > 1000
