"""Checkpoint directories: ``config.json`` + one ``model.safetensors`` or shards with an index.

Everything here works offline on a local directory. Loading is strict: a checkpoint that does not
match the module name for name and shape for shape is an error that lists every difference.
"""

from __future__ import annotations

import json
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

import torch
from safetensors import safe_open
from safetensors.torch import save_file
from torch import Tensor, nn

from flashdrive_train.model.config import VLMConfig
from flashdrive_train.model.vlm import VLM

SINGLE_FILE = "model.safetensors"
INDEX_FILE = "model.safetensors.index.json"


class CheckpointMismatchError(ValueError):
    """A state dict does not match the module it is loaded into."""


def read_config_json(path: str | Path) -> dict[str, Any]:
    """The ``config.json`` of a checkpoint directory."""
    file = Path(path) / "config.json"
    if not file.is_file():
        raise FileNotFoundError(f"no config.json in checkpoint directory {Path(path)} (looked for {file})")
    return json.loads(file.read_text())


def safetensors_files(path: str | Path) -> dict[Path, list[str] | None]:
    """Weight files of a directory: each shard with the keys the index assigns it, or the single file
    with None (no index: it holds whatever it holds)."""
    path = Path(path)
    index = path / INDEX_FILE
    if index.is_file():
        weight_map: dict[str, str] = json.loads(index.read_text())["weight_map"]
        files: dict[Path, list[str]] = {}
        for key, name in weight_map.items():
            files.setdefault(path / name, []).append(key)
        missing = [str(f) for f in files if not f.is_file()]
        if missing:
            raise FileNotFoundError(f"{index} names shards that do not exist: {', '.join(missing)}")
        return files
    if (path / SINGLE_FILE).is_file():
        return {path / SINGLE_FILE: None}
    raise FileNotFoundError(f"no weights in {path}: neither {INDEX_FILE} nor {SINGLE_FILE}")


def read_safetensors_dir(path: str | Path, device: str | torch.device = "cpu") -> dict[str, Tensor]:
    """Every tensor of a checkpoint directory, in its stored dtype."""
    state: dict[str, Tensor] = {}
    for file, keys in safetensors_files(path).items():
        with safe_open(str(file), framework="pt", device=str(device)) as f:
            stored = set(f.keys())
            if keys is not None and not set(keys) <= stored:
                absent = sorted(set(keys) - stored)
                raise CheckpointMismatchError(f"{file}: the index assigns it tensors it lacks: {', '.join(absent)}")
            for key in keys if keys is not None else sorted(stored):
                state[key] = f.get_tensor(key)
    return state


def write_safetensors_dir(
    state: Mapping[str, Tensor], path: str | Path, *, max_shard_bytes: int | None = None
) -> list[Path]:
    """Write ``state`` as one ``model.safetensors`` or, past ``max_shard_bytes``, as transformers-style
    shards ``model-0000i-of-0000n.safetensors`` plus ``model.safetensors.index.json``."""
    path = Path(path)
    path.mkdir(parents=True, exist_ok=True)
    seen: set[int] = set()
    tensors: dict[str, Tensor] = {}
    for k, v in state.items():
        v = v.detach().cpu().contiguous()
        ptr = v.untyped_storage().data_ptr()
        tensors[k] = v.clone() if ptr in seen else v  # safetensors refuses shared storage (tied weights)
        seen.add(ptr)
    shards: list[dict[str, Tensor]] = [{}]
    size = 0
    for k, v in tensors.items():
        nbytes = v.numel() * v.element_size()
        if max_shard_bytes is not None and shards[-1] and size + nbytes > max_shard_bytes:
            shards.append({})
            size = 0
        shards[-1][k] = v
        size += nbytes
    if len(shards) == 1:
        save_file(shards[0], str(path / SINGLE_FILE), metadata={"format": "pt"})
        return [path / SINGLE_FILE]
    files, weight_map = [], {}
    for i, shard in enumerate(shards, 1):
        name = f"model-{i:05d}-of-{len(shards):05d}.safetensors"
        save_file(shard, str(path / name), metadata={"format": "pt"})
        files.append(path / name)
        weight_map.update(dict.fromkeys(shard, name))
    total = sum(v.numel() * v.element_size() for v in tensors.values())
    (path / INDEX_FILE).write_text(json.dumps({"metadata": {"total_size": total}, "weight_map": weight_map}, indent=2))
    return files


def load_state_dict_strict(
    module: nn.Module, state: Mapping[str, Tensor], *, source: str, allow_missing: Iterable[str] = ()
) -> None:
    """Copy ``state`` into ``module`` (cast to each tensor's dtype, in place), or raise one error that
    names every missing key, unexpected key and mis-shaped tensor (with both shapes) and ``source``.

    ``allow_missing``: keys the checkpoint may lack (e.g. buffers rebuilt from the config); the module
    keeps its current values for them. Nothing else is ever skipped.
    """
    expected = module.state_dict()
    allowed = set(allow_missing)
    missing = [k for k in expected if k not in state and k not in allowed]
    unexpected = [k for k in state if k not in expected]
    wrong = [
        f"{k}: checkpoint {list(v.shape)} vs model {list(expected[k].shape)}"
        for k, v in state.items()
        if k in expected and v.shape != expected[k].shape
    ]
    if missing or unexpected or wrong:
        lines = [f"{source}: checkpoint does not match {type(module).__name__}"]
        for title, items in (("missing", missing), ("unexpected", unexpected), ("wrong shape", wrong)):
            if items:
                lines.append(f"  {title} ({len(items)}):")
                lines += [f"    {item}" for item in items]
        raise CheckpointMismatchError("\n".join(lines))
    module.load_state_dict(state, strict=False)  # keys and shapes checked above; copy_ casts dtypes


def load_vlm(
    path: str | Path, *, dtype: torch.dtype = torch.float32, device: str | torch.device = "cpu"
) -> VLM:
    """A transformers Qwen3-VL checkpoint directory (``save_pretrained`` of
    ``Qwen3VLForConditionalGeneration``) as a ``VLM`` in ``dtype`` on ``device``."""
    path = Path(path)
    cfg = VLMConfig.from_hf(read_config_json(path))
    with torch.device("meta"):
        model = VLM(cfg)
    # allocate straight in the target dtype; the VLM has no buffers that to_empty would lose
    model = model.to(dtype=dtype).to_empty(device=device)
    model.tie_weights()
    tied = {"lm_head.weight"} if cfg.tie_word_embeddings else set()
    load_state_dict_strict(model, read_safetensors_dir(path), source=str(path), allow_missing=tied)
    return model.eval()
