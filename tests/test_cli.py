"""The CLI as a user runs it: subprocesses of ``python -m flashdrive_train``."""

import json

import pytest
from helpers.cli import cli
from helpers.wandb_offline import offline_run

from flashdrive_train.cli import JOBS
from flashdrive_train.paths import RECIPES_DIR


def test_no_job_prints_table():
    r = cli()
    assert r.returncode == 0
    for name in JOBS:
        assert name in r.stdout


def test_unknown_job_names_valid_jobs():
    r = cli("describ")
    assert r.returncode == 2
    assert "unknown job 'describ'" in r.stderr and "Did you mean 'describe'" in r.stderr
    assert all(name in r.stderr for name in JOBS)


def test_mistyped_key_names_closest(tmp_path):
    r = cli("describe", "model.vlm.text.hiden_size=8", f"hydra.run.dir={tmp_path}")
    assert r.returncode != 0
    assert "unknown config key 'model.vlm.text.hiden_size'" in r.stderr
    assert "model.vlm.text.hidden_size" in r.stderr
    assert not (tmp_path / "model_summary.json").exists()


def test_mistyped_group_option_names_choices(tmp_path):
    r = cli("describe", "model=tinyy", f"hydra.run.dir={tmp_path}")
    assert r.returncode != 0
    assert "model/tinyy" in r.stderr and "alpamayo_r1" in r.stderr and "tiny" in r.stderr


# Parameter counts of Alpamayo-R1-10B derived from its released config.json: vision 0.576B,
# embed_tokens 0.638B, LM layers 6.946B, lm_head 0.638B, expert 2.279B, action_in_proj 1.35M,
# action_out_proj 4.1k, rounded to these digits.
R1_COUNTS = {
    "vision tower": (0.576e9, 0.0005e9),
    "text embeddings": (0.638e9, 0.0005e9),
    "text layers + norm": (6.946e9, 0.0005e9),
    "lm_head": (0.638e9, 0.0005e9),
    "action expert": (2.279e9, 0.0005e9),
    "action_in_proj": (1.35e6, 0.005e6),
    "action_out_proj": (4.1e3, 0.05e3),
}


def test_describe_real_shapes(tmp_path):
    r = cli("describe", "model=alpamayo_r1", f"hydra.run.dir={tmp_path}")
    assert r.returncode == 0, r.stderr
    counts = json.loads((tmp_path / "model_summary.json").read_text())
    for name, (want, tol) in R1_COUNTS.items():
        assert abs(counts[name] - want) <= tol, (name, counts[name])
    assert abs(counts["total"] - 11.08e9) < 0.005e9


def test_ddp_relaunch_argv(tmp_path):
    """Lightning re-runs ``python -m flashdrive_train`` with sys.argv[1:] (already rewritten) plus
    hydra.run.dir; the job must still be found."""
    r = cli(
        "--config-name=describe",
        f"--config-dir={RECIPES_DIR}",
        "model=tiny",
        f"hydra.run.dir={tmp_path}",
        "hydra.output_subdir=null",
    )
    assert r.returncode == 0, r.stderr
    counts = json.loads((tmp_path / "model_summary.json").read_text())
    # the tiny stand-in is about a million parameters (~1.05M with 3 text layers; its 4x4 merger is
    # 0.4M of them)
    assert 9e5 < counts["total"] < 1.2e6


def test_cfg_passthrough():
    r = cli("describe", "model=small", "--cfg", "job")
    assert r.returncode == 0 and "job: describe" in r.stdout and "hidden_size: 512" in r.stdout


def test_sft_cfg_job_and_overrides():
    r = cli("sft", "trainer.max_steps=7", "seed=3", "logger=none", "--cfg", "job")
    assert r.returncode == 0, r.stderr
    assert "max_steps: 7" in r.stdout and "seed: 3" in r.stdout and "job: sft" in r.stdout
    bad = cli("sft", "trainer.max_stepz=7")
    assert bad.returncode != 0 and "trainer.max_steps" in bad.stderr


