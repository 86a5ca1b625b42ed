"""jobs/logs.py: what a run leaves in wandb and CSV (config, summary figures, tables, PNGs), run names
and multirun groups, and the reports' plots that go with them."""

import csv
import json
import math

import numpy as np
import pytest
import yaml
from helpers.wandb_offline import offline_run
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf

from flashdrive_train.cli import JOBS, check_overrides
from flashdrive_train.data.world.coc_grammar import TEMPLATES, template_of
from flashdrive_train.jobs import drafter, sft, streaming_ft
from flashdrive_train.jobs.logs import (
    RUN_NAME_MAX,
    Logged,
    build_loggers,
    close_loggers,
    log_report,
    logger_names,
    run_name,
    summary_figures,
)
from flashdrive_train.metrics import clip_mean_se
from flashdrive_train.paths import CONF_DIR
from flashdrive_train.report import Table, save_figure, subplots

METRICS = {"minade_1": 1.25, "rows": {"all": {"tau": 3.5, "note": "text", "ok": True}}, "acc": [0.5, 0.25]}


def _png(tmp_path, name="plot.png"):
    fig, ax = subplots()
    ax.plot([0, 1], [0, 1])
    return save_figure(fig, tmp_path / name)


def _table():
    t = Table("demo", ["setting", "minADE_1"])
    t.add_row("base", "1.250")
    return t


def _compose(job, tmp_path, *overrides, hydra=False):
    with initialize_config_dir(str(CONF_DIR), version_base="1.3"):
        dirs = [
            f"paths.root_dir={tmp_path}",
            f"paths.output_dir={tmp_path}/run",
            f"paths.cache_dir={tmp_path}/c",
        ]
        return compose(job, overrides=[*dirs, *overrides], return_hydra_config=hydra)


def test_summary_figures_are_the_numbers_by_dotted_path():
    """contract: a report's figures are every number of its result by the dotted path sweeps use;
    text and flags are left out."""
    assert summary_figures(METRICS) == {"minade_1": 1.25, "rows.all.tau": 3.5, "acc.0": 0.5, "acc.1": 0.25}


def test_run_name_is_the_job_and_its_overrides_without_paths_cut_to_length(tmp_path):
    """contract: a run is named by its job and overrides (Hydra's override_dirname), paths and the
    logger choice left out; a long name is cut to RUN_NAME_MAX and ends in a hash of the whole."""
    cfg = _compose("sft", tmp_path, "seed=3", "logger=wandb", "trainer.max_steps=5", hydra=True)
    assert logger_names("sft", cfg.hydra) == {"name": "sft:seed=3,trainer.max_steps=5", "group": None}
    assert run_name("eval") == "eval"
    long_a, long_b = (run_name("sft", ",".join(f"k{i}={v}" for i in range(40))) for v in "ab")
    assert len(long_a) == len(long_b) == RUN_NAME_MAX and long_a != long_b
    assert long_a.startswith("sft:k0=a,k1=a")


def test_a_multirun_shares_one_group_named_by_its_sweep_dir(tmp_path):
    """contract: every job of a multirun gets the group <job>/<sweep dir name> and is named by its own
    swept values (those of the command line and hydra.sweeper.params, from the sweep's multirun.yaml),
    not cut off by the settings all its jobs share; without that file, by all its overrides."""
    sweep = tmp_path / "multiruns" / "2026-12-15_16-00-00"
    multirun = ["hydra.mode=MULTIRUN", f"hydra.sweep.dir={sweep}"]
    shared = [f"trainer.max_steps={'9' * 90}"]  # a long shared setting
    hydra = [
        _compose("sft", tmp_path, f"seed={s}", "data.batch_size=2", *shared, *multirun, hydra=True).hydra
        for s in (0, 1)
    ]
    before = [logger_names("sft", h) for h in hydra]
    assert [n["group"] for n in before] == ["sft/2026-12-15_16-00-00"] * 2
    assert (
        before[0]["name"].startswith("sft:data.batch_size=2,seed=0,trainer")
        and len(before[0]["name"]) == RUN_NAME_MAX
    )
    sweep.mkdir(parents=True)
    saved = {"overrides": {"task": ["seed=0,1", *shared]}, "sweeper": {"params": {"data.batch_size": "2,4"}}}
    OmegaConf.save({"hydra": saved}, sweep / "multirun.yaml")
    names = [logger_names("sft", h) for h in hydra]
    assert names == [
        {"name": f"sft:seed={s},data.batch_size=2", "group": "sft/2026-12-15_16-00-00"} for s in (0, 1)
    ]


