"""A base checkpoint directory resolved once (``Base.resolve``) into the one object every loader and
checker takes: its parsed ``config.json``, its ``VLAConfig``, its backbone folder and chat-token
lookup, its fingerprint; ``check`` reads every header, ``load`` the weights, and the exports applied
to it (a ``streaming_ft`` overlay, a drafter) are checked against it once (``check_overlay``,
``check_drafter``).

A released Alpamayo-R1 / 1.5 ``config.json`` (what NVIDIA's ``save_pretrained`` writes) names its
backbone by hub id (``vlm_name_or_path``) and carries the expert / action-head settings under
``*_cfg`` keys; the backbone's shapes, tokenizer and image processor come from that backbone's folder
(``model/backbone.py``). It is parsed directly (``alpamayo_config``), never through Alpamayo's config
class (which calls the network). Checkpoints this project writes use the same keys plus ``vlm_config`` (the
transformers Qwen3-VL dict of their backbone, so they need no backbone folder),
``im_start_token_id``/``im_end_token_id`` and ``flashdrive_window`` (the sample window).
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path
from typing import Any

import torch
from tokenizers import Tokenizer

from .alpamayo_config import TokenLookup, vla_config_from_alpamayo
from .backbone import Backbone, read_backbone, resolve_backbone
from .checkpoint import ALPAMAYO_1_5_OMITTED, read_vla, torch_dtype
from .checkpoint_checks import check_alpamayo_config
from .config import VLAConfig
from .config_limits import check_memory_plan
from .drafter import DrafterExport
from .loading import CheckpointMismatchError, StoredTensor, check_stored, read_config_json, stored_tensors
from .overlay import Overlay
from .provenance import base_fingerprint, is_dflash_config, read_export_metadata
from .tokenizer import load_alpamayo_tokenizer
from .vla import AlpamayoVLA


@dataclass(frozen=True)
class _Headers:
    """A base's shard headers, checked against the model built from its config on the meta device."""

    model: AlpamayoVLA  # on the meta device: the names and shapes an export must fit
    stored: dict[str, StoredTensor]


@dataclass(frozen=True, eq=False)
class Base:
    """A base checkpoint directory, resolved (``resolve``): what it is is known, nothing is read twice."""

    path: Path
    config: dict[str, Any]  # its config.json
    vla_config: VLAConfig
    backbone: Backbone | None  # the folder a release base names; None when config.json inlines vlm_config
    token_to_id: TokenLookup | None  # the chat-token lookup (the backbone's tokenizer.json), if any

    @classmethod
    def resolve(
        cls, path: str | Path, *, backbone: str | Path | None = None, token_to_id: TokenLookup | None = None
    ) -> Base:
        """Read ``path``'s config.json, resolve the backbone folder it names (``backbone``, else its
        ``vlm_name_or_path`` as a local folder or in the Hugging Face cache) and parse its VLAConfig. A
        drafter or streaming_ft export given as a base is refused before anything else is looked for,
        saying what to pass instead; so is a release base with no tokenizer anywhere. ``token_to_id``
        overrides the chat-token lookup (default: the backbone folder's tokenizer.json)."""
        path = Path(path)
        d = _base_config(path)
        found = None
        if "vlm_config" not in d:
            where = str(path / "config.json")
            found = read_backbone(
                resolve_backbone(d.get("vlm_name_or_path"), backbone=backbone, source=where)
            )
        if token_to_id is None and found is not None:
            token_to_id = found.token_to_id()
            if token_to_id is None and not (path / "tokenizer.json").is_file():
                raise _no_tokenizer(path, found)
        cfg = vla_config_from_alpamayo(d, str(path / "config.json"), backbone=found, token_to_id=token_to_id)
        return cls(path, d, cfg, found, token_to_id)

    @cached_property
    def fingerprint(self) -> str:
        """What an export trained on this base records (``provenance.base_fingerprint``)."""
        return base_fingerprint(self.path)

    def tokenizer(self) -> Tokenizer:
        """A new tokenizer of the base: ``tokenizer.json`` beside its weights (this project's
        checkpoints, ids checked), else the backbone folder's with Alpamayo's tokens added as NVIDIA adds
        them (a release folder has none); ``model.tokenizer.load_alpamayo_tokenizer`` does both."""
        folders = [self.path, *([self.backbone.path] if self.backbone else [])]
        return load_alpamayo_tokenizer(folders, self.vla_config)

    def check(self) -> Base:
        """Everything ``load`` needs before it reads a weight, without reading one (done once; jobs call
        it first, so a bad base fails before data is prepared or weights load): the tokenizer's
        added-token ids against the checkpoint's, the memory plan, and every shard's header (the index's
        files, names and shapes against the model built on the meta device). Returns the base."""
        self._checked  # noqa: B018 (a cached property: computed once, its presence the record)
        return self

    @property
    def checked(self) -> bool:
        """Whether ``check`` has passed."""
        return "_checked" in self.__dict__

    @cached_property
    def _checked(self) -> bool:
        self.tokenizer()
        self._headers  # noqa: B018 (a cached property)
        return True

    @cached_property
    def _headers(self) -> _Headers:
        check_memory_plan(self.vla_config, str(self.path / "config.json"))  # before a module is built
        with torch.device("meta"):
            model = AlpamayoVLA(self.vla_config)
        stored = stored_tensors(self.path)
        _refuse_partial_export(self.path, stored)
        check_stored(model, stored, source=str(self.path), allow_missing=ALPAMAYO_1_5_OMITTED)
        return _Headers(model, stored)

    def check_overlay(self, path: str | Path, *, arg: str = "overlay") -> Overlay:
        """A streaming_ft export checked against this base from its headers (``Overlay.check``), after
        this base's own headers; ``Overlay.check_values`` reads its tensors too."""
        model = self._headers.model
        return Overlay.check(path, self.path, self.vla_config, self.fingerprint, model, arg=arg)

    def check_drafter(self, path: str | Path, *, arg: str = "drafter") -> DrafterExport:
        """A drafter export checked against this base as its target from its headers
        (``DrafterExport.check``); ``DrafterExport.check_values`` reads its tensors too."""
        return DrafterExport.check(path, self.path, self.vla_config.vlm.text, self.fingerprint, arg=arg)

    def load(
        self,
        *,
        overlay: Overlay | None = None,
        dtype: torch.dtype | str | None = None,
        keep_fp32: Iterable[str] = (),
        device: str | torch.device = "cpu",
    ) -> AlpamayoVLA:
        """The base's VLA strictly by name and shape (``checkpoint.read_vla``: every tensor straight into
        ``dtype``, default float32, the top-level modules in ``keep_fp32`` float32), after its headers
        are checked (once), then ``overlay``'s tensors (checked against this base) copied over it."""
        if overlay is not None and overlay.base != self.path:
            raise ValueError(
                f"{overlay.arg}={overlay.path} was checked against base={overlay.base}, not {self.path}"
            )
        stored = self._headers.stored
        model = read_vla(
            self.vla_config, stored, self.config, dtype=torch_dtype(dtype), keep_fp32=keep_fp32, device=device
        )
        if overlay is not None:
            overlay.copy_onto(model)
        return model


