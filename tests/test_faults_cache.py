"""The cached builds under a lock, exports that record the step folder
they used and follow the umask, the documented world override, a refused empty held-out split."""

from __future__ import annotations

import json
import logging
import multiprocessing
import os
import signal
import time
from pathlib import Path

import pytest
from filelock import FileLock
from helpers.jobs import FakeTrainer
from omegaconf import OmegaConf

from flashdrive_train.export import write_export
from flashdrive_train.jobs.base import BUILD_LOCK, build_once, resolve_base, resolve_job_export

FORK = multiprocessing.get_context("fork")  # children inherit the fake build; no re-import of torch


def _wait_for(path: Path, timeout: float = 20.0, text: str | None = None) -> None:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if path.is_file() and (text is None or text in path.read_text()):
            return
        time.sleep(0.01)
    raise AssertionError(f"{path} never appeared{f' with {text!r}' if text else ''}")


def _fake_build(cache: Path, gate: Path | None = None) -> None:
    """What a job does to the cache folder, fast: a checkpoint, then (after ``gate``) its one export."""
    with (cache.parent / "builds.log").open("a") as f:
        f.write(f"{os.getpid()}\n")
    (cache / "checkpoints").mkdir(exist_ok=True)
    (cache / "checkpoints" / "last.ckpt").write_text("partial")
    (cache.parent / f"started-{os.getpid()}").touch()
    if gate is not None:
        _wait_for(gate, timeout=60)

    def model(d: Path) -> None:
        (d / "config.json").write_text("{}")

    write_export(cache, model, train_config={}, metadata={"step": 1})


def _builder(cache: Path, gate: Path | None, log_file: Path, out: Path) -> None:
    logging.basicConfig(filename=log_file, level=logging.INFO, force=True)
    got = build_once(cache, lambda: _fake_build(cache, gate), "test", "thing")
    out.write_text(str(got))


def test_concurrent_builders_of_one_cache_build_once(tmp_path):
    """contract: jobs started together over an empty cache build each cached export once; the others
    wait for the builder's lock (logged, naming the lock file) and use its export."""
    cache, gate = tmp_path / "thing-abc", tmp_path / "gate"
    procs = []
    for i in range(2):
        p = FORK.Process(target=_builder, args=(cache, gate, tmp_path / f"log{i}", tmp_path / f"out{i}"))
        p.start()
        procs.append(p)
        if i == 0:  # the second starts while the first holds the lock mid-build
            _wait_for(tmp_path / f"started-{p.pid}")
    _wait_for(tmp_path / "log1", text="waiting for it")
    gate.touch()
    for p in procs:
        p.join(30)
        assert p.exitcode == 0
    assert len((tmp_path / "builds.log").read_text().split()) == 1  # one build, not two
    assert str(cache / BUILD_LOCK) in (tmp_path / "log1").read_text()
    used = {(tmp_path / f"out{i}").read_text() for i in range(2)}
    assert used == {str(cache / "exports" / "step-0000001")}  # no step-0000001-<hash> second export
    assert sorted(p.name for p in (cache / "exports").iterdir()) == ["step-0000001"]


def _killed_builder(cache: Path) -> None:
    def hang(d: Path) -> None:  # killed mid-export: the temporary folder holds a half export
        (d / "config.json").write_text("{}")
        (cache.parent / "mid-export").touch()
        time.sleep(600)

    build_once(cache, lambda: write_export(cache, hang, train_config={}, metadata={"step": 1}), "t", "thing")


def test_a_builder_killed_mid_build_is_built_again_and_leaves_no_stuck_lock(tmp_path, caplog):
    """contract: a builder killed mid-build (SIGKILL) leaves neither a stuck lock nor anything the next
    job mistakes for a finished build: the next one builds it again."""
    cache = tmp_path / "thing-abc"
    p = FORK.Process(target=_killed_builder, args=(cache,))
    p.start()
    _wait_for(tmp_path / "mid-export")
    os.kill(p.pid, signal.SIGKILL)
    p.join(10)
    assert not (cache / "export").exists()
    lock = FileLock(cache / BUILD_LOCK)
    lock.acquire(timeout=5)  # the kernel dropped the dead holder's lock
    lock.release()
    with caplog.at_level(logging.WARNING, logger="flashdrive_train.jobs.base"):
        got = build_once(cache, lambda: _fake_build(cache), "test", "thing")
    assert "unfinished thing build" in caplog.text
    assert got == cache / "exports" / "step-0000001" and (got / "config.json").is_file()
    assert not list((cache / "exports").glob(".tmp-*"))  # the dead writer's half export is swept


def _two_exports(run: Path) -> Path:
    for step in (1, 2):
        write_export(
            run, lambda d: (d / "config.json").write_text("{}"), train_config={}, metadata={"step": step}
        )
    return run / "export"


