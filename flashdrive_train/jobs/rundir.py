"""One folder per run, and a run that survives being stopped.

- ``claim_run_dir``: a job never writes into a folder that holds another run. It refuses, naming the
  folder and what is there, unless that folder holds an unfinished run of the same job with the same
  settings: then it is this run, restarted (a SLURM requeue, a rerun after preemption), and the job
  resumes from its newest whole checkpoint (``ckpt_path`` set automatically), at the same step and
  data position. A resume whose run-defining settings (``RUN_KEYS``) differ from the checkpoint's run
  is refused, naming each, unless ``resume_allow_changes`` lists them.
- ``handle_preemption``: SIGTERM, SIGINT (Ctrl-C) and SIGUSR1 (SLURM's warning before the time limit,
  ``--signal=SIGUSR1@90``) end the job with ``128 + signal`` and one line saying what to rerun. During
  ``fit`` the stop waits for the step to end, as Lightning's own SIGTERM handling does, and the
  checkpoint callback saves that step (``callbacks.CheckpointOnSigterm``); under SLURM a SIGUSR1 also
  requeues the job (``scontrol requeue``), whose next start finds its run dir and resumes.
"""

from __future__ import annotations

import contextlib
import logging
import os
import re
import shlex
import signal
import subprocess
import threading
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any

import yaml
from hydra.experimental.callback import Callback
from lightning.pytorch.utilities import rank_zero_only
from omegaconf import DictConfig, OmegaConf, open_dict

from ..ckpt_check import NOT_RESUMED, check_whole, checkpoint_problem, resumable
from ..files import CorruptFileError
from ..report import RESULT

log = logging.getLogger(__name__)

CONFIG = "config.yaml"  # the resolved config every job writes into its run dir first (common.start)
CHECKPOINTS = "checkpoints"
# what a run leaves in its folder; anything else (Hydra's .hydra/ and log, a build lock) is not a run
RUN_MARKERS = (CONFIG, RESULT, CHECKPOINTS, "export", "exports")

# The settings that make a resume exact: the data and its order, the model, the seed, the batch and
# the world it is split over. Anything else (learning rate, max_steps, checkpoint cadence, logging)
# may change on a resume.
RUN_KEYS = (
    "data",
    "model",
    "seed",
    "trainer.devices",
    "trainer.num_nodes",
    "trainer.accumulate_grad_batches",
    "streaming_ft.rollout",  # the rollout lengths the samples are drawn with
    "block",  # the drafter's block size
)
# where the data lies and how it is read, not what it is
NOT_RUN_DEFINING = (
    "data.root",
    "data.prepared_dir",
    "data.prepared_root",
    "data.num_workers",
    "data.prepare_workers",
    "data.record_samples",
)
ALLOW_CHANGES = "resume_allow_changes"

PREEMPT_SIGNALS = (signal.SIGTERM, signal.SIGINT, signal.SIGUSR1)
# set on the trainer: the signal that stopped its fit, and the checkpoint saved for it
PREEMPT_SIGNAL, PREEMPT_CHECKPOINT = "_flashdrive_preempt_signal", "_flashdrive_preempt_checkpoint"


class RunDirError(RuntimeError):
    """A run dir that holds another run, or a resume whose settings differ from the checkpoint's."""


# ---------------------------------------------------------------------------------------------
# paths in overrides


def override_value(value: Any) -> str:
    """``value`` as a Hydra override value that reads back exactly, whatever it holds (spaces, commas,
    parentheses, quotes, non-ASCII letters, ``${``): as written when it is plain (letters, digits and
    ``./+@%:-_``), else a quoted string with the quotes, the backslashes before a quote or the end,
    and interpolation starts escaped."""
    if re.fullmatch(r"[\w./+@%:-]+", str(value), flags=re.ASCII):  # reads back as written
        return str(value)
    text = re.sub(r"(\\+)(?='|$)", lambda m: m.group(1) * 2, str(value))
    return "'" + text.replace("'", "\\'").replace("${", "\\${") + "'"


