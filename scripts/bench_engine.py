"""The engine's rows (conf/eval.yaml) on random weights: per-stage latency against the baseline row.

Random weights are enough for stage latencies, except that a random drafter is never accepted; so the
speculative rows use the reference drafter (``inference.speculative.ReferenceDrafter``) with a real
drafter's forward run every round (its cost is paid), proposing the target's own greedy continuation,
recorded in an untimed pass of the same row without speculation. Its τ is therefore the ceiling for
the block size, and the decode figure the best case; the tiny stand-in's `eval` job gives the τ a
trained drafter reaches.

Every row runs the same clip(s) with the same noise; the first --warmup steps of each clip are run
but not timed (compilation, the first full prefill). Each row's model is built for its pass and freed
after it (Alpamayo 1.5 is 22 GB in bf16), and --json is rewritten after every row. On a GPU each row
also reports its peak memory and the CUDA graphs it recorded; --profile prints each stage's top ops
and host syncs. CPU figures are ratios; milliseconds only mean something on a GPU. The paper
(Table 1, RTX PRO 6000, on top of the system-optimised baseline): encode 3.4x, prefill 3.2x,
decode 2.9x, action 2.4x, end to end 2.9x.

    python scripts/bench_engine.py --model small --repeats 3 --json bench.json   # docs/engine.md's CPU table
    python scripts/bench_engine.py --model alpamayo1_5 --device cuda --dtype bfloat16   # CUDA graphs
    python scripts/bench_engine.py --rows all --quant int8 w4a8_reference   # quantised weights, vs all
    python scripts/bench_engine.py --rows baseline --quant int8 --quant-rows baseline   # eager int8
    python scripts/bench_engine.py --model alpamayo1_5 --device cuda --dtype bfloat16 --rows all \
        --quant w4a8_fp8 --compile-mode reduce-overhead   # FP8 x INT4 (fbgemm-gpu-genai, sm_90+)
    python scripts/bench_engine.py --rows system speculative --profile system speculative   # ops per stage
    python scripts/bench_engine.py --model tiny --rows baseline streaming --guidance   # each row guided too

--guidance makes the preset an Alpamayo 1.5 trained for classifier-free guidance, gives every window a
navigation text and runs each row also with ``guidance`` (row+guidance, against the row).
"""

from __future__ import annotations

import argparse
import dataclasses
import gc
import json
import statistics
import traceback
from collections import Counter
from contextlib import contextmanager

import torch
from bench_streaming import clip_windows
from omegaconf import OmegaConf
from tokenizers import AddedToken, Tokenizer, models

from flashdrive_train.data.batch import BatchBuilder
from flashdrive_train.data.world.tokenizer import build_tiny_tokenizer
from flashdrive_train.inference.adaptive import AdaptiveSteps
from flashdrive_train.inference.engine import STAGES, Engine, EngineConfig, Switches
from flashdrive_train.inference.profiling import format_stage_tables, stage_times
from flashdrive_train.inference.quant import QUANT_MODES
from flashdrive_train.inference.scoring import score_row
from flashdrive_train.inference.speculative import ReferenceDrafter
from flashdrive_train.model.drafter import Drafter, drafter_config_for
from flashdrive_train.model.presets import load_preset
from flashdrive_train.model.tokenizer import add_alpamayo_tokens, prompt_words, word_tokenizer
from flashdrive_train.model.tokens import QWEN_SPECIALS
from flashdrive_train.model.vla import AlpamayoVLA
from flashdrive_train.paths import CONF_DIR


@contextmanager
def built_as(device: str, dtype: torch.dtype):
    """Modules built inside are created on ``device`` in ``dtype``: Alpamayo 1.5 is 22 GB in bf16, and
    44 GB more if it were made in fp32 first and cast."""
    default = torch.get_default_dtype()
    torch.set_default_dtype(dtype)
    try:
        with torch.device(device):
            yield
    finally:
        torch.set_default_dtype(default)


NAV_TEXT = "Turn left in 40m"  # every window's navigation text under --guidance


