"""``eval``: the paper's Table 1 on held-out clips, one engine configuration per row.

Every row runs the same clips step by step through the engine (batch 1, as a car would), with the
same flow-matching noise per (clip, step), so rows differ only by their switches. The first
``eval.warmup`` steps of every clip are run but not scored (the first full prefill happens there),
and each row first runs ``eval.warmup_clips`` whole clips unscored, so that compilation happens
there too: a path first taken late in a clip (a longer CoC, a fully accepted draft block) would
otherwise recompile inside a scored step. Latency is per stage, mean over scored steps, of the first
trajectory only (the paper's "latency with 1 trajectory"); the other samples are drawn untimed for
minADE_6. Rows with ``streaming`` use the ``streaming_ft`` expert, as in the paper. On CPU the table
reports latency as speedups against the baseline row of the same run; milliseconds only on a GPU.
"""

from __future__ import annotations

import json
import logging
from pathlib import Path
from typing import Any

import torch
from omegaconf import DictConfig
from rich.console import Console
from rich.table import Table

from ..inference.adaptive import AdaptiveSteps
from ..inference.engine import STAGES, Engine, EngineConfig, Switches
from ..metrics import mean_of_clip_means, min_ade, token_accuracy
from ..model.checkpoint import read_vla_config
from .base import base_options, resolve_base, resolve_job_export
from .common import start, to_plain
from .training import build_datamodule, ensure_prepared

log = logging.getLogger(__name__)


def engine_config(e: dict[str, Any], ev: dict[str, Any]) -> EngineConfig:
    a = e["adaptive"]
    return EngineConfig(
        max_new_tokens=ev["max_new_tokens"], num_steps=e.get("num_steps"),
        adaptive=AdaptiveSteps(num_steps=a["num_steps"], reuse=tuple(a["reuse"])), compile_mode=e["compile_mode"],
    )  # fmt: skip


def score_row(engine: Engine, clips, noise: torch.Tensor, warmup: int, warmup_clips: int = 0) -> dict[str, Any]:
    builder, switches = engine.builder, engine.switches
    for c, windows in enumerate(clips[:warmup_clips]):  # run, not scored: compiles every path they take
        engine.reset()
        for k, w in enumerate(windows):
            engine.step(w, noise[c, k])
    lat = {s: [] for s in STAGES}
    tokens, m1, mk, coc, refs, ids, accepted = 0, [], [], [], [], [], []
    for c, windows in enumerate(clips):
        engine.reset()
        for k, w in enumerate(windows):
            out = engine.step(w, noise[c, k])
            if k < warmup:
                continue
            for s in STAGES:
                lat[s].append(out.latency[s])
            tokens += out.decoded_tokens
            best, first = min_ade(out.xyz[None], torch.from_numpy(w.fut_xyz)[None].to(out.xyz))
            m1.append(float(first[0]))
            mk.append(float(best[0]))
            coc.append(out.coc)
            refs.append(builder.coc_ids(w.coc))
            ids.append(w.clip_id)
            if out.spec is not None:
                accepted += out.spec.accepted
    mean = {s: sum(v) / len(v) for s, v in lat.items()}
    mean["total"] = sum(mean[s] for s in STAGES)
    k = noise.shape[2]
    return {
        "switches": {s: getattr(switches, s) for s in Switches.__dataclass_fields__},
        "latency_s": mean,
        "decode_tokens_per_s": tokens / sum(lat["decode"]),
        "minade_1": mean_of_clip_means(m1, ids),
        f"minade_{k}": mean_of_clip_means(mk, ids),
        "coc_token_accuracy": token_accuracy(coc, refs),
        "tau": sum(a + 1 for a in accepted) / len(accepted) if accepted else None,
        "windows": len(ids),
    }


def add_speedups(rows: dict[str, dict[str, Any]], baseline: str) -> None:
    ref = rows[baseline]["latency_s"]
    for r in rows.values():
        r["speedup"] = {s: ref[s] / r["latency_s"][s] for s in ref}
        r["speedup"]["decode_tokens_per_s"] = r["decode_tokens_per_s"] / rows[baseline]["decode_tokens_per_s"]