def literal(value: Any) -> str:
    """``value`` as a string to assign into an OmegaConf config that stays as written (a path holding
    ``${`` would otherwise be read as an interpolation)."""
    return str(value).replace("${", "\\${")


def build_object(node: Any, **kwargs: Any) -> Any:
    """``node``'s ``_target_`` called with its other keys, resolved once (and ``kwargs``): Hydra's
    ``instantiate`` resolves a config again after resolving it, which reads a path holding ``${`` as an
    interpolation. For the flat callback and logger entries of ``conf/``."""
    from hydra.utils import get_object
    from omegaconf import OmegaConf

    spec = OmegaConf.to_container(node, resolve=True)
    nested = [k for k, v in spec.items() if isinstance(v, dict) and "_target_" in v]
    if nested:
        raise ValueError(f"{spec['_target_']}: nested _target_ entries {nested} are not built here")
    target = get_object(spec.pop("_target_"))
    return target(**{**spec, **kwargs})  # kwargs over the entry's own, as instantiate merges them


def override(key: str, value: Any) -> str:
    """``key=<value>`` for a Hydra command line or ``compose``, quoted by ``override_value``."""
    return f"{key}={override_value(value)}"


# ---------------------------------------------------------------------------------------------
# the run dir


def _present(out: Path) -> list[str]:
    found = [m for m in RUN_MARKERS if (out / m).exists() or (out / m).is_symlink()]
    ckpts = sorted(p.name for p in (out / CHECKPOINTS).glob("*.ckpt")) if (out / CHECKPOINTS).is_dir() else []
    if ckpts:
        found[found.index(CHECKPOINTS)] = f"{CHECKPOINTS}/{{{', '.join(ckpts)}}}"
    return found


def _read_config(path: Path) -> dict[str, Any]:
    try:
        value = yaml.safe_load(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, yaml.YAMLError) as err:
        raise CorruptFileError(f"{path}: not a readable run config ({err})") from None
    if not isinstance(value, dict):
        raise CorruptFileError(f"{path}: holds no run config (a YAML mapping expected)")
    return value


def _select(tree: Mapping[str, Any], dotted: str) -> Any:
    node: Any = tree
    for part in dotted.split("."):
        if not isinstance(node, Mapping) or part not in node:
            return None
        node = node[part]
    return node


def _flatten(prefix: str, node: Any, into: dict[str, Any]) -> None:
    if isinstance(node, Mapping):
        for k, v in node.items():
            _flatten(f"{prefix}.{k}", v, into)
    else:
        into[prefix] = node


def run_settings(cfg: DictConfig | Mapping[str, Any]) -> dict[str, Any]:
    """The run-defining settings (``RUN_KEYS`` less ``NOT_RUN_DEFINING``) of a config, flat."""
    tree: Mapping[str, Any]
    if OmegaConf.is_config(cfg):
        tree = {}
        for key in RUN_KEYS:
            node = OmegaConf.select(cfg, key, default=None, throw_on_missing=False)
            tree = {
                **tree,
                key: OmegaConf.to_container(node, resolve=True) if OmegaConf.is_config(node) else node,
            }
        picked = tree
    else:
        picked = {key: _select(cfg, key) for key in RUN_KEYS}
    flat: dict[str, Any] = {}
    for key, value in picked.items():
        _flatten(key, value, flat)
    return {k: v for k, v in flat.items() if not k.startswith(NOT_RUN_DEFINING)}


def changed_settings(before: Mapping[str, Any], now: Mapping[str, Any], allowed: list[str]) -> list[str]:
    """``key: before -> now`` for each run-defining setting that differs, but those ``allowed`` names
    (a key or a section: ``data`` allows every ``data.*``)."""

    def ok(key: str) -> bool:
        return any(key == a or key.startswith(a + ".") for a in allowed)

    keys = sorted(set(before) | set(now))
    return [
        f"{k}: {before.get(k)!r} -> {now.get(k)!r}" for k in keys if before.get(k) != now.get(k) and not ok(k)
    ]


