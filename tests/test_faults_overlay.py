"""Faults: exports applied to the wrong base. Overlays and drafters are checked against the base they
are applied to (their kind, config, tensor set, shapes, finiteness and the base fingerprint recorded
at export) and refused with a message naming both folders; eval checks every export before any row."""

import copy
import json

import pytest
import torch
from helpers.exports import write_drafter, write_metadata, write_overlay
from helpers.models import make_model
from hydra import compose, initialize_config_dir

from flashdrive_train.data.world.tokenizer import build_tiny_tokenizer
from flashdrive_train.inference.rows import RowExports
from flashdrive_train.jobs import eval as eval_job
from flashdrive_train.model import Base, checkpoint, load_vla, save_vla
from flashdrive_train.model.drafter import Drafter, drafter_config_for, load_drafter, save_drafter
from flashdrive_train.model.loading import CheckpointMismatchError, write_safetensors_dir
from flashdrive_train.model.overlay import overlay_state
from flashdrive_train.model.provenance import base_fingerprint
from flashdrive_train.paths import CONF_DIR


@pytest.fixture(scope="module")
def bases(tmp_path_factory):
    """Two untrained tiny bases of one architecture (seeds 0 and 1), a tuned action head of base A
    and a drafter for A."""
    root = tmp_path_factory.mktemp("bases")
    a, b = make_model(seed=0), make_model(seed=1)
    for name, model in (("A", a), ("B", b)):
        save_vla(model, root / name)
        build_tiny_tokenizer(model.cfg).save(str(root / name / "tokenizer.json"))
    tuned = copy.deepcopy(a)
    with torch.no_grad():
        tuned.action_out_proj.weight.add_(1.0)
    torch.manual_seed(2)
    drafter = Drafter(drafter_config_for(a.cfg, block_size=4))
    return root, a, tuned, drafter


def test_overlay_of_its_base_loads(bases, tmp_path):
    """contract: a streaming_ft export loads onto the base it was trained on (load_vla(base, overlay=))."""
    root, _, tuned, _ = bases
    ft = write_overlay(tuned, root / "A", tmp_path / "ft")
    merged = load_vla(root / "A", overlay=ft)
    for k, v in overlay_state(tuned).items():
        assert torch.equal(merged.state_dict()[k], v), k


def test_overlay_with_one_tensor_is_refused(bases, tmp_path):
    """contract: an overlay must hold exactly the action head's tensors (expert, action_in_proj,
    action_out_proj; derived from the model); a partial one is refused naming both folders."""
    root, _, tuned, _ = bases
    ft = tmp_path / "ft"
    write_overlay(tuned, root / "A", ft)
    write_safetensors_dir({"action_out_proj.weight": tuned.action_out_proj.weight}, ft)
    with pytest.raises(CheckpointMismatchError, match=r"(?s)ft: not the action-head overlay.*A\n.*missing"):
        load_vla(root / "A", overlay=ft)


def test_overlay_with_a_wrong_shape_or_config_is_refused(bases, tmp_path):
    """contract: an overlay's config.json must have its base's architecture fields, and every tensor
    its base's shape."""
    root, _, tuned, _ = bases
    ft = write_overlay(tuned, root / "A", tmp_path / "ft")
    d = json.loads((ft / "config.json").read_text())
    d["expert_cfg"]["num_hidden_layers"] = 7
    (ft / "config.json").write_text(json.dumps(d))
    with pytest.raises(
        CheckpointMismatchError,
        match=r"(?s)config.json is not of base=.*A's.*num_hidden_layers: overlay 7, base absent",
    ):
        load_vla(root / "A", overlay=ft)
    ft2 = write_overlay(tuned, root / "A", tmp_path / "ft2")
    state = overlay_state(tuned)
    state["action_out_proj.weight"] = torch.zeros(3, 5)
    write_safetensors_dir(state, ft2)
    with pytest.raises(CheckpointMismatchError, match=r"wrong shape \(1\): action_out_proj.weight"):
        load_vla(root / "A", overlay=ft2)


def test_overlay_trained_on_another_base_is_refused(bases, tmp_path, monkeypatch):
    """contract: an export records the fingerprint of the base it was trained on; applied to another
    base (same architecture, other weights) it is refused naming both folders and both fingerprints,
    before any weight of the base is read."""
    root, _, tuned, _ = bases
    ft = write_overlay(tuned, root / "A", tmp_path / "ft")
    assert base_fingerprint(root / "A") != base_fingerprint(root / "B")

    def no_read(*args, **kwargs):
        raise AssertionError("the base's weights were read before the overlay was checked")

    monkeypatch.setattr(checkpoint, "load_into_meta", no_read)
    with pytest.raises(CheckpointMismatchError, match=r"ft was trained on another base.*base=.*B has fdfp1:"):
        load_vla(root / "B", overlay=ft)


def test_non_finite_overlay_is_refused(bases, tmp_path):
    """contract: an overlay holding NaN or inf is refused, naming the tensors."""
    root, _, tuned, _ = bases
    ft = write_overlay(tuned, root / "A", tmp_path / "ft")
    write_safetensors_dir({k: torch.full_like(v, float("nan")) for k, v in overlay_state(tuned).items()}, ft)
    with pytest.raises(CheckpointMismatchError, match=r"ft \(for base=.*A\): \d+ tensors hold NaN or inf"):
        load_vla(root / "A", overlay=ft)


