"""Checkpoint directories: ``config.json`` + one ``model.safetensors`` or shards with an index.

Everything here works offline on a local directory. Loading is strict: a checkpoint that does not
match the module name for name and shape for shape is an error that lists every difference.
"""

from __future__ import annotations

import contextlib
import json
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from safetensors import SafetensorError, safe_open
from safetensors.torch import save_file
from torch import Tensor, nn

from flashdrive_train.files import CorruptFileError, read_json_object, size_of
from flashdrive_train.model.config import VLMConfig
from flashdrive_train.model.vlm import VLM
from flashdrive_train.progress import track

SINGLE_FILE = "model.safetensors"
INDEX_FILE = "model.safetensors.index.json"


class CheckpointMismatchError(ValueError):
    """A state dict does not match the module it is loaded into."""


def read_config_json(path: str | Path) -> dict[str, Any]:
    """The ``config.json`` of a checkpoint directory."""
    file = Path(path) / "config.json"
    if not file.is_file():
        raise FileNotFoundError(f"no config.json in checkpoint directory {Path(path)} (looked for {file})")
    return read_json_object(file, "a checkpoint's config.json")


def _weight_map(index: Path) -> dict[str, str]:
    """The index's tensor name -> shard file name, checked to be that."""
    expected = 'a safetensors index: {"weight_map": {tensor name: shard file name}}'
    weight_map = read_json_object(index, expected).get("weight_map")
    if not isinstance(weight_map, dict) or not weight_map:
        raise CorruptFileError(f"{index}: weight_map is {weight_map!r}; expected {expected}, not empty")
    bad = [f"{k!r}: {v!r}" for k, v in weight_map.items() if not (isinstance(v, str) and v)]
    if bad:
        raise CorruptFileError(f"{index}: weight_map entries {bad[:3]} name no shard; expected {expected}")
    return weight_map


@contextlib.contextmanager
def open_safetensors(file: Path, device: str | torch.device = "cpu") -> Iterator[Any]:
    """``safe_open`` on one weight file; a file whose header does not parse or whose data does not cover
    what the header describes (truncated, garbage) is a ``CorruptFileError`` naming it."""
    try:
        handle = safe_open(str(file), framework="pt", device=str(device))
    except SafetensorError as err:
        raise CorruptFileError(
            f"{file}: not a readable safetensors file ({err}; {size_of(file)}); expected an 8-byte header "
            "length, a JSON header and the tensor data it describes. The file is truncated or damaged: "
            "copy or download it again"
        ) from None
    with handle as f:
        yield f


def safetensors_files(path: str | Path) -> dict[Path, list[str] | None]:
    """Weight files of a directory: each shard with the keys the index assigns it, or the single file
    with None (no index: it holds whatever it holds)."""
    path = Path(path)
    index = path / INDEX_FILE
    if index.is_file():
        weight_map = _weight_map(index)
        outside = sorted({n for n in weight_map.values() if Path(n).name != n or n in (".", "..")})
        if outside:
            raise CorruptFileError(
                f"{index} names shards outside its folder ({', '.join(map(repr, outside[:3]))}); expected "
                f"plain file names of shards in {path}"
            )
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


@dataclass(frozen=True)
class StoredTensor:
    """One tensor of a checkpoint directory as its file's header describes it (no data read)."""

    file: Path
    shape: tuple[int, ...]
    dtype: str  # safetensors' name: "BF16", "F32", ...


def stored_tensors(path: str | Path) -> dict[str, StoredTensor]:
    """Name -> (file, shape, dtype) of every tensor in a checkpoint directory, read from the headers
    only, so a wrong checkpoint is reported before any weight is allocated or read."""
    out: dict[str, StoredTensor] = {}
    for file, keys in safetensors_files(path).items():
        with open_safetensors(file) as f:
            for key in _indexed_keys(file, f, keys):
                sl = f.get_slice(key)
                out[key] = StoredTensor(file, tuple(sl.get_shape()), sl.get_dtype())
    return out


