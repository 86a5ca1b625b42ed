"""One engine configuration scored over held-out clips: per-stage latency, decode throughput, minADE,
CoC token accuracy and τ; and the speed-ups of a set of such rows against a baseline row. The
``eval`` job's table and ``scripts/bench_engine.py`` are both built from these."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import torch

from ..data.windows import Window
from ..metrics import clip_mean_se, mean_of_clip_means, min_ade, paired_clip_difference, token_accuracy
from ..progress import track
from .engine import STAGES, Engine, Switches
from .speculative import SpecStats


def mean(values: Sequence[float]) -> float:
    return sum(values) / len(values)


def steps(clips: Sequence[Sequence[Window]]) -> list[tuple[int, int, Window]]:
    """(clip, step, window) of every step of ``clips``, clip by clip."""
    return [(c, k, w) for c, windows in enumerate(clips) for k, w in enumerate(windows)]


def aggregate_latency(
    lat: dict[str, list[float]], latency: Callable[[Sequence[float]], float] = mean
) -> dict[str, float]:
    """Each stage's seconds over the scored steps (``latency``: the mean, or a benchmark's median), and
    their ``total``; the caller leaves its warm-up steps (compilation, the first full prefill) out."""
    agg = {s: latency(lat[s]) for s in STAGES}
    agg["total"] = sum(agg[s] for s in STAGES)
    return agg


def score_row(
    engine: Engine,
    clips: Sequence[Sequence[Window]],
    noise: torch.Tensor,
    warmup: int,
    warmup_clips: int = 0,
    *,
    latency: Callable[[Sequence[float]], float] = mean,
    before_step: Callable[[int, int], None] | None = None,
    name: str | None = None,
) -> dict[str, Any]:
    """Run every clip step by step with ``noise[clip, step]``, scoring the steps after the first
    ``warmup`` of each; ``warmup_clips`` whole clips run unscored first, so that compilation happens
    there. ``latency`` aggregates each stage's seconds over the scored steps (the mean; benchmarks may
    take the median); ``before_step(clip, step)`` runs before each step (e.g. to feed an oracle
    drafter the continuation of that step). The warm-up and the scored steps are counted (``track``),
    under the row's ``name`` where given."""
    builder, switches = engine.builder, engine.switches
    label = f"row {name}: " if name else ""
    # run, not scored: compiles every path they take
    for c, k, w in track(steps(clips[:warmup_clips]), f"{label}compile warm-up", unit="steps"):
        if k == 0:
            engine.reset()
        if before_step is not None:
            before_step(c, k)
        engine.step(w, noise[c, k])
    lat = {s: [] for s in STAGES}
    tokens, m1, mk, coc, refs, ids, specs = 0, [], [], [], [], [], []
    for c, k, w in track(steps(clips), f"{label}scoring", unit="steps"):
        if k == 0:
            engine.reset()
        if before_step is not None:
            before_step(c, k)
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
            specs.append(out.spec)
    agg = aggregate_latency(lat, latency)
    k = noise.shape[2]
    spec = SpecStats.pooled(specs)
    return {
        "switches": {s: getattr(switches, s) for s in Switches.__dataclass_fields__},
        "latency_s": agg,
        "decode_tokens_per_s": tokens / sum(lat["decode"]),
        "minade_1": mean_of_clip_means(m1, ids),
        f"minade_{k}": mean_of_clip_means(mk, ids),
        # standard errors over clips (NaN below 2 clips); the per-clip means pair rows (same clips and
        # noise) in ``add_paired_differences``
        "minade_1_se": clip_mean_se(m1, ids),
        f"minade_{k}_se": clip_mean_se(mk, ids),
        "clip_means": {"minade_1": _clip_means(m1, ids), f"minade_{k}": _clip_means(mk, ids)},
        "coc_token_accuracy": token_accuracy(coc, refs),
        "tau": spec.tau if spec.rounds else None,
        "windows": len(ids),
    }


def _clip_means(values: Sequence[float], ids: Sequence[str]) -> dict[str, float]:
    out: dict[str, list[float]] = {}
    for v, c in zip(values, ids, strict=True):
        out.setdefault(c, []).append(v)
    return {c: sum(v) / len(v) for c, v in out.items()}


def add_paired_differences(rows: dict[str, dict[str, Any]], baseline: str) -> None:
    """Each row's ``vs_baseline``: per minADE, the mean over clips of (row - ``baseline``) per-clip
    means and its paired standard error over clips (every row scores the same clips with the same
    noise, so the clip-to-clip spread that both share cancels)."""
    ref = rows[baseline]["clip_means"]
    for r in rows.values():
        r["vs_baseline"] = {}
        for metric, means in r["clip_means"].items():
            ids = list(means)
            diff, se = paired_clip_difference([means[c] for c in ids], [ref[metric][c] for c in ids], ids)
            r["vs_baseline"][metric] = {"diff": diff, "se": se}


def add_speedups(rows: dict[str, dict[str, Any]], baseline: str) -> None:
    """Each row's ``speedup`` per stage (and in decode tokens/s) against the ``baseline`` row."""
    ref = rows[baseline]["latency_s"]
    for r in rows.values():
        r["speedup"] = {s: ref[s] / r["latency_s"][s] for s in ref}
        r["speedup"]["decode_tokens_per_s"] = r["decode_tokens_per_s"] / rows[baseline]["decode_tokens_per_s"]
