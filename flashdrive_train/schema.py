"""Typed schemas of every config group, checked before a job does any work.

The YAML under ``conf/`` holds the values; these dataclasses hold only types and constraints (every
field defaults to ``???``), so no default lives in two places. ``validate(cfg, job)`` merges the
composed config into the job's schema (OmegaConf structured configs: a wrong type is refused naming
the key), then applies each field's range/choice check and the cross-field checks, and raises one
``ConfigError`` listing every bad key with its value and what was expected.

Sections are open (extra keys, e.g. ``+data.foo``, pass untyped) except where an unknown key fails
later anyway: ``trainer`` (Lightning's keyword arguments), ``model`` (``VLAConfig``) and
``data.world`` (``SyntheticWorldConfig``). The last two are typed by the code's own dataclasses,
checked after the cheap checks pass: importing them imports torch, so a bad trainer, data or job
override is refused first, in a fraction of a second.
"""

from __future__ import annotations

import dataclasses
import functools
import types
import typing
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any, ClassVar, Union

from omegaconf import MISSING, DictConfig, ListConfig, OmegaConf
from omegaconf.errors import ConfigKeyError, OmegaConfBaseException, ValidationError

from .data.evalset import SOURCES as EVAL_DATA_SOURCES
from .data.evalset import eval_data_errors


class ConfigError(ValueError):
    """A composed config that does not fit its schema; the message names every bad key."""


# A check returns None for a good value, else what was expected ("an int >= 1").
Check = Callable[[Any], str | None]


def setting(check: Check | None = None, *, entries: Check | None = None) -> Any:
    """A schema field: its type is the annotation, its value comes from the YAML (``???`` here);
    ``check`` applies to the value, ``entries`` to each value of a mapping (named by its key)."""
    return field(default=MISSING, metadata={"check": check, "entries": entries})


