"""``python -m flashdrive_train JOB [overrides]``: one Hydra entry for every job.

The job word becomes ``--config-name=JOB`` (and ``recipes/`` joins the search path) instead of being
dropped, so that the argv Lightning re-launches DDP children with still names the job.
"""

from __future__ import annotations

import contextlib
import difflib
import importlib
import os
import sys
from dataclasses import dataclass
from typing import Any

from .paths import CONF_DIR, RECIPES_DIR


@dataclass(frozen=True)
class Job:
    module: str  # exposes run(cfg) -> dict
    summary: str


# Only jobs that work are listed; each has a primary config conf/<name>.yaml.
JOBS: dict[str, Job] = {
    "prepare": Job(
        "flashdrive_train.jobs.prepare", "clips (synthetic world or PhysicalAI-AV) -> a prepared HF dataset"
    ),
    "sft": Job(
        "flashdrive_train.jobs.sft", "train the tiny stand-in Alpamayo: VLM CE, then expert flow matching"
    ),
    "streaming_ft": Job(
        "flashdrive_train.jobs.streaming_ft",
        "fine-tune the action expert on the streaming KV cache (rollouts)",
    ),
    "drafter": Job(
        "flashdrive_train.jobs.drafter",
        "train a DFlash drafter on the frozen target's hidden states (block=8|16)",
    ),
    "eval": Job(
        "flashdrive_train.jobs.eval",
        "the paper's Table 1: per-stage latency and minADE per engine configuration",
    ),
    "velocity": Job(
        "flashdrive_train.jobs.velocity",
        "velocity similarity across flow-matching steps -> PNG and a proposed reuse schedule",
    ),
    "closed_loop": Job(
        "flashdrive_train.jobs.closed_loop",
        "engine rows drive the synthetic world in the loop -> AlpaSim's metrics per row (skeleton)",
    ),
    "describe": Job(
        "flashdrive_train.jobs.describe", "build a model preset and print its modules and parameter counts"
    ),
    "merge": Job("flashdrive_train.jobs.merge", "base + streaming_ft overlay -> a full checkpoint; hf_vlm"),
}


def recipe_summary(path) -> str:
    """A recipe's first comment line after ``# @package``: what it is."""
    for line in path.read_text().splitlines():
        if line.startswith("#") and not line.startswith("# @package"):
            return line.lstrip("# ").strip()
    return ""


def recipes() -> list[tuple[str, str, str]]:
    """(job, override, summary) for every recipe: experiment=<job>/<name> and sweep=<name>."""
    out = [
        (p.parent.name, f"experiment={p.parent.name}/{p.stem}", recipe_summary(p))
        for p in sorted((RECIPES_DIR / "experiment").glob("*/*.yaml"))
    ]
    for p in sorted((RECIPES_DIR / "sweep").glob("*.yaml")):  # named <job>_<what>
        job = max((j for j in JOBS if p.stem.startswith(j + "_")), key=len, default="?")
        out.append((job, f"sweep={p.stem}", recipe_summary(p)))
    return out


def job_table() -> str:
    width = max(len(n) for n in JOBS)
    lines = ["usage: python -m flashdrive_train JOB [hydra overrides]", "", "jobs:"]
    lines += [f"  {name:<{width}}  {job.summary}" for name, job in JOBS.items()]
    rec = recipes()
    rw = max(len(f"{j} {o}") for j, o, _ in rec)
    lines += ["", "recipes (recipes/README.md):"]
    lines += [f"  {f'{j} {o}':<{rw}}  {s[:90]}" for j, o, s in rec]
    lines += ["", "Show a job's config: python -m flashdrive_train JOB --cfg job"]
    return "\n".join(lines)


def _task(cfg: Any) -> Any:
    from hydra.core.hydra_config import HydraConfig

    # the job is the config's name, not cfg.job: ``describe job=streaming_ft`` estimates that job
    result = importlib.import_module(JOBS[HydraConfig.get().job.config_name].module).run(cfg)
    metric = cfg.get("optimized_metric")  # a dotted path into the result, for Optuna-style sweepers
    if not (metric and isinstance(result, dict)):
        return result
    from .report import value_at

    return value_at(result, metric)


MULTIRUN_FLAGS = {"-m", "--multirun"}


