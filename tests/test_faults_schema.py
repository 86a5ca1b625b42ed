"""Bad configuration is refused before any work, naming the key, the value and what was expected
(``flashdrive_train.schema``), and nothing a shipped recipe, sweep or debug config uses is refused."""

import inspect
import typing

import lightning as L
import pytest
from helpers.jobs import compose_ft
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf

from flashdrive_train import choices, cli, schema
from flashdrive_train.jobs import streaming_ft
from flashdrive_train.paths import CONF_DIR, RECIPES_DIR
from flashdrive_train.schema import ConfigError, validate
from flashdrive_train.typecheck import field_types


def refused(tmp_path, job: str, *overrides: str) -> str:
    """Run the CLI in-process with ``overrides`` and a prepare root, cache and run dir under
    ``tmp_path``; return its refusal, which must come before anything is written (no prepare, build
    or run dir: what "before any work" means; a wall-clock bound here failed on a busy machine)."""
    where = [
        f"data.prepared_root={tmp_path}/prepared",
        f"paths.cache_dir={tmp_path}/cache",
        f"hydra.run.dir={tmp_path}/run",
        f"hydra.sweep.dir={tmp_path}/sweep",
    ]
    with pytest.raises(SystemExit) as exit_info:
        cli.main([job, *overrides, *where])
    for made in ("prepared", "cache", "run", "sweep"):
        assert not (tmp_path / made).exists(), made  # no prepare, no build, no run dir
    return str(exit_info.value)


@pytest.mark.parametrize(
    "job,override,message",
    [
        ("sft", "trainer.max_steps=abc", "trainer.max_steps='abc': expected int"),
        ("sft", "data.batch_size=-1", "data.batch_size=-1: expected >= 1"),
        ("streaming_ft", "streaming_ft.rollout=[9,5]", "streaming_ft.rollout=[9, 5]: expected [lo, hi]"),
        ("sft", "model.dtype=float17", "model.dtype='float17'; expected 'float32' or 'bfloat16'"),
        ("drafter", "drafter.context=partial", "drafter.context='partial': expected one of full, streaming"),
        ("sft", "data.val_fraction=2", "data.val_fraction=2: expected in (0, 1)"),
    ],
)
def test_a_bad_override_is_refused_before_any_work(tmp_path, job, override, message):
    """contract: every config value is checked against its job's typed schema (types, ranges, choices)
    before anything runs: a bad override exits before prepare, naming the key, the
    value and what was expected."""
    text = refused(tmp_path, job, override)
    assert f"flashdrive_train {job}: invalid config" in text and message in text, text


@pytest.mark.parametrize("job", ["eval", "closed_loop"])
def test_a_table_without_rows_is_refused_before_any_work(tmp_path, job):
    """The schema refuses an empty ``rows`` (the jobs themselves do not check it again)."""
    text = refused(tmp_path, job, "~rows", "+rows={}")
    assert "rows={}: expected at least one row of engine switches" in text, text


def _composed(job: str, *overrides: str, hydra: bool = False):
    searchpath = f"hydra.searchpath=[file://{RECIPES_DIR}]"
    return compose(job, overrides=[searchpath, *overrides], return_hydra_config=hydra)


def _refusal(cfg, job: str, **values) -> str:
    """What ``validate`` says of ``cfg`` with each dotted key set (``+`` adds it). A plain copy, as a
    programmatic caller builds it: the composed ``data.world`` node is structured and would refuse a bad
    type itself (the CLI's way, tested in test_faults_cache), before ``validate`` sees it."""
    cfg = OmegaConf.create(OmegaConf.to_container(cfg))
    for key, value in values.items():
        OmegaConf.update(cfg, key.replace("__", "."), value, force_add=True)
    with pytest.raises(ConfigError) as err:
        validate(cfg, job)
    return str(err.value)


def test_every_bad_key_is_named_at_once_and_each_kind_of_value_is_checked():
    """contract: one refusal lists every bad key (types first: a range is checked on a typed value),
    covering Lightning's own choices, data.world's types and the engine's switches."""
    with initialize_config_dir(str(CONF_DIR), version_base="1.3"):
        drafter_cfg, sft_cfg, eval_cfg = _composed("drafter"), _composed("sft"), _composed("eval")
    text = _refusal(drafter_cfg, "drafter", block=1, data__batch_size=0, eval__max_windows="abc")
    for message in ("block=1: expected >= 2", "data.batch_size=0: expected >= 1", "eval.max_windows='abc'"):
        assert message in text, text
    for message, values in {
        "trainer.precision='bf17': expected one of auto": {"trainer__precision": "bf17"},
        "trainer.fast_dev_run=1.5: expected int | bool": {"trainer__fast_dev_run": 1.5},
        "trainer.foo: unknown key; expected one of": {"trainer__foo": 1},
        "data.world.duration_s='ten': expected float": {"data__world__duration_s": "ten"},
        "data.world.duraton_s: unknown key": {"data__world__duraton_s": 10},
        "model.vlm.text.hidden_size='x': expected int": {"model__vlm__text__hidden_size": "x"},
    }.items():
        assert message in (text := _refusal(sft_cfg, "sft", **values)), text
    text = _refusal(eval_cfg, "eval", eval__warmup=30, eval__steps=6)
    assert "eval.warmup=30: expected < eval.steps=6" in text, text
    assert "rows.system=" in _refusal(eval_cfg, "eval", rows__system__fusd=True)
    assert (
        "quant one of none, int8, w4a8, w4a8_reference, w4a8_fp8, w4a8_fp8_reference (not 'int4')"
        in _refusal(eval_cfg, "eval", rows__all__quant="int4")
    )
    assert "true or false for fused" in _refusal(eval_cfg, "eval", rows__all__fused="int8")
    text = _refusal(eval_cfg, "eval", engine__quant_group_size=0)
    assert "engine.quant_group_size=0: expected >= 1" in text, text