def build(preset: str, device: str = "cpu", dtype: torch.dtype = torch.float32, guided: bool = False):
    """Random weights, built on the device in the benchmark's dtype (the cast only reaches buffers
    made in an explicit dtype); ``guided``: as an Alpamayo 1.5 trained for guidance over navigation."""
    torch.manual_seed(0)
    cfg = load_preset(preset)
    if guided:
        diffusion = dataclasses.replace(cfg.diffusion, use_classifier_free_guidance=True)
        cfg = dataclasses.replace(cfg, model_type="alpamayo1_5", diffusion=diffusion)
    with built_as(device, dtype):
        model = AlpamayoVLA(cfg)
    model = model.to(dtype).eval()
    return model, BatchBuilder(model, bench_tokenizer(model.cfg))


def bench_tokenizer(cfg) -> Tokenizer:
    """The prompt's words for a preset of any vocabulary: the tiny stand-in's own tokenizer where its
    Qwen specials sit at the front; for a release-shaped preset (Qwen's specials at 151643-151656) a
    word-level one with the specials at the config's ids and the prompt's words below them, then
    Alpamayo's tokens, checked as for a real backbone (``add_alpamayo_tokens``)."""
    v = cfg.vlm
    specials = dict(
        zip(
            QWEN_SPECIALS,
            (
                cfg.tokens.im_start_token_id - 1,  # <|endoftext|>, as in Qwen's vocabulary
                cfg.tokens.im_start_token_id,
                cfg.tokens.im_end_token_id,
                v.vision_start_token_id,
                v.vision_end_token_id,
                v.image_token_id,
                v.image_token_id + 1,  # <|video_pad|>
            ),
            strict=True,
        )
    )
    if max(specials.values()) < len(QWEN_SPECIALS):
        return build_tiny_tokenizer(cfg)
    vocab = dict(specials)
    free = (i for i in range(cfg.tokens.base_vocab_size) if i not in specials.values())
    for w in ("<|unk|>", *prompt_words()):
        vocab.setdefault(w, next(free))
    vocab.update({f"<|reserved_{i}|>": i for i in free})
    tok = Tokenizer(models.WordLevel(vocab, unk_token="<|unk|>"))
    tok.pre_tokenizer = word_tokenizer([], len(QWEN_SPECIALS) + 1).pre_tokenizer  # the tiny one's split
    tok.add_special_tokens([AddedToken(s, special=True, normalized=False) for s in QWEN_SPECIALS])
    return add_alpamayo_tokens(tok, cfg)


def make_engine(args, switches: Switches, cfg: EngineConfig):
    model, builder = build(args.model, args.device, args.dtype, args.guidance)
    drafter = None
    if switches.speculative:
        torch.manual_seed(1)
        with built_as(args.device, args.dtype):
            real = Drafter(drafter_config_for(model.cfg, block_size=args.block))
        real = real.to(args.device, args.dtype)
        drafter = ReferenceDrafter(real.cfg, drafter=real)
    return Engine(model, builder, switches, cfg, drafter)


def free(device: str) -> None:
    """Let a row's model go before the next one is built: one row's weights on the device at a time.
    Dynamo's caches and the CUDA-graph trees (their memory pools, the graphs recorded over the row's
    weights) are dropped too: nothing compiled for one row keeps its tensors alive into the next."""
    torch._dynamo.reset()
    gc.collect()
    if device.startswith("cuda"):
        torch.cuda.empty_cache()


def prepare_row(args, switches: Switches, clips, noise) -> tuple[Engine, object]:
    """The row's engine, built (fused, compiled) once for every repeat, and its ``before_step``: for a
    speculative row, feeding the reference drafter the target's greedy CoC of each step, recorded in an
    untimed pass under the same switches without speculation."""
    cfg = EngineConfig(
        max_new_tokens=args.max_new_tokens,
        adaptive=AdaptiveSteps(*args.adaptive),
        compile_mode=args.compile_mode,
    )
    refs = None
    if switches.speculative:
        plain = make_engine(args, Switches(**{**vars(switches), "speculative": False, "compile": False}), cfg)
        refs = []
        for c, clip in enumerate(clips):
            plain.reset()
            refs.append([plain.step(w, noise[c, k]).coc for k, w in enumerate(clip)])
        del plain
        free(args.device)
    engine = make_engine(args, switches, cfg)
    cot_end = engine.model.token_ids["cot_end"]
    follow = (lambda c, k: engine.drafter.follow(refs[c][k], cot_end)) if refs is not None else None
    return engine, follow


