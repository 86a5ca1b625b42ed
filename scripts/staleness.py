"""How stale is the streaming cache, and what does it cost?

For a stand-in, stream clips window by window (``StreamingState``: a full prefill, then newest frames
only) and after k streaming steps compare, per decoder layer, the cached K and V of every view's
older frame slots with a full recompute of the same window into a fresh pre-RoPE cache:
||streamed - recomputed|| / ||recomputed||; for a labelled prompt (Alpamayo 1.5's) also of the label
slots, which keep the clip's full-prefill KV. Layer 0 is exact (docs/design.md, streaming contract);
deeper layers are what streaming_ft trains the expert to tolerate. With a trained base it also prints
the minADE gap that streaming with the base expert causes against full recompute on the same windows
and noise (``streaming_ft.evaluate_streaming``, paired over clips).

    python scripts/staleness.py --base ~/.cache/flashdrive_train/base-*/export   # a trained stand-in
    python scripts/staleness.py --set vlm.text.num_hidden_layers=6            # random init

Clips are the first ``--clips`` of the jobs' fixed evaluation set (``conf/eval_data``; ``--overrides``
names another), prepared and cached by the jobs' own code.
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch
from omegaconf import OmegaConf

from flashdrive_train.data.batch import BatchBuilder
from flashdrive_train.data.windows import Window
from flashdrive_train.data.world.tokenizer import build_tiny_tokenizer
from flashdrive_train.inference.prefill import prefill_prompt
from flashdrive_train.inference.streaming import StreamingLayout, StreamingState
from flashdrive_train.model.base import Base
from flashdrive_train.model.config import VLAConfig
from flashdrive_train.model.init import init_weights
from flashdrive_train.model.kv_cache import KVCache
from flashdrive_train.model.presets import PRESET_DIR
from flashdrive_train.model.rope import apply_rope
from flashdrive_train.model.vla import AlpamayoVLA


def older_frame_slots(state: StreamingState) -> torch.Tensor:
    """Every view's frames 0..F-2: the slots whose KV a streaming step reuses, shifted."""
    return torch.cat([torch.arange(*f) for view in state.layout.frames for f in view[:-1]])


def label_slots(state: StreamingState) -> torch.Tensor:
    """The text between the first frame and the tail (Alpamayo 1.5's camera and ``frame k`` labels;
    empty in an unlabelled prompt): slots a streaming step never recomputes, so their KV stay those of
    the clip's full prefill."""
    layout = state.layout
    inside = torch.zeros(layout.length, dtype=torch.bool)
    inside[layout.frames[0][0][0] : layout.tail[0]] = True
    for view in layout.frames:
        for s, e in view:
            inside[s:e] = False
    return inside.nonzero().flatten()


@torch.no_grad()
def recompute(model: AlpamayoVLA, builder: BatchBuilder, windows: list[Window]) -> KVCache:
    """A full prefill of ``windows`` into a fresh pre-RoPE cache (what streaming approximates)."""
    b = builder(windows, with_coc=False)
    cache = KVCache(model.cfg.vlm.text.num_hidden_layers, b.input_ids.shape[1], pre_rope=True)
    return prefill_prompt(model, b, cache).cache


def rel(a: torch.Tensor, b: torch.Tensor) -> float:
    return float((a - b).norm() / b.norm().clamp_min(1e-12))


@torch.no_grad()
def staleness_by(
    model: AlpamayoVLA,
    builder: BatchBuilder,
    clips: list[list[Window]],
    slot_sets: dict[str, Callable[[StreamingState], torch.Tensor]],
) -> dict[str, np.ndarray]:
    """Per slot set, [steps, layers, 2]: relative K and V difference of its slots after k streaming
    steps (k = 0 is the full prefill itself: zero), over every clip of the batch; one streaming pass
    and one recompute per step serve every set."""
    model.eval()
    state = StreamingState(model)
    out: dict[str, list] = {name: [] for name in slot_sets}
    for k in range(len(clips[0])):
        ws = [c[k] for c in clips]
        state.step(state.batch(builder, ws))
        full = recompute(model, builder, ws)
        pairs = [
            ((state.cache.keys[i], full.keys[i]), (state.cache.values[i], full.values[i]))
            for i in range(len(full.keys))
        ]
        for name, slots_of in slot_sets.items():
            slots = slots_of(state)
            out[name].append([[rel(a[:, :, slots], b[:, :, slots]) for a, b in layer] for layer in pairs])
    return {name: np.array(rows) for name, rows in out.items()}