def test_every_job_takes_the_logger_group():
    """contract: `eval logger=csv` passes the CLI's check (it was refused: 'To append to your default
    list use +logger=csv'), and every job's primary config chooses a logger, so each takes the group."""
    check_overrides("eval", ["logger=csv"])
    for job in JOBS:
        defaults = yaml.safe_load((CONF_DIR / f"{job}.yaml").read_text())["defaults"]
        assert any(isinstance(d, dict) and "logger" in d for d in defaults), job


def test_csv_records_the_config_figures_and_one_csv_per_table(tmp_path):
    """contract: with logger=csv a job's log dir holds hparams.yaml (the resolved config), its figures
    in metrics.csv and one CSV file per report table."""
    cfg = _compose("eval", tmp_path, "logger=csv", "seed=7")
    loggers = build_loggers(cfg)
    log_report(loggers, METRICS, Logged(tables={"eval_table": _table()}))
    close_loggers(loggers)
    logs = tmp_path / "run" / "csv"
    hparams = yaml.safe_load((logs / "hparams.yaml").read_text())
    assert hparams["seed"] == 7 and hparams["job"] == "eval" and hparams["rows"]["all"]["streaming"] is True
    with open(logs / "eval_table.csv") as f:
        assert list(csv.reader(f)) == [["setting", "minADE_1"], ["base", "1.250"]]
    with open(logs / "metrics.csv") as f:
        (row,) = list(csv.DictReader(f))
    assert float(row["minade_1"]) == 1.25 and float(row["rows.all.tau"]) == 3.5


def test_an_image_the_report_did_not_write_is_named(tmp_path):
    """contract: a report naming a PNG it did not write is an error naming the key and the file."""
    with pytest.raises(FileNotFoundError, match="latency: .*latency.png"):
        log_report([], {}, Logged(images={"latency": tmp_path / "latency.png"}))


@pytest.mark.slow  # wandb's service starts in a few seconds
def test_wandb_offline_run_holds_the_config_figures_tables_and_images(tmp_path, monkeypatch):
    """contract: with logger=wandb (offline) the run folder holds the resolved config, the report's
    figures in its summary, its tables and its PNGs; the run is named from the overrides."""
    monkeypatch.setenv("WANDB_MODE", "offline")
    cfg = _compose("eval", tmp_path, "logger=wandb", "seed=7")
    loggers = build_loggers(cfg)
    assert loggers[0].experiment.name == "eval"  # no Hydra run here: the job alone
    log_report(loggers, METRICS, Logged(tables={"eval_table": _table()}, images={"latency": _png(tmp_path)}))
    close_loggers(loggers)
    (run,) = (tmp_path / "run" / "wandb").glob("offline-run-*")
    recorded = offline_run(run)
    config, summary = recorded["config"], recorded["summary"]
    assert config["seed"] == 7 and config["job"] == "eval" and config["rows"]["all"]["streaming"] is True
    assert summary["minade_1"] == 1.25 and summary["rows.all.tau"] == 3.5 and summary["acc.1"] == 0.25
    assert list((run / "files" / "media" / "images").glob("images/latency_*.png"))
    (table,) = (run / "files" / "media" / "table").glob("tables/eval_table_*.table.json")
    assert json.loads(table.read_text())["data"] == [["base", "1.250"]]


def test_template_of_inverts_the_grammar():
    """contract: every template's rendering maps back to its key (the per-template CoC scores); a
    text no template renders maps to None."""
    from flashdrive_train.data.world.coc_grammar import SLOTS, _render

    for key, t in TEMPLATES.items():
        slots = {s: SLOTS[s][-1] for s in SLOTS if "{" + s + "}" in t}
        assert template_of(_render(key, **slots)) == key
    assert template_of("the car ahead is purple so fly") is None


def test_sft_report_draws_trajectories_over_front_frames_and_coc_per_template(tmp_path):
    """contract: sft's report leaves trajectories.png (front frame + bird's-eye view per window) and
    coc_by_template.png beside itself and hands both, with its tables, to the loggers."""
    rng = np.random.default_rng(0)
    example = {
        "title": "clip t0=2.0s",
        "camera": "camera_front_wide_120fov",
        "frame": rng.integers(0, 255, (32, 48, 3), dtype=np.uint8),
        "hist": rng.normal(size=(16, 3)),
        "truth": rng.normal(size=(64, 3)),
        "samples": rng.normal(size=(2, 64, 3)),
    }
    by_template = {"a": 0.25, "b": 1.0}
    metrics = {
        "minade_1": 1.0,
        "coc_token_accuracy": 0.5,
        "coc_token_accuracy_by_template": by_template,
        "windows_by_template": {"a": 3, "b": 1},
    }
    logged = sft.report(metrics, tmp_path, [example, example])
    assert set(logged.images) == {"trajectories", "coc_by_template"}
    assert all(p.is_file() and p.parent == tmp_path for p in logged.images.values())
    assert set(logged.tables) == {"eval", "coc_by_template"}