def _hydra_argv(job: str, overrides: list[str]) -> list[str]:
    return [f"--config-name={job}", f"--config-dir={RECIPES_DIR}", *overrides]


def _is_group(key: str) -> bool:
    key = key.lstrip("+~").split("@", 1)[0]
    return any((root / key).is_dir() for root in (CONF_DIR, RECIPES_DIR))


def _plain_key(override: str) -> str | None:
    """The dotted key of a plain ``key=value`` override; None for group choices, +/~ and flags."""
    if override.startswith(("-", "+", "~")) or "=" not in override:
        return None
    key = override.split("=", 1)[0]
    return None if key.startswith("hydra.") or _is_group(key) else key


def _compose(job: str, overrides: list[str], *, with_hydra: bool = False) -> Any:
    """``job``'s config as the run composes it (Hydra initialised by the caller). A composition error
    exits: for a mistyped key naming the closest valid keys (``_check_keys`` on the config before the
    plain overrides, composed only then: a compose is a few tenths of a second), else Hydra's own
    message (a mistyped group option names the choices)."""
    from hydra import compose
    from hydra.errors import HydraException

    def composed(these: list[str]) -> Any:
        searchpath = f"hydra.searchpath=[file://{RECIPES_DIR}]"
        return compose(job, overrides=[searchpath, *these], return_hydra_config=with_hydra)

    try:
        return composed(overrides)
    except HydraException as err:
        try:
            before = composed([o for o in overrides if _is_group_override(o)])
        except HydraException:
            before = None
        if before is not None:
            _check_keys(job, before, overrides)
        raise SystemExit(f"flashdrive_train {job}: {err}") from None


def _check_keys(job: str, cfg: Any, overrides: list[str]) -> None:
    """Fail on a mistyped key, naming the closest valid keys (Hydra names group options itself)."""
    from omegaconf import OmegaConf

    for override in overrides:
        key = _plain_key(override)
        if key is None:
            continue
        parent, _, leaf = key.rpartition(".")
        node = OmegaConf.select(cfg, parent, throw_on_missing=False) if parent else cfg
        if OmegaConf.is_dict(node) and leaf in node.keys():  # keys(): `in` is False for a "???" value
            continue
        if node is None or not OmegaConf.is_dict(node):  # the parent itself is wrong: list the top
            node, parent, leaf = cfg, "", key.split(".", 1)[0]
        valid = sorted(str(k) for k in node.keys() if parent or k != "hydra")
        where = f"'{parent}'" if parent else "the top level"
        close = difflib.get_close_matches(leaf, valid, n=3)
        hint = (
            f" Did you mean {', '.join(repr(f'{parent}.{c}' if parent else c) for c in close)}?"
            if close
            else ""
        )
        raise SystemExit(
            f"flashdrive_train {job}: unknown config key '{key}'.{hint}\n"
            f"Valid keys at {where}: {', '.join(valid)}\n"
            f"(prefix with '+' to add a new key)"
        )


def _check_config(job: str, cfg: Any, label: str = "") -> None:
    """The composed config against the job's schema (``flashdrive_train.schema``)."""
    from .schema import ConfigError, validate

    try:
        validate(cfg, job)
    except ConfigError as err:
        raise SystemExit(f"flashdrive_train {job}{label}: {err}") from None


def _trainer_keywords(overrides: list[str]) -> list[str]:
    """``trainer.K=v`` for any Lightning Trainer keyword K (``choices.TRAINER_KEYWORDS``) becomes
    ``++trainer.K=v`` where ``conf/trainer/default.yaml`` does not set K, so every Trainer argument
    takes a plain override, as Lightning's own CLI allows; other keys still fail as mistyped."""
    from omegaconf import OmegaConf

    from .choices import TRAINER_KEYWORDS

    listed = set(OmegaConf.load(CONF_DIR / "trainer" / "default.yaml").keys())
    keywords = set(TRAINER_KEYWORDS) - listed
    out = []
    for override in overrides:
        key = _plain_key(override)
        if key and key.startswith("trainer.") and key.removeprefix("trainer.") in keywords:
            override = "++" + override
        out.append(override)
    return out


def _is_group_override(override: str) -> bool:
    return "=" in override and _is_group(override.split("=", 1)[0])


BASIC_SWEEPER = "hydra._internal.core_plugins.basic_sweeper.BasicSweeper"


