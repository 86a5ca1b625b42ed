"""The fixed evaluation set (``eval_data``, ``data.evalset``, ``jobs.training.eval_set``): apart from
the training clips, prepared once and reused, what the jobs' held-out reports score; ``held_out``
keeps the held-out split of ``data``."""

import math
from pathlib import Path

import pytest
from helpers.jobs import compose_job
from hydra import compose, initialize_config_dir

from flashdrive_train.data import prepare as prepare_module
from flashdrive_train.data.evalset import check_eval_data
from flashdrive_train.inference.scoring import add_paired_differences
from flashdrive_train.jobs.common import vla_config
from flashdrive_train.jobs.training import build_datamodule, ensure_prepared, eval_set
from flashdrive_train.paths import CONF_DIR
from flashdrive_train.schema import ConfigError, validate


def small(tmp_path, *overrides):
    """A small sft config: 3 training clips (seeds 0-2), an eval set of 2 (seeds 1000000-1000001) in
    the session's shared folder (``helpers.jobs.shared_eval_sets``), as every small job run has."""
    cfg = compose_job("sft", tmp_path, "data.prepare_workers=0", *overrides)
    return cfg, vla_config(cfg)


def test_an_eval_set_overlapping_the_training_seeds_is_refused_naming_both_ranges(tmp_path):
    cfg = compose_job("sft", tmp_path, "eval_data.seed=2")
    want = (
        r"eval_data seeds \[2, 4\) \(eval_data\.seed=2, eval_data\.num_clips=2\) overlap the training "
        r"clips' seeds \[0, 3\) \(data\.seed=0, data\.num_clips=3\).*eval_data\.seed to 3 or above"
    )
    with pytest.raises(ConfigError, match=want):  # what every job checks first (jobs.common.start)
        validate(cfg)
    with pytest.raises(ValueError, match=want):  # and the function the jobs' reports read
        eval_set(cfg, vla_config(cfg), None)
    syn = {"source": "synthetic"}
    check_eval_data({**syn, "seed": 0, "num_clips": 3}, {**syn, "seed": 3, "num_clips": 9})  # above: apart
    check_eval_data({**syn, "seed": 5, "num_clips": 1}, {**syn, "seed": 0, "num_clips": 3})  # below: apart
    with pytest.raises(ValueError, match=r"\[3, 6\).*\[5, 10\).*to 10 or above \(or to 2 or below\)"):
        check_eval_data({**syn, "seed": 5, "num_clips": 5}, {**syn, "seed": 3, "num_clips": 3})
    with initialize_config_dir(str(CONF_DIR), version_base="1.3"):
        real = compose("sft", overrides=["data=physical_ai_av", "data.root=/x", "eval_data=synthetic"])
    with pytest.raises(ConfigError, match="data.source=physical_ai_av: pick eval_data=held_out"):
        validate(real)


def test_the_eval_set_is_prepared_once_and_reused(tmp_path, monkeypatch):
    cfg, model_cfg = small(tmp_path)
    first = eval_set(cfg, model_cfg, None)  # no training data needed: the set is prepared on its own
    assert first.where.parent == Path(cfg.eval_data.prepared_root) and first.where.name.startswith(
        "synthetic-"
    )

    def no_second_prepare(*args, **kwargs):
        raise AssertionError("the eval set was prepared again")

    monkeypatch.setattr(prepare_module, "_prepare_locked", no_second_prepare)
    again = eval_set(cfg, model_cfg, None)  # a second job with the same settings
    assert again.where == first.where and again.fingerprint == first.fingerprint
    assert again.clip_ids == first.clip_ids
    other, _ = small(tmp_path, "eval_data.seed=2000000")
    with pytest.raises(AssertionError, match="prepared again"):  # another seed range: its own folder
        eval_set(other, model_cfg, None)


def test_held_out_reports_score_the_eval_seed_range_not_the_training_split(tmp_path):
    cfg, model_cfg = small(tmp_path)
    es = eval_set(cfg, model_cfg, None)
    assert es.clip_ids == ["synth-1000000", "synth-1000001"] and len(es) == 2
    assert es.label == "eval set synthetic seed 1000000 x 2 clips"
    assert es.info()["label"] == es.label and es.info()["clips"] == 2
    training = {f"synth-{cfg.data.seed + i:06d}" for i in range(cfg.data.num_clips)}  # all of data
    cut = {
        "windows (sft, velocity)": [w.clip_id for w in es.windows(3)],
        "rollouts (drafter)": [r[-1].clip_id for r in es.rollouts(3, steps=4)],
        "clips (streaming_ft, eval, closed_loop)": [c[0].clip_id for c in es.clips(5)],
    }
    for what, ids in cut.items():
        assert set(ids) == set(es.clip_ids) and not set(ids) & training, what
    assert [len(c) for c in es.clips(5, max_clips=1)] == [5]  # the jobs' caps still apply


def test_held_out_keeps_the_split_of_data(tmp_path):
    cfg, model_cfg = small(tmp_path, "eval_data=held_out", "data.num_clips=2")
    path, _ = ensure_prepared(cfg, model_cfg)
    dm = build_datamodule(cfg, path, model_cfg, collate=None)
    es = eval_set(cfg, model_cfg, dm)
    assert es.clip_indices == dm.val_idx and len(es) == 1 and es.where == path
    assert es.label == "held-out split of data (1 of 2 clips)"
    assert [(w.clip_id, w.t0_us) for w in es.windows(3)] == [(w.clip_id, w.t0_us) for w in dm.eval_windows(3)]
    assert [[w.t0_us for w in c] for c in es.clips(4)] == [[w.t0_us for w in c] for c in dm.held_out_clips(4)]
    with initialize_config_dir(str(CONF_DIR), version_base="1.3"):  # what real-data runs get
        assert compose("sft", overrides=["data=physical_ai_av"]).eval_data.source == "held_out"


def test_eval_rows_give_standard_errors_and_paired_differences_from_the_baseline():
    rows = {
        "baseline": {"clip_means": {"minade_1": {"a": 1.0, "b": 2.0, "c": 3.0}}},
        "fast": {"clip_means": {"minade_1": {"a": 1.1, "b": 2.3, "c": 3.2}}},
    }
    add_paired_differences(rows, "baseline")
    assert rows["baseline"]["vs_baseline"]["minade_1"]["diff"] == 0.0
    fast = rows["fast"]["vs_baseline"]["minade_1"]
    assert math.isclose(fast["diff"], 0.2) and math.isclose(fast["se"], 0.1 / math.sqrt(3))
