"""Recipes compose as documented, real-run recipes refuse to start without their inputs, and a
multirun ends with a summary table of its jobs."""

import importlib.util
import json
from pathlib import Path

import pytest
from helpers.cli import cli
from helpers.pai import smooth_clip
from helpers.wandb_offline import offline_run
from hydra import compose, initialize_config_dir
from hydra.core.hydra_config import HydraConfig
from omegaconf import OmegaConf, open_dict

from flashdrive_train.cli import JOBS, recipes
from flashdrive_train.data import physical_ai_av_writer
from flashdrive_train.data.prepare import PrepareSettings
from flashdrive_train.data.sources import make_source
from flashdrive_train.data.windows import WindowSpec
from flashdrive_train.model.config import VLAConfig
from flashdrive_train.paths import CONF_DIR, RECIPES_DIR
from flashdrive_train.schema import validate
from flashdrive_train.sweep import markdown, summarize


def composed(job, *overrides):
    with initialize_config_dir(str(CONF_DIR), version_base="1.3"):
        return compose(job, overrides=[f"hydra.searchpath=[file://{RECIPES_DIR}]", *overrides])


@pytest.mark.parametrize(
    "job,recipe,model,batch,extra",
    [
        (
            "streaming_ft",
            "streaming_ft/alpamayo1_5",
            "alpamayo1_5",
            32,
            {
                "streaming_ft.rollout": [5, 17],
                "streaming_ft.optimizer.lr": 1e-5,
                "streaming_ft.warmup": 1000,
                "trainer.max_epochs": 5,
            },
        ),
        (
            "streaming_ft",
            "streaming_ft/alpamayo_r1",
            "alpamayo_r1",
            16,
            {"streaming_ft.rollout": [5, 17], "trainer.max_epochs": 5},
        ),
        (
            "drafter",
            "drafter/alpamayo1_5",
            "alpamayo1_5",
            8,
            {"block": 8, "drafter.num_hidden_layers": 2, "drafter.target_layer_ids": [24, 30, 31, 32, 34]},
        ),
        ("drafter", "drafter/alpamayo1_5_b16", "alpamayo1_5", 8, {"block": 16}),
        ("drafter", "drafter/alpamayo_r1", "alpamayo_r1", 8, {"block": 8}),
    ],
)
def test_paper_recipes_compose_with_the_papers_settings(job, recipe, model, batch, extra):
    cfg = composed(job, f"experiment={recipe}")
    assert (
        cfg.model.model_type == model and cfg.data.source == "physical_ai_av" and cfg.data.batch_size == batch
    )
    for key, want in extra.items():
        assert OmegaConf.to_container(OmegaConf.create({"v": OmegaConf.select(cfg, key)}))["v"] == want, key
    assert set(cfg.required) == {"base", "data.root"}


DRAFTERS = ["drafter/alpamayo1_5", "drafter/alpamayo1_5_b16", "drafter/alpamayo_r1"]


@pytest.mark.parametrize(
    "recipe", ["streaming_ft/alpamayo1_5", "streaming_ft/alpamayo_r1", "streaming_ft/paper", *DRAFTERS]
)
def test_real_recipes_run_the_authors_global_batch_on_8_gpus(recipe):
    """The authors' global batch per optimizer step: streaming_ft counts rollout samples per GPU (their
    per-rank DataLoader: 16 for R1, 32 for 1.5), the drafter 64 offline blocks per GPU (here windows x
    num_anchors), each on 8 GPUs, with no gradient accumulation."""
    job = recipe.split("/")[0]
    cfg = composed(job, f"experiment={recipe}")
    world = cfg.trainer.devices * cfg.trainer.num_nodes * cfg.trainer.get("accumulate_grad_batches", 1)
    per_gpu = cfg.data.batch_size * (cfg.drafter.num_anchors if job == "drafter" else 1)
    want = {"streaming_ft/alpamayo1_5": 32}.get(recipe, 16) if job == "streaming_ft" else 64
    assert world == 8 and per_gpu == want
    assert cfg.trainer.strategy == ("fsdp_shard_grad_op" if job == "streaming_ft" else "ddp")
    assert cfg[job].activation_checkpointing is True


@pytest.mark.parametrize("recipe", ["alpamayo1_5", "alpamayo1_5_b16", "alpamayo_r1"])
def test_real_drafter_recipes_train_on_streaming_contexts(recipe):
    """Trained as served: the engine hands the drafter streaming contexts (the authors trained on
    full-prefill ones); the held-out τ is scored on the same (eval.context follows)."""
    cfg = composed("drafter", f"experiment=drafter/{recipe}")
    assert cfg.drafter.context == "streaming" and cfg.eval.context is None
    assert composed("drafter").drafter.context == "full"  # the tiny stand-in's default