def _sweep_runs(cfg: Any, overrides: list[str]) -> list[list[str]] | None:
    """Every job's overrides of a multirun under Hydra's basic sweeper, as it expands them (the
    config's ``hydra.sweeper.params`` first, then the command line); None for another sweeper
    (Optuna draws its values as it goes: each job is then checked by its own ``run``)."""
    from hydra._internal.core_plugins.basic_sweeper import BasicSweeper
    from hydra.core.override_parser.overrides_parser import OverridesParser

    if cfg.hydra.sweeper.get("_target_") != BASIC_SWEEPER:
        return None
    params = [f"{k}={v}" for k, v in (cfg.hydra.sweeper.get("params") or {}).items()]
    parsed = OverridesParser.create().parse_overrides([*params, *overrides])
    return BasicSweeper.split_arguments(parsed, None)[0]


def check_overrides(job: str, overrides: list[str], multirun: bool = False) -> None:
    """Fail before any work (a second, not a prepare) on a mistyped key, naming the closest valid
    keys, or on a config that does not fit the job's schema (``flashdrive_train.schema``: types,
    ranges, choices), naming each bad key, its value and what was expected. A multirun (``-m`` or a
    sweep recipe's ``hydra.mode: MULTIRUN``) checks every swept combination before the first job."""
    from hydra import initialize_config_dir
    from hydra.core.override_parser.overrides_parser import OverridesParser

    from .compose import register_structured_configs

    register_structured_configs()
    parsed = OverridesParser.create().parse_overrides(overrides)
    fixed = [o for o, p in zip(overrides, parsed, strict=True) if not p.is_sweep_override()]
    with initialize_config_dir(str(CONF_DIR), version_base="1.3", job_name=job):
        cfg = _compose(job, fixed, with_hydra=True)  # what every job of a multirun shares
        if not (multirun or str(cfg.hydra.get("mode")).endswith("MULTIRUN")):
            _check_config(job, cfg if fixed == overrides else _compose(job, overrides))
            return
        runs = _sweep_runs(cfg, overrides)
        if runs is None:  # another sweeper draws the swept values: each job checks its own
            _check_config(job, cfg)
            return
        for num, run in enumerate(runs):
            swept = " ".join(o for o in run if not all(o in other for other in runs))  # its own values
            _check_config(job, _compose(job, run), f" (multirun job {num}: {swept})")


ROOT_ENV = "FLASHDRIVE_ROOT"


@contextlib.contextmanager
def _launch_root() -> Any:
    """``FLASHDRIVE_ROOT`` (``paths.root_dir``) set to the launch directory when unset, for this call
    and the processes it starts (nested base builds, DDP children): an absolute root in every saved
    config, and one that a sweeper can resolve before Hydra's own config exists."""
    if os.environ.get(ROOT_ENV):
        yield
        return
    os.environ[ROOT_ENV] = os.getcwd()
    try:
        yield
    finally:
        os.environ.pop(ROOT_ENV, None)


def main(argv: list[str] | None = None) -> int:
    with _launch_root():
        return _main(argv)


def _main(argv: list[str] | None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help", "help"):
        print(job_table())
        return 0
    if argv[0].startswith("--config-name"):  # a re-launched DDP child: already rewritten
        hydra_argv = argv
    else:
        job, overrides = argv[0], _trainer_keywords(argv[1:])
        if job not in JOBS:
            close = difflib.get_close_matches(job, JOBS, n=1)
            hint = f" Did you mean '{close[0]}'?" if close else ""
            print(
                f"flashdrive_train: unknown job '{job}'.{hint} Valid jobs: {', '.join(JOBS)}", file=sys.stderr
            )
            return 2
        flags = {o for o in overrides if o.startswith("-")}
        if flags <= MULTIRUN_FLAGS:  # --cfg/--help/--info go to Hydra untouched
            check_overrides(job, [o for o in overrides if o not in flags], multirun=bool(flags))
        hydra_argv = _hydra_argv(job, overrides)

    import hydra

    from .compose import register_structured_configs

    register_structured_configs()
    sys.argv = [sys.argv[0], *hydra_argv]
    hydra.main(version_base="1.3", config_path=str(CONF_DIR), config_name=None)(_task)()
    return 0