def test_streaming_ft_paper_recipe():
    r = cli("streaming_ft", "experiment=streaming_ft/paper", "--cfg", "job")
    assert r.returncode == 0, r.stderr
    assert "lr: 1.0e-05" in r.stdout and "warmup: 1000" in r.stdout and "- 17" in r.stdout
    bad = cli("streaming_ft", "streaming_ft.rolout=[5,9]")
    assert bad.returncode != 0 and "streaming_ft.rollout" in bad.stderr


# slow: test_multirun_… runs sft from the CLI (two jobs, wandb offline) in the default suite
@pytest.mark.slow
def test_sft_fast_dev_run(tmp_path):
    env_dirs = [f"paths.cache_dir={tmp_path}/cache", f"hydra.run.dir={tmp_path}/run"]
    r = cli("sft", "debug=fdr", "logger=none", *env_dirs)
    assert r.returncode == 0, r.stderr[-3000:]
    assert (tmp_path / "run" / "export" / "model.safetensors").is_file()
    assert (tmp_path / "run" / "config.yaml").is_file() and (tmp_path / "run" / "result.json").is_file()


# drafter: slow, the same base build path as streaming_ft
@pytest.mark.parametrize("job", ["streaming_ft", pytest.param("drafter", marks=pytest.mark.slow)])
def test_base_jobs_fast_dev_run_build_a_debug_base(tmp_path, job):
    """debug=fdr builds (and caches apart) a debug tiny base with sft, then runs one step of the job."""
    env_dirs = [f"paths.cache_dir={tmp_path}/cache", f"hydra.run.dir={tmp_path}/run"]
    r = cli(job, "debug=fdr", "logger=none", *env_dirs)
    assert r.returncode == 0, r.stderr[-3000:]
    assert "building it with `sft` debug=fdr" in r.stderr + r.stdout
    assert (tmp_path / "run" / "export" / "model.safetensors").is_file()
    assert len(list((tmp_path / "cache").glob("tiny_base-*"))) == 1  # keyed by the debug recipe


def test_prepare_physical_ai_av_from_cli(tmp_path):
    """The documented command on a local copy in the dataset's own layout (written by this repo)."""
    from flashdrive_train.data.physical_ai_av_writer import write_dataset
    from flashdrive_train.data.world import SyntheticWorldConfig, generate_clip

    world = SyntheticWorldConfig(duration_s=9.0)
    write_dataset([generate_clip(s, world) for s in (1, 2)], tmp_path / "pav")
    r = cli(
        "prepare",
        "data=physical_ai_av",
        f"data.root={tmp_path / 'pav'}",
        "data.prepare_workers=0",
        f"data.prepared_dir={tmp_path / 'prep'}",
        f"hydra.run.dir={tmp_path / 'run'}",
    )
    assert r.returncode == 0, r.stderr[-2000:]
    summary = json.loads((tmp_path / "prep" / "summary.json").read_text())
    assert summary["kept"] == 2 and summary["skipped"] == {}
    missing = cli("prepare", "data=physical_ai_av", f"hydra.run.dir={tmp_path / 'run2'}")
    assert missing.returncode != 0 and "data.root" in missing.stderr


