"""A job's section as the typed object its components take, from the job's own YAML defaults."""

from typing import Any, TypeVar

from omegaconf import OmegaConf

from flashdrive_train.paths import CONF_DIR
from flashdrive_train.schema import section

T = TypeVar("T")


def conf_section(job: str, key: str, cls: type[T], **overrides: Any) -> T:
    """``key``'s section of ``conf/<job>.yaml`` as its schema ``cls``, with ``overrides`` merged in
    (a nested section's as a mapping: ``optimizer={"lr": 1e-2}``)."""
    node = OmegaConf.merge(OmegaConf.load(CONF_DIR / f"{job}.yaml")[key], overrides)
    return section({key: node}, key, cls)