def _indexed_keys(file: Path, f, keys: list[str] | None) -> list[str]:
    """The tensors to read from an open shard: those the index assigns it (all present, else an error
    naming the shard and the absent ones), or every tensor of an unindexed file."""
    stored = set(f.keys())
    if keys is None:
        return sorted(stored)
    absent = sorted(set(keys) - stored)
    if absent:
        raise CheckpointMismatchError(f"{file}: the index assigns it tensors it lacks: {', '.join(absent)}")
    return list(keys)


def read_safetensors_dir(path: str | Path, device: str | torch.device = "cpu") -> dict[str, Tensor]:
    """Every tensor of a checkpoint directory, in its stored dtype."""
    state: dict[str, Tensor] = {}
    for file, keys in track(safetensors_files(path).items(), f"loading {Path(path)}", unit="shards"):
        with open_safetensors(file, device) as f:
            for key in _indexed_keys(file, f, keys):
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
    (path / INDEX_FILE).write_text(
        json.dumps({"metadata": {"total_size": total}, "weight_map": weight_map}, indent=2)
    )
    return files


def load_state_dict_strict(
    module: nn.Module, state: Mapping[str, Tensor], *, source: str, allow_missing: Iterable[str] = ()
) -> None:
    """Copy ``state`` into ``module`` (cast to each tensor's dtype, in place), or raise one error that
    names every missing key, unexpected key and mis-shaped tensor (with both shapes) and ``source``.

    ``allow_missing``: keys the checkpoint may lack (e.g. buffers rebuilt from the config); the module
    keeps its current values for them. Nothing else is ever skipped.
    """
    check_shapes(
        module, {k: tuple(v.shape) for k, v in state.items()}, source=source, allow_missing=allow_missing
    )
    module.load_state_dict(state, strict=False)  # keys and shapes checked above; copy_ casts dtypes


def check_shapes(
    module: nn.Module, shapes: Mapping[str, Sequence[int]], *, source: str, allow_missing: Iterable[str] = ()
) -> None:
    """Raise one ``CheckpointMismatchError`` naming ``source`` and every missing key, unexpected key
    and mis-shaped tensor (both shapes) of a checkpoint's ``shapes`` against ``module`` (which may be
    on the meta device: only names and shapes are compared)."""
    expected = module.state_dict()
    allowed = set(allow_missing)
    missing = [k for k in expected if k not in shapes and k not in allowed]
    unexpected = [k for k in shapes if k not in expected]
    wrong = [
        f"{k}: checkpoint {list(v)} vs model {list(expected[k].shape)}"
        for k, v in shapes.items()
        if k in expected and tuple(v) != tuple(expected[k].shape)
    ]
    if missing or unexpected or wrong:
        lines = [f"{source}: checkpoint does not match {type(module).__name__}"]
        for title, items in (("missing", missing), ("unexpected", unexpected), ("wrong shape", wrong)):
            if items:
                lines.append(f"  {title} ({len(items)}):")
                lines += [f"    {item}" for item in items]
        raise CheckpointMismatchError("\n".join(lines))


# safetensors' names of the floating dtypes (a floating parameter must be stored as one of them)
FLOAT_DTYPES = frozenset({"F64", "F32", "F16", "BF16", "F8_E4M3", "F8_E5M2"})


def check_stored(
    module: nn.Module,
    stored: Mapping[str, StoredTensor],
    *,
    source: str,
    allow_missing: Iterable[str] = (),
) -> None:
    """``check_shapes``, then every stored tensor's kind against the module's: a floating parameter
    or buffer stored as an integer (or the reverse) is refused naming the tensor, its shard and both
    dtypes, from the headers, before any weight is read."""
    check_shapes(module, {k: v.shape for k, v in stored.items()}, source=source, allow_missing=allow_missing)
    expected = module.state_dict()

    def want(t: Tensor) -> str:
        return "a floating dtype" if t.is_floating_point() else str(t.dtype).removeprefix("torch.")

    wrong = [
        f"{k} in {spec.file.name}: stored as {spec.dtype}, expected {want(expected[k])}"
        for k, spec in stored.items()
        if (spec.dtype in FLOAT_DTYPES) != expected[k].is_floating_point()
    ]
    if wrong:
        raise CheckpointMismatchError(
            f"{source}: {len(wrong)} tensors of the wrong kind (floating point vs integer), e.g. "
            + "; ".join(wrong[:5])
            + ". The checkpoint was written wrong or edited: copy or download it again"
        )


