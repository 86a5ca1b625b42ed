"""The export writer: complete folders only, swapped in atomically; a failed write keeps the last one."""

import json

import pytest
from omegaconf import OmegaConf

from flashdrive_train.export import read_metadata, write_export
from flashdrive_train.jobs.training import resolve_precision


def write_files(content: str):
    def write(d):
        (d / "model.safetensors").write_text(content)
        (d / "config.json").write_text(json.dumps({"content": content}))

    return write


def test_export_swaps_atomically_and_survives_a_failed_write(tmp_path):
    cfg = OmegaConf.create({"a": 1, "b": "${a}"})
    link = write_export(tmp_path, write_files("one"), train_config=cfg, metadata={"job": "x", "step": 5})
    assert link.is_symlink() and (link / "model.safetensors").read_text() == "one"
    assert OmegaConf.load(link / "train_config.yaml") == {"a": 1, "b": 1}  # resolved
    meta = read_metadata(link)
    assert meta["job"] == "x" and meta["step"] == 5 and "git_revision" in meta

    def crash(d):
        (d / "model.safetensors").write_text("half")
        raise KeyboardInterrupt  # a job stopped mid-export

    with pytest.raises(KeyboardInterrupt):
        write_export(tmp_path, crash, train_config=cfg, metadata={"job": "x", "step": 9})
    assert (tmp_path / "export" / "model.safetensors").read_text() == "one"
    assert not [p for p in (tmp_path / "exports").iterdir() if p.name.startswith(".tmp")]
    write_export(tmp_path, write_files("two"), train_config=cfg, metadata={"job": "x", "step": 9})
    assert (tmp_path / "export" / "model.safetensors").read_text() == "two"
    assert (tmp_path / "exports" / "step-0000005" / "model.safetensors").read_text() == "one"


def test_metadata_missing_is_named(tmp_path):
    with pytest.raises(FileNotFoundError, match="metadata.json"):
        read_metadata(tmp_path)


def test_precision_auto_is_fp32_on_cpu():
    assert resolve_precision({"precision": "auto", "accelerator": "cpu"}) == "32-true"
    assert resolve_precision({"precision": "bf16-mixed"}) == "bf16-mixed"


def test_sigkill_mid_export_leaves_the_previous_export_loadable(tmp_path):
    """A real model export, then a second writer SIGKILLed halfway through its safetensors: the link
    still shows the first export, it loads, and the next export sweeps the dead writer's folder."""
    import os
    import signal
    import subprocess
    import sys
    import time

    import torch
    from helpers.models import make_model

    from flashdrive_train.model import load_vla
    from flashdrive_train.model.loading import write_safetensors_dir

    model = make_model(layers=1)
    from flashdrive_train.model.alpamayo_config import alpamayo_config

    def write(d):
        write_safetensors_dir(model.state_dict(), d)
        (d / "config.json").write_text(json.dumps(alpamayo_config(model.cfg, torch.float32)))

    write_export(tmp_path, write, train_config={}, metadata={"step": 1})
    started = tmp_path / "started"
    child = subprocess.Popen(
        [
            sys.executable,
            "-c",
            f"""
import time, pathlib
from flashdrive_train.export import write_export
def write(d):
    (d / "model.safetensors").write_bytes(b"half a tensor")
    pathlib.Path({str(started)!r}).touch()
    time.sleep(60)
write_export({str(tmp_path)!r}, write, train_config={{}}, metadata={{"step": 2}})
""",
        ]
    )
    for _ in range(600):
        if started.exists():
            break
        time.sleep(0.1)
    assert started.exists()
    os.kill(child.pid, signal.SIGKILL)
    child.wait()
    assert [p.name.startswith(".tmp-") for p in (tmp_path / "exports").iterdir()].count(
        True
    ) == 1  # the corpse
    reloaded = load_vla(tmp_path / "export")
    assert read_metadata(tmp_path / "export")["step"] == 1
    for k, v in model.state_dict().items():
        assert torch.equal(reloaded.state_dict()[k], v), k
    write_export(tmp_path, write_files("three"), train_config={}, metadata={"step": 3})
    assert not [p for p in (tmp_path / "exports").iterdir() if p.name.startswith(".tmp-")]


def test_a_second_export_at_the_same_step_never_removes_the_shown_one(tmp_path):
    write_export(tmp_path, write_files("one"), train_config={}, metadata={"step": 4})
    shown = (tmp_path / "export").resolve()
    write_export(tmp_path, write_files("again"), train_config={}, metadata={"step": 4})
    assert (tmp_path / "export" / "model.safetensors").read_text() == "again"
    assert (shown / "model.safetensors").read_text() == "one"  # the old folder was not deleted under the link
