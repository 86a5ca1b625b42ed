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
