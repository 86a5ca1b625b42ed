"""streaming_ft on prompts with navigation (Alpamayo 1.5's route span): which samples train with it,
how rollouts of different route lengths stream, and minADE with and without it on held-out clips.

Navigation text sits in the prompt's tail, after every frame. A streaming step recomputes the whole
tail and frames never attend to it, so the cache a rollout's last step leaves depends on the last
window's route text only: every step of a rollout takes the last window's text, which is exact and
keeps one prompt length per rollout. Samples whose route texts differ in token length cannot share a
streaming cache (one slot layout per batch), so a batch streams in groups of equal prompt length.

On a base trained for classifier-free guidance (``diffusion.use_classifier_free_guidance``) the
expert must keep both conditions the guided sampler reads: a share ``streaming_ft.nav_drop`` of the
samples trains with the route span removed, drawn from a hash of (seed, clip, t0), so the choice is
the same in every worker and on every resume. NVIDIA's public recipes drop none (alpamayo-recipes
``data/pai_nav.py`` gives every annotated sample its ``nav_text``; ``chat_template/components.py``
``construct_route`` leaves the span out only where a sample has none): their unguided samples are
the ones without an annotation. Every synthetic pose has one, so the share is this job's setting.
"""

from __future__ import annotations

import dataclasses
import hashlib
from collections.abc import Sequence

import torch

from ..data.batch import BatchBuilder
from ..data.windows import Window
from ..inference.engine import Engine, EngineConfig, Switches
from ..inference.scoring import score_row
from ..model.vla import AlpamayoVLA
from ..schema.sections import StreamingEvalSchema


def guided(model: AlpamayoVLA) -> bool:
    """Whether the model's prompts carry navigation and it was trained for guidance over it."""
    return model.cfg.route_in_prompt and model.cfg.diffusion.use_classifier_free_guidance


def drops_navigation(seed: int, window: Window, share: float) -> bool:
    """Whether the sample ending at ``window`` trains without navigation (a ``share`` of them)."""
    h = hashlib.sha256(f"{seed}:{window.clip_id}:{window.t0_us}".encode()).digest()
    return int.from_bytes(h[:8], "big") / 2**64 < share


def navigation_groups(
    builder: BatchBuilder, samples: Sequence[list[Window]], share: float, seed: int
) -> list[list[list[Window]]]:
    """The samples, each step with its last window's route text (None where dropped), grouped by
    that text's token length, in first-seen order; samples keep their order within a group."""
    groups: dict[int, list[list[Window]]] = {}
    for sample in samples:
        last = sample[-1]
        nav = None if share > 0 and drops_navigation(seed, last, share) else last.nav_text
        key = -1 if nav is None else len(builder.prompts.encode_text(nav))
        groups.setdefault(key, []).append([dataclasses.replace(w, nav_text=nav) for w in sample])
    return list(groups.values())


def without_navigation(clips: Sequence[Sequence[Window]]) -> list[list[Window]]:
    return [[dataclasses.replace(w, nav_text=None) for w in clip] for clip in clips]


@torch.no_grad()
def evaluate_navigation(
    tuned: AlpamayoVLA,
    builder: BatchBuilder,
    clips: Sequence[Sequence[Window]],
    eval_cfg: StreamingEvalSchema,
    seed: int,
) -> dict[str, dict[str, float]]:
    """The fine-tuned expert on the streaming engine, clip by clip, with each window's navigation,
    without it, and guided (the blend at the checkpoint's ``inference_guidance_weight``): minADE over
    the windows after ``eval.warmup``, the same noise in all three."""
    k = eval_cfg.num_samples
    noise = torch.randn(
        len(clips), len(clips[0]), k, tuned.n_waypoints, 2, generator=torch.Generator().manual_seed(seed)
    )
    cfg = EngineConfig(max_new_tokens=eval_cfg.max_new_tokens, num_steps=eval_cfg.num_steps)
    rows = {
        "with_navigation": (Switches(streaming=True), clips),
        "without_navigation": (Switches(streaming=True), without_navigation(clips)),
        "guided": (Switches(streaming=True, guidance=True), clips),
    }
    out = {}
    for name, (switches, row_clips) in rows.items():
        engine = Engine(tuned, builder, switches, cfg)  # no switch that changes the model
        r = score_row(engine, row_clips, noise, eval_cfg.warmup, name=f"navigation {name}")
        out[name] = {m: r[m] for m in ("minade_1", f"minade_{k}", "minade_1_se", "windows")}
    return out
