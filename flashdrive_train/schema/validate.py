"""``validate(cfg, job)``: a composed config merged into its job's schema, every type, range and choice
checked, and one ``ConfigError`` naming every bad key; ``section(cfg, key, cls)``: one validated
section as its schema's dataclass, for the component that owns it (``default_section``: a job's own
defaults as one, for code that builds a component without composing a job)."""

from __future__ import annotations

import dataclasses
import functools
import typing
from collections.abc import Mapping
from typing import Any, TypeVar

from omegaconf import MISSING, DictConfig, ListConfig, OmegaConf
from omegaconf.errors import ConfigKeyError, MissingMandatoryValue, OmegaConfBaseException, ValidationError

from ..paths import CONF_DIR
from ..typecheck import UNIONS, field_types, type_name
from . import sections
from .checks import ConfigError, is_interpolation
from .sections import SCHEMAS, JobSchema

T = TypeVar("T")


def _plain(node: Any) -> Any:
    """``node`` as plain containers, every interpolation that resolves here resolved, and the rest
    (``${hydra:…}`` before Hydra runs) kept as written: the job's own check sees them resolved."""
    if OmegaConf.is_dict(node):
        return {k: _leaf(node, k) for k in node.keys()}
    if OmegaConf.is_list(node):
        return [_leaf(node, i) for i in range(len(node))]
    return node


def _leaf(node: DictConfig | ListConfig, key: Any) -> Any:
    if OmegaConf.is_missing(node, key):
        return MISSING
    try:
        value = node[key]
    except OmegaConfBaseException:
        return node._get_node(key)._value()  # the interpolation as written
    if OmegaConf.is_config(value) and OmegaConf.is_interpolation(node, key):
        # a whole section taken from another (eval_data.world: ${data.world}) is checked there, once
        return node._get_node(key)._value()
    return _plain(value)


def _field_type(cls: type, path: str) -> Any:
    """The annotated type at ``path`` (``a.b[0].c``) below dataclass ``cls``; None if not found."""
    tp: Any = cls
    for part in path.replace("[", ".[").split("."):
        if not part:
            continue
        origin, args = typing.get_origin(tp), typing.get_args(tp)
        if origin in UNIONS:  # X | None: look inside X
            inner = [a for a in args if a is not type(None)]
            tp = inner[0] if len(inner) == 1 else tp
            origin, args = typing.get_origin(tp), typing.get_args(tp)
        if part.startswith("["):
            tp = args[0] if origin is list and args else None
        elif origin is dict:
            tp = args[1] if args else None
        elif dataclasses.is_dataclass(tp):
            tp = field_types(tp).get(part)
        else:
            return None
        if tp is None:
            return None
    return tp


def _is_closed(cls: type) -> bool:
    """The schemas (``schema.sections``) are open unless marked ``closed``; the code's own dataclasses
    (model, world) are closed: their constructors refuse an unknown key."""
    return getattr(cls, "closed", cls.__module__ != sections.__name__)


def _open_sections(node: DictConfig, cls: type) -> None:
    """Structured configs refuse unknown keys; every section but a ``closed`` one accepts them."""
    if not _is_closed(cls):
        OmegaConf.set_struct(node, False)
    for name, tp in field_types(cls).items():
        if dataclasses.is_dataclass(tp) and OmegaConf.is_dict(node._get_node(name)):
            _open_sections(node[name], tp)


@functools.cache
def _structured(cls: type) -> DictConfig:
    """``cls`` as an OmegaConf structured config, its open sections opened (merges copy it)."""
    schema = OmegaConf.structured(cls)
    _open_sections(schema, cls)
    return schema


def _type_error(cls: type, err: OmegaConfBaseException, key: str, value: Any, prefix: str) -> str:
    if isinstance(err, ConfigKeyError):
        parent = str(err.full_key).rpartition(".")[0]
        where = _field_type(cls, parent) if parent else cls
        valid = sorted(field_types(where)) if dataclasses.is_dataclass(where) else []
        return f"{prefix}{err.full_key}: unknown key; expected one of {', '.join(valid)}"
    # a whole section replaced by a scalar is reported without a key: name the section
    full_key, value = (str(err.full_key), err.value) if err.full_key else (key, value)
    tp = _field_type(cls, full_key)
    want = type_name(tp) if tp is not None else err.msg.splitlines()[0]
    return f"{prefix}{full_key}={value!r}: expected {want}"


def _type_errors(cls: type, values: Mapping[str, Any], prefix: str = "") -> dict[str, str]:
    """``values`` merged into ``cls``'s structured config: {top-level key: what is wrong below it}.
    A merge stops at its first error, so a bad key is set aside and the rest merged again."""
    fields = field_types(cls)
    extra = [k for k in values if k not in fields] if _is_closed(cls) else []
    errors = {k: f"{prefix}{k}: unknown key; expected one of {', '.join(sorted(fields))}" for k in extra}
    todo = {k: v for k, v in values.items() if k in fields}
    while todo:
        try:
            OmegaConf.merge(_structured(cls), todo)
            break
        except (ConfigKeyError, ValidationError) as err:
            key = str(err.full_key).split(".")[0].split("[")[0]
            if key not in todo:  # no key named: find the section one merge at a time
                key = next(k for k in todo if _merge_fails(cls, k, todo[k]))
            errors[key] = _type_error(cls, err, key, todo.pop(key), prefix)
    return errors