def test_overlay_without_metadata_is_refused_until_vouched_for(bases, tmp_path):
    """contract: an overlay without metadata.json (nothing says which base it belongs to) is refused;
    the message says how to vouch for it, and then it loads."""
    root, _, tuned, _ = bases
    ft = write_overlay(tuned, root / "A", tmp_path / "ft")
    (ft / "metadata.json").unlink()
    with pytest.raises(CheckpointMismatchError, match="has no metadata.json") as err:
        load_vla(root / "A", overlay=ft)
    assert base_fingerprint(root / "A") in str(err.value)
    write_metadata(ft, "streaming_ft", root / "A")  # what the message asks for
    load_vla(root / "A", overlay=ft)
    (ft / "metadata.json").write_text(json.dumps({"job": "streaming_ft"}))  # written before fingerprints
    with pytest.raises(CheckpointMismatchError, match="records no base_fingerprint"):
        load_vla(root / "A", overlay=ft)


def test_drafter_on_the_wrong_target_is_refused(bases, tmp_path):
    """contract: a drafter export records its target's fingerprint and is refused on another target
    (naming both folders), or when it holds NaN/inf; its config.json stays the DFlash one."""
    root, _, _, drafter = bases
    dft = write_drafter(drafter, root / "A", tmp_path / "dft")
    assert "base_fingerprint" not in (dft / "config.json").read_text()  # DFlash's file stays DFlash's
    assert Base.resolve(root / "A").check_drafter(dft).cfg == drafter.cfg
    with pytest.raises(CheckpointMismatchError, match=r"drafter=.*dft was trained on another base.*B has"):
        Base.resolve(root / "B").check_drafter(dft)
    bad = copy.deepcopy(drafter)
    with torch.no_grad():
        bad.fc.weight.fill_(float("inf"))
    save_drafter(bad, dft)
    with pytest.raises(CheckpointMismatchError, match=r"dft: 1 tensors hold NaN or inf, e.g. fc.weight"):
        load_drafter(dft)


def test_drafter_export_as_base_says_what_to_pass(bases, tmp_path):
    """contract: base=<a drafter export> is refused as a drafter export, saying to pass base=<its
    target> drafter=<it>."""
    root, _, _, drafter = bases
    dft = write_drafter(drafter, root / "A", tmp_path / "dft")
    want = rf"base={dft} is a drafter export .*: pass base={root / 'A'} drafter={dft}"
    with pytest.raises(CheckpointMismatchError, match=want):
        Base.resolve(dft)
    with pytest.raises(CheckpointMismatchError, match=want):
        load_vla(dft)


def test_overlay_as_base_says_what_to_pass(bases, tmp_path):
    """contract: base=<a streaming_ft export> is refused as an overlay before its tokenizer or
    backbone is looked for, saying to pass base=<its base> streaming_ft=<it>."""
    root, _, tuned, _ = bases
    ft = write_overlay(tuned, root / "A", tmp_path / "ft")
    want = rf"base={ft} is a streaming_ft export.*: pass base={root / 'A'} streaming_ft={ft}"
    with pytest.raises(CheckpointMismatchError, match=want):
        Base.resolve(ft)
    (ft / "metadata.json").unlink()  # a partial checkpoint of no known job: still not a base
    with pytest.raises(
        CheckpointMismatchError, match=r"holds only \['action_in_proj', .* pass base=<its base>"
    ):
        load_vla(ft)


def test_eval_refuses_swapped_exports_before_any_row(bases, tmp_path, monkeypatch):
    """contract: eval checks every export it will use (kind, fit, base fingerprint, finiteness) before
    data is prepared or any row runs; a swapped one says which argument it belongs to."""
    root, _, tuned, drafter = bases
    ft = write_overlay(tuned, root / "A", tmp_path / "ft")
    dft = write_drafter(drafter, root / "A", tmp_path / "dft")
    base = Base.resolve(root / "A").check()
    RowExports.check(base, ft, dft)  # the right ones pass
    with pytest.raises(
        CheckpointMismatchError, match=rf"streaming_ft={dft} is a `drafter` export.*drafter={dft}"
    ):
        RowExports.check(base, dft, None)
    with pytest.raises(
        CheckpointMismatchError, match=rf"drafter={ft} is a `streaming_ft`.*streaming_ft={ft}"
    ):
        RowExports.check(base, None, ft)
    (dft / "metadata.json").unlink()  # a DFlash config.json alone says what it is
    with pytest.raises(CheckpointMismatchError, match=r"is a `drafter` export \(its config.json is a DFlash"):
        RowExports.check(base, dft, None)

    def no_work(*args, **kwargs):
        raise AssertionError("eval prepared data or ran a row before checking its exports")

    monkeypatch.setattr(eval_job, "ensure_prepared", no_work)
    monkeypatch.setattr(eval_job.Engine, "load", no_work)
    with initialize_config_dir(str(CONF_DIR), version_base="1.3"):
        cfg = compose(
            "eval",
            overrides=[
                f"paths.root_dir={tmp_path}",
                f"paths.output_dir={tmp_path}/run",
                f"paths.cache_dir={tmp_path}/cache",
                f"base={root / 'A'}",
                f"streaming_ft={ft}",
                f"drafter={ft}",
            ],
        )
    with pytest.raises(CheckpointMismatchError, match=rf"drafter={ft} is a `streaming_ft` export"):
        eval_job.run(cfg)
