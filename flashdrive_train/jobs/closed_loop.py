"""``closed_loop``: engine rows driving the synthetic world in the loop, scored by AlpaSim's metrics
(``flashdrive_train.sim``).

Each episode starts at the first window of a held-out clip (the same clips as ``eval``), re-simulated
from the clip's seed; every step the engine plans from the world's window (streaming state kept
across the episode's steps), the ego follows the first trajectory through the tracking controller,
the other drivers react and the world renders the next window. Every row runs the same episodes with
the same noise. Per row: the mean of every metric over episodes (booleans: rates) and the per-stage
latency over the steps after each episode's first ``closed_loop.warmup`` (compilation, the first full
prefill: ``inference.scoring.aggregate_latency``, as ``eval``). The report writes the table (JSON,
markdown), ``closed_loop_paths.png`` (a few episodes' paths over the road) and
``closed_loop_latency.png`` (per-stage latency per row), logged through ``jobs.logs.record``.

Not here: the paper's 100 AlpaSim clips (that is the AlpaSim driver plugin,
``integrations.alpasim``); episodes beyond the synthetic world (``data.source=synthetic`` only).
"""

from __future__ import annotations

import dataclasses
import logging
import math
from pathlib import Path
from typing import Any

import numpy as np
import torch
from omegaconf import DictConfig

from ..data.windows import WindowSpec
from ..data.world import SyntheticWorldConfig
from ..data.world.trace import simulate
from ..inference.engine import STAGES, Engine
from ..inference.rows import engine_config
from ..inference.scoring import aggregate_latency
from ..metrics import clip_mean_se
from ..report import RESULT, Table, pm, save_figure, show, subplots, write_json, write_markdown
from ..schema import section
from ..schema.sections import ClosedLoopSection, EngineSchema
from ..sim import ClosedLoopConfig, ClosedLoopWorld, EpisodeTrace, episode_metrics
from .common import start, to_plain
from .eval import latency_chart, setup_rows
from .logs import Logged, record

log = logging.getLogger(__name__)


def clip_seed(clip_id: str) -> int:
    """The world seed of a synthetic clip (``data.sources.SyntheticSource`` names clip i synth-<seed>)."""
    prefix = "synth-"
    if not clip_id.startswith(prefix) or not clip_id[len(prefix) :].isdigit():
        raise ValueError(f"closed_loop: clip {clip_id!r} is not a synthetic-world clip (synth-NNNNNN)")
    return int(clip_id[len(prefix) :])


def run_row(
    engine: Engine,
    episodes: list[tuple[int, int]],
    world_cfg: SyntheticWorldConfig,
    spec: WindowSpec,
    sim_cfg: ClosedLoopConfig,
    steps: int,
    noise: torch.Tensor,
    warmup: int = 0,
) -> tuple[dict[str, Any], list[EpisodeTrace]]:
    """Every episode (seed, start pose) for ``steps`` steps; noise [episodes, steps, K, 64, 2]. The first
    ``warmup`` steps of each episode drive the car and are scored by the metrics, but their latency
    (compilation, the first full prefill) is left out, as ``eval``'s. Returns the row's summary and
    each episode's trace (for the path figure)."""
    if not 0 <= warmup < steps:
        raise ValueError(f"closed_loop.warmup={warmup}: expected 0 <= warmup < closed_loop.steps={steps}")
    per_episode, traces, lat = [], [], {s: [] for s in STAGES}
    for e, (seed, i_start) in enumerate(episodes):
        engine.reset()
        world = ClosedLoopWorld(seed, i_start, world_cfg, spec, sim_cfg)
        window = world.observation()
        for k in range(steps):
            out = engine.step(window, noise[e, k])
            if k >= warmup:
                for s in STAGES:
                    lat[s].append(out.latency[s])
            window = world.step(out.xyz[0].cpu().double().numpy())
        trace = world.episode(simulate(seed, world_cfg))
        traces.append(trace)
        per_episode.append({"seed": seed, "i_start": i_start, **episode_metrics(trace)})
    names = [k for k in per_episode[0] if k not in ("seed", "i_start")]
    ids = [str(e) for e in range(len(per_episode))]  # one episode per clip: the independent units
    summary = {
        "metrics": {k: float(np.mean([float(p[k]) for p in per_episode])) for k in names},
        # standard error of each mean over episodes (NaN below 2); rows share episodes and noise
        "metrics_se": {k: clip_mean_se([float(p[k]) for p in per_episode], ids) for k in names},
        "latency_s": aggregate_latency(lat),
        "episodes": per_episode,
    }
    return summary, traces