# the paper's ablation (Table 1): each technique on top of the system-optimised row; system and all
# against the baseline
TECHNIQUES = ("streaming", "speculative", "adaptive_steps", "all")
# FlashDrive Table 1 (Alpamayo 1.5-10B, RTX PRO 6000, 1 trajectory), ms: encode, prefill, decode,
# action, total; printed beside a GPU run's rows ("all" + W4A8 is the paper's 151.4 ms row)
PAPER_MS = {
    "baseline": (87.0, 165.3, 271.7, 192.9, 716.9),
    "system": (40.5, 188.3, 170.6, 113.9, 513.3),
    "streaming": (12.0, 59.6, 170.5, 113.8, 355.8),
    "speculative": (40.7, 187.3, 58.2, 115.0, 401.3),
    "adaptive_steps": (40.9, 188.3, 173.6, 47.6, 450.4),
    "all": (12.1, 58.9, 57.5, 47.5, 176.0),
}


TOKENS = "decode tok/s"  # the summary's per-token decode column


def comparisons(names: list[str]) -> list[tuple[str, str]]:
    """(row, reference) pairs the benchmark reports, among the rows it ran."""
    pairs = [(n, "system") for n in TECHNIQUES if n in names and "system" in names]
    quant = [n for n in names if "+" in n and not n.endswith("+guidance")]  # --quant: each against its row
    pairs += [(n, n.split("+")[0]) for n in quant if n.split("+")[0] in names]
    pairs += [(n, n.removesuffix("+guidance")) for n in names if n.endswith("+guidance")]  # --guidance
    pairs += [(n, names[0]) for n in names[1:] if n in ("system", "all") or "system" not in names]
    return list(dict.fromkeys(pairs))


def profile_row(engine: Engine, follow, clips, noise, warmup: int) -> tuple[dict, int, Counter, int]:
    """Op self-times per stage over the steps after ``warmup`` (one profiled pass), how many steps,
    the host syncs per stage and the tokens decoded in those steps."""
    total = {s: Counter() for s in STAGES}
    syncs, tokens = Counter(), 0
    steps = 0
    for c, clip in enumerate(clips):
        engine.reset()
        for k, w in enumerate(clip):
            if follow is not None:
                follow(c, k)
            if k < warmup:
                engine.step(w, noise[c, k])
                continue
            out = []
            step = lambda: out.append(engine.step(w, noise[c, k]))  # noqa: B023, E731
            for s, ops in stage_times(step, engine.device, syncs).items():
                total[s].update(ops)
            tokens += out[0].decoded_tokens
            steps += 1
    return total, steps, syncs, tokens