def staleness(
    model: AlpamayoVLA, builder: BatchBuilder, clips: list[list[Window]], slots_of=older_frame_slots
) -> np.ndarray:
    """[steps, layers, 2] of ``staleness_by`` for one slot set: the older frame slots by default."""
    return staleness_by(model, builder, clips, {"slots": slots_of})["slots"]


@torch.no_grad()
def attention_mix(model: AlpamayoVLA, builder: BatchBuilder, windows: list[Window]) -> np.ndarray:
    """[layers, 4]: in a full prefill, the attention mass that frame tokens put on their own frame, on
    other frames (earlier frames and views: the context a streamed frame was computed under) and on
    the system prompt, and the size of the attention update against the residual stream it adds to.
    Mass on other frames, and updates that move the stream, make cached KV context-dependent."""
    b = builder(windows, with_coc=False)
    layout = StreamingLayout.from_ids(b.input_ids[0].tolist(), model.cfg)
    frames = [f for view in layout.frames for f in view]
    P = layout.length
    owner = torch.full((P,), -1)  # frame index of each slot; -1 = text
    for j, (s, e) in enumerate(frames):
        owner[s:e] = j
    first = frames[0][0]
    rows = []

    def hook(attn, args, _out):
        x, a = args
        B, T, _ = x.shape
        q = attn.q_norm(attn.q_proj(x).view(B, T, -1, attn.head_dim)).transpose(1, 2)
        k = attn.k_norm(attn.k_proj(x).view(B, T, -1, attn.head_dim)).transpose(1, 2)
        q, k = apply_rope(q, a.cos, a.sin), apply_rope(k, a.cos, a.sin)
        k = k.repeat_interleave(attn.n_heads // attn.n_kv, 1)
        logits = q @ k.transpose(-1, -2) / attn.head_dim**0.5
        p = logits.masked_fill(~torch.ones(T, T, dtype=torch.bool).tril(), float("-inf")).softmax(-1)
        p = p[:, :, :P, :P].mean((0, 1))  # [query slot, key slot], over clips and heads
        q_is_frame = owner >= 0
        own = (owner[:, None] == owner[None, :]) & q_is_frame[:, None]
        other = (owner[None, :] >= 0) & ~own
        system = torch.arange(P)[None, :] < first
        rows.append([float((p * m)[q_is_frame].sum(-1).mean()) for m in (own, other, system)])

    residual = []

    def layer_hook(layer, args, _out):  # how much one attention update moves a frame token's stream
        # (runs the layer's attention again: its hook records each layer twice, hence rows[::2])
        x = args[0][:, :P][:, owner >= 0]
        y = layer.self_attn(layer.input_layernorm(args[0]), args[1])[:, :P][:, owner >= 0]
        residual.append(float(y.norm(dim=-1).mean() / x.norm(dim=-1).mean()))

    layers = model.vlm.model.language_model.layers
    handles = [layer.self_attn.register_forward_hook(hook) for layer in layers]
    handles += [layer.register_forward_hook(layer_hook) for layer in layers]
    try:
        images = model.vlm.encode_images(b.pixel_values, b.image_grid_thw)
        model.vlm(b.input_ids, image_grid_thw=b.image_grid_thw, images=images, logits_to_keep=1)
    finally:
        for h in handles:
            h.remove()
    return np.array([[*r, q] for r, q in zip(rows[::2], residual, strict=True)])


def eval_clips(model: AlpamayoVLA, n: int, steps: int, overrides: list[str]) -> list[list[Window]]:
    """``steps`` consecutive windows from each of the first ``n`` clips of the jobs' evaluation set
    (``conf/eval_data``, prepared and cached by the jobs' own code)."""
    from hydra import compose, initialize_config_dir

    from flashdrive_train.compose import register_structured_configs
    from flashdrive_train.jobs.training import eval_set
    from flashdrive_train.paths import CONF_DIR

    register_structured_configs()
    with initialize_config_dir(str(CONF_DIR), version_base="1.3"):
        cfg = compose("streaming_ft", overrides=["paths.output_dir=.", *overrides])
    return eval_set(cfg, model.cfg, None).clips(steps, n)


def minade_gap(model: AlpamayoVLA, builder: BatchBuilder, args: argparse.Namespace) -> dict:
    """Streaming with the base expert against full recompute on ``--gap-clips`` clips, same windows and
    noise, as streaming_ft's report computes it (its ``eval`` settings)."""
    from hydra import compose, initialize_config_dir

    from flashdrive_train.compose import register_structured_configs
    from flashdrive_train.jobs.streaming_ft import evaluate_streaming, plan_shift
    from flashdrive_train.paths import CONF_DIR
    from flashdrive_train.schema import section
    from flashdrive_train.schema.sections import StreamingEvalSchema

    register_structured_configs()
    with initialize_config_dir(str(CONF_DIR), version_base="1.3"):
        composed = compose("streaming_ft", overrides=["paths.output_dir=.", *args.overrides])
        eval_cfg = section(composed, "eval", StreamingEvalSchema)
    clips = eval_clips(model, args.gap_clips, eval_cfg.steps, args.overrides)
    r = evaluate_streaming(model, model, builder, clips, eval_cfg, seed=0)
    s = r["summary"]
    print(
        f"minADE_1 on {s['clips']} clips ({s['windows']} windows after warm-up): full recompute "
        f"{r['full_base']['minade_1']:.3f} m, streaming {r['streaming_base']['minade_1']:.3f} m, gap "
        f"{s['streaming_gap_minade_1']:+.3f} ± {s['streaming_gap_se_minade_1']:.3f} m (paired s.e.)"
    )
    print(" ", plan_shift(s))
    print(
        "  by streaming step:",
        ", ".join(
            f"{k}: {a - b:+.3f}"
            for k, a, b in zip(
                r["by_step"]["steps"], r["by_step"]["streaming_base"], r["by_step"]["full_base"], strict=True
            )
        ),
    )
    return {"summary": s, "by_step": r["by_step"]}


@torch.no_grad()
def frame_dependence(model: AlpamayoVLA, builder: BatchBuilder, args: argparse.Namespace) -> dict:
    """How much the model's trajectory depends on what the frames show: minADE_1 with each window's own
    frames against the same windows with another clip's frames (history, poses and noise the same),
    and with another clip's older frames only (each view's newest frame its own): what the older
    frames alone carry bounds what stale KV of theirs can cost. A model whose plans barely change
    without them cannot lose much to streaming."""
    import dataclasses

    from flashdrive_train.inference.predict import predict
    from flashdrive_train.metrics import ade, mean_of_clip_means, min_ade, paired_clip_difference

    clips = eval_clips(model, args.blind_clips, 12, args.overrides)
    windows = [c[k] for c in clips for k in (4, 8)]
    shift = 2 * (len(clips) // 2)  # another clip's window at the same step
    other = [windows[(i + shift) % len(windows)].frames for i in range(len(windows))]
    settings = {
        "own": windows,
        "other": [dataclasses.replace(w, frames=o) for w, o in zip(windows, other, strict=True)],
        "other_older": [
            dataclasses.replace(w, frames=np.concatenate([o[:, :-1], w.frames[:, -1:]], axis=1))
            for w, o in zip(windows, other, strict=True)
        ],
    }
    err, plans = {}, {}
    for name, ws in settings.items():
        p = predict(
            model, builder, ws, num_samples=1, max_new_tokens=24, generator=torch.Generator().manual_seed(0)
        )
        err[name], plans[name] = min_ade(p.xyz, p.fut_xyz)[1].tolist(), p.xyz[:, 0]
    ids = [w.clip_id for w in windows]
    out = {"own": mean_of_clip_means(err["own"], ids)}
    print(f"frame dependence on {len(clips)} clips: minADE_1 own frames {out['own']:.3f} m")
    for name, what in (("other", "another clip's frames"), ("other_older", "another clip's older frames")):
        d, se = paired_clip_difference(err[name], err["own"], ids)
        moved = mean_of_clip_means(ade(plans[name], plans["own"]).tolist(), ids)
        out |= {f"{name}_minus_own": d, f"{name}_se": se, f"{name}_plan_shift": moved}
        print(
            f"  {what}: {mean_of_clip_means(err[name], ids):.3f} m ({d:+.3f} ± {se:.3f}); "
            f"the plan moves {moved:.3f} m ADE"
        )
    return out


@torch.no_grad()
def context_swap(
    model: AlpamayoVLA,
    builder: BatchBuilder,
    own_clips: list[list[Window]],
    others: list[list[Window]],
    primer: int,
    max_new_tokens: int = 24,
) -> list[dict]:
    """Does the stand-in read the context its cached frames were computed under? A probe, not a
    stand-in: each clip is streamed twice over the same windows, once from its own full prefill, once
    after ``primer`` windows of another clip (``others``), its windows then streamed one newest frame
    at a time, so that from its window F-1 on the window shows only its own frames while their deep KV
    were computed with the other clip's frames in context (a context that fades one frame a step).
    Per step from F-1: minADE_1 of the swapped minus the own cache (same noise, base expert, paired
    over clips) and how far the plan moves; near zero means the plans do not read what a frame's
    cached context was."""
    from flashdrive_train.inference.predict import sample_trajectories
    from flashdrive_train.metrics import ade, mean_of_clip_means, min_ade, paired_clip_difference

    F = model.cfg.window.num_frames
    own, swapped = StreamingState(model), StreamingState(model)
    for k in range(primer):
        swapped.step(swapped.batch(builder, [c[k] for c in others]))
    g = torch.Generator().manual_seed(0)
    rows = []
    for k in range(len(own_clips[0])):
        ws = [c[k] for c in own_clips]
        own_step = own.step(own.batch(builder, ws))
        swapped_step = swapped.step(swapped.batch(builder, ws))  # a streaming step from the first
        if k < F - 1:  # the swapped cache still holds the other clip's frames
            continue
        full = builder(ws, with_coc=False)
        noise = torch.randn(len(ws), 1, model.n_waypoints, 2, generator=g)
        err, plan = {}, {}
        for name, state, step in (("own", own, own_step), ("swapped", swapped, swapped_step)):
            xyz = sample_trajectories(
                model,
                state.decode(step, max_new_tokens=max_new_tokens),
                full.hist_xyz,
                full.hist_rot,
                noise,
                None,
            )
            err[name], plan[name] = min_ade(xyz, full.fut_xyz)[1].tolist(), xyz[:, 0]
        ids = [w.clip_id for w in ws]
        d, se = paired_clip_difference(err["swapped"], err["own"], ids)
        moved = mean_of_clip_means(ade(plan["swapped"], plan["own"]).tolist(), ids)
        rows.append(
            {"step": k, "own": mean_of_clip_means(err["own"], ids), "diff": d, "se": se, "shift": moved}
        )
    return rows


def print_context_swap(model: AlpamayoVLA, builder: BatchBuilder, args: argparse.Namespace) -> dict:
    """``context_swap`` on ``--swap-clips`` clips of the evaluation set, primed by as many others."""
    n = args.swap_clips
    clips = eval_clips(model, 2 * n, args.steps, args.overrides)
    rows = context_swap(model, builder, clips[:n], clips[n:], args.swap_primer)
    print(
        f"context swap on {n} clips (after {args.swap_primer} windows of another clip): minADE_1 swapped"
        " - own cache, and how far the plan moves, by streaming step"
    )
    for r in rows:
        print(f"  step {r['step']:2d}: {r['diff']:+.3f} ± {r['se']:.3f} m; plan moves {r['shift']:.3f} m ADE")
    return {"rows": rows}


@torch.no_grad()
def expert_reads(model: AlpamayoVLA, builder: BatchBuilder, windows: list[Window]) -> np.ndarray:
    """[layers, 5]: the expert's attention mass, per layer, over a full prefill's cache: on the older
    frames (the slots streaming reuses), the newest frames, the other prompt text, the decoded CoC,
    and its own action tokens (one draw, every flow step averaged)."""
    from flashdrive_train.inference.decode import decode_coc
    from flashdrive_train.inference.predict import sample_trajectories

    b = builder(windows, with_coc=False)
    layout = StreamingLayout.from_ids(b.input_ids[0].tolist(), model.cfg)
    P = layout.length
    kind = torch.full((P,), 2)  # 0 older frame, 1 newest frame, 2 text
    for view in layout.frames:
        for j, (s, e) in enumerate(view):
            kind[s:e] = 1 if j == len(view) - 1 else 0
    sums = np.zeros((model.cfg.vlm.text.num_hidden_layers, 5))

    def hook(attn, args, _out):
        x, a = args
        B, T, _ = x.shape
        q = apply_rope(
            attn.q_norm(attn.q_proj(x).view(B, T, -1, attn.head_dim)).transpose(1, 2), a.cos, a.sin
        )
        k_new = apply_rope(
            attn.k_norm(attn.k_proj(x).view(B, T, -1, attn.head_dim)).transpose(1, 2), a.cos, a.sin
        )
        keys = torch.cat((a.cache.keys[attn.layer_idx], k_new), 2).repeat_interleave(
            attn.n_heads // attn.n_kv, 1
        )
        logits = (q @ keys.transpose(-1, -2)) / attn.head_dim**0.5
        if a.mask is not None:  # None: every row sees the whole cache
            logits = logits.masked_fill(~a.mask, float("-inf"))
        p = logits.softmax(-1).mean((0, 1, 2))  # over rows, heads, queries
        S, C = p.shape[0], a.cache.keys[attn.layer_idx].shape[2]
        slot_kind = torch.cat((kind, torch.full((C - P,), 3), torch.full((S - C,), 4)))
        sums[attn.layer_idx] += [float(p[slot_kind == c].sum()) for c in range(5)]

    dec = decode_coc(model, b, max_new_tokens=24)
    handles = [layer.self_attn.register_forward_hook(hook) for layer in model.expert.layers]
    try:
        noise = torch.randn(len(windows), 1, model.n_waypoints, 2, generator=torch.Generator().manual_seed(0))
        sample_trajectories(model, dec, b.hist_xyz, b.hist_rot, noise)
    finally:
        for h in handles:
            h.remove()
    return sums / sums.sum(-1, keepdims=True)


def build_model(args: argparse.Namespace) -> tuple[AlpamayoVLA, BatchBuilder, str]:
    if args.base:
        base = Base.resolve(args.base).check()
        model, tok = base.load(), base.tokenizer()
        return model, BatchBuilder(model, tok), f"trained {args.base}"
    raw = OmegaConf.merge(
        OmegaConf.load(PRESET_DIR / f"{args.preset}.yaml"), OmegaConf.from_dotlist(args.set)
    )
    cfg = VLAConfig(**OmegaConf.to_container(raw, resolve=True))
    torch.manual_seed(args.init_seed)
    model = AlpamayoVLA(cfg)
    if args.ckpt:  # a training checkpoint of this architecture (sft's, mid-run)
        state = torch.load(args.ckpt, map_location="cpu", weights_only=True)["state_dict"]
        model.load_state_dict({k.removeprefix("model."): v for k, v in state.items()})
        return model, BatchBuilder(model, build_tiny_tokenizer(cfg)), f"checkpoint {args.ckpt}"
    init_weights(model, std=args.init_std)
    return model, BatchBuilder(model, build_tiny_tokenizer(cfg)), f"random init std {args.init_std}"


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--base", type=Path, help="a trained base export (sft's); else random init of --preset")
    p.add_argument("--preset", default="tiny")
    p.add_argument(
        "--set",
        nargs="*",
        default=[],
        help="random init: preset overrides, e.g. vlm.text.num_hidden_layers=6",
    )
    p.add_argument(
        "--ckpt", type=Path, help="an sft Lightning checkpoint of --preset (+ --set) instead of random init"
    )
    p.add_argument("--init-std", type=float, default=0.02)
    p.add_argument("--init-seed", type=int, default=0)
    p.add_argument(
        "--overrides",
        nargs="*",
        default=[],
        help="job config overrides for the clips, e.g. eval_data.seed=2000000",
    )
    p.add_argument("--clips", type=int, default=8)
    p.add_argument(
        "--steps", type=int, default=12, help="windows per clip: 1 full prefill + steps-1 streamed"
    )
    p.add_argument(
        "--gap-clips", type=int, default=0, help="trained base: also the minADE gap on this many clips"
    )
    p.add_argument(
        "--blind-clips", type=int, default=0, help="also minADE with another clip's frames on this many"
    )
    p.add_argument(
        "--swap-clips", type=int, default=0, help="also the context-swap probe on this many clips (x2 read)"
    )
    p.add_argument("--swap-primer", type=int, default=4, help="the other clip's windows streamed first")
    p.add_argument("--json", type=Path, help="also write the table here")
    args = p.parse_args()
    torch.set_grad_enabled(False)
    model, builder, what = build_model(args)
    clips = eval_clips(model, args.clips, args.steps, args.overrides)
    labelled = model.cfg.camera_labels or model.cfg.frame_labels
    sets = {"frames": older_frame_slots} | ({"labels": label_slots} if labelled else {})
    tables = staleness_by(model, builder, clips, sets)
    table, labels = tables["frames"], tables.get("labels")
    t = model.cfg.vlm.text
    print(f"{what}: {t.num_hidden_layers} layers x {t.hidden_size} wide, {len(clips)} clips")
    print("K / V relative difference of the older frame slots, per layer (layer 0 first)")
    for k in range(1, table.shape[0]):
        cells = ", ".join(f"{kk:.3f}/{vv:.3f}" for kk, vv in table[k])
        print(f"  after {k:2d} streaming steps: {cells}")
    if labels is not None:
        print("K / V relative difference of the label slots (never recomputed), per layer")
        for k in range(1, labels.shape[0]):
            cells = ", ".join(f"{kk:.3f}/{vv:.3f}" for kk, vv in labels[k])
            print(f"  after {k:2d} streaming steps: {cells}")
    mix = attention_mix(model, builder, [c[-1] for c in clips])
    print(
        "frame tokens in a full prefill, per layer: attention on own frame / other frames / system prompt;"
        " |attention update| / |residual stream|"
    )
    for i, (own, other, system, update) in enumerate(mix):
        print(f"  layer {i}: {own:.3f} / {other:.3f} / {system:.3f}; {update:.3f}")
    reads = expert_reads(model, builder, [c[-1] for c in clips])
    print(
        "the expert's attention per layer: older frames / newest frames / prompt text / CoC / action tokens"
    )
    for i, row in enumerate(reads):
        print(f"  layer {i}: " + " / ".join(f"{x:.3f}" for x in row))
    result = {
        "what": what,
        "staleness": table.tolist(),
        "label_staleness": None if labels is None else labels.tolist(),
        "attention": mix.tolist(),
        "expert": reads.tolist(),
    }
    if args.blind_clips:
        result["frame_dependence"] = frame_dependence(model, builder, args)
    if args.gap_clips:
        result["gap"] = minade_gap(model, builder, args)
    if args.swap_clips:
        result["context_swap"] = print_context_swap(model, builder, args)
    if args.json:
        args.json.write_text(json.dumps(result))


if __name__ == "__main__":
    main()
