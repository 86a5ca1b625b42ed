"""A base is resolved once (``model.base.Base``) and every loader and checker takes that object: its
config.json is read once, its headers and fingerprint once however many exports are checked and
rows loaded, and the engine loads exports checked against it without checking them again."""

import copy

import pytest
import torch
from helpers.exports import write_drafter, write_overlay
from helpers.models import make_model

from flashdrive_train.data.world.tokenizer import build_tiny_tokenizer
from flashdrive_train.inference.engine import EngineConfig, Switches
from flashdrive_train.inference.rows import RowExports, row_engine
from flashdrive_train.model import Base, base, save_vla
from flashdrive_train.model.drafter import Drafter, DrafterExport, drafter_config_for
from flashdrive_train.model.overlay import Overlay


@pytest.fixture(scope="module")
def folders(tmp_path_factory):
    """A tiny base with its tokenizer, a tuned action head of it and a drafter for it."""
    root = tmp_path_factory.mktemp("resolved")
    model = make_model()
    save_vla(model, root / "base")
    build_tiny_tokenizer(model.cfg).save(str(root / "base" / "tokenizer.json"))
    tuned = copy.deepcopy(model)
    with torch.no_grad():
        tuned.action_out_proj.weight.add_(1.0)
    write_overlay(tuned, root / "base", root / "ft")
    torch.manual_seed(1)
    write_drafter(Drafter(drafter_config_for(model.cfg, block_size=4)), root / "base", root / "dft")
    return root, tuned


def _count(monkeypatch, module, name: str) -> list:
    calls, real = [], getattr(module, name)
    monkeypatch.setattr(module, name, lambda *a, **k: calls.append(a) or real(*a, **k))
    return calls


def test_a_base_is_read_once_and_checked_once(folders, monkeypatch):
    root, _ = folders
    configs = _count(monkeypatch, base, "read_config_json")
    headers = _count(monkeypatch, base, "stored_tensors")
    fingerprints = _count(monkeypatch, base, "base_fingerprint")
    resolved = Base.resolve(root / "base")
    assert len(configs) == 1 and not resolved.checked
    assert resolved.check() is resolved and resolved.checked
    resolved.check()
    resolved.check_overlay(root / "ft")
    resolved.check_drafter(root / "dft")
    resolved.load()
    resolved.load()
    assert (len(configs), len(headers), len(fingerprints)) == (1, 1, 1)


def test_rows_load_exports_checked_once(folders, monkeypatch):
    """Every row's engine takes the exports checked before the first row: no row checks them again."""
    root, tuned = folders
    resolved = Base.resolve(root / "base").check()
    exports = RowExports.check(resolved, root / "ft", root / "dft")
    assert exports.streaming_ft.arg == "streaming_ft" and exports.drafter.arg == "drafter"

    def again(*a, **k):
        raise AssertionError("an export was checked again when a row's engine loaded")

    monkeypatch.setattr(Overlay, "check", again)
    monkeypatch.setattr(DrafterExport, "check", again)
    headers = _count(monkeypatch, base, "stored_tensors")
    ecfg = EngineConfig(max_new_tokens=4)
    for switches in (Switches(), Switches(streaming=True, speculative=True)):
        engine = row_engine(resolved, switches, ecfg, exports, device="cpu", dtype=torch.float32)
        assert (engine.drafter is not None) == switches.speculative
        overlaid = torch.equal(engine.model.action_out_proj.weight, tuned.action_out_proj.weight)
        assert overlaid == switches.streaming
    assert not headers


def test_an_overlay_checked_against_another_base_is_refused_at_load(folders, tmp_path):
    root, _ = folders
    overlay = Base.resolve(root / "base").check_overlay(root / "ft")
    other = save_vla(make_model(seed=3), tmp_path / "other")
    with pytest.raises(ValueError, match=rf"overlay={root / 'ft'} was checked against base={root / 'base'}"):
        Base.resolve(other).load(overlay=overlay)
