"""``velocity``: measure how the expert's velocity changes across flow-matching steps and propose
which steps adaptive-step sampling may reuse (the paper's velocity-similarity figure, made a tool).

On held-out windows (full prefill, greedy CoC) every Euler step's velocity is recorded for
``eval.num_samples`` draws. The job plots cos(v_i, v_{i+1}) and ||v_{i+1} - v_i|| / ||v_i|| per step
(PNG), proposes a reuse schedule per tolerance (``inference.adaptive.propose_reuse``), and scores
each proposal and the paper's fixed schedule by the ADE between its trajectory and the all-steps
trajectory from the same noise, with the expert calls it saves.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

import torch
from omegaconf import DictConfig

from ..data.batch import BatchBuilder
from ..inference.adaptive import AdaptiveSteps, propose_reuse, velocity_stats
from ..inference.decode import decode_coc
from ..inference.predict import sample_trajectories
from ..metrics import ade
from ..model.vla import action_positions
from ..progress import track
from ..report import RESULT, Table, save_figure, show, subplots, write_json
from ..schema import section
from ..schema.sections import VelocitySection, WindowEvalSchema
from .base import base_options, checked_base, resolve_base
from .common import start
from .logs import Logged, record
from .training import build_datamodule, ensure_prepared, eval_set

log = logging.getLogger(__name__)


@torch.no_grad()
def measure(
    model,
    builder: BatchBuilder,
    windows,
    num_steps: int,
    num_samples: int,
    max_new_tokens: int,
    batch_size: int,
    seed: int,
    schedules: dict[str, list[int]] | None = None,
):
    """Velocities [W*K, N, 64, 2] of every step, the all-steps trajectories, and (for each schedule)
    the trajectories of the same draws with those steps reused."""
    g = torch.Generator().manual_seed(seed)
    vel, full, sched_xyz = [], [], {name: [] for name in schedules or {}}
    what = "velocity: reuse schedules" if schedules else "velocity: velocities"
    for i in track(range(0, len(windows), batch_size), what, unit="batches"):
        ws = windows[i : i + batch_size]
        batch = builder(ws, with_coc=False)
        dec = decode_coc(
            model,
            batch,
            max_new_tokens=max_new_tokens,
        )
        pos = action_positions(dec.cache.positions, dec.traj_future_start, model.n_waypoints)
        for _ in range(num_samples):
            noise = torch.randn(len(ws), model.n_waypoints, 2, generator=g)
            trace: list[torch.Tensor] = []
            a = model.sample_actions(
                dec.cache, pos, dec.visible, num_steps=num_steps, noise=noise, trace=trace
            )
            vel.append(torch.stack(trace, 1))
            full.append(model.action_space.action_to_traj(a, batch.hist_xyz, batch.hist_rot)[0])
            for name, reuse in (schedules or {}).items():
                flags = AdaptiveSteps(num_steps, tuple(reuse)).schedule()
                xyz = sample_trajectories(
                    model, dec, batch.hist_xyz, batch.hist_rot, noise[:, None], num_steps, flags
                )
                sched_xyz[name].append(xyz[:, 0])
    return torch.cat(vel), torch.cat(full), {k: torch.cat(v) for k, v in sched_xyz.items()}


def plot(stats: dict[str, torch.Tensor], path: Path) -> Path:
    steps = [f"{i}->{i + 1}" for i in range(len(stats["cosine"]))]
    fig, (a, b) = subplots(1, 2, figsize=(10, 3.6))
    a.plot(steps, stats["cosine"].tolist(), marker="o")
    a.set_title("cos(v_i, v_i+1)")
    b.plot(steps, (100 * stats["rel_diff"]).tolist(), marker="o", color="tab:red")
    b.set_title("||v_i+1 - v_i|| / ||v_i|| (%)")
    for ax in (a, b):
        ax.set_xlabel("Euler step")
        ax.grid(alpha=0.3)
    return save_figure(fig, path)


def run(cfg: DictConfig) -> dict[str, Any]:
    out = start(cfg)
    base_dir = resolve_base(cfg)
    # base and dataset are checked (and the data prepared) before any weight is read
    base = checked_base(cfg, base_dir)
    prepared_dir, prep = ensure_prepared(cfg, base.vla_config)
    model, tokenizer = base.load(**base_options(cfg)), base.tokenizer()
    model.eval()
    v, ev = section(cfg, "velocity", VelocitySection), section(cfg, "eval", WindowEvalSchema)
    dm = build_datamodule(cfg, prepared_dir, model.cfg, collate=None)
    held_out_set = eval_set(cfg, model.cfg, dm)
    windows = held_out_set.windows(ev.max_windows_per_clip)[: ev.max_windows]
    builder = BatchBuilder(model, tokenizer)
    n = v.num_steps
    args = (model, builder, windows, n, ev.num_samples, ev.max_new_tokens, ev.batch_size, cfg.seed)
    vel, _, _ = measure(*args)
    stats = velocity_stats(vel)
    schedules = {f"tol {t:g}": propose_reuse(stats["rel_to"], t) for t in v.tolerances}
    schedules["paper"] = list(v.paper_reuse)
    _, full, xyz = measure(*args, schedules=schedules)  # the same draws again (same seed), now per schedule
    rows = {
        name: {
            "reuse": reuse,
            "expert_calls": n - len(reuse),
            "ade_to_all_steps": float(ade(xyz[name], full).mean()),
        }
        for name, reuse in schedules.items()
    }
    result = {
        "windows": len(windows),
        "samples": ev.num_samples,
        "num_steps": n,
        "base": str(base_dir),
        "cosine": stats["cosine"].tolist(),
        "rel_diff": stats["rel_diff"].tolist(),
        "rel_to": stats["rel_to"].tolist(),
        "schedules": rows,
        "data_fingerprint": prep["fingerprint"],
        "eval_set": held_out_set.info(),
    }
    logged = report(result, out)
    logged.images["velocity_similarity"] = plot(stats, out / "velocity_similarity.png")
    record(cfg, result, logged)  # the config, figures, tables and PNG into the loggers
    write_json(out / RESULT, result)
    return result


def report(result: dict[str, Any], out: Path) -> Logged:
    draws = (
        f"{result['windows']} windows of the {result['eval_set']['label']} x {result['samples']} draws, "
        f"{result['num_steps']} Euler steps"
    )
    table = Table(f"velocity similarity over {draws}", ["step", "cos(v_i, v_i+1)", "rel diff %"], left=0)
    for i, (c, r) in enumerate(zip(result["cosine"], result["rel_diff"], strict=True)):
        table.add_row(f"{i}->{i + 1}", f"{c:.4f}", f"{100 * r:.2f}")
    title = "proposed schedules (ADE to the all-steps trajectory, same noise; mean over draws)"
    sched = Table(title, ["schedule", "reused steps", "expert calls", "ADE (m)"], left=0)
    for name, r in result["schedules"].items():
        sched.add_row(name, str(r["reuse"]), str(r["expert_calls"]), f"{r['ade_to_all_steps']:.4f}")
    show(table, sched)
    write_json(out / "velocity_similarity.json", result)
    return Logged(tables={"velocity_similarity": table, "schedules": sched})
