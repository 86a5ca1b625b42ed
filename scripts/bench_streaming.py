"""Streaming step vs full recompute of the same window, and streaming_ft's memory against L.

1. Time per window, same model, same run: the vision tower (16 frames vs the 4 newest) and the
   decoder prefill (the whole prompt vs the newest frames + the text tail over the streaming cache).
   FlashDrive reports 3.4x (encode) and 3.2x (prefill); 4x is the bound (a quarter of the frames).
2. Peak memory of one streaming_ft training step at L=5 and L=17 (each in a fresh process, peak
   RSS above the process's RSS before the step): the rollout keeps no graph, so it must stay flat.

CPU figures are ratios; milliseconds only mean something on a GPU.

    python scripts/bench_streaming.py --model small
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import resource
import statistics
import time

import numpy as np
import torch

from flashdrive_train.data.batch import BatchBuilder
from flashdrive_train.data.windows import Window
from flashdrive_train.data.world.tokenizer import build_tiny_tokenizer
from flashdrive_train.inference.prefill import prefill_prompt
from flashdrive_train.inference.streaming import StreamingState
from flashdrive_train.model.kv_cache import KVCache
from flashdrive_train.model.presets import load_preset
from flashdrive_train.model.vla import AlpamayoVLA


def clip_windows(model: AlpamayoVLA, n: int, seed: int = 0) -> list[Window]:
    """n consecutive windows of a random-pixel clip (window k shows frames k..k+3 of each view)."""
    w = model.cfg.window
    views, frames = len(w.cameras), w.num_frames
    rng = np.random.default_rng(seed)
    video = rng.integers(0, 256, (views, n + frames - 1, w.image_height, w.image_width, 3), dtype=np.uint8)
    eye = lambda k: np.broadcast_to(np.eye(3, dtype=np.float32), (k, 3, 3)).copy()  # noqa: E731
    out = []
    for k in range(n):
        hist = np.cumsum(rng.uniform(0.5, 1.5, (w.num_history_steps, 3)), 0).astype(np.float32) - 16.0
        hist[:, 2] = 0.0
        fut = np.cumsum(np.ones((w.num_future_steps, 3), np.float32), 0)
        out.append(
            Window(
                clip_id=f"bench{seed}",
                t0_us=100_000 * k,
                cameras=tuple(w.cameras),
                frames=video[:, k : k + frames],
                frame_timestamps=np.zeros((views, frames), np.int64),
                hist_timestamps=np.zeros(w.num_history_steps, np.int64),
                hist_xyz=hist,
                hist_rot=eye(w.num_history_steps),
                fut_timestamps=np.zeros(w.num_future_steps, np.int64),
                fut_xyz=fut,
                fut_rot=eye(w.num_future_steps),
                coc="",
            )
        )
    return out


def build(preset: str, seed: int = 0) -> tuple[AlpamayoVLA, BatchBuilder]:
    torch.manual_seed(seed)
    model = AlpamayoVLA(load_preset(preset)).eval()
    return model, BatchBuilder(model, build_tiny_tokenizer(model.cfg))


def timed(fn, reps: int) -> float:
    fn()  # warm-up: first-call allocations and kernel selection are not the steady state
    times = []
    for _ in range(reps):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return statistics.median(times)


@torch.no_grad()
def bench_step(preset: str, batch: int, reps: int) -> dict[str, float]:
    model, builder = build(preset)
    clips = [clip_windows(model, 2, seed=s) for s in range(batch)]
    state = StreamingState(model)
    state.step(state.batch(builder, [c[0] for c in clips]))  # the clips' first windows: a full prefill
    full = builder([c[1] for c in clips], with_coc=False)  # window 1 recomputed in full ...
    new = state.batch(builder, [c[1] for c in clips])  # ... and as a streaming step
    full_images, new_images = state.encode(full), state.encode(new)

    def full_prefill():
        cache = KVCache(model.cfg.vlm.text.num_hidden_layers, full.input_ids.shape[1])
        prefill_prompt(model, full, cache, images=full_images)

    def stream_prefill():  # every call is a genuine step: shift, then recompute the new slots
        state.prefill(new, new_images)

    r = {
        "encode_full": timed(lambda: state.encode(full), reps),
        "encode_stream": timed(lambda: state.encode(new), reps),
        "prefill_full": timed(full_prefill, reps),
        "prefill_stream": timed(stream_prefill, reps),
        "tokens_full": full.input_ids.shape[1],
        "tokens_stream": len(state.layout.step_slots()),
    }
    return r


def _train_step_peak(preset: str, L: int, batch: int, queue) -> None:
    # here, not at the top: bench_engine imports this module's clips on a GPU image without the
    # training stack (datasets)
    from flashdrive_train.jobs import streaming_ft
    from flashdrive_train.schema import default_section
    from flashdrive_train.schema.sections import StreamingFTSection

    model, builder = build(preset)
    collate = streaming_ft.RolloutCollate(builder)
    rollout = collate([clip_windows(model, L, seed=s) for s in range(batch)])
    decode = {"temperature": 0.0, "top_p": 1.0, "max_new_tokens": 8}
    cfg = default_section("streaming_ft", "streaming_ft", StreamingFTSection, decode=decode, warmup=1)
    module = streaming_ft.StreamingFTModule(model, cfg, total_steps=1, seed=0)
    module.log = lambda *a, **k: None  # no trainer attached: nothing to log to
    rss = lambda: int(open("/proc/self/statm").read().split()[1]) * resource.getpagesize()  # noqa: E731
    before = rss()
    loss = module.training_step(rollout, 0)
    loss.backward()
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
    queue.put((L, max(0, peak - before)))


def bench_memory(preset: str, batch: int, lengths=(5, 17)) -> dict[int, int]:
    ctx = mp.get_context("spawn")
    out = {}
    for L in lengths:
        q = ctx.Queue()
        p = ctx.Process(target=_train_step_peak, args=(preset, L, batch, q))
        p.start()
        L_, peak = q.get()
        p.join()
        out[L_] = peak
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--model", default="small")
    ap.add_argument("--batch", type=int, default=1)
    ap.add_argument("--reps", type=int, default=5)
    ap.add_argument("--skip-memory", action="store_true")
    args = ap.parse_args()
    r = bench_step(args.model, args.batch, args.reps)
    print(f"model={args.model} batch={args.batch} threads={torch.get_num_threads()} (median of {args.reps})")
    print(f"  prompt tokens: full {r['tokens_full']}, streaming step {r['tokens_stream']}")
    print("  (FlashDrive reports 3.4x encode and 3.2x prefill; a quarter of the frames bounds both near 4x)")
    for stage in ("encode", "prefill"):
        f, s = r[f"{stage}_full"], r[f"{stage}_stream"]
        print(f"  {stage:<8} full {f * 1e3:8.1f} ms   streaming {s * 1e3:8.1f} ms   speed-up {f / s:5.2f}x")
    stages = ("encode", "prefill")
    step = sum(r[f"{s}_stream"] for s in stages) / sum(r[f"{s}_full"] for s in stages)
    print(f"  no-grad rollout step (encode + prefill): streaming / full {step:.2f} (target: <= 0.30)")
    if not args.skip_memory:
        mem = bench_memory(args.model, args.batch)
        a, b = mem[5], mem[17]
        print(
            f"  streaming_ft step peak RSS above baseline: L=5 {a / 2**20:.1f} MiB, "
            f"L=17 {b / 2**20:.1f} MiB, "
            f"ratio {b / max(a, 1):.2f} (target: <= 1.10)"
        )


if __name__ == "__main__":
    main()