def test_every_listed_recipe_composes():
    listed = recipes()
    assert len(listed) >= 12
    for job, override, summary in listed:
        if override.startswith("sweep=") and "optuna" in override:
            continue  # needs the optional sweeper plugin
        composed(job, override)
        assert summary, override


def _missing_keys(cfg) -> list[str]:
    """Dotted keys of every ``???`` value (outside hydra's own node)."""
    found = []

    def walk(node, prefix):
        for key in node.keys() if OmegaConf.is_dict(node) else []:
            path = f"{prefix}{key}"
            if OmegaConf.is_missing(node, key):
                found.append(path)
            else:
                child = node._get_node(key)
                if OmegaConf.is_dict(child) and not child._is_interpolation():
                    walk(child, path + ".")

    walk(cfg, "")
    return [k for k in found if not k.startswith("hydra.")]


def resolved(job: str, *overrides: str, out: Path, fixtures: dict[str, str]) -> dict:
    """The config a job resolves in ``start()``: composed as the CLI composes it, every ``required:``
    key and ``???`` value set from ``fixtures``, hydra's runtime dirs set, then fully resolved."""
    with initialize_config_dir(str(CONF_DIR), version_base="1.3"):
        base = [f"hydra.searchpath=[file://{RECIPES_DIR}]", f"hydra.runtime.output_dir={out}", *overrides]
        cfg = compose(job, overrides=base, return_hydra_config=True)
        need = sorted(set(_missing_keys(cfg)) | set((cfg.get("required") or {}).keys()))
        unknown = [k for k in need if k not in fixtures]
        assert not unknown, f"{job} {overrides}: no fixture for {unknown}"
        cfg = compose(job, overrides=[*base, *(f"{k}={fixtures[k]}" for k in need)], return_hydra_config=True)
        HydraConfig.instance().set_config(cfg)
        with open_dict(cfg):
            del cfg["hydra"]
        return OmegaConf.to_container(cfg, resolve=True, throw_on_missing=True)


@pytest.fixture(scope="module")
def fixtures(tmp_path_factory) -> dict[str, str]:
    """What real-run recipes require: a checkpoint folder (only its path is resolved here) and a
    PhysicalAI-AV copy with the rig's 7 cameras."""
    root = tmp_path_factory.mktemp("recipes")
    (root / "ckpt").mkdir()
    physical_ai_av_writer.write_dataset([smooth_clip("c0", 2.0)], root / "pav")
    return {
        "base": str(root / "ckpt"),
        "data.root": str(root / "pav"),
        "paths.cache_dir": str(root / "cache"),
    }


def _cases():
    with_data = [job for job in JOBS if "  - data:" in (CONF_DIR / f"{job}.yaml").read_text()]
    out = [(job, "") for job in JOBS] + [(job, "data=physical_ai_av") for job in with_data]
    # the optuna sweep needs the optional sweeper plugin
    out += [(job, override) for job, override, _ in recipes() if "optuna" not in override]
    return out


@pytest.mark.parametrize("job,override", _cases())
def test_every_job_and_recipe_resolves(job, override, fixtures, tmp_path):
    """Composing is not enough: `streaming_ft experiment=streaming_ft/alpamayo1_5` composed and then
    failed at resolution (data.prepared_dir interpolated data.num_clips, which PhysicalAI-AV lacks)."""
    overrides = [override, f"paths.cache_dir={fixtures['paths.cache_dir']}"]
    cfg = resolved(job, *filter(None, overrides), out=tmp_path, fixtures=fixtures)
    assert cfg["job"] == job
    validate(cfg, job)  # and fits the job's schema (tests/test_faults_schema.py)
    if "data" in cfg:
        assert cfg["data"]["prepared_root"] == f"{fixtures['paths.cache_dir']}/prepared"


def _prepared_folder(cfg: dict) -> Path:
    model_cfg = VLAConfig(**cfg["model"])
    source = make_source(cfg["data"], model_cfg.window.cameras, WindowSpec.from_config(model_cfg.window))
    data = cfg["data"]
    if data["prepared_dir"]:
        return Path(data["prepared_dir"])
    return PrepareSettings.of(source, model_cfg).default_dir(data["prepared_root"])


