"""``schema.section``: a validated section as its schema's dataclass, the object the job hands the
component that owns it; every section a shipped config gives a job converts, with the values the
YAML holds."""

import dataclasses

import pytest
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf

from flashdrive_train import cli
from flashdrive_train.paths import CONF_DIR, RECIPES_DIR
from flashdrive_train.schema import SCHEMAS, ConfigError, default_section, section
from flashdrive_train.schema.sections import DrafterSection, OptimizerSchema
from flashdrive_train.typecheck import field_types

# the sections each job reads as typed objects
TYPED = {
    "sft": ("sft", "eval", "export"),
    "streaming_ft": ("streaming_ft", "eval"),
    "drafter": ("drafter", "eval"),
    "velocity": ("velocity", "eval"),
}


def _shipped() -> list[tuple[str, list[str]]]:
    """(job, overrides): each job's default, data=physical_ai_av, debug=fdr and every experiment."""
    out = [(job, extra) for job in TYPED for extra in ([], ["data=physical_ai_av"], ["debug=fdr"])]
    return out + [(job, [o]) for job, o, _ in cli.recipes() if job in TYPED and o.startswith("experiment=")]


def test_every_shipped_section_converts_with_the_yamls_values():
    dirs = ["paths.root_dir=/r", "paths.output_dir=/r/run", "paths.cache_dir=/r/cache"]
    with initialize_config_dir(str(CONF_DIR), version_base="1.3"):
        for job, overrides in _shipped():
            cfg = compose(job, overrides=[f"hydra.searchpath=[file://{RECIPES_DIR}]", *dirs, *overrides])
            for key in TYPED[job]:
                cls = field_types(SCHEMAS[job])[key]
                typed = section(cfg, key, cls)
                assert isinstance(typed, cls)
                plain = OmegaConf.to_container(cfg[key], resolve=True)
                declared = {k: v for k, v in plain.items() if k in field_types(cls)}
                assert dataclasses.asdict(typed) == declared, (job, overrides, key)


def _drafter_yaml():
    return OmegaConf.load(CONF_DIR / "drafter.yaml")


def test_a_section_is_typed_resolved_and_keeps_undeclared_keys():
    cfg = _drafter_yaml()
    cfg.drafter.context_len = "${block}"
    cfg.drafter.note = "kept"
    d = section(cfg, "drafter", DrafterSection)
    assert d.context_len == cfg.block and isinstance(d.optimizer, OptimizerSchema)
    assert d.optimizer.warmup == 30 and isinstance(d.optimizer.warmup, float)  # its annotated type
    assert d.note == "kept" and "note" not in dataclasses.asdict(d)
    assert section(OmegaConf.to_container(cfg), "drafter", DrafterSection) == d  # a plain mapping too


def test_a_jobs_default_section_takes_overrides():
    d = default_section("drafter", "drafter", DrafterSection, optimizer={"lr": 1e-2}, context="streaming")
    yaml = section(_drafter_yaml(), "drafter", DrafterSection)
    assert d.optimizer == dataclasses.replace(yaml.optimizer, lr=1e-2)  # the rest of it: the YAML's
    assert d == dataclasses.replace(yaml, context="streaming", optimizer=d.optimizer)


@pytest.mark.parametrize(
    "key,value,message",
    [
        ("offline_cache", "???", r"drafter\.offline_cache: unset; expected a value"),
        ("context_len", "abc", r"drafter\.context_len='abc': expected int"),
    ],
)
def test_an_unset_or_mistyped_field_is_refused_naming_it(key, value, message):
    cfg = _drafter_yaml()
    cfg.drafter[key] = value
    with pytest.raises(ConfigError, match=message):
        section(cfg, "drafter", DrafterSection)