def _number(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def at_least(lo: float) -> Check:
    return lambda v: None if not _number(v) or v >= lo else f">= {lo}"


def above(lo: float) -> Check:
    return lambda v: None if not _number(v) or v > lo else f"> {lo}"


def between(lo: float, hi: float, *, lo_open: bool = False, hi_open: bool = False) -> Check:
    want = f"in {'(' if lo_open else '['}{lo}, {hi}{')' if hi_open else ']'}"

    def check(v: Any) -> str | None:
        if not _number(v):
            return None
        low_ok = v > lo if lo_open else v >= lo
        high_ok = v < hi if hi_open else v <= hi
        return None if low_ok and high_ok else want

    return check


def one_of(*choices: Any) -> Check:
    names = ", ".join("null" if c is None else str(c) for c in choices)
    return lambda v: None if v in choices else f"one of {names}"


def each(check: Check) -> Check:
    def run(v: Any) -> str | None:
        bad = [x for x in v if check(x) is not None] if isinstance(v, list) else []
        return f"every item {check(bad[0])}" if bad else None

    return run


def ordered_pair(lo: int) -> Check:
    """``[lo, hi]`` with ``lo`` at least ``lo`` and ``lo <= hi`` (a range of lengths)."""

    def check(v: Any) -> str | None:
        ok = isinstance(v, list) and len(v) == 2 and all(_number(x) for x in v)
        return None if ok and lo <= v[0] <= v[1] else f"[lo, hi] with {lo} <= lo <= hi"

    return check


def target(v: Any) -> str | None:
    """An entry of a group of Hydra ``_target_`` nodes (loggers, callbacks), instantiated as written."""
    ok = isinstance(v, Mapping) and isinstance(v.get("_target_"), str)
    return None if ok else "a mapping with a '_target_' class path"


# ---------------------------------------------------------------------------------------------
# sections shared by several jobs


@dataclass
class PathsSchema:
    root_dir: str = setting()
    log_dir: str = setting()
    output_dir: str = setting()
    cache_dir: str = setting()


# Lightning's accepted ``precision`` values (``lightning.fabric.connector._PRECISION_INPUT``, checked
# against Lightning's own signature in tests) and ours: "auto" (jobs.training.resolve_precision).
PRECISIONS = (
    "auto",
    *(64, 32, 16, "64", "32", "16", "bf16"),
    *("transformer-engine", "transformer-engine-float16", "16-true", "16-mixed", "bf16-true"),
    *("bf16-mixed", "32-true", "64-true"),
)


def _devices(v: Any) -> str | None:
    ok = (
        (isinstance(v, int) and not isinstance(v, bool) and v >= -1)
        or isinstance(v, str)
        or (isinstance(v, list) and all(isinstance(x, int) and x >= 0 for x in v))
    )
    return None if ok else "an int >= -1 (-1: all), a string ('auto', '0,1') or a list of GPU indices"


def _deterministic(v: Any) -> str | None:
    return None if v is None or isinstance(v, bool) or v == "warn" else "true, false, 'warn' or null"


@dataclass
class TrainerSchema:
    """``lightning.Trainer``'s keyword arguments with Lightning 2.x's types, less the three that
    ``jobs.training.build_trainer`` passes itself (``logger``, ``callbacks``, ``default_root_dir``:
    set them through the ``logger``/``callbacks`` groups and ``paths``) and ``plugins`` (objects)."""

    closed: ClassVar[bool] = True  # Lightning refuses an unknown keyword anyway, after the prepare

    accelerator: str = setting()
    strategy: str = setting()
    devices: Any = setting(_devices)
    num_nodes: int = setting(at_least(1))
    precision: int | str | None = setting(one_of(*PRECISIONS, None))
    fast_dev_run: int | bool = setting(at_least(0))
    max_epochs: int | None = setting(at_least(-1))
    min_epochs: int | None = setting(at_least(0))
    max_steps: int = setting(at_least(-1))
    min_steps: int | None = setting(at_least(0))
    max_time: Any = setting()  # "DD:HH:MM:SS" or {days: .., hours: ..}
    limit_train_batches: int | float | None = setting(at_least(0))
    limit_val_batches: int | float | None = setting(at_least(0))
    limit_test_batches: int | float | None = setting(at_least(0))
    limit_predict_batches: int | float | None = setting(at_least(0))
    overfit_batches: int | float = setting(at_least(0))
    val_check_interval: Any = setting(above(0))  # steps (int), an epoch fraction, a time, or null
    check_val_every_n_epoch: int | None = setting(at_least(1))
    num_sanity_val_steps: int | None = setting(at_least(-1))
    log_every_n_steps: int | None = setting(at_least(1))
    enable_checkpointing: bool | None = setting()
    enable_progress_bar: bool | None = setting()
    enable_model_summary: bool | None = setting()
    accumulate_grad_batches: int = setting(at_least(1))
    gradient_clip_val: int | float | None = setting(at_least(0))
    gradient_clip_algorithm: str | None = setting(one_of("norm", "value", None))
    deterministic: Any = setting(_deterministic)
    benchmark: bool | None = setting()
    inference_mode: bool = setting()
    use_distributed_sampler: bool = setting()
    profiler: str | None = setting()
    detect_anomaly: bool = setting()
    barebones: bool = setting()
    sync_batchnorm: bool = setting()
    reload_dataloaders_every_n_epochs: int = setting(at_least(0))
    enable_autolog_hparams: bool = setting()
    model_registry: str | None = setting()


@dataclass
class DataSchema:
    """``conf/data/*.yaml``: the synthetic world's keys and PhysicalAI-AV's (each source uses its own)."""

    source: str = setting(one_of("synthetic", "physical_ai_av"))
    # synthetic
    num_clips: int = setting(at_least(1))
    seed: int = setting()
    world: dict[str, Any] = setting()  # typed by SyntheticWorldConfig (the second stage)
    # physical_ai_av
    root: str | None = setting()
    clip_ids: list[str] | None = setting()
    max_clips: int | None = setting(at_least(1))
    nav_table: str | None = setting()  # a navigation table (data/nav_table.py)
    # prepare
    prepared_dir: str | None = setting()
    prepared_root: str = setting()
    part_size: int = setting(at_least(1))
    prepare_workers: int = setting(at_least(0))
    strict: bool = setting()
    # training jobs
    batch_size: int = setting(at_least(1))
    num_workers: int = setting(at_least(0))
    # 0 would hold no clip out: every held-out metric would be a NaN
    val_fraction: float = setting(between(0, 1, lo_open=True, hi_open=True))
    per_clip_cap: int | None = setting(at_least(1))
    record_samples: str | None = setting()


@dataclass
class EvalDataSchema:
    """``conf/eval_data/*.yaml``: the clips held-out reports score. ``held_out`` sets only ``source``."""

    source: str = setting(one_of(*EVAL_DATA_SOURCES))
    # synthetic: a seed range of data's world, prepared like data
    num_clips: int = setting(at_least(1))
    seed: int = setting()
    world: dict[str, Any] = setting()  # ${data.world}: typed with data's
    prepared_dir: str | None = setting()
    prepared_root: str = setting()
    part_size: int = setting(at_least(1))
    prepare_workers: int = setting(at_least(0))
    strict: bool = setting()


def _eval_data_apart(v: Mapping[str, Any], prefix: str) -> list[str]:
    """``data.evalset.eval_data_errors``: a synthetic evaluation set of the synthetic world only,
    its seeds apart from the training clips'."""
    data, eval_data = v.get("data"), v.get("eval_data")
    if not isinstance(data, Mapping) or not isinstance(eval_data, Mapping):
        return []
    return eval_data_errors(data, eval_data)


@dataclass
class OptimizerSchema:
    lr: float = setting(above(0))
    weight_decay: float = setting(at_least(0))
    warmup: float = setting(at_least(0))  # steps, or a fraction of the run below 1


@dataclass
class JobSchema:
    """What every job's config has."""

    job: str = setting()
    paths: PathsSchema = field(default_factory=PathsSchema)
    model: dict[str, Any] = setting()  # typed by VLAConfig (the second stage)
    logger: dict[str, Any] | None = setting(entries=target)  # every job records into its loggers


@dataclass
class DataJobSchema(JobSchema):
    """A job that reads prepared data (every job but ``describe``)."""

    cross_checks: ClassVar = staticmethod(_eval_data_apart)

    seed: int = setting()
    data: DataSchema = field(default_factory=DataSchema)
    eval_data: EvalDataSchema = field(default_factory=EvalDataSchema)
    summary_metrics: list[str] = setting()
    optimized_metric: str | None = setting()
    required: dict[str, str] | None = setting()


@dataclass
class BaseJobSchema(DataJobSchema):
    """A job that starts from a base checkpoint (or the cached tiny one)."""

    base: str | None = setting()
    backbone: str | None = setting()
    base_sft_overrides: list[str] = setting()


def _checkpoint_keep(v: Mapping[str, Any], prefix: str) -> list[str]:
    """``callbacks.checkpoint.keep`` (``jobs.callbacks.PeriodicCheckpoint``): how many periodic
    checkpoints stay; the callbacks group is otherwise a free mapping of ``_target_`` nodes."""
    callbacks = v.get("callbacks")
    entry = callbacks.get("checkpoint") if isinstance(callbacks, Mapping) else None
    keep = entry.get("keep", 0) if isinstance(entry, Mapping) else 0
    ok = isinstance(keep, int) and not isinstance(keep, bool) and keep >= -1
    if ok or keep == MISSING or _is_interpolation(keep):
        return []
    return [f"{prefix}callbacks.checkpoint.keep={keep!r}: expected an int >= -1 (-1: keep all)"]


@dataclass
class TrainingJobSchema(BaseJobSchema):
    cross_checks: ClassVar = staticmethod(
        lambda v, prefix: [*_eval_data_apart(v, prefix), *_checkpoint_keep(v, prefix)]
    )

    ckpt_path: str | None = setting()
    resume_allow_changes: list[str] = setting()  # jobs.rundir.RUN_KEYS a resume may change
    trainer: TrainerSchema = field(default_factory=TrainerSchema)
    callbacks: dict[str, Any] | None = setting(entries=target)


def _warmup_before_steps(v: Mapping[str, Any], prefix: str) -> list[str]:
    warmup, steps = v.get("warmup"), v.get("steps")
    if _number(warmup) and _number(steps) and warmup >= steps:
        return [f"{prefix}warmup={warmup}: expected < {prefix}steps={steps} (no window would be scored)"]
    return []


# ---------------------------------------------------------------------------------------------
# each job's own sections


@dataclass
class SftSection:
    stage1_fraction: float = setting(between(0, 1))
    future_tokens: bool = setting()
    future_loss_weight: float = setting(at_least(0))
    stage1: OptimizerSchema = field(default_factory=OptimizerSchema)
    stage2: OptimizerSchema = field(default_factory=OptimizerSchema)


@dataclass
class WindowEvalSchema:
    """Held-out windows scored in batches (sft, velocity)."""

    max_windows_per_clip: int = setting(at_least(1))
    max_windows: int | None = setting(at_least(1))
    batch_size: int = setting(at_least(1))
    num_samples: int = setting(at_least(1))
    num_steps: int | None = setting(at_least(1))
    max_new_tokens: int = setting(at_least(1))


@dataclass
class SftExportSchema:
    hf_vlm: bool = setting()  # also write <export>/hf_vlm, a transformers Qwen3-VL folder


@dataclass
class SftEvalSchema(WindowEvalSchema):
    plot_windows: int = setting(at_least(0))


@dataclass
class SftSchema(TrainingJobSchema):
    sft: SftSection = field(default_factory=SftSection)
    export: SftExportSchema = field(default_factory=SftExportSchema)
    eval: SftEvalSchema = field(default_factory=SftEvalSchema)


@dataclass
class DecodeSchema:
    temperature: float = setting(at_least(0))
    top_p: float = setting(between(0, 1, lo_open=True))
    max_new_tokens: int = setting(at_least(1))


@dataclass
class AdamWSchema(OptimizerSchema):
    betas: list[float] = setting(each(between(0, 1, hi_open=True)))
    eps: float = setting(above(0))


@dataclass
class StreamingFTSection:
    rollout: list[int] = setting(ordered_pair(1))  # L per batch, drawn from [lo, hi]
    decode: DecodeSchema = field(default_factory=DecodeSchema)
    optimizer: AdamWSchema = field(default_factory=AdamWSchema)
    warmup: float = setting(at_least(0))
    nav_drop: float = setting(between(0, 1))  # on a guidance-trained base: samples without navigation


@dataclass
class StreamingEvalSchema:
    cross_checks: ClassVar = staticmethod(_warmup_before_steps)

    max_clips: int | None = setting(at_least(1))
    steps: int = setting(at_least(1))
    warmup: int = setting(at_least(0))
    every: int = setting(at_least(1))
    num_samples: int = setting(at_least(1))
    num_steps: int | None = setting(at_least(1))
    max_new_tokens: int = setting(at_least(1))


@dataclass
class StreamingFTSchema(TrainingJobSchema):
    streaming_ft: StreamingFTSection = field(default_factory=StreamingFTSection)
    eval: StreamingEvalSchema = field(default_factory=StreamingEvalSchema)


# the prefill a drafter's contexts are captured under (jobs.drafter.CONTEXTS; a test keeps them equal)
DRAFTER_CONTEXTS = ("full", "streaming")
# the special tokens a drafter's MASK may be (model.drafter.MASK_TOKEN_KEYS; a test keeps them equal)
DRAFTER_MASK_TOKENS = (
    "image_pre_tkn",
    "traj_history_pre_tkn",
    "meta_action_start",
    "meta_action_end",
    "traj_future_pre_tkn",
    "vectorized_wm",
    "vectorized_wm_start",
    "vectorized_wm_end",
    "vectorized_wm_pre_tkn",
)


@dataclass
class DrafterDecodeSchema:
    max_new_tokens: int = setting(at_least(1))


@dataclass
class DrafterSection:
    num_hidden_layers: int = setting(at_least(1))
    context_len: int = setting(at_least(1))
    target_layer_ids: list[int] | None = setting(each(at_least(0)))
    mask_token: str = setting(one_of(*DRAFTER_MASK_TOKENS))
    gamma: float | None = setting(above(0))
    context: str = setting(one_of(*DRAFTER_CONTEXTS))
    rollout: list[int] = setting(ordered_pair(1))
    offline_cache: str | None = setting()
    decode: DrafterDecodeSchema = field(default_factory=DrafterDecodeSchema)
    optimizer: OptimizerSchema = field(default_factory=OptimizerSchema)


@dataclass
class DrafterEvalSchema:
    max_windows: int | None = setting(at_least(1))
    windows_per_clip: int = setting(at_least(1))
    max_new_tokens: int = setting(at_least(1))
    context: str | None = setting(one_of(*DRAFTER_CONTEXTS, None))
    rollout: int = setting(at_least(1))


@dataclass
class DrafterSchema(TrainingJobSchema):
    block: int = setting(at_least(2))  # the drafter's block size (the paper's: 8 and 16)
    drafter: DrafterSection = field(default_factory=DrafterSection)
    eval: DrafterEvalSchema = field(default_factory=DrafterEvalSchema)


# the engine switches a row of eval may set (inference.engine.SWITCHES; a test keeps them equal)
ROW_SWITCHES = ("streaming", "speculative", "adaptive_steps", "fused", "compile", "quant", "guidance")
# inference.quant.QUANT_MODES (a test keeps them equal)
QUANT_MODES = ("none", "int8", "w4a8", "w4a8_reference", "w4a8_fp8", "w4a8_fp8_reference")


def _some_rows(v: Any) -> str | None:
    return None if v else "at least one row of engine switches"


def _row(v: Any) -> str | None:
    v = v or {}
    bad = sorted(set(v) - set(ROW_SWITCHES))
    if bad:
        return f"switches among {', '.join(ROW_SWITCHES)} (not {', '.join(bad)})"
    if v.get("quant", "none") not in QUANT_MODES:
        return f"quant one of {', '.join(QUANT_MODES)} (not {v['quant']!r})"
    flags = [k for k, x in v.items() if k != "quant" and not isinstance(x, bool)]
    return f"true or false for {', '.join(flags)}" if flags else None


@dataclass
class AdaptiveSchema:
    num_steps: int = setting(at_least(2))
    reuse: list[int] = setting(each(at_least(1)))

    @staticmethod
    def cross_checks(v: Mapping[str, Any], prefix: str) -> list[str]:
        n, reuse = v.get("num_steps"), v.get("reuse")
        bad = [r for r in reuse or [] if _number(n) and _number(r) and r >= n]
        return [f"{prefix}reuse={reuse}: expected steps in 1..{prefix}num_steps-1 ({n - 1})"] if bad else []


@dataclass
class EngineSchema:
    num_steps: int | None = setting(at_least(1))
    adaptive: AdaptiveSchema = field(default_factory=AdaptiveSchema)
    compile_mode: str = setting()
    dtype: str = setting(one_of("auto", "float32", "bfloat16", "float16"))
    quant_group_size: int = setting(at_least(1))
    # a guidance row's blend weight (null: config.json's inference_guidance_weight) and the flow's
    # initial-noise scale; optional, so configs written before them still validate
    guidance_weight: float | None = field(default=None, metadata={"check": None, "entries": None})
    noise_temperature: float = field(default=1.0, metadata={"check": above(0), "entries": None})


@dataclass
class TableEvalSchema:
    cross_checks: ClassVar = staticmethod(_warmup_before_steps)

    max_clips: int | None = setting(at_least(1))
    steps: int = setting(at_least(1))
    warmup: int = setting(at_least(0))
    warmup_clips: int = setting(at_least(0))
    num_samples: int = setting(at_least(1))
    max_new_tokens: int = setting(at_least(1))


@dataclass
class EvalSchema(BaseJobSchema):
    device: str = setting()
    streaming_ft: str | None = setting()  # here: export folders, not the jobs' sections
    drafter: str | None = setting()
    streaming_ft_overrides: list[str] = setting()
    drafter_overrides: list[str] = setting()
    engine: EngineSchema = field(default_factory=EngineSchema)
    eval: TableEvalSchema = field(default_factory=TableEvalSchema)
    rows: dict[str, dict[str, Any] | None] = setting(_some_rows, entries=_row)  # _row types them


@dataclass
class ClosedLoopSection:
    cross_checks: ClassVar = staticmethod(_warmup_before_steps)

    max_clips: int | None = setting(at_least(1))
    steps: int = setting(at_least(1))
    warmup: int = setting(at_least(0))
    plot_episodes: int = setting(at_least(1))
    max_new_tokens: int = setting(at_least(1))


@dataclass
class ClosedLoopSchema(BaseJobSchema):
    device: str = setting()
    streaming_ft: str | None = setting()
    drafter: str | None = setting()
    streaming_ft_overrides: list[str] = setting()
    drafter_overrides: list[str] = setting()
    engine: EngineSchema = field(default_factory=EngineSchema)
    closed_loop: ClosedLoopSection = field(default_factory=ClosedLoopSection)
    sim: dict[str, Any] = setting()  # typed by sim.ClosedLoopConfig (checked by the job)
    rows: dict[str, dict[str, Any] | None] = setting(_some_rows, entries=_row)  # _row types them


@dataclass
class VelocitySection:
    num_steps: int = setting(at_least(2))
    tolerances: list[float] = setting(each(at_least(0)))
    paper_reuse: list[int] = setting(each(at_least(1)))


@dataclass
class VelocitySchema(BaseJobSchema):
    velocity: VelocitySection = field(default_factory=VelocitySection)
    eval: WindowEvalSchema = field(default_factory=WindowEvalSchema)


@dataclass
class PrepareSchema(DataJobSchema):
    pass


# describe's own job word and the jobs it estimates (jobs.describe.ESTIMATED_JOBS; a test keeps them equal)
DESCRIBED_JOBS = ("describe", "streaming_ft", "drafter")


@dataclass
class DescribeSchema(JobSchema):
    job: str = setting(one_of(*DESCRIBED_JOBS))  # another job: its per-GPU memory is estimated too
    recipe: str | None = setting()
    device: str = setting()


@dataclass
class MergeSchema:
    """``merge`` reads no data and no preset: its model is the base's."""

    job: str = setting()
    paths: PathsSchema = field(default_factory=PathsSchema)
    logger: dict[str, Any] | None = setting(entries=target)
    base: str | None = setting()
    backbone: str | None = setting()
    streaming_ft: str | None = setting()
    hf_vlm: bool = setting()
    dtype: str = setting(one_of("bfloat16", "float32"))


SCHEMAS: dict[str, type] = {
    "prepare": PrepareSchema,
    "sft": SftSchema,
    "streaming_ft": StreamingFTSchema,
    "drafter": DrafterSchema,
    "eval": EvalSchema,
    "velocity": VelocitySchema,
    "closed_loop": ClosedLoopSchema,
    "describe": DescribeSchema,
    "merge": MergeSchema,
}


# ---------------------------------------------------------------------------------------------
# validation


def _plain(node: Any) -> Any:
    """``node`` as plain containers, every interpolation that resolves here resolved, and the rest
    (``${hydra:…}`` before Hydra runs) kept as written: the job's own check sees them resolved."""
    if OmegaConf.is_dict(node):
        return {k: _leaf(node, k) for k in node.keys()}
    if OmegaConf.is_list(node):
        return [_leaf(node, i) for i in range(len(node))]
    return node


def _leaf(node: DictConfig | ListConfig, key: Any) -> Any:
    if OmegaConf.is_missing(node, key):
        return MISSING
    try:
        value = node[key]
    except OmegaConfBaseException:
        return node._get_node(key)._value()  # the interpolation as written
    if OmegaConf.is_config(value) and OmegaConf.is_interpolation(node, key):
        # a whole section taken from another (eval_data.world: ${data.world}) is checked there, once
        return node._get_node(key)._value()
    return _plain(value)


def _is_interpolation(v: Any) -> bool:
    return isinstance(v, str) and "${" in v


@functools.cache
def _fields(cls: type) -> dict[str, Any]:
    """A schema dataclass's fields and their resolved types (ClassVars left out)."""
    hints = typing.get_type_hints(cls)
    return {f.name: hints[f.name] for f in dataclasses.fields(cls)}


UNIONS = (Union, types.UnionType)


def _type_name(tp: Any) -> str:
    if tp is type(None):
        return "null"
    args = typing.get_args(tp)
    if typing.get_origin(tp) in UNIONS:
        return " | ".join(_type_name(a) for a in args)
    if typing.get_origin(tp) is list:
        return f"a list of {_type_name(args[0])}" if args else "a list"
    if typing.get_origin(tp) is dict or dataclasses.is_dataclass(tp):
        return "a mapping"
    return getattr(tp, "__name__", str(tp))


def _field_type(cls: type, path: str) -> Any:
    """The annotated type at ``path`` (``a.b[0].c``) below dataclass ``cls``; None if not found."""
    tp: Any = cls
    for part in path.replace("[", ".[").split("."):
        if not part:
            continue
        origin, args = typing.get_origin(tp), typing.get_args(tp)
        if origin in UNIONS:  # X | None: look inside X
            inner = [a for a in args if a is not type(None)]
            tp = inner[0] if len(inner) == 1 else tp
            origin, args = typing.get_origin(tp), typing.get_args(tp)
        if part.startswith("["):
            tp = args[0] if origin is list and args else None
        elif origin is dict:
            tp = args[1] if args else None
        elif dataclasses.is_dataclass(tp):
            tp = _fields(tp).get(part)
        else:
            return None
        if tp is None:
            return None
    return tp


def _is_closed(cls: type) -> bool:
    """Schemas of this module are open unless marked ``closed``; the code's own dataclasses (model,
    world) are closed: their constructors refuse an unknown key."""
    return getattr(cls, "closed", cls.__module__ != __name__)


def _open_sections(node: DictConfig, cls: type) -> None:
    """Structured configs refuse unknown keys; every section but a ``closed`` one accepts them."""
    if not _is_closed(cls):
        OmegaConf.set_struct(node, False)
    for name, tp in _fields(cls).items():
        if dataclasses.is_dataclass(tp) and OmegaConf.is_dict(node._get_node(name)):
            _open_sections(node[name], tp)


@functools.cache
def _structured(cls: type) -> DictConfig:
    """``cls`` as an OmegaConf structured config, its open sections opened (merges copy it)."""
    schema = OmegaConf.structured(cls)
    _open_sections(schema, cls)
    return schema


def _type_error(cls: type, err: OmegaConfBaseException, key: str, value: Any, prefix: str) -> str:
    if isinstance(err, ConfigKeyError):
        parent = str(err.full_key).rpartition(".")[0]
        where = _field_type(cls, parent) if parent else cls
        valid = sorted(_fields(where)) if dataclasses.is_dataclass(where) else []
        return f"{prefix}{err.full_key}: unknown key; expected one of {', '.join(valid)}"
    # a whole section replaced by a scalar is reported without a key: name the section
    full_key, value = (str(err.full_key), err.value) if err.full_key else (key, value)
    tp = _field_type(cls, full_key)
    want = _type_name(tp) if tp is not None else err.msg.splitlines()[0]
    return f"{prefix}{full_key}={value!r}: expected {want}"


def _type_errors(cls: type, values: Mapping[str, Any], prefix: str = "") -> dict[str, str]:
    """``values`` merged into ``cls``'s structured config: {top-level key: what is wrong below it}.
    A merge stops at its first error, so a bad key is set aside and the rest merged again."""
    fields = _fields(cls)
    extra = [k for k in values if k not in fields] if _is_closed(cls) else []
    errors = {k: f"{prefix}{k}: unknown key; expected one of {', '.join(sorted(fields))}" for k in extra}
    todo = {k: v for k, v in values.items() if k in fields}
    while todo:
        try:
            OmegaConf.merge(_structured(cls), todo)
            break
        except (ConfigKeyError, ValidationError) as err:
            key = str(err.full_key).split(".")[0].split("[")[0]
            if key not in todo:  # no key named: find the section one merge at a time
                key = next(k for k in todo if _merge_fails(cls, k, todo[k]))
            errors[key] = _type_error(cls, err, key, todo.pop(key), prefix)
    return errors


def _merge_fails(cls: type, key: str, value: Any) -> bool:
    try:
        OmegaConf.merge(_structured(cls), {key: value})
    except (ConfigKeyError, ValidationError):
        return True
    return False


def _value_errors(cls: type, values: Mapping[str, Any], prefix: str = "") -> list[str]:
    """Every field's check and every section's ``cross_checks``, below dataclass ``cls``."""
    errors = list(getattr(cls, "cross_checks", lambda v, p: [])(values, prefix))
    hints = _fields(cls)
    for f in dataclasses.fields(cls):
        if f.name not in values:
            continue
        v = values[f.name]
        if v == MISSING or _is_interpolation(v):
            continue
        check, entries = f.metadata.get("check"), f.metadata.get("entries")
        want = check(v) if check and v is not None else None
        if want:
            errors.append(f"{prefix}{f.name}={v!r}: expected {want}")
        for k, x in v.items() if entries and isinstance(v, Mapping) else ():
            if want := entries(x):
                errors.append(f"{prefix}{f.name}.{k}={x!r}: expected {want}")
        if dataclasses.is_dataclass(hints[f.name]) and isinstance(v, Mapping):
            errors += _value_errors(hints[f.name], v, f"{prefix}{f.name}.")
    return errors


def _dataclass_errors(cls: type, values: Any, key: str) -> list[str]:
    """``values`` against one of the code's own dataclasses (closed): types, then construction,
    whose ``__post_init__`` checks the cross-field rules (e.g. ``model.dtype``, head sizes)."""
    if not isinstance(values, Mapping):
        return [f"{key}={values!r}: expected a mapping"]
    errors = list(_type_errors(cls, values, f"{key}.").values())
    if errors or any(_is_interpolation(v) for v in values.values()):
        return errors
    try:
        cls(**values)
    except (TypeError, ValueError) as err:  # their messages name the key (``model.dtype=…``) or part
        return [str(err) if str(err).startswith(f"{key}.") else f"{key}: {err}"]
    return []


def validate(cfg: DictConfig | Mapping[str, Any], job: str | None = None) -> None:
    """Refuse ``cfg`` (``job``'s composed config; ``job`` defaults to ``cfg.job``) unless it fits
    ``SCHEMAS[job]``: every key's type, range and choice, naming each bad key, its value and what was
    expected. Keys the schema does not declare (``hydra``, a recipe's own) are not looked at."""
    job = job or cfg.get("job")
    cls = SCHEMAS.get(job, JobSchema)
    if OmegaConf.is_config(cfg):  # only the declared keys: resolving all of ``hydra`` costs time
        values = {k: _leaf(cfg, k) for k in _fields(cls) if k in cfg}
    else:
        values = dict(cfg)
    type_errors = _type_errors(cls, values)
    typed = {k: v for k, v in values.items() if k not in type_errors}
    errors = [*type_errors.values(), *_value_errors(cls, typed)]
    if not errors:  # the code's own dataclasses import torch: a cheap refusal comes first
        from .model.config import VLAConfig

        if "model" in values:
            errors += _dataclass_errors(VLAConfig, values["model"], "model")
        world = values.get("data", {}).get("world") if isinstance(values.get("data"), Mapping) else None
        if world:
            from .data.world import SyntheticWorldConfig

            errors += _dataclass_errors(SyntheticWorldConfig, world, "data.world")
    if errors:
        raise ConfigError("invalid config:\n  " + "\n  ".join(errors))