def test_a_base_given_as_an_export_link_resolves_to_its_step_folder(tmp_path):
    """contract: metadata.json's parent_checkpoint names the step folder (exports/step-NNNNNNN) a job
    read, not the run's moving export link."""
    link = _two_exports(tmp_path / "run")
    assert link.is_symlink()
    step2 = tmp_path / "run" / "exports" / "step-0000002"
    assert resolve_base(OmegaConf.create({"base": str(link)})) == step2
    cfg = OmegaConf.create({"base": str(tmp_path / "release"), "drafter": str(link)})
    assert resolve_job_export(cfg, "drafter") == step2
    (tmp_path / "release").mkdir()
    (tmp_path / "release" / "config.json").write_text("{}")
    assert resolve_base(cfg) == tmp_path / "release"  # a plain folder: kept as given


@pytest.mark.parametrize("umask", [0o022, 0o077])
def test_export_files_follow_the_umask(tmp_path, umask):
    """contract: export files and folders get the mode ordinary ones get under the umask (not 0600)."""
    import torch
    from safetensors.torch import save_file

    old = os.umask(umask)
    try:
        link = write_export(
            tmp_path / "run",
            lambda d: save_file({"w": torch.zeros(2)}, str(d / "model.safetensors")),
            train_config={},
            metadata={"step": 1},
        )
    finally:
        os.umask(old)
    folder = link.resolve()
    assert folder.stat().st_mode & 0o777 == 0o777 & ~umask
    for name in ("model.safetensors", "metadata.json", "train_config.yaml"):
        assert (folder / name).stat().st_mode & 0o777 == 0o666 & ~umask, name
    assert json.loads((folder / "metadata.json").read_text())["step"] == 1


@pytest.mark.parametrize("job", ["sft", "streaming_ft", "drafter", "eval", "velocity"])
def test_a_held_out_split_of_nothing_is_refused_before_any_work(tmp_path, job):
    """contract: data.val_fraction=0 (no held-out clip: every held-out metric a mean over nothing) is
    refused up front by the job's schema, naming the key; nothing is written."""
    from flashdrive_train.jobs.common import start

    cfg = OmegaConf.create({"job": job, "data": {"val_fraction": 0}, "paths": {"output_dir": str(tmp_path)}})
    with pytest.raises(ValueError, match=r"data\.val_fraction=0: expected in \(0, 1\)"):
        start(cfg, print_config=False)
    assert not list(tmp_path.iterdir())


def _finish(tmp_path, metrics, **extra):
    from flashdrive_train.jobs import runner

    return runner.fit_evaluate_export(
        OmegaConf.create({"paths": {"output_dir": str(tmp_path)}}),
        FakeTrainer(),
        "module",
        {},
        job="demo",
        evaluate=lambda: metrics,
        report=lambda m, out: None,
        write_model=lambda d: (d / "config.json").write_text("{}"),
        parent=None,
        data_fingerprint="fp",
        **extra,
    )


def test_a_nan_metric_in_the_final_evaluation_is_an_error_naming_it(tmp_path):
    """contract: a NaN/inf metric of the final evaluation is an error naming it; no export and no
    result.json are written with it."""
    from flashdrive_train.report import NonFiniteMetricError

    nan = float("nan")
    metrics = {"minade_1": nan, "windows": 0, "acceptance_by_position": [0.5, float("inf")]}
    with pytest.raises(NonFiniteMetricError, match=r"demo.*minade_1=nan, acceptance_by_position\.1=inf"):
        _finish(tmp_path, metrics)
    assert not (tmp_path / "export").exists() and not (tmp_path / "result.json").exists()


def test_figures_undefined_by_design_may_stay_nan(tmp_path):
    """contract: figures a job leaves NaN on purpose (a standard error over one clip) pass; any other
    NaN does not."""
    from flashdrive_train.jobs.streaming_ft import UNDEFINED_OK
    from flashdrive_train.report import NonFiniteMetricError

    summary = {k.split(".", 1)[1]: float("nan") for k in UNDEFINED_OK}
    result = _finish(tmp_path / "a", {"minade_1": 1.0, "summary": summary}, undefined_ok=UNDEFINED_OK)
    assert (tmp_path / "a" / "result.json").is_file() and result["minade_1"] == 1.0
    with pytest.raises(NonFiniteMetricError, match="summary.other"):
        _finish(tmp_path / "b", {"summary": {**summary, "other": float("nan")}}, undefined_ok=UNDEFINED_OK)


