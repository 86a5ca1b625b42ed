"""The per-GPU memory estimate (``describe job=...``) against ``torch.cuda.max_memory_allocated``.

One steady-state training step of streaming_ft and of the drafter (each job's own LightningModule,
bf16 frozen weights, bf16 autocast, fp32 masters: the real recipes' precision) on random weights of
a preset, measured and compared with ``model/memory.py``'s estimate for the same shapes and levers.
Exits 1 when one is off by more than 25 %. The same measurement as ``tests/test_memory_measured.py``
(whose CPU half runs in the default suite); 10B shapes fit one 80 GB card at batch 1-2.

    .venv/bin/python scripts/gpu_memory_check.py --json $OUT/gpu_memory.json
    .venv/bin/python scripts/gpu_memory_check.py --presets tiny --device cpu   # the CPU measurement
"""

from __future__ import annotations

import argparse
import gc
import json
import sys
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "tests"))  # the measurement and the synthetic windows the tests use

from helpers.memory import compare, measure_drafter, measure_streaming_ft  # noqa: E402

TOLERANCE = 0.25
# (job, preset) -> the step's shapes and levers: the recipes' (activation checkpointing, sampled
# anchors, chunked cross-entropy) at a batch one card holds
CASES = {
    ("streaming_ft", "small"): dict(batch=4, coc=16, length=3, ckpt=True),
    ("drafter", "small"): dict(batch=4, coc=16, length=2, ckpt=True, num_anchors=8, loss_chunk=8),
    ("streaming_ft", "alpamayo1_5"): dict(batch=1, coc=32, length=2, ckpt=True),
    ("drafter", "alpamayo1_5"): dict(batch=2, coc=32, length=2, ckpt=True, num_anchors=8, loss_chunk=16),
    ("streaming_ft", "tiny"): dict(batch=2, coc=8, length=2, ckpt=True),
    ("drafter", "tiny"): dict(batch=2, coc=8, length=2, ckpt=True, num_anchors=4, loss_chunk=3),
}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--presets", nargs="+", default=["small", "alpamayo1_5"])
    ap.add_argument("--jobs", nargs="+", default=["streaming_ft", "drafter"])
    ap.add_argument("--device", default="cuda", choices=["cuda", "cpu"])
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args()
    if args.device == "cuda" and not torch.cuda.is_available():
        sys.exit("gpu_memory_check: no CUDA device (torch.cuda.is_available() is False)")
    rows, bad = [], []
    for preset in args.presets:
        for job in args.jobs:
            kw = CASES[(job, preset)]
            t = time.perf_counter()
            measure = measure_streaming_ft if job == "streaming_ft" else measure_drafter
            measured, plan, phases = measure(preset, device=args.device, **kw)
            ratio, line = compare(measured, plan, phases)
            ok = abs(ratio - 1) <= TOLERANCE
            print(f"{job} {preset} {kw}: {line}; ratio {ratio:.3f} {'ok' if ok else 'OFF'}", flush=True)
            rows.append(
                {
                    "job": job,
                    "preset": preset,
                    "device": args.device,
                    **kw,
                    "measured_gib": measured,
                    "estimated_gib": plan.total,
                    "peak_phase": plan.peak_phase,
                    "phases_gib": plan.phase_totals(),
                    "ratio": ratio,
                    "seconds": time.perf_counter() - t,
                }
            )
            bad += [] if ok else [f"{job} {preset}"]
            gc.collect()
            if args.device == "cuda":
                torch.cuda.empty_cache()
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(rows, indent=2))
    if bad:
        print(
            f"gpu_memory_check: measured peak off the estimate by more than {TOLERANCE:.0%}: {', '.join(bad)}"
        )
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