@pytest.mark.parametrize(
    "overrides,message",
    [
        (["-m", "streaming_ft.rollout=[3,5],[9,5]"], "(multirun job 1: streaming_ft.rollout=[9,5])"),
        (["sweep=streaming_ft_lr_rollout", "streaming_ft.warmup=-1"], "streaming_ft.warmup=-1: expected"),
    ],
)
def test_every_multirun_combination_is_checked_before_the_first_job(tmp_path, overrides, message):
    """contract: a multirun (-m or a sweep recipe) checks every swept combination before its first
    job starts (Hydra's basic sweeper; under Optuna each job checks its own config first)."""
    assert message in refused(tmp_path, "streaming_ft", *overrides)


def test_a_programmatic_run_is_checked_first(tmp_path):
    """contract: a job's run(cfg) checks the same schema before it writes anything (tests, train(cfg))."""
    with pytest.raises(ConfigError, match=r"data\.batch_size=0: expected >= 1"):
        streaming_ft.run(compose_ft(tmp_path, "data.batch_size=0"))
    assert not (tmp_path / "run").exists() and not (tmp_path / "cache").exists()


def test_valid_lightning_values_and_added_keys_pass():
    """contract: the trainer schema takes whatever Lightning's Trainer takes, and `+key=` additions
    outside trainer/model/data.world are left to the job; data.world keys are declared (no `+`)."""
    valid = [
        "trainer.devices=[0,1]",
        "trainer.devices='0,1'",
        "trainer.devices=-1",
        "trainer.precision=16",
        "trainer.precision=bf16-mixed",
        "+trainer.fast_dev_run=true",
        "+trainer.limit_val_batches=0.25",
        "trainer.val_check_interval=0.5",
        "trainer.deterministic=warn",
        "+trainer.max_time='00:01:00:00'",
        "data.world.duration_s=10",
        "data.world.driver.max_jerk=6",
        "+sft.note=anything",
    ]
    with initialize_config_dir(str(CONF_DIR), version_base="1.3"):
        validate(_composed("sft", *valid), "sft")


def _shipped() -> list[tuple[str, list[str]]]:
    """(job, overrides) of every job's default, data=physical_ai_av, debug=fdr and every recipe."""
    out = [(job, []) for job in cli.JOBS]
    for job in cli.JOBS:
        text = (CONF_DIR / f"{job}.yaml").read_text()
        out += [(job, ["data=physical_ai_av"])] if "  - data:" in text else []
        out += [(job, ["debug=fdr"])] if "  - debug:" in text else []
    # the Optuna sweep needs the optional sweeper plugin (test_recipes skips it too)
    return out + [(job, [override]) for job, override, _ in cli.recipes() if "optuna" not in override]


@pytest.mark.slow  # ~8 s; test_recipes checks every job and recipe's resolved config by default
def test_every_shipped_config_validates():
    """contract: every shipped recipe, sweep (each combination) and debug config fits its schema."""
    with initialize_config_dir(str(CONF_DIR), version_base="1.3"):
        for job, overrides in _shipped():
            cfg = _composed(job, *overrides, hydra=True)
            multirun = str(cfg.hydra.get("mode")).endswith("MULTIRUN")
            for run in cli._sweep_runs(cfg, overrides) if multirun else [overrides]:
                validate(_composed(job, *run), job)


def test_the_trainer_choices_are_lightnings():
    """Lightning's own Trainer signature: every keyword a config may give it (all but those
    build_trainer passes itself) and every precision it accepts, plus our "auto"."""
    params = inspect.signature(L.Trainer.__init__).parameters
    assert choices.TRAINER_KEYWORDS == tuple(k for k in params if k not in {"self", *choices.TRAINER_PASSED})
    assert set(field_types(schema.TrainerSchema)) == set(choices.TRAINER_KEYWORDS)
    literals = typing.get_args(params["precision"].annotation)
    lightning = {v for lit in literals for v in typing.get_args(lit)}
    assert set(choices.PRECISIONS) == lightning | {"auto"}
    assert OmegaConf.is_config(OmegaConf.structured(schema.SCHEMAS["eval"]))