@pytest.mark.parametrize(
    "job,recipe",
    [
        ("streaming_ft", "experiment=streaming_ft/alpamayo1_5"),
        ("drafter", "experiment=drafter/alpamayo1_5"),
        ("streaming_ft", "experiment=streaming_ft/alpamayo_r1"),
        ("eval", "model=alpamayo1_5"),
    ],
)
def test_prepare_and_the_real_run_jobs_meet_in_one_folder(job, recipe, fixtures, tmp_path):
    """`prepare` with the recipe's model and data, then the job: one folder, prepared once."""
    model = "alpamayo_r1" if "r1" in recipe else "alpamayo1_5"
    common = [f"data.root={fixtures['data.root']}", f"paths.cache_dir={fixtures['paths.cache_dir']}"]
    prep = resolved(
        "prepare", f"model={model}", "data=physical_ai_av", *common, out=tmp_path / "p", fixtures=fixtures
    )
    other = ["data=physical_ai_av"] if job == "eval" else []
    run = resolved(job, recipe, *other, *common, out=tmp_path / "j", fixtures=fixtures)
    assert _prepared_folder(prep) == _prepared_folder(run)
    assert _prepared_folder(prep).parent == Path(fixtures["paths.cache_dir"]) / "prepared"
    tiny = resolved("prepare", "data=physical_ai_av", *common, out=tmp_path / "t", fixtures=fixtures)
    assert _prepared_folder(tiny) != _prepared_folder(prep)  # another image size: another folder


def test_real_run_recipe_refuses_to_start_without_base_and_data(tmp_path):
    r = cli(
        "streaming_ft",
        "experiment=streaming_ft/alpamayo1_5",
        f"paths.cache_dir={tmp_path}/c",
        f"hydra.run.dir={tmp_path}/run",
    )
    assert r.returncode != 0
    assert "this recipe needs base=…" in r.stderr and "data.root=…" in r.stderr
    assert (
        not (tmp_path / "run" / "config.yaml").exists() and not (tmp_path / "c").exists()
    )  # nothing started


def test_summary_table_from_job_dirs(tmp_path):
    for num, block, tau in ((0, 8, 5.5), (1, 16, 7.25), (2, 32, None)):
        d = tmp_path / str(num) / ".hydra"
        d.mkdir(parents=True)
        (d / "overrides.yaml").write_text(f"- block={block}\n- debug=fdr\n")
        if tau is not None:  # job 2 failed: no result
            (tmp_path / str(num) / "result.json").write_text(json.dumps({"tau": tau, "nested": {"x": num}}))
    s = summarize(tmp_path, ["tau", "nested.x"])
    assert s["swept"] == ["block"]  # debug=fdr is common to all jobs
    assert [r["metrics"] for r in s["rows"]] == [
        {"tau": 5.5, "nested.x": 0},
        {"tau": 7.25, "nested.x": 1},
        None,
    ]
    md = markdown(s)
    assert (
        "| job | block | tau | nested.x |" in md
        and "| 1 | 16 | 7.25 | 1 |" in md
        and "| 2 | 32 | failed | failed |" in md
    )


def only_sweep_dir(root: Path, job: str) -> Path:
    """The one multirun folder a sweep typed with no ``hydra.sweep.dir`` made under ``root``."""
    (sweep,) = (root / "logs" / job / "multiruns").iterdir()
    return sweep


def test_every_sweep_recipe_resolves_its_sweep_dir_before_hydra_is_set(tmp_path, monkeypatch):
    """Hydra's sweepers read ``hydra.sweep.dir`` before the Hydra config exists, so it may use no
    ``hydra:`` interpolation (``${hydra:runtime.cwd}`` there failed every sweep typed without a
    literal ``hydra.sweep.dir``); resolved with the root the CLI sets, it lies under that root."""
    monkeypatch.setenv("FLASHDRIVE_ROOT", str(tmp_path))
    sweeps = [(job, o) for job, o, _ in recipes() if o.startswith("sweep=")]
    assert len(sweeps) >= 3
    for job, override in sweeps:
        with initialize_config_dir(str(CONF_DIR), version_base="1.3"):
            searchpath = f"hydra.searchpath=[file://{RECIPES_DIR}]"
            cfg = compose(job, overrides=[searchpath, override], return_hydra_config=True)
        assert str(cfg.hydra.mode).endswith("MULTIRUN"), override
        monkeypatch.setattr(HydraConfig.instance(), "cfg", None)  # unset, as the sweeper meets it
        sweep_dir = Path(str(cfg.hydra.sweep.dir))
        assert sweep_dir.parent == tmp_path / "logs" / job / "multiruns", (override, sweep_dir)


