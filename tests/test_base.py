"""base=…: an explicit checkpoint dir, or the cached tiny base built by sft on first use."""

import logging

import pytest
from hydra import compose, initialize_config_dir
from omegaconf import open_dict

from flashdrive_train.export import read_metadata
from flashdrive_train.jobs.base import resolve_base
from flashdrive_train.model import load_vla
from flashdrive_train.paths import CONF_DIR


def job_cfg(tmp_path, *overrides, **extra):
    with initialize_config_dir(str(CONF_DIR), version_base="1.3"):
        cfg = compose(
            "describe",
            overrides=[
                f"paths.cache_dir={tmp_path}/cache",
                f"paths.output_dir={tmp_path}/run",
                f"paths.root_dir={tmp_path}",
                *overrides,
            ],
        )
    with open_dict(cfg):
        cfg.base = extra.get("base")
        cfg.base_sft_overrides = extra.get("base_sft_overrides", [])
    return cfg


def test_explicit_base_must_be_a_checkpoint(tmp_path):
    with pytest.raises(FileNotFoundError, match="base=.*nowhere.*config.json"):
        resolve_base(job_cfg(tmp_path, base=str(tmp_path / "nowhere")))


def test_real_presets_need_a_base(tmp_path):
    with pytest.raises(ValueError, match="base is required"):
        resolve_base(job_cfg(tmp_path, "model=small"))


def test_tiny_base_built_once_and_cached(tmp_path, caplog):
    cfg = job_cfg(tmp_path, base_sft_overrides=["debug=fdr"])
    with caplog.at_level(logging.INFO, logger="flashdrive_train.jobs.base"):
        path = resolve_base(cfg)
    assert "building it with `sft`" in caplog.text
    meta = read_metadata(path)
    assert meta["job"] == "sft" and (path / "tokenizer.json").is_file()
    load_vla(path)  # loads as a base
    caplog.clear()
    with caplog.at_level(logging.INFO, logger="flashdrive_train.jobs.base"):
        again = resolve_base(cfg)
    assert again == path and "using the cached tiny_base" in caplog.text
    assert read_metadata(again) == meta


def test_cache_tag_follows_the_recipe(monkeypatch):
    """A cached build is keyed by what shapes it: the composed job config (not its paths), the world
    version and the parent export; so a changed default rebuilds instead of reusing a stale base."""
    from flashdrive_train.data import world
    from flashdrive_train.jobs.base import _recipe_tag

    def tag(*overrides, parent=None):
        with initialize_config_dir(str(CONF_DIR), version_base="1.3"):
            return _recipe_tag(compose("sft", overrides=list(overrides)), parent)

    plain = tag()
    assert tag("paths.cache_dir=/elsewhere") == plain
    assert tag("sft.stage1.lr=1e-3") != plain and tag("debug=fdr") != plain
    assert tag(parent="/a") != tag(parent="/b")
    monkeypatch.setattr(world, "WORLD_VERSION", world.WORLD_VERSION + 1)
    assert tag() != plain
    world = tag()
    from flashdrive_train.model import tokens

    monkeypatch.setattr(tokens, "PROMPT_FORMAT_VERSION", tokens.PROMPT_FORMAT_VERSION + 1)
    assert tag() != world  # a new prompt format rebuilds the tiny base its prompts trained