def check_same_settings(cfg: DictConfig, ckpt: Path, source: Path) -> None:
    """Refuse resuming ``ckpt`` with run-defining settings other than those of its run (``source``,
    that run's config.yaml), naming each, unless ``resume_allow_changes`` lists them."""
    allowed = [str(a) for a in (cfg.get(ALLOW_CHANGES) or [])]
    diff = changed_settings(run_settings(_read_config(source)), run_settings(cfg), allowed)
    if diff:
        raise RunDirError(
            f"{cfg.job}: resuming {ckpt} would not be an exact resume: these settings differ from its "
            f"run's ({source}): {'; '.join(diff)}. Run with that run's settings, or continue anyway "
            f"(not an exact resume) with {ALLOW_CHANGES}=[{','.join(d.split(':')[0] for d in diff)}]"
        )


def _source_config(ckpt: Path) -> Path | None:
    """The config.yaml of the run a checkpoint was saved in (``<run dir>/checkpoints/<name>.ckpt``)."""
    if ckpt.parent.name != CHECKPOINTS:
        return None
    path = ckpt.parent.parent / CONFIG
    return path if path.is_file() else None


def claim_run_dir(cfg: DictConfig, probe: bool = False) -> Path | None:
    """Make ``cfg.paths.output_dir`` this run's own, before anything is written into it; returns the
    checkpoint the run resumes from (None: a fresh start). A folder holding a finished run, another
    job's, or one from another checkpoint is refused, naming what is there. A folder holding an
    unfinished run of this job resumes it: ``cfg.ckpt_path`` is set to its newest whole checkpoint
    (unless given; one given must then lie in that folder), and the CSV metrics of the earlier start
    are kept as ``csv/metrics.<n>.csv`` (Lightning's CSV logger deletes ``metrics.csv`` when it
    starts). Every rank decides alike (each reads the same folder); rank 0 alone refuses and writes.
    ``probe``: decide and refuse, but neither set, log nor write (``ClaimRunDirFirst``)."""
    out = Path(cfg.paths.output_dir)
    given = Path(cfg.ckpt_path) if cfg.get("ckpt_path") else None
    found = _present(out) if out.is_dir() else []
    if rank_zero_only.rank != 0:  # rank 0 has claimed the folder and may be writing its config
        if given is None and found and not (out / RESULT).exists():
            newest = resumable(out / CHECKPOINTS)[:1]
            if newest and not probe:
                _set_ckpt_path(cfg, newest[0])
            return newest[0] if newest else None
        return given
    if given is not None:
        check_whole(given)
    if not found:
        if given is not None and (source := _source_config(given)) is not None:
            check_same_settings(cfg, given, source)
        return given
    config = out / CONFIG
    what = f"{out} holds {', '.join(found)}"
    before = _read_config(config).get("job") if config.is_file() else None
    elsewhere = "pick another hydra.run.dir (or paths.output_dir)"
    if (out / RESULT).exists():
        raise RunDirError(f"{cfg.job}: {what}: a finished {before or 'unknown'} run; {elsewhere}")
    if before != cfg.job:
        raise RunDirError(
            f"{cfg.job}: {what}: a run of {before or 'an unknown job (no config.yaml)'}, not of "
            f"{cfg.job}; {elsewhere}"
        )
    if given is not None and given.resolve().parent != (out / CHECKPOINTS).resolve():
        raise RunDirError(
            f"{cfg.job}: {what}: an unfinished {cfg.job} run, and ckpt_path={given} is not one of its "
            f"checkpoints (resuming it here would overwrite this run's): {elsewhere}, or drop ckpt_path "
            "to resume this run"
        )
    auto = given is None
    if auto:
        newest = resumable(out / CHECKPOINTS)
        good = out / CHECKPOINTS / NOT_RESUMED[0]
        if good.is_file() and (not newest or good.stat().st_mtime_ns > newest[0].stat().st_mtime_ns):
            raise RunDirError(
                f"{cfg.job}: {what}: this run stopped on a non-finite loss; resume it deliberately from "
                f"its last good state, ckpt_path={good} (e.g. at a lower learning rate), or {elsewhere}"
            )
        given = newest[0] if newest else None
    if given is not None or found != [CONFIG]:
        check_same_settings(cfg, given or out, config)
    if probe:
        return given
    if given is None:
        log.warning(
            "%s: %s holds an unfinished %s run with no checkpoint; starting it again", cfg.job, out, cfg.job
        )
    elif auto:
        for damaged in sorted(set((out / CHECKPOINTS).glob("*.ckpt")) - set(newest) - {good}):
            log.warning("%s: skipping %s: %s", cfg.job, damaged, checkpoint_problem(damaged))
        _set_ckpt_path(cfg, given)
        log.warning("%s: %s holds this run, unfinished: resuming from %s", cfg.job, out, given)
    _keep_metrics(out)
    return given