def paths_figure(
    traces: dict[str, list[EpisodeTrace]], n: int, path: Path, titles: list[str] | None = None
) -> Path:
    """The first ``n`` episodes, one panel each: the road's lane boundaries (edges solid), the recorded
    route, every row's driven path (a dot at its start) and its other cars' and pedestrians' final
    positions (crosses)."""
    rows = list(traces)
    n = min(n, len(traces[rows[0]]))
    fig, axes = subplots(1, n, figsize=(5 * n, 5), squeeze=False)
    colors = [f"C{i}" for i in range(len(rows))]
    for e, ax in enumerate(axes[0]):
        ref = traces[rows[0]][e]
        drawn = np.concatenate([ref.route_xy, *[traces[r][e].ego_xy for r in rows]])
        lo, hi = drawn.min(0), drawn.max(0)
        margin = 0.1 * float((hi - lo).max()) + ref.road.lane_width * ref.road.num_lanes
        lo, hi = lo - margin, hi + margin
        road = ref.road
        reach = max(abs(road.left_edge), abs(road.right_edge))  # boundaries of a centreline point near
        near = np.all((road.xy >= lo - reach) & (road.xy <= hi + reach), axis=1)
        s = road.s[near]
        for j in range(road.num_lanes + 1):
            xy = road.to_xy(s, np.full_like(s, road.right_edge + j * road.lane_width))
            edge = j in (0, road.num_lanes)
            ax.plot(*xy.T, color="0.3" if edge else "0.6", lw=1.2 if edge else 0.8, ls="-" if edge else "--")
        ax.plot(*ref.route_xy.T, color="k", lw=2.5, alpha=0.3, label="recorded route")
        for r, c in zip(rows, colors, strict=True):
            tr = traces[r][e]
            ax.plot(*tr.ego_xy.T, color=c, lw=1.5, label=r)
            ax.plot(*tr.ego_xy[0], "o", color=c, ms=4)
            last = tr.agent_xy[-1]
            keep = np.all(np.isfinite(last) & (last >= lo) & (last <= hi), axis=1)
            ax.plot(*last[keep].T, "x", color=c, ms=5, ls="none")
        ax.set_xlim(lo[0], hi[0])
        ax.set_ylim(lo[1], hi[1])
        ax.set_aspect("equal", adjustable="datalim")
        ax.set_title(titles[e] if titles else f"episode {e}", fontsize=9)
        ax.set_xlabel("x (m)")
    axes[0][0].set_ylabel("y (m)")
    axes[0][0].legend(loc="best", fontsize=7)
    return save_figure(fig, path)


def report(result: dict[str, Any], out: Path, traces: dict[str, list[EpisodeTrace]]) -> Logged:
    rows = result["rows"]
    cols = [
        "collision_any",
        "offroad",
        "wrong_lane",
        "progress",
        "progress_rel",
        "dist_to_gt_trajectory",
        "dist_to_gt_location",
        "plan_deviation",
        "total ms",
    ]
    meta = result["meta"]
    title = (
        f"closed_loop: {meta['episodes']} episodes x {meta['steps']} steps from clips of the "
        f"{meta.get('eval_set', {}).get('label', 'held-out split')} "
        f"(AlpaSim metrics, mean over episodes ± standard error; latency: {meta['warmup']} warm-up steps "
        "per episode excluded)"
    )
    table = Table(title, ["row", *cols])
    for name, r in rows.items():
        m, se = r["metrics"], r.get("metrics_se", {})
        cells = [pm(m[c], se.get(c, math.nan)) for c in cols[:-1]]
        table.add_row(name, *cells, f"{r['latency_s']['total'] * 1e3:.1f}")
    show(table, min_width=150)
    write_markdown(out / "closed_loop_table.md", title, table.markdown())
    write_json(out / "closed_loop_table.json", result)
    first = next(iter(rows.values()))["episodes"]
    titles = [f"synth-{ep['seed']:06d} from pose {ep['i_start']}" for ep in first]
    images = {
        "paths": paths_figure(traces, meta["plot_episodes"], out / "closed_loop_paths.png", titles),
        "latency": latency_chart(rows, meta["device"].startswith("cuda"), out / "closed_loop_latency.png"),
    }
    return Logged(tables={"closed_loop": table}, images=images)


def run(cfg: DictConfig) -> dict[str, Any]:
    out = start(cfg)
    if cfg.data.source != "synthetic":
        raise ValueError(
            f"closed_loop: data.source={cfg.data.source}: the loop runs the synthetic world only"
        )
    sim_cfg = ClosedLoopConfig.from_dict(to_plain(cfg.sim) or {})
    setup = setup_rows(cfg, "closed_loop")
    model_cfg, held_out_set, device = setup.base.vla_config, setup.held_out_set, setup.device
    cl = section(cfg, "closed_loop", ClosedLoopSection)
    spec = WindowSpec.from_config(model_cfg.window)
    clips = held_out_set.clips(1, cl.max_clips)
    # the world renders at the model's frame size, as prepare resizes recorded clips to it
    world_cfg = dataclasses.replace(
        SyntheticWorldConfig(**(to_plain(cfg.data.world) or {})),
        image_height=model_cfg.window.image_height,
        image_width=model_cfg.window.image_width,
    )
    episodes = [(clip_seed(w[0].clip_id), spec.num_past) for w in clips]
    steps = cl.steps
    if spec.num_past + steps >= world_cfg.num_poses:
        raise ValueError(
            f"closed_loop.steps={steps}: expected < {world_cfg.num_poses - spec.num_past} "
            f"(a clip of {world_cfg.num_poses} poses, episodes start at pose {spec.num_past})"
        )
    g = torch.Generator().manual_seed(cfg.seed)
    noise = torch.randn(len(episodes), steps, 1, model_cfg.action_space.n_waypoints, 2, generator=g)
    ecfg = engine_config(section(cfg, "engine", EngineSchema), cl.max_new_tokens)
    rows, traces = {}, {}
    for name, sw in setup.rows.items():
        log.info("closed_loop: row %s (%s)", name, sw.label())
        engine = setup.engine(sw, ecfg)
        rows[name], traces[name] = run_row(
            engine, episodes, world_cfg, spec, sim_cfg, steps, noise, cl.warmup
        )
    result = {
        "rows": rows,
        "meta": {
            "device": str(device),
            "episodes": len(episodes),
            "steps": steps,
            "warmup": cl.warmup,
            "plot_episodes": cl.plot_episodes,
            "sim": dataclasses.asdict(sim_cfg),
            "base": str(setup.base.path),
            **setup.export_paths(),
            "data_fingerprint": setup.prep["fingerprint"],
            "eval_set": held_out_set.info(),
        },
    }
    record(cfg, result, report(result, out, traces))  # the config, figures and table into the loggers
    write_json(out / RESULT, result)
    return result