def load_vla(
    path: str | Path,
    *,
    overlay: str | Path | None = None,
    dtype: torch.dtype | str | None = None,
    device: str | torch.device = "cpu",
    backbone: str | Path | None = None,
    token_to_id: TokenLookup | None = None,
    keep_fp32: Iterable[str] = (),
) -> AlpamayoVLA:
    """Read an Alpamayo checkpoint directory (released or this project's) into the VLA, strictly by
    name and shape, then copy ``overlay``'s tensors over it (a streaming_ft export, checked against
    this base before any weight is read). ``Base.resolve``, ``Base.check_overlay`` and ``Base.load`` in
    one call; ``backbone``/``token_to_id`` as in ``Base.resolve``, the rest as in ``Base.load``."""
    base = Base.resolve(path, backbone=backbone, token_to_id=token_to_id)
    checked = None if overlay is None else base.check_overlay(overlay)
    return base.load(overlay=checked, dtype=dtype, keep_fp32=keep_fp32, device=device)


def _no_tokenizer(base_dir: Path, backbone: Backbone | None) -> FileNotFoundError:
    looked = [str(base_dir / "tokenizer.json")] + (
        [str(backbone.path / "tokenizer.json")] if backbone else []
    )
    return FileNotFoundError(
        f"base={base_dir}: no tokenizer; looked in {', '.join(looked)}. A release checkpoint takes it from "
        "its backbone folder: set backbone=<folder> (a Hugging Face-layout Qwen3-VL folder with "
        "tokenizer.json)"
    )


def _base_config(path: Path) -> dict[str, Any]:
    """A base's ``config.json``; a drafter or streaming_ft export given as a base is refused before
    anything else is looked for (its backbone, its tokenizer), saying what to pass instead."""
    d = read_config_json(path)
    meta = read_export_metadata(path) or {}
    parent = meta.get("parent_checkpoint")
    if is_dflash_config(d) or meta.get("job") == "drafter":
        target = parent or "<its target>"
        raise CheckpointMismatchError(
            f"base={path} is a drafter export (a DFlash drafter, trained on target {target}), not a base "
            f"checkpoint: pass base={target} drafter={path}"
        )
    if meta.get("job") == "streaming_ft":
        _refuse_overlay_as_base(path, parent, "is a streaming_ft export, an overlay of the action head")
    check_alpamayo_config(d, path / "config.json")
    return d


def _refuse_overlay_as_base(path: Path, parent: str | None, what: str) -> None:
    base = parent or "<its base>"
    raise CheckpointMismatchError(
        f"base={path} {what} (trained on base {base}), not a base checkpoint: pass base={base} "
        f"streaming_ft={path} (in Python: "
        f"load_vla('{base}', overlay='{path}'))"
    )


def _refuse_partial_export(path: Path, stored: dict) -> None:
    """A checkpoint without the VLM (``vlm.*``) is an overlay, not a base."""
    if not any(k.startswith("vlm.") for k in stored):
        parts = sorted({k.split(".")[0] for k in stored})
        parent = (read_export_metadata(path) or {}).get("parent_checkpoint")
        _refuse_overlay_as_base(path, parent, f"holds only {parts} tensors, an overlay")