def spread(values: list[float]) -> dict[str, float]:
    return {"median": statistics.median(values), "min": min(values), "max": max(values)}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--model", default="small")
    p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    p.add_argument("--dtype", default="float32", choices=["float32", "bfloat16"])
    p.add_argument("--clips", type=int, default=1)
    p.add_argument("--steps", type=int, default=8, help="windows per clip")
    p.add_argument("--warmup", type=int, default=3, help="untimed steps per clip")
    p.add_argument("--repeats", type=int, default=1, help="timed passes over every row, interleaved")
    p.add_argument("--max-new-tokens", type=int, default=32)
    p.add_argument("--block", type=int, default=8)
    p.add_argument(
        "--compile-mode",
        default="auto",
        help="torch.compile mode of the compiled rows (auto: max-autotune on CUDA; reduce-overhead: CUDA "
        "graphs without autotuning, minutes less to compile)",
    )
    p.add_argument(
        "--adaptive", type=int, nargs="+", default=[8, 3, 4, 5, 6], help="num_steps then reused steps"
    )
    p.add_argument("--rows", nargs="*", default=None, help="rows of conf/eval.yaml (default: all)")
    p.add_argument(
        "--quant", nargs="*", default=[], choices=QUANT_MODES[1:], help="also run the all row in these modes"
    )
    p.add_argument(
        "--quant-rows", nargs="*", default=["all"], help="the rows --quant also runs (default: all)"
    )
    p.add_argument("--profile", nargs="*", default=[], help="rows to profile after timing: top ops per stage")
    p.add_argument("--guidance", action="store_true", help="a 1.5 guided preset; each row also guided")
    p.add_argument("--threads", type=int, default=None)
    p.add_argument("--json", default=None, help="also write the results here")
    args = p.parse_args()
    args.dtype = getattr(torch, args.dtype)
    args.adaptive = (args.adaptive[0], tuple(args.adaptive[1:]))
    if args.threads:
        torch.set_num_threads(args.threads)
    rows_cfg = OmegaConf.to_container(OmegaConf.load(CONF_DIR / "eval.yaml").rows)
    names = args.rows or list(rows_cfg)
    for mode in args.quant:  # the paper's last row: all techniques with quantised weights, against all
        for base in args.quant_rows:
            rows_cfg[f"{base}+{mode}"] = {**(rows_cfg[base] or {}), "quant": mode}
            names.append(f"{base}+{mode}")
    if args.guidance:
        for name in list(names):
            rows_cfg[f"{name}+guidance"] = {**(rows_cfg[name] or {}), "guidance": True}
            names.append(f"{name}+guidance")
    unknown = sorted(set(args.profile) - set(names))
    if unknown:
        p.error(f"--profile {' '.join(unknown)}: not among the rows run ({', '.join(names)})")
    model, _ = build(args.model, "meta")  # shapes only: the clips need the window config
    clips = [clip_windows(model, args.steps, seed=s) for s in range(args.clips)]
    if args.guidance:
        clips = [[dataclasses.replace(w, nav_text=NAV_TEXT) for w in clip] for clip in clips]
    noise = torch.randn(
        args.clips, args.steps, 1, model.n_waypoints, 2, generator=torch.Generator().manual_seed(0)
    )
    del model
    gpu = args.device.startswith("cuda")
    if gpu:
        count_graph_recordings()
    repeats: list[dict] = [{} for _ in range(args.repeats)]
    profiles: dict[str, dict] = {}
    failed: dict[str, str] = {}
    for rep in range(args.repeats):
        # every repeat runs every row once, the order rotated, so drift in the machine's speed falls on
        # all rows alike rather than on the last ones; each row is built (fused, compiled) for its pass
        # and freed after it, so one row's model is on the device at a time
        order = names[rep % len(names) :] + names[: rep % len(names)]
        for name in order:
            if gpu:
                torch.cuda.reset_peak_memory_stats(args.device)
            graphs = recorded_graphs()
            engine = follow = None
            try:
                engine, follow = prepare_row(args, Switches.parse(rows_cfg[name] or {}), clips, noise)
                r = score_row(
                    engine, clips, noise, args.warmup, latency=statistics.median, before_step=follow
                )
            except Exception as err:  # noqa: BLE001 - one failing row (a GPU's first run) keeps the rest
                traceback.print_exc()
                print(f"repeat {rep + 1} {name:>15}: FAILED {type(err).__name__}: {err}", flush=True)
                failed[name] = f"{type(err).__name__}: {err}"
                del engine, follow
                free(args.device)
                continue
            if gpu:
                r["peak_memory_gb"] = torch.cuda.max_memory_allocated(args.device) / 2**30
                r["cuda_graphs_recorded"] = recorded_graphs() - graphs
            repeats[rep][name] = r
            print(
                f"repeat {rep + 1} {name:>15}: "
                + "  ".join(f"{s} {r['latency_s'][s] * 1e3:8.1f} ms" for s in [*STAGES, "total"])
                + f"  decode {r['decode_tokens_per_s']:6.1f} tok/s"
                + (f"  tau {r['tau']:.2f}" if r["tau"] else "")
                + (f"  peak {r['peak_memory_gb']:.1f} GiB" if gpu else "")
                + (f"  graphs {r['cuda_graphs_recorded']}" if gpu else ""),
                flush=True,
            )
            if rep == args.repeats - 1 and name in args.profile:  # after timing: the profiler's own
                per, n, syncs, tokens = profile_row(engine, follow, clips, noise, args.warmup)
                print(f"\nprofile of row {name} ({'device' if gpu else 'CPU'} self time, {n} steps):")
                print(format_stage_tables(per, n))
                per_stage = ", ".join(f"{s} {syncs[s] / n:.1f}" for s in STAGES)
                per_token = syncs["decode"] / max(tokens, 1)
                print(f"host syncs per step: {per_stage}; decode {per_token:.2f} per decoded token")
                profiles[name] = {s: {op: us / n / 1e3 for op, us in ops.items()} for s, ops in per.items()}
                profiles[name]["host_syncs_per_step"] = {s: syncs[s] / n for s in STAGES}
            del engine, follow
            free(args.device)
            if args.json:  # after every row: a run cut short keeps the rows it finished
                write_json(args, {"repeats": repeats, "profile_ms": profiles, "failed": failed})
    names = [n for n in names if n not in failed]
    stages = [*STAGES, "total"]

    def ratios(row: str, ref: str, s: str) -> dict[str, float]:  # one speed-up per repeat, same pass
        if s == TOKENS:  # decode per token: rows that decode different CoCs differ in tokens per step
            tok = "decode_tokens_per_s"
            return spread([rep[row][tok] / rep[ref][tok] for rep in repeats])
        return spread([rep[ref]["latency_s"][s] / rep[row]["latency_s"][s] for rep in repeats])

    cols = [*stages, TOKENS]
    summary = {f"{row} vs {ref}": {s: ratios(row, ref, s) for s in cols} for row, ref in comparisons(names)}
    ms = {n: {s: spread([r[n]["latency_s"][s] * 1e3 for r in repeats]) for s in stages} for n in names}
    steps = args.clips * (args.steps - args.warmup)
    print(
        f"\n{args.model} on {args.device}, {args.dtype}: speed-up, median [min-max] of {args.repeats} "
        f"interleaved repeat(s); each repeat the median of {steps} steps after {args.warmup} warm-up "
        "steps per clip, 1 trajectory"
    )
    print(f"{'row vs reference':>28} " + " ".join(f"{s:>18}" for s in cols))
    for label, per in summary.items():
        cells = [f"{v['median']:5.2f}x [{v['min']:.2f}-{v['max']:.2f}]" for v in (per[s] for s in cols)]
        print(f"{label:>28} " + " ".join(f"{c:>18}" for c in cells))
    if gpu:
        name = torch.cuda.get_device_name(args.device)
        print(f"\nmedian ms per stage on {name} (paper, RTX PRO 6000, in brackets)")
        print(f"{'row':>15} " + " ".join(f"{s:>16}" for s in stages))
        for n in names:
            paper = PAPER_MS.get(n, (float("nan"),) * len(stages))
            cells = [f"{ms[n][s]['median']:7.1f} [{p:6.1f}]" for s, p in zip(stages, paper, strict=True)]
            print(f"{n:>15} " + " ".join(f"{c:>16}" for c in cells))
    taus = {n: repeats[0][n]["tau"] for n in names if repeats[0][n]["tau"]}
    if taus:
        print("tau: " + ", ".join(f"{n} {t:.2f}" for n, t in taus.items()))
    if args.json:
        out = {"speedup": summary, "latency_ms": ms, "repeats": repeats, "profile_ms": profiles}
        write_json(args, {**out, "failed": failed})
    if failed:
        raise SystemExit(f"bench_engine: rows failed: {', '.join(failed)}")


def write_json(args, results: dict) -> None:
    with open(args.json, "w") as f:
        json.dump({"args": {k: str(v) for k, v in vars(args).items()}, **results}, f, indent=2)


_RECORDED = [0]


def count_graph_recordings() -> None:
    """Count the CUDA graphs the trees record (torch keeps no count of its own): a graph recorded in
    a timed step is time the row pays."""
    from torch._inductor.cudagraph_trees import CUDAGraphTreeManager

    record = CUDAGraphTreeManager.record_function

    def counted(self, *args, **kwargs):
        _RECORDED[0] += 1
        return record(self, *args, **kwargs)

    CUDAGraphTreeManager.record_function = counted


def recorded_graphs() -> int:
    return _RECORDED[0]


if __name__ == "__main__":
    main()
