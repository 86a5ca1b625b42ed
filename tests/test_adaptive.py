"""Velocity-similarity statistics and the proposed reuse schedule, on velocities built by hand."""

import math

import pytest
import torch

from flashdrive_train.inference.adaptive import AdaptiveSteps, propose_reuse, velocity_stats


def test_stats_on_known_velocities():
    base = torch.tensor([3.0, 4.0])  # norm 5
    steps = [base, base, 2 * base, -base]  # same, doubled, reversed
    v = torch.stack(steps)[None].expand(3, -1, -1)  # three identical draws
    s = velocity_stats(v)
    torch.testing.assert_close(s["cosine"], torch.tensor([1.0, 1.0, -1.0], dtype=torch.float64))
    torch.testing.assert_close(s["rel_diff"], torch.tensor([0.0, 1.0, 1.5], dtype=torch.float64))
    assert s["rel_to"][3, 0].item() == pytest.approx(2.0)  # ||-b - b|| / ||b||
    assert s["rel_to"][2, 1].item() == pytest.approx(1.0)
    assert torch.all(s["rel_to"].diagonal() == 0)


def test_stats_average_over_draws():
    a = torch.tensor([[1.0, 0.0], [0.0, 1.0]])  # orthogonal consecutive velocities: cos 0
    b = torch.tensor([[1.0, 0.0], [1.0, 0.0]])  # identical: cos 1
    s = velocity_stats(torch.stack([a, b]))
    assert s["cosine"].item() == pytest.approx(0.5)
    assert s["rel_diff"].item() == pytest.approx(math.sqrt(2) / 2)


def test_propose_reuse_walks_from_the_last_computed_step():
    # a U-shaped 6-step field: step 1 differs from 0, steps 2-4 stay near 1, step 5 jumps
    rel = torch.full((6, 6), 1.0)
    rel[2, 1], rel[3, 1], rel[4, 1] = 0.01, 0.03, 0.08
    assert propose_reuse(rel, 0.05) == [2, 3]  # step 4 is 0.08 from its anchor (step 1): computed
    assert propose_reuse(rel, 0.1) == [2, 3, 4]
    assert propose_reuse(rel, 0.0) == []
    assert AdaptiveSteps(6, tuple(propose_reuse(rel, 0.1))).schedule() == [
        False,
        False,
        True,
        True,
        True,
        False,
    ]


def test_velocity_job_plots_and_scores_its_proposals(tmp_path):
    """The velocity job on an untrained tiny base: the curves, a PNG, and schedules scored against
    the all-steps trajectory from the same noise (no reuse: exactly 0 m)."""
    import json

    from helpers.jobs import compose_ft
    from hydra import compose, initialize_config_dir

    from flashdrive_train.data.world.tokenizer import build_tiny_tokenizer
    from flashdrive_train.jobs import velocity
    from flashdrive_train.jobs.common import vla_config
    from flashdrive_train.model import save_vla
    from flashdrive_train.model.vla import AlpamayoVLA
    from flashdrive_train.paths import CONF_DIR

    model_cfg = vla_config(compose_ft(tmp_path))
    save_vla(AlpamayoVLA(model_cfg), tmp_path / "base")
    build_tiny_tokenizer(model_cfg).save(str(tmp_path / "base" / "tokenizer.json"))
    with initialize_config_dir(str(CONF_DIR), version_base="1.3"):
        cfg = compose(
            "velocity",
            overrides=[
                f"base={tmp_path / 'base'}",
                f"paths.root_dir={tmp_path}",
                f"paths.output_dir={tmp_path}/run",
                f"paths.cache_dir={tmp_path}/cache",
                "data.num_clips=3",
                "eval_data.num_clips=2",
                "data.world.duration_s=10",
                "eval.max_windows=3",
                "eval.num_samples=2",
                "eval.max_new_tokens=4",
                "velocity.tolerances=[0.0,1e9]",
                "logger=csv",  # a job without a Trainer records into its loggers too
            ],
        )
    result = velocity.run(cfg)
    assert len(result["cosine"]) == 7 and all(-1 <= c <= 1 for c in result["cosine"])
    s = result["schedules"]
    assert s["tol 0"]["reuse"] == [] and s["tol 0"]["ade_to_all_steps"] == 0.0
    assert s["tol 1e+09"]["reuse"] == list(range(1, 8)) and s["tol 1e+09"]["expert_calls"] == 1
    assert (
        s["paper"]["reuse"] == [3, 4, 5, 6]
        and s["paper"]["expert_calls"] == 4
        and s["paper"]["ade_to_all_steps"] > 0
    )
    assert (tmp_path / "run" / "velocity_similarity.png").stat().st_size > 0
    assert json.loads((tmp_path / "run" / "velocity_similarity.json").read_text())["num_steps"] == 8
    logs = tmp_path / "run" / "csv"
    assert (logs / "velocity_similarity.csv").is_file() and (logs / "schedules.csv").is_file()
    assert "tolerances:" in (logs / "hparams.yaml").read_text()
