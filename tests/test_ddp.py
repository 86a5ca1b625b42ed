"""Two DDP processes on CPU (gloo), each job: the ranks train on disjoint samples, one run dir, and
rank 0 alone writes the config and the export, which equals the trained weights."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from helpers.cli import cli

from flashdrive_train.model import load_vla
from flashdrive_train.model.drafter import load_drafter

REPO = Path(__file__).resolve().parents[1]


# Lightning's own launcher: slow (its relaunch argv is tested in test_cli); torchrun in the default suite
@pytest.mark.parametrize(
    "job,launcher",
    [
        pytest.param("streaming_ft", "lightning", marks=pytest.mark.slow),
        pytest.param("drafter", "lightning", marks=pytest.mark.slow),
        ("streaming_ft", "torchrun"),
    ],
)
def test_two_rank_ddp(ft_setup, job, launcher):
    """launcher: Lightning spawning the second rank itself, or scripts/launch.sh starting both with
    torchrun."""
    tmp, _, base = ft_setup
    run, seen = tmp / f"ddp_{job}_{launcher}", tmp / f"seen_{job}_{launcher}"
    common = [
        f"base={base}",
        f"paths.root_dir={tmp}",
        f"paths.cache_dir={tmp}/cache",
        "logger=none",
        "data.num_clips=3",
        "eval_data.num_clips=2",
        "data.world.duration_s=10",
        "data.batch_size=2",
        "trainer.max_steps=2",
        "trainer.accelerator=cpu",
        f"data.record_samples={seen}",
    ]
    extra = {
        "streaming_ft": [
            "streaming_ft.rollout=[3,4]",
            "streaming_ft.decode.max_new_tokens=4",
            "eval.steps=5",
            "eval.warmup=2",
            "eval.num_samples=2",
            "eval.max_new_tokens=4",
            "eval.max_clips=1",
        ],
        "drafter": [
            "block=4",
            "trainer.val_check_interval=2",
            "drafter.decode.max_new_tokens=6",
            "eval.max_windows=2",
            "eval.windows_per_clip=2",
            "eval.max_new_tokens=6",
        ],
    }[job]
    if launcher == "lightning":
        r = cli(
            job,
            *common,
            *extra,
            f"hydra.run.dir={run}",
            "trainer.devices=2",
            "trainer.strategy=ddp",
            timeout=600,
        )
    else:
        r = subprocess.run(
            ["bash", str(REPO / "scripts" / "launch.sh"), "torchrun", "2", job, *common, *extra],
            capture_output=True,
            text=True,
            timeout=600,
            env={**os.environ, "RUN_DIR": str(run), "PYTHON": sys.executable},
        )
    assert r.returncode == 0, r.stderr[-4000:]
    ranks = [
        [tuple(s) for line in (seen / f"rank{k}.jsonl").read_text().splitlines() for s in json.loads(line)]
        for k in (0, 1)
    ]
    assert all(len(rk) == 2 * 2 for rk in ranks)  # 2 steps x batch 2 per rank
    assert not set(ranks[0]) & set(ranks[1]), ranks  # disjoint samples
    assert (run / "config.yaml").is_file()
    assert "global_rank" not in json.loads((run / "result.json").read_text())  # rank 0's report, not rank 1's
    ckpt = torch.load(run / "checkpoints" / "last.ckpt", map_location="cpu", weights_only=True)["state_dict"]
    if job == "streaming_ft":
        exported = load_vla(base, overlay=run / "export").state_dict()
        trained = {k.removeprefix("model."): v for k, v in ckpt.items()}
    else:
        exported = load_drafter(run / "export").state_dict()
        trained = {k.removeprefix("drafter."): v for k, v in ckpt.items() if k.startswith("drafter.")}
    assert trained and all(torch.equal(exported[k], v) for k, v in trained.items())


@pytest.mark.slow  # ~25 s: two ranks through prepare, four steps and the held-out evaluation
def test_two_rank_sft_across_its_stage_boundary(tmp_path):
    """sft on two gloo ranks through both stages (2 steps of VLM CE, 2 of the expert's flow matching):
    each stage leaves the other's parameters without gradients, which DDP, finding no gradient for a
    parameter it was built to reduce, refuses unless told the set of used parameters changes
    (``find_unused_parameters``). AdamW never stepped a part in the stage that left it unused: each
    parameter's step count is its own stage's 2 (a zero gradient in the other stage would count)."""
    run = tmp_path / "ddp_sft"
    r = subprocess.run(
        [
            "bash",
            str(REPO / "scripts" / "launch.sh"),
            "torchrun",
            "2",
            "sft",
            f"paths.root_dir={tmp_path}",
            f"paths.cache_dir={tmp_path}/cache",
            "logger=none",
            "data.num_clips=3",
            "eval_data.num_clips=2",
            "data.world.duration_s=10",
            "data.batch_size=2",
            "trainer.max_steps=4",
            "trainer.accelerator=cpu",
            "sft.stage1_fraction=0.5",
            "eval.max_windows=2",
            "eval.num_samples=2",
            "eval.max_new_tokens=4",
            "eval.batch_size=2",
        ],
        capture_output=True,
        text=True,
        timeout=600,
        env={**os.environ, "RUN_DIR": str(run), "PYTHON": sys.executable},
    )
    assert r.returncode == 0, r.stderr[-4000:]
    ckpt = torch.load(run / "checkpoints" / "last.ckpt", map_location="cpu", weights_only=True)
    assert ckpt["global_step"] == 4
    steps = [float(st["step"]) for opt in ckpt["optimizer_states"] for st in opt["state"].values()]
    assert steps and all(n == 2 for n in steps), sorted(set(steps))