def _merge_fails(cls: type, key: str, value: Any) -> bool:
    try:
        OmegaConf.merge(_structured(cls), {key: value})
    except (ConfigKeyError, ValidationError):
        return True
    return False


def _value_errors(cls: type, values: Mapping[str, Any], prefix: str = "") -> list[str]:
    """Every field's check and every section's ``cross_checks``, below dataclass ``cls``."""
    errors = list(getattr(cls, "cross_checks", lambda v, p: [])(values, prefix))
    hints = field_types(cls)
    for f in dataclasses.fields(cls):
        if f.name not in values:
            continue
        v = values[f.name]
        if v == MISSING or is_interpolation(v):
            continue
        check, entries = f.metadata.get("check"), f.metadata.get("entries")
        want = check(v) if check and v is not None else None
        if want:
            errors.append(f"{prefix}{f.name}={v!r}: expected {want}")
        for k, x in v.items() if entries and isinstance(v, Mapping) else ():
            if want := entries(x):
                errors.append(f"{prefix}{f.name}.{k}={x!r}: expected {want}")
        if dataclasses.is_dataclass(hints[f.name]) and isinstance(v, Mapping):
            errors += _value_errors(hints[f.name], v, f"{prefix}{f.name}.")
    return errors


def _dataclass_errors(cls: type, values: Any, key: str) -> list[str]:
    """``values`` against one of the code's own dataclasses (closed): types, then construction,
    whose ``__post_init__`` checks the cross-field rules (e.g. ``model.dtype``, head sizes)."""
    if not isinstance(values, Mapping):
        return [f"{key}={values!r}: expected a mapping"]
    errors = list(_type_errors(cls, values, f"{key}.").values())
    if errors or any(is_interpolation(v) for v in values.values()):
        return errors
    try:
        cls(**values)
    except (TypeError, ValueError) as err:  # their messages name the key (``model.dtype=…``) or part
        return [str(err) if str(err).startswith(f"{key}.") else f"{key}: {err}"]
    return []


def validate(cfg: DictConfig | Mapping[str, Any], job: str | None = None) -> None:
    """Refuse ``cfg`` (``job``'s composed config; ``job`` defaults to ``cfg.job``) unless it fits
    ``SCHEMAS[job]``: every key's type, range and choice, naming each bad key, its value and what was
    expected. Keys the schema does not declare (``hydra``, a recipe's own) are not looked at."""
    job = job or cfg.get("job")
    cls = SCHEMAS.get(job, JobSchema)
    if OmegaConf.is_config(cfg):  # only the declared keys: resolving all of ``hydra`` costs time
        values = {k: _leaf(cfg, k) for k in field_types(cls) if k in cfg}
    else:
        values = dict(cfg)
    type_errors = _type_errors(cls, values)
    typed = {k: v for k, v in values.items() if k not in type_errors}
    errors = [*type_errors.values(), *_value_errors(cls, typed)]
    if not errors:  # the code's own dataclasses import torch: a cheap refusal comes first
        from ..model.config import VLAConfig

        if "model" in values:
            errors += _dataclass_errors(VLAConfig, values["model"], "model")
        world = values.get("data", {}).get("world") if isinstance(values.get("data"), Mapping) else None
        if world:
            from ..data.world import SyntheticWorldConfig

            errors += _dataclass_errors(SyntheticWorldConfig, world, "data.world")
    if errors:
        raise ConfigError("invalid config:\n  " + "\n  ".join(errors))


def section(cfg: DictConfig | Mapping[str, Any], key: str, cls: type[T]) -> T:
    """``cfg``'s section ``key`` (``drafter``, ``eval``) as an instance of its schema ``cls``
    (``DrafterSection``), nested sections as theirs: its interpolations resolved as the job's own
    reads resolve them (``OmegaConf.to_container(resolve=True)``), each value of its annotated type
    (an int in a float field is a float), a key an open section does not declare kept as an attribute.
    Every field is a setting of the YAML: one left ``???`` is a ``ConfigError`` naming it."""
    root = cfg if OmegaConf.is_config(cfg) else OmegaConf.create(dict(cfg))
    node = OmegaConf.select(root, key, throw_on_missing=False)
    if not OmegaConf.is_dict(node):
        raise ConfigError(f"invalid config:\n  {key}={node!r}: expected a section ({cls.__name__})")
    values = OmegaConf.to_container(node, resolve=True)
    try:
        return OmegaConf.to_object(OmegaConf.merge(_structured(cls), values))
    except MissingMandatoryValue as err:
        raise ConfigError(f"invalid config:\n  {key}.{err.full_key}: unset; expected a value") from None
    except (ConfigKeyError, ValidationError):
        errors = _type_errors(cls, values, f"{key}.").values()
        raise ConfigError("invalid config:\n  " + "\n  ".join(errors)) from None


def default_section(job: str, key: str, cls: type[T], **overrides: Any) -> T:
    """``key``'s section of ``conf/<job>.yaml`` (the job's own values, no recipe) as ``cls``, with
    ``overrides`` merged in (a nested section's as a mapping: ``optimizer={"lr": 1e-2}``)."""
    node = OmegaConf.merge(OmegaConf.load(CONF_DIR / f"{job}.yaml")[key], overrides)
    return section({key: node}, key, cls)