def _finite(t: Tensor) -> bool:
    """No NaN or inf in ``t``. A NaN or inf makes the sum non-finite, and the sum costs a thirtieth of
    ``isfinite`` (0.3 vs 10 ns per element on a CPU core); a sum of finite values that overflows
    (fp16) falls back to the exact test."""
    return bool(torch.isfinite(t.sum())) or bool(torch.isfinite(t).all())


def load_into_meta(
    module: nn.Module,
    stored: Mapping[str, StoredTensor],
    *,
    dtype_for: Callable[[str], torch.dtype],
    device: str | torch.device = "cpu",
) -> None:
    """Fill a module built on the meta device with a checkpoint's tensors, one tensor at a time.

    Each tensor is read from its shard (``safe_open``, one file open at a time) and converted straight
    to ``dtype_for(name)`` on ``device`` (floating tensors; others keep their dtype), then assigned as
    the module's parameter or buffer (``load_state_dict(assign=True)``, so no second copy is made and
    a bf16 tensor loaded as bf16 is never widened). Names and shapes must have been checked
    (``check_stored``); tensors the checkpoint lacks stay on the meta device for the caller. A floating
    tensor holding NaN or inf (after the cast: an fp32 value past fp16's range is one) is refused
    naming it and its shard, once that shard is read.
    """
    by_file: dict[Path, list[str]] = {}
    for key, spec in stored.items():
        by_file.setdefault(spec.file, []).append(key)
    state: dict[str, Tensor] = {}
    where = next(iter(by_file)).parent if by_file else "checkpoint"
    for file, keys in track(by_file.items(), f"loading {where}", unit="shards"):
        with open_safetensors(file, device) as f:
            for key in keys:
                t = f.get_tensor(key)
                state[key] = t.to(dtype_for(key)) if t.is_floating_point() else t
        bad = [k for k in keys if state[k].is_floating_point() and not _finite(state[k])]
        if bad:
            more = f" and {len(bad) - 5} more" if len(bad) > 5 else ""
            raise CheckpointMismatchError(
                f"{file.parent}: {len(bad)} tensors hold NaN or inf, e.g. {', '.join(bad[:5])}{more} (in "
                f"{file.name}); expected finite weights: the file is damaged or a run that diverged wrote it"
            )
    module.load_state_dict(state, strict=False, assign=True)


def materialize_meta_buffers(
    module: nn.Module, *, dtype_for: Callable[[str], torch.dtype], device: str | torch.device = "cpu"
) -> list[str]:
    """Replace every buffer still on the meta device with an uninitialised one (for the caller to
    rebuild); returns their names. A parameter still on meta is a bug and raises."""
    left = [n for n, p in module.named_parameters() if p.is_meta]
    if left:
        raise RuntimeError(f"parameters left unloaded: {left[:5]}")
    names = []
    for name, buf in list(module.named_buffers()):
        if buf.is_meta:
            owner, _, leaf = name.rpartition(".")
            sub = module.get_submodule(owner) if owner else module
            sub._buffers[leaf] = torch.empty(buf.shape, dtype=dtype_for(name), device=device)
            names.append(name)
    return names


def load_vlm(
    path: str | Path, *, dtype: torch.dtype = torch.float32, device: str | torch.device = "cpu"
) -> VLM:
    """A transformers Qwen3-VL checkpoint directory (``save_pretrained`` of
    ``Qwen3VLForConditionalGeneration``) as a ``VLM`` in ``dtype`` on ``device``."""
    path = Path(path)
    cfg = VLMConfig.from_hf(read_config_json(path), str(path / "config.json"))
    with torch.device("meta"):
        model = VLM(cfg)
    stored = stored_tensors(path)
    tied = {"lm_head.weight"} if cfg.tie_word_embeddings else set()
    check_stored(model, stored, source=str(path), allow_missing=tied)
    if cfg.tie_word_embeddings:
        stored = {k: v for k, v in stored.items() if k != "lm_head.weight"}
    load_into_meta(model, stored, dtype_for=lambda _: dtype, device=device)
    model.tie_weights()
    materialize_meta_buffers(model, dtype_for=lambda _: dtype, device=device)  # the VLM has none
    return model.eval()
