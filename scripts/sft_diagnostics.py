"""Why is the stand-in's CoC wrong? Frame reliance and per-template accuracy of an sft export.

1. Teacher-forced CoC cross-entropy on held-out windows with the real frames, with black frames,
   and with frames shuffled between windows: a model that reads the cameras loses a lot when the
   frames are shuffled; one that reasons from the ego history alone barely notices.
2. Greedy CoC exact-token accuracy grouped by the reference sentence's first five words (the
   template), with each template's share of the windows.

    python scripts/sft_diagnostics.py RUN_DIR PREPARED_DIR
"""

from __future__ import annotations

import argparse
import dataclasses
from collections import defaultdict

import numpy as np
import torch
from tokenizers import Tokenizer

from flashdrive_train.data.batch import BatchBuilder
from flashdrive_train.data.datamodule import DrivingDataModule
from flashdrive_train.data.samplers import eval_windows
from flashdrive_train.inference.predict import predict
from flashdrive_train.jobs.sft import assistant_ce, assistant_targets
from flashdrive_train.metrics import token_accuracy
from flashdrive_train.model import load_vla


def coc_ce(model, builder, windows) -> tuple[float, float]:
    """Teacher-forced CoC cross-entropy and next-token argmax accuracy over the CoC span."""
    batch = builder(windows)
    with torch.no_grad():
        logits = model.vlm(
            batch.input_ids, batch.pixel_values, batch.image_grid_thw, attention_mask=batch.attention_mask
        ).logits
    labels, coc, _ = assistant_targets(batch)
    hit = (logits[:, :-1].argmax(-1) == labels)[coc].float().mean()
    return float(assistant_ce(logits, batch)[0]), float(hit)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("run_dir")
    ap.add_argument("prepared_dir")
    ap.add_argument("--windows", type=int, default=200)
    ap.add_argument("--split", choices=["val", "train"], default="val", help="train: memorised or learned?")
    args = ap.parse_args()
    model = load_vla(f"{args.run_dir}/export").eval()
    tok = Tokenizer.from_file(f"{args.run_dir}/export/tokenizer.json")
    builder = BatchBuilder(model, tok)
    dm = DrivingDataModule(args.prepared_dir, model.cfg, None, batch_size=8, val_fraction=0.1, seed=0)
    dm.setup()
    keys = eval_windows(
        dm.dataset.clips.num_poses,
        dm.spec,
        stride=2,
        max_per_clip=40,
        clip_indices=dm.val_idx if args.split == "val" else dm.train_idx,
    )
    windows = [dm.dataset.window(c, i0) for c, i0 in keys][: args.windows]

    sample = windows[:48]
    perm = np.random.default_rng(0).permutation(len(sample))
    print("teacher-forced CoC cross-entropy (nats/token) and next-token argmax accuracy:")
    for name, ws in (
        ("real frames    ", sample),
        ("black frames   ", [dataclasses.replace(w, frames=np.zeros_like(w.frames)) for w in sample]),
        (
            "shuffled frames",
            [dataclasses.replace(w, frames=sample[j].frames) for w, j in zip(sample, perm, strict=True)],
        ),
    ):
        ce, acc = coc_ce(model, builder, ws)
        print(f"  {name} {ce:.3f}  acc {acc:.3f}")

    by_template: dict[str, list[float]] = defaultdict(list)
    for i in range(0, len(windows), 16):
        p = predict(model, builder, windows[i : i + 16], num_samples=1, max_new_tokens=24)
        for gen, ref in zip(p.coc, p.reference_coc, strict=False):
            by_template[" ".join(tok.decode(ref).split()[:5])].append(token_accuracy([gen], [ref]))
    total = sum(map(len, by_template.values()))
    overall = np.mean([a for accs in by_template.values() for a in accs])
    print(f"greedy CoC accuracy by template ({total} {args.split} windows; all: {overall:.3f}):")
    for key, accs in sorted(by_template.items(), key=lambda kv: -len(kv[1])):
        print(f"  {len(accs) / total:5.2f} of windows  acc {np.mean(accs):.2f}  {key} …")


if __name__ == "__main__":
    main()