def test_the_documented_world_override_works_and_is_checked(tmp_path):
    """contract: every synthetic-world setting is declared (its defaults from SyntheticWorldConfig) and
    takes the plain override conf/data/synthetic.yaml shows, type-checked, e.g. data.world.duration_s=10."""
    import dataclasses

    from hydra import compose, initialize_config_dir
    from hydra.errors import ConfigCompositionException

    from flashdrive_train.cli import check_overrides
    from flashdrive_train.data.sources import SyntheticSource
    from flashdrive_train.data.world import SyntheticWorldConfig
    from flashdrive_train.paths import CONF_DIR

    documented = ["data.world.duration_s=10", "data.world.driver.reaction_time_s=0.6"]
    assert all(o in (CONF_DIR / "data" / "synthetic.yaml").read_text() for o in documented)
    check_overrides("prepare", documented)  # the CLI's key check knows them
    with initialize_config_dir(str(CONF_DIR), version_base="1.3"):
        cfg = compose("prepare", overrides=documented)
        with pytest.raises(ConfigCompositionException, match="data.world.duration_s=abc"):
            compose("prepare", overrides=["data.world.duration_s=abc"])
        plain = compose("prepare")
    world = OmegaConf.to_container(cfg.data.world)
    assert world["duration_s"] == 10.0 and world["driver"]["reaction_time_s"] == 0.6
    defaults = json.loads(json.dumps(dataclasses.asdict(SyntheticWorldConfig())))
    assert OmegaConf.to_container(plain.data.world) == defaults  # one source of truth: the dataclass
    # the declared defaults shape the data exactly as the dataclass's own: same prepared fingerprint
    declared = SyntheticSource(2, 0, OmegaConf.to_container(plain.data.world)).describe()
    own = SyntheticSource(2, 0).describe()
    assert json.dumps(declared, sort_keys=True) == json.dumps(own, sort_keys=True)
    with pytest.raises(SystemExit, match="data.world.duration_s"):
        check_overrides("prepare", ["data.world.duraton_s=10"])  # a typo names the closest key


def _documented_commands() -> list[tuple[str, list[str]]]:
    """(job, overrides) of every command the configs' and recipes' comments show: the
    ``python -m flashdrive_train JOB …`` lines (``\\`` continues one) and the quoted `describe …`."""
    import re

    from flashdrive_train.paths import CONF_DIR, RECIPES_DIR

    found = []
    for path in sorted([*CONF_DIR.rglob("*.yaml"), *RECIPES_DIR.rglob("*.yaml")]):
        comments = [line.split("#", 1)[1].strip() for line in path.read_text().splitlines() if "#" in line]
        text = "\n".join(comments).replace("\\\n", " ")
        for line in re.findall(r"python -m flashdrive_train (\w.*)", text):
            found.append(line.split())
        found += [m.split() for m in re.findall(r"`(describe [^`]+)`", text)]
    return [(words[0], words[1:]) for words in found]


@pytest.mark.slow
def test_every_command_the_configs_document_passes_the_override_check():
    """contract: every command line shown in conf/ and recipes/ comments names only keys that exist."""
    import importlib.util

    from flashdrive_train.cli import check_overrides

    commands = _documented_commands()
    assert len(commands) >= 15 and any(job == "describe" for job, _ in commands)
    plugins = importlib.util.find_spec("hydra_plugins") is not None
    optuna = plugins and importlib.util.find_spec("hydra_plugins.hydra_optuna_sweeper") is not None
    for job, overrides in commands:
        if "sweep=streaming_ft_optuna" in overrides and not optuna:
            continue  # the optional `sweep` extra (hydra-optuna-sweeper) is not installed here
        # a value the reader fills in (`trainer.max_steps=...`) is not one the schema could accept
        overrides = [o for o in overrides if not o.endswith("=...")]
        check_overrides(job, overrides)  # SystemExit naming the key for a wrong one


@pytest.mark.slow
def test_two_streaming_ft_runs_over_an_empty_cache_build_one_base(tmp_path):
    """contract: two jobs started together over an empty cache pay one base build between them and
    record the step folder they trained on (two `streaming_ft debug=fdr`)."""
    import subprocess
    import sys

    cmd = [sys.executable, "-m", "flashdrive_train", "streaming_ft", "debug=fdr", "logger=none"]
    cmd.append(f"paths.cache_dir={tmp_path / 'cache'}")
    runs = [
        subprocess.Popen(
            [*cmd, f"hydra.run.dir={tmp_path / f'run{i}'}"],
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
        )
        for i in range(2)
    ]
    outs = [r.communicate(timeout=900)[0] for r in runs]
    assert [r.returncode for r in runs] == [0, 0], "\n".join(o[-3000:] for o in outs)
    (base,) = (tmp_path / "cache").glob("tiny_base-*")
    assert sorted(p.name for p in (base / "exports").iterdir()) == ["step-0000001"]
    assert not list((base / "checkpoints").glob("last-v*.ckpt"))  # nobody trained over the other
    assert sum("building it with `sft`" in o for o in outs) == 1
    assert sum("waiting for it" in o for o in outs) == 1  # the other started mid-build and waited
    for i in range(2):
        meta = json.loads((tmp_path / f"run{i}" / "export" / "metadata.json").read_text())
        assert meta["parent_checkpoint"] == str(base / "exports" / "step-0000001")


@pytest.mark.slow
def test_sft_with_no_held_out_clip_fails_before_prepare(tmp_path):
    """contract: `sft data.val_fraction=0` fails at once naming the key; no data prepared, no
    result.json, no export (rather than exit 0 with NaN in result.json)."""
    from helpers.cli import cli

    r = cli(
        "sft",
        "debug=fdr",
        "logger=none",
        "data.val_fraction=0",
        f"paths.cache_dir={tmp_path / 'cache'}",
        f"hydra.run.dir={tmp_path / 'run'}",
    )
    assert r.returncode != 0 and "data.val_fraction=0" in r.stderr
    assert not (tmp_path / "cache").exists()
    assert not (tmp_path / "run" / "result.json").exists() and not (tmp_path / "run" / "export").exists()