@pytest.mark.slow
def test_drafter_block_sweep_as_typed_from_another_directory(tmp_path):
    """`-m block=8,16` (debug=fdr) as typed, from another working directory and no sweep dir given:
    one run dir per job under logs/drafter/multiruns/, each with its export, and the summary table."""
    r = cli(
        "drafter", "-m", "block=8,16", "debug=fdr", "logger=none", f"paths.cache_dir={tmp_path}/cache",
        cwd=tmp_path, timeout=600,
    )  # fmt: skip
    assert r.returncode == 0, r.stderr[-3000:]
    sweep = only_sweep_dir(tmp_path, "drafter")
    for num, block in ((0, 8), (1, 16)):
        cfg = json.loads((sweep / str(num) / "export" / "config.json").read_text())
        assert cfg["block_size"] == block
    summary = json.loads((sweep / "summary.json").read_text())
    assert summary["swept"] == ["block"] and all(row["metrics"]["tau"] >= 1 for row in summary["rows"])
    for row in summary["rows"]:
        result = json.loads((sweep / row["job"] / "result.json").read_text())
        assert row["metrics"]["tau"] == result["tau"]
    assert "sweep summary" in r.stdout


@pytest.mark.skipif(
    importlib.util.find_spec("hydra_plugins.hydra_optuna_sweeper") is None,
    reason="the optional `sweep` extra (hydra-optuna-sweeper) is not installed",
)
def test_optuna_sweep_as_typed_from_another_directory(tmp_path):
    """``sweep=streaming_ft_optuna`` as typed (two trials, debug=fdr), from another working directory:
    each trial's run dir and result under logs/streaming_ft/multiruns/, the summary equal to them."""
    r = cli(
        "streaming_ft", "sweep=streaming_ft_optuna", "debug=fdr", "logger=none",
        "hydra.sweeper.n_trials=2", f"paths.cache_dir={tmp_path}/cache",
        cwd=tmp_path, timeout=600,
    )  # fmt: skip
    assert r.returncode == 0, r.stderr[-3000:]
    sweep = only_sweep_dir(tmp_path, "streaming_ft")
    summary = json.loads((sweep / "summary.json").read_text())
    assert [row["job"] for row in summary["rows"]] == ["0", "1"]
    # the summary's swept keys are those whose values differ: lr always (a continuous draw), warm-up
    # where the two trials drew different steps
    assert "streaming_ft.optimizer.lr" in summary["swept"]
    assert set(summary["swept"]) <= {"streaming_ft.optimizer.lr", "streaming_ft.warmup"}
    for row in summary["rows"]:
        result = json.loads((sweep / row["job"] / "result.json").read_text())
        got = row["metrics"]["streaming_ft.minade_1"]
        assert got == result["streaming_ft"]["minade_1"] and got > 0  # a NaN fails both
    assert "Best value" in r.stdout + r.stderr


def test_multirun_gives_each_job_its_run_dir_wandb_run_and_a_summary(tmp_path):
    r = cli(
        "sft",
        "-m",
        "seed=0,1",
        "logger=wandb",
        "trainer.max_steps=2",
        "data.num_clips=3",
        "eval_data.num_clips=2",
        "data.world.duration_s=10",
        "eval.max_windows=2",
        "eval.num_samples=1",
        "eval.max_new_tokens=4",
        f"paths.cache_dir={tmp_path}/cache",
        cwd=tmp_path,  # as typed: no sweep dir given, the run root is the working directory
        env={"WANDB_MODE": "offline"},
        timeout=420,
    )
    assert r.returncode == 0, r.stderr[-3000:]
    sweep = only_sweep_dir(tmp_path, "sft")
    for num in (0, 1):
        job = sweep / str(num)
        assert (job / "export" / "model.safetensors").is_file() and (job / "result.json").is_file()
        # its own run, finished before the next job, in the multirun's group, named by its own seed
        (run,) = (job / "wandb").glob("offline-run-*")
        recorded = offline_run(run)
        assert (recorded["group"], recorded["name"]) == (f"sft/{sweep.name}", f"sft:seed={num}")
    summary = json.loads((sweep / "summary.json").read_text())
    assert summary["swept"] == ["seed"] and [row["overrides"]["seed"] for row in summary["rows"]] == [
        "0",
        "1",
    ]
    results = [json.loads((sweep / str(n) / "result.json").read_text()) for n in (0, 1)]
    for row, result in zip(summary["rows"], results, strict=True):
        acc = row["metrics"]["coc_token_accuracy"]
        assert acc == result["coc_token_accuracy"] and 0.0 <= acc <= 1.0  # a NaN fails both
    assert "| job | seed | minade_1 |" in (sweep / "summary.md").read_text()