def report(result: dict[str, Any], out: Path) -> None:
    rows, meta = result["rows"], result["meta"]
    gpu, k = meta["device"].startswith("cuda"), meta["num_samples"]
    stages = [*STAGES, "total"]

    def lat(r: dict, s: str) -> str:
        x = f"{r['speedup'][s]:.2f}x"
        return f"{r['latency_s'][s] * 1e3:.1f} ms ({x})" if gpu else x

    cols = [*stages, "tok/s", "minADE_1", f"minADE_{k}", "CoC acc", "tau"]  # tau: tokens per verify
    unit = "ms (speedup)" if gpu else "speedup vs baseline"
    title = (f"eval: {meta['windows']} held-out windows of {meta['clips']} clips, latency {unit} per stage "
             f"(1 trajectory, {meta['warmup']} warm-up steps per clip excluded); minADE: mean of per-clip means")  # fmt: skip
    table = Table(title=title)
    table.add_column("row")
    for c in cols:
        table.add_column(c, justify="right")
    md = [f"{title}\n", "| row | " + " | ".join(cols) + " |", "|---|" + "---:|" * len(cols)]
    for name, r in rows.items():
        tps = f"{r['decode_tokens_per_s']:.0f}" if gpu else f"{r['speedup']['decode_tokens_per_s']:.2f}x"
        vals = [lat(r, s) for s in stages] + [tps, f"{r['minade_1']:.3f}", f"{r[f'minade_{k}']:.3f}",
                                               f"{r['coc_token_accuracy']:.3f}", "-" if r["tau"] is None else f"{r['tau']:.2f}"]  # fmt: skip
        table.add_row(name, *vals)
        md.append(f"| {name} | " + " | ".join(vals) + " |")
    Console(width=max(Console().width, 150)).print(table)  # a narrow terminal would truncate the figures
    (out / "eval_table.md").write_text("\n".join(md) + "\n")
    (out / "eval_table.json").write_text(json.dumps(result, indent=2))
    latency_chart(rows, gpu, out / "latency.png")


def latency_chart(rows: dict[str, dict[str, Any]], gpu: bool, path: Path) -> None:
    """Stacked per-stage latency per row: milliseconds on a GPU, fractions of the baseline total on CPU."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(rows)
    base_total = rows[names[0]]["latency_s"]["total"]
    fig, ax = plt.subplots(figsize=(8, 0.5 * len(names) + 1.5))
    left = [0.0] * len(names)
    for s in STAGES:
        vals = [rows[n]["latency_s"][s] * (1e3 if gpu else 1 / base_total) for n in names]
        ax.barh(names, vals, left=left, label=s)
        left = [a + b for a, b in zip(left, vals)]
    ax.invert_yaxis()
    ax.set_xlabel("latency per step (ms)" if gpu else f"latency per step, fraction of '{names[0]}' total (CPU)")
    ax.legend(loc="lower right")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def run(cfg: DictConfig) -> dict[str, Any]:
    out = start(cfg)
    rows_cfg = {name: Switches.parse(to_plain(sw) or {}) for name, sw in to_plain(cfg.rows).items()}
    if not rows_cfg:
        raise ValueError("eval: rows is empty; give at least one row of engine switches")
    base_dir = resolve_base(cfg)
    ft_dir = resolve_job_export(cfg, "streaming_ft") if any(s.streaming for s in rows_cfg.values()) else None
    drafter_dir = resolve_job_export(cfg, "drafter") if any(s.speculative for s in rows_cfg.values()) else None
    model_cfg = read_vla_config(base_dir, backbone=cfg.get("backbone"))
    prepared_dir, prep = ensure_prepared(cfg, model_cfg)
    ev = to_plain(cfg.eval)
    dm = build_datamodule(cfg, prepared_dir, model_cfg, collate=None)
    clips = dm.held_out_clips(ev["steps"], ev.get("max_clips"))
    device = torch.device(cfg.device if cfg.device != "auto" else ("cuda" if torch.cuda.is_available() else "cpu"))
    g = torch.Generator().manual_seed(cfg.seed)
    n_waypoints = model_cfg.action_space.n_waypoints
    noise = torch.randn(len(clips), ev["steps"], ev["num_samples"], n_waypoints, 2, generator=g)
    ecfg = engine_config(to_plain(cfg.engine), ev)
    rows = {}
    for name, sw in rows_cfg.items():
        log.info("eval: row %s (%s)", name, sw.label())
        engine = Engine.load(base_dir, sw, ecfg, streaming_ft=ft_dir if sw.streaming else None,
                             drafter=drafter_dir if sw.speculative else None, device=device,
                             **base_options(cfg))  # fmt: skip
        rows[name] = score_row(engine, clips, noise, ev["warmup"], ev["warmup_clips"])
    add_speedups(rows, next(iter(rows)))
    result = {
        "rows": rows,
        "meta": {
            "device": str(device) if device.type == "cpu" else f"cuda ({torch.cuda.get_device_name(device)})",
            "baseline": next(iter(rows)), "clips": len(clips), "windows": rows[next(iter(rows))]["windows"],
            "warmup": ev["warmup"], "num_samples": ev["num_samples"], "aggregation": "mean of per-clip means",
            "latency": "per stage, mean over scored steps, first trajectory only",
            "base": str(base_dir), "streaming_ft": str(ft_dir) if ft_dir else None,
            "drafter": str(drafter_dir) if drafter_dir else None, "data_fingerprint": prep["fingerprint"],
        },  # fmt: skip
    }
    report(result, out)
    (out / "result.json").write_text(json.dumps(result, indent=2))
    return result