def _set_ckpt_path(cfg: DictConfig, ckpt: Path) -> None:
    with open_dict(cfg):
        cfg.ckpt_path = literal(ckpt)


def _keep_metrics(out: Path) -> None:
    metrics = out / "csv" / "metrics.csv"
    if metrics.is_file():
        n = 1 + len(list(metrics.parent.glob("metrics.*.csv")))
        metrics.rename(metrics.with_name(f"metrics.{n}.csv"))


# ---------------------------------------------------------------------------------------------
# preemption


class Preempted(SystemExit):
    """The job was stopped by a signal: exit status ``128 + signum``; ``line`` says what to rerun."""

    def __init__(self, signum: int, line: str) -> None:
        super().__init__(128 + signum)
        self.signum, self.line = signum, line


_nested = 0  # nested builds running in this process (base._cached_build): the outermost job speaks
_fitting: list[Any] = []  # the Lightning trainer now fitting, if any: it stops at the step's end


@contextlib.contextmanager
def nested_build() -> Iterator[None]:
    global _nested
    _nested += 1
    try:
        yield
    finally:
        _nested -= 1


def signal_name(signum: int) -> str:
    return signal.Signals(signum).name


# what scripts/launch.sh adds to a job's overrides itself
LAUNCHER_KEYS = (
    "hydra.run.dir=",
    "ckpt_path=",
    "trainer.devices=",
    "trainer.num_nodes=",
    "trainer.strategy=",
)


def rerun_command(cfg: DictConfig) -> str:
    """The command that continues this run: the same job and overrides in the same run dir (under
    SLURM, the sbatch line with that run dir)."""
    from hydra.core.hydra_config import HydraConfig

    out = Path(cfg.paths.output_dir)
    if _nested or not HydraConfig.initialized():
        return f"the same {cfg.job} job with paths.output_dir={out}"
    hydra = HydraConfig.get()
    job = hydra.job.config_name
    if _slurm():
        task = [o for o in hydra.overrides.task if not o.startswith(LAUNCHER_KEYS)]
        sbatch = shlex.join(["sbatch", "scripts/slurm/train.sbatch", job, *task])
        return f"RUN_DIR={shlex.quote(str(out))} {sbatch}"  # sbatch passes the environment on
    task = [o for o in hydra.overrides.task if not o.startswith(("hydra.run.dir=", "ckpt_path="))]
    return shlex.join(["python", "-m", "flashdrive_train", job, *task, override("hydra.run.dir", out)])


def preempted(signum: int, cfg: DictConfig, what: str) -> Preempted:
    """The ``Preempted`` exit of this job, its line logged once (by the outermost job)."""
    if signum == signal.SIGUSR1 and _slurm():
        what += " (the job is requeued: it resumes by itself)"
    line = f"{cfg.job}: stopped by {signal_name(signum)} {what}; to continue, rerun {rerun_command(cfg)}"
    if _nested == 0 and rank_zero_only.rank == 0:
        log.error("%s", line)
    return Preempted(signum, line)


def _slurm() -> bool:
    from lightning.fabric.plugins.environments import SLURMEnvironment

    return SLURMEnvironment.detect()


