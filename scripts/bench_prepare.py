"""Prepare throughput and storage per clip, against the authors' per-window layout on the same clips.

The FlashDrive authors dump 120 full windows per clip (t0 = 1.7 s + k * 0.1 s), each a tokenized
16-image prompt with the processor's float32 ``pixel_values`` plus poses.
Their bytes are computed here from the same clips' windows with this repo's processor, so the ratio
compares layouts, not resolutions.

    python scripts/bench_prepare.py --clips 8 --model tiny
"""

from __future__ import annotations

import argparse
import tempfile
import time

from flashdrive_train.data.prepare import PreparedClips, load_prepared, prepare
from flashdrive_train.data.sources import SyntheticSource
from flashdrive_train.data.windows import WindowSpec, cut_window, valid_t0_indices
from flashdrive_train.model.image_processing import num_image_tokens, preprocess_images
from flashdrive_train.model.presets import load_preset

AUTHORS_WINDOWS = 120  # windows per clip in the authors' dumps


def per_window_bytes(window, cfg, prompt_tokens: int) -> int:
    frames = window.frames.reshape(-1, *window.frames.shape[-3:])  # 16 images, view-major
    pixel_values, grid = preprocess_images(frames, cfg.image, cfg.vlm.vision)
    ids = prompt_tokens * 8 * 2  # input_ids + attention_mask, int64
    poses = (16 + 64) * (3 + 9) * 4  # xyz + rotation, float32
    return pixel_values.numel() * 4 + grid.numel() * 8 + ids + poses


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--clips", type=int, default=8)
    ap.add_argument("--model", default="tiny")
    ap.add_argument("--seed", type=int, default=1000)
    ap.add_argument("--workers", type=int, default=0, help="prepare processes (0: in this process)")
    args = ap.parse_args()
    cfg = load_preset(args.model)
    source = SyntheticSource(args.clips, args.seed)
    with tempfile.TemporaryDirectory() as tmp:
        t = time.perf_counter()
        summary = prepare(source, tmp, cfg, progress=False, num_workers=args.workers)
        seconds = time.perf_counter() - t
        clips = PreparedClips(load_prepared(tmp)[0])
        spec = WindowSpec.from_config(cfg.window)
        tokens_per_image = num_image_tokens(
            cfg.window.image_height, cfg.window.image_width, cfg.image, cfg.vlm.vision
        )
        prompt_tokens = 16 * (tokens_per_image + 2) + 50 + 40  # images, history block, text (approx.)
        w = cut_window(clips.row(0), valid_t0_indices(clips.num_poses[0], spec)[0], spec)
        authors = AUTHORS_WINDOWS * per_window_bytes(w, cfg, prompt_tokens)
    ours = summary.bytes_on_disk / summary.kept
    print(
        f"model={args.model} clips={summary.kept} frames={cfg.window.image_height}x{cfg.window.image_width}"
    )
    print(
        f"prepare throughput: {summary.kept / seconds:.2f} clips/s "
        f"({seconds:.1f} s total, workers={args.workers})"
    )
    print(f"stored per clip: {ours / 1e6:.2f} MB (frames once, PNG)")
    print(
        f"authors' per-window layout per clip: {authors / 1e6:.1f} MB "
        f"({AUTHORS_WINDOWS} windows, float32 pixel_values)"
    )
    print(f"ratio authors/ours: {authors / ours:.0f}x")


if __name__ == "__main__":
    main()