def test_streaming_ft_and_drafter_reports_log_their_plots(tmp_path):
    """contract: streaming_ft's report draws the three settings' minADE with error bars (minade.png)
    and against streaming steps (minade_by_step.png), tables the CoC per template,
    the drafter's its acceptance per position (acceptance.png); both are handed to the loggers."""
    k, nan = 2, float("nan")
    settings = streaming_ft.SETTINGS
    result = {
        s: {"minade_1": 1.0 + i, f"minade_{k}": 0.5 + i, "coc_token_accuracy": 0.5}
        for i, s in enumerate(settings)
    }
    result["summary"] = {
        "windows": 4,
        "clips": 2,
        "streaming_gap_minade_1": 1.0,
        "streaming_gap_se_minade_1": 0.1,
        "ft_gain_minade_1": -1.0,
        "ft_gain_se_minade_1": 0.1,
        "recovered_fraction_minade_1": -1.0,
        "streaming_shift_ade_1": 0.5,
        "sampler_spread_ade_1": 1.5,
        "streaming_same_coc": 0.75,
        **{f"{s}_se_minade_{m}": nan if s == "full_base" else 0.1 for s in settings for m in (1, k)},
    }
    result["by_step"] = {"steps": [0, 2], **{s: [1.0, 1.5] for s in settings}}
    result["full_base"]["coc_token_accuracy_by_template"] = {"lead_braking": 0.75}
    result["streaming_base"]["coc_token_accuracy_by_template"] = {"lead_braking": 0.5}
    logged = streaming_ft.report(result, tmp_path, k)
    assert logged.images == {
        "minade": tmp_path / "minade.png",
        "minade_by_step": tmp_path / "minade_by_step.png",
    }
    assert all(p.is_file() for p in logged.images.values())
    assert set(logged.tables) == {"eval_table", "coc_by_template"}
    assert [list(r) for r in logged.tables["coc_by_template"].rows] == [["lead_braking", "0.750", "0.500"]]
    md = (tmp_path / "eval_table.md").read_text()  # the verdict, then how far streaming moved the plan
    assert "streaming gap in minADE_1: +1.000 ± 0.100 m" in md
    assert (
        "moves the base expert's plan 0.500 m ADE from full recompute's under the same noise (a second "
        "noise draw moves it 1.500 m); the greedy CoC is the same in 75% of windows" in md
    )
    s = {
        "block": 4, "windows": 2, "clips": 1, "rounds": 3, "context": "full", "eval_context": "full",
        "tau": 2.0, "tau_se": 0.25, "tau_ceiling": 3.0, "tau_ceiling_se": float("nan"), "tau_ratio": 0.67,
        "acceptance_by_position": [0.9, 0.5, 0.1],
        "accepted_histogram": [1, 1, 1, 0], "ceiling_histogram": [0, 1, 1, 1],
        "decode_speedup": 1.2, "lossless_fraction": 1.0,
    }  # fmt: skip
    logged = drafter.report(s, tmp_path)
    rows = logged.tables["drafter_eval"].markdown()
    assert "2.000 ± 0.250" in rows and "| 3.000 |" in rows  # an SE over one clip is left out
    assert logged.images == {"acceptance": tmp_path / "acceptance.png"}
    assert logged.images["acceptance"].is_file() and set(logged.tables) == {"drafter_eval"}


def test_the_streaming_ft_error_bars_are_standard_errors_over_clips():
    """contract: each setting's error bar is the standard error of its mean of per-clip means (clips
    are the independent units); over one held-out clip it is NaN by design, not an error."""
    assert clip_mean_se([1.0, 1.0, 3.0], ["a", "a", "b"]) == pytest.approx(1.0)  # std([1, 3]) / sqrt(2)
    assert math.isnan(clip_mean_se([1.0, 2.0], ["a", "a"]))
    assert {"summary.full_base_se_minade_1", "summary.streaming_ft_se_minade_6"} <= set(
        streaming_ft.undefined_ok(6)
    )