def requeue_slurm_job() -> None:
    """``scontrol requeue`` this SLURM job (rank 0; its array task if any), as Lightning's SLURM
    environment does; the requeued job starts again in the same run dir and resumes."""
    if not _slurm() or rank_zero_only.rank != 0:
        return
    array = os.environ.get("SLURM_ARRAY_JOB_ID")
    job = f"{array}_{os.environ['SLURM_ARRAY_TASK_ID']}" if array else os.environ["SLURM_JOB_ID"]
    try:
        status = subprocess.call(["scontrol", "requeue", job])
    except OSError as err:
        log.error("SIGUSR1: requeueing SLURM job %s failed: %s", job, err)
        return
    if status == 0:
        log.warning("SIGUSR1: requeued SLURM job %s", job)
    else:
        log.error("SIGUSR1: `scontrol requeue %s` exited %d; the job is not requeued", job, status)


def where_it_stands(out: Path) -> str:
    newest = resumable(out / CHECKPOINTS)[:1]
    return f"(it resumes from {newest[0]})" if newest else "(no checkpoint yet: the rerun starts over)"


def handle_preemption(cfg: DictConfig) -> None:
    """From now on a SIGTERM, SIGINT or SIGUSR1 ends this job with ``Preempted`` (``128 + signal``)
    and one line naming what to rerun; while a trainer fits, it stops at the end of the step instead
    (``fitting``). Only the main thread can take signals; elsewhere this does nothing."""
    if threading.current_thread() is not threading.main_thread():
        return
    out = Path(cfg.paths.output_dir)
    owner = os.getpid()

    def handler(signum: int, frame: Any) -> None:
        if os.getpid() != owner:  # a forked child (a DataLoader worker): the signal's default action
            signal.signal(signum, signal.SIG_DFL)
            os.kill(os.getpid(), signum)
            return
        if _fitting:
            stop_fit(_fitting[-1], signum)
            return
        if signum == signal.SIGUSR1:
            requeue_slurm_job()
        raise preempted(signum, cfg, where_it_stands(out))

    for signum in PREEMPT_SIGNALS:
        signal.signal(signum, handler)


def stop_fit(trainer: Any, signum: int) -> None:
    """Ask ``trainer`` to stop at the end of this step, as Lightning does on a SIGTERM (its loops raise
    ``SIGTERMException`` there); a second Ctrl-C does not wait."""
    first = getattr(trainer, PREEMPT_SIGNAL, None)
    if signum == signal.SIGINT and first == signal.SIGINT:
        raise KeyboardInterrupt
    if first is None:  # SLURM's SIGTERM after a SIGUSR1 requeue: still the requeue
        setattr(trainer, PREEMPT_SIGNAL, signum)
    trainer._signal_connector.received_sigterm = True


@contextlib.contextmanager
def fitting(trainer: Any) -> Iterator[None]:
    """While ``trainer`` fits, a preemption signal stops it at the end of the step."""
    _fitting.append(trainer)
    try:
        yield
    finally:
        _fitting.remove(trainer)


class ClaimRunDirFirst(Callback):
    """A Hydra callback (``conf/hydra/default.yaml``): the run-dir check of ``claim_run_dir`` before
    Hydra writes its ``.hydra/`` and log file into the run dir, so a refused folder is left exactly as
    it was. The job's own ``claim_run_dir`` (``common.start``) then makes the same decision."""

    def on_run_start(self, config: DictConfig, **kwargs: Any) -> None:
        from hydra.core.hydra_config import HydraConfig

        if "paths" not in config:
            return
        HydraConfig.instance().set_config(config)  # what run_job does next: ${hydra:...} resolves
        probe = OmegaConf.masked_copy(config, [k for k in config if k != "hydra"])
        with open_dict(probe):
            probe.paths.output_dir = literal(Path(config.hydra.run.dir).absolute())
        try:
            claim_run_dir(probe, probe=True)
        except (RunDirError, CorruptFileError, FileNotFoundError) as err:
            raise SystemExit(f"flashdrive_train {err}") from None
