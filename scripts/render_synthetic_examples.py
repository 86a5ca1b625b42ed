"""Save a PNG grid of one synthetic window: 4 cameras x 4 frames (t0-0.3 s ... t0) around an event.

The event (a traffic light changing colour, or the lead car's brake lamps coming on) happens at t0,
so only the newest column shows it. Example:

    python scripts/render_synthetic_examples.py --event light --out /tmp/synthetic_light.png
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from flashdrive_train.data.world import SyntheticWorldConfig, WorldTrace, render_trace, simulate

EVENTS = {"light": "light_change", "brake": "lead_brake_onset", "pedestrian": "pedestrian_start"}


def find_event(
    kind: str, first_seed: int, cfg: SyntheticWorldConfig, tries: int = 200
) -> tuple[WorldTrace, int]:
    """The first (trace, pose index) from ``first_seed`` on where the event starts with a full window."""
    name = EVENTS[kind]
    for seed in range(first_seed, first_seed + tries):
        trace = simulate(seed, cfg)
        ok = np.flatnonzero(trace.events[name])
        ok = ok[(ok >= 15) & (ok + 64 < len(trace.t_us))]
        if kind == "light":  # one close enough to read at 64x64, that the CoC is about
            ok = ok[
                (trace.light_dist[ok] < 60.0) & np.array(["light" in trace.coc[j] for j in ok], dtype=bool)
            ]
        elif kind == "brake":
            ok = ok[np.array(["braking" in trace.coc[j] for j in ok], dtype=bool)]
        if len(ok):
            return trace, int(ok[0])
    raise RuntimeError(f"no {kind} event in seeds {first_seed}..{first_seed + tries - 1}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--event", choices=sorted(EVENTS), default="light")
    ap.add_argument("--seed", type=int, default=0, help="first seed to search from")
    ap.add_argument("--out", type=Path, default=Path("/tmp/synthetic_example.png"))
    args = ap.parse_args()

    cfg = SyntheticWorldConfig()
    trace, i = find_event(args.event, args.seed, cfg)
    steps = np.arange(i - 3, i + 1)
    frames = render_trace(trace, cfg, steps)

    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:  # PIL fallback: a plain grid, no labels
        from PIL import Image

        grid = np.concatenate([np.concatenate(list(f), axis=1) for f in frames.values()], axis=0)
        Image.fromarray(grid).resize((grid.shape[1] * 4, grid.shape[0] * 4), Image.NEAREST).save(args.out)
        print(f"wrote {args.out} (seed {trace.seed}, t0 {trace.t_us[i] / 1e6:.1f} s): {trace.coc[i]}")
        return

    cams = list(frames)
    fig, axes = plt.subplots(len(cams), len(steps), figsize=(2.2 * len(steps), 2.3 * len(cams) + 0.8))
    for r, cam in enumerate(cams):
        for c, step in enumerate(steps):
            ax = axes[r, c]
            ax.imshow(frames[cam][c], interpolation="nearest")
            ax.set_xticks([])
            ax.set_yticks([])
            if r == 0:
                ax.set_title(f"t0{(step - i) / cfg.hz:+.1f} s" if step != i else "t0", fontsize=9)
            if c == 0:
                ax.set_ylabel(cam.replace("camera_", ""), fontsize=8)
    v = trace.ego_speed
    fig.suptitle(
        f"seed {trace.seed} ({trace.scenario}), t0 = {trace.t_us[i] / 1e6:.1f} s, event: {args.event}, "
        f"speed {v[i]:.1f} -> {v[min(i + 30, len(v) - 1)]:.1f} m/s in 3 s\nCoC: {trace.coc[i]}",
        fontsize=8,
    )
    fig.tight_layout()
    fig.savefig(args.out, dpi=110)
    print(f"wrote {args.out} (seed {trace.seed}, t0 {trace.t_us[i] / 1e6:.1f} s): {trace.coc[i]}")


if __name__ == "__main__":
    main()
