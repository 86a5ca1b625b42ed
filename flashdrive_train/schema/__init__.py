"""Typed schemas of every config group, checked before a job does any work.

The YAML under ``conf/`` holds the values; these dataclasses hold only types and constraints (every
field defaults to ``???``), so no default lives in two places. ``validate(cfg, job)`` merges the
composed config into the job's schema (OmegaConf structured configs: a wrong type is refused naming
the key), then applies each field's range/choice check and the cross-field checks, and raises one
``ConfigError`` listing every bad key with its value and what was expected.

Sections are open (extra keys, e.g. ``+data.foo``, pass untyped) except where an unknown key fails
later anyway: ``trainer`` (Lightning's keyword arguments), ``model`` (``VLAConfig``) and
``data.world`` (``SyntheticWorldConfig``). The last two are typed by the code's own dataclasses,
checked after the cheap checks pass: importing them imports torch, so a bad trainer, data or job
override is refused first, in a fraction of a second.

After ``validate``, a job hands each component its own section as a typed object:
``section(cfg, "drafter", DrafterSection)`` is the ``drafter`` section as a ``DrafterSection``.
"""

from .checks import ConfigError
from .sections import SCHEMAS, TrainerSchema
from .validate import default_section, section, validate

__all__ = ["SCHEMAS", "ConfigError", "TrainerSchema", "default_section", "section", "validate"]