# slow: test_multirun_… checks the offline wandb runs of two CLI sft jobs in the default suite
@pytest.mark.slow
def test_wandb_offline(tmp_path):
    # not debug=fdr: Lightning's fast_dev_run swaps every logger for a dummy
    r = cli(
        "sft",
        "logger=wandb",
        "trainer.max_steps=2",
        "data.num_clips=3",
        "eval_data.num_clips=2",
        "data.world.duration_s=10",
        "eval.max_windows=2",
        "eval.num_samples=1",
        "eval.max_new_tokens=4",
        f"paths.cache_dir={tmp_path}/cache",
        f"hydra.run.dir={tmp_path}/run",
        env={"WANDB_MODE": "offline"},
    )
    assert r.returncode == 0, r.stderr[-3000:]
    runs = list((tmp_path / "run" / "wandb").glob("offline-run-*"))
    assert len(runs) == 1 and list(runs[0].glob("*.wandb"))
    # the run records the resolved config, the report's figures, its tables and PNGs (jobs/logs.py)
    recorded, result = offline_run(runs[0]), json.loads((tmp_path / "run" / "result.json").read_text())
    assert recorded["name"].startswith("sft:data.num_clips=3,") and "paths" not in recorded["name"]
    assert recorded["config"]["trainer"]["max_steps"] == 2 and recorded["config"]["job"] == "sft"
    assert recorded["summary"]["minade_1"] == result["minade_1"]
    images = {p.name.split("_")[0] for p in (runs[0] / "files" / "media" / "images").rglob("*.png")}
    assert images >= {"trajectories", "coc"}  # coc_by_template_<step>_<hash>.png
    assert list((runs[0] / "files" / "media" / "table").rglob("eval_*.table.json"))


# slow: builds three exports in subprocesses; test_real_runs.test_eval_uncompiled_rows runs eval's rows
# in the default suite
@pytest.mark.slow
def test_eval_fast_dev_run_builds_its_exports_and_writes_the_table(tmp_path):
    """eval debug=fdr: the debug base, streaming_ft and drafter exports are built once and cached, every
    row of the paper's ablation is scored on the same windows, and the table lands as JSON, md and PNG."""
    env_dirs = [f"paths.cache_dir={tmp_path}/cache", f"hydra.run.dir={tmp_path}/run"]
    eager = [
        f"rows.{r}.compile=false" for r in ("system", "streaming", "speculative", "adaptive_steps", "all")
    ]
    # compilation is tested in test_engine; logger=wandb while the exports are built by jobs in the same
    # process (each finishing the active wandb run at its end)
    offline = {"WANDB_MODE": "offline"}
    r = cli("eval", "debug=fdr", "logger=wandb", *eager, *env_dirs, timeout=420, env=offline)
    assert r.returncode == 0, r.stderr[-3000:]
    log = r.stderr + r.stdout
    assert (
        "building it with `streaming_ft` debug=fdr" in log and "building it with `drafter` debug=fdr" in log
    )
    run = tmp_path / "run"
    table = json.loads((run / "eval_table.json").read_text())
    rows = table["rows"]
    assert list(rows) == ["baseline", "system", "streaming", "speculative", "adaptive_steps", "all"]
    assert {row["windows"] for row in rows.values()} == {table["meta"]["windows"]} and table["meta"][
        "windows"
    ] > 0
    assert all(v == 1.0 for v in rows["baseline"]["speedup"].values())
    assert rows["speculative"]["tau"] >= 1.0 and rows["baseline"]["tau"] is None
    assert rows["streaming"]["switches"]["streaming"] and not rows["system"]["switches"]["streaming"]
    assert (run / "latency.png").stat().st_size > 0 and "| speculative |" in (
        run / "eval_table.md"
    ).read_text()
    (wandb_run,) = (run / "wandb").glob("offline-run-*")
    recorded = offline_run(wandb_run)
    assert recorded["config"]["job"] == "eval" and recorded["name"].startswith("eval:debug=fdr,")
    assert recorded["summary"]["rows.all.minade_1"] == rows["all"]["minade_1"]
    media = wandb_run / "files" / "media"
    assert list(media.rglob("latency_*.png")) and list(media.rglob("eval_table_*.table.json"))
    drop = [
        "~rows.system",
        "~rows.speculative",
        "~rows.adaptive_steps",
        "~rows.all",
        "rows.streaming.compile=false",
    ]
    again = cli(
        "eval", "debug=fdr", *drop, f"paths.cache_dir={tmp_path}/cache", f"hydra.run.dir={tmp_path}/run2"
    )
    assert again.returncode == 0, again.stderr[-3000:]
    assert "building it" not in again.stderr + again.stdout  # the cached exports are reused
    assert list(json.loads((tmp_path / "run2" / "eval_table.json").read_text())["rows"]) == [
        "baseline",
        "streaming",
    ]
