"""A ``streaming_ft`` export: an overlay of the action head (``EXPERT_PARTS``), written with its
``config.json``, checked against the base it is applied to (``Base.check_overlay``) and copied onto a
model loaded from that base (``Base.load``)."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from .alpamayo_config import alpamayo_config
from .config import VLAConfig
from .loading import (
    CheckpointMismatchError,
    read_config_json,
    read_safetensors_dir,
    stored_tensors,
    write_safetensors_dir,
)
from .provenance import check_kind, check_recorded_base, iter_tensors, nonfinite, refuse_nonfinite
from .vla import EXPERT_PARTS, AlpamayoVLA

# config.json keys that shape the action head's tensors or what they mean: an overlay's must equal
# those its base's config gives (dtype, diffusion steps, window and image budget may differ)
OVERLAY_CONFIG_KEYS = (
    "architectures",
    "model_type",
    "vlm_config",
    "vocab_size",
    "traj_vocab_size",
    "traj_token_start_idx",
    "tokens_per_history_traj",
    "tokens_per_future_traj",
    "expert_cfg",
    "expert_non_causal_attention",
    "action_in_proj_cfg",
    "action_out_proj_cfg",
    "action_space_cfg",
)


def overlay_state(model: AlpamayoVLA) -> dict[str, torch.Tensor]:
    """What a streaming_ft export holds: every state entry of the action head (``EXPERT_PARTS``)."""
    return {k: v for k, v in model.state_dict().items() if k.split(".", 1)[0] in EXPERT_PARTS}


def save_overlay(model: AlpamayoVLA, path: str | Path) -> Path:
    """Write ``overlay_state(model)`` and its ``config.json`` (the job adds ``metadata.json``)."""
    path = Path(path)
    write_safetensors_dir(overlay_state(model), path)
    (path / "config.json").write_text(json.dumps(alpamayo_config(model.cfg, torch.float32), indent=2))
    return path


def _flat(d: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in d.items():
        if isinstance(v, dict) and v:
            out.update(_flat(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


@dataclass(frozen=True)
class Overlay:
    """A streaming_ft export checked against the base folder ``base`` (``check``), given as ``arg=``."""

    path: Path
    base: Path
    arg: str = "overlay"

    @classmethod
    def check(
        cls,
        path: str | Path,
        base: Path,
        cfg: VLAConfig,
        fingerprint: str,
        model: AlpamayoVLA,
        *,
        arg: str = "overlay",
    ) -> Overlay:
        """Refuse an overlay that does not belong to ``base`` (of config ``cfg``, fingerprint
        ``fingerprint``, ``model`` built from it on the meta device), naming both folders: another job's
        export; a config.json whose architecture fields differ from the base's; a tensor set other than
        exactly the action head's (``overlay_state`` of the model, names and shapes, from the headers); a
        recorded base fingerprint other than the base's (``provenance``). Reads no weight: finiteness is
        checked where they are read (``check_values``, ``copy_onto``)."""
        overlay = Path(path)
        check_kind(overlay, "streaming_ft", arg)
        _check_config(overlay, base, cfg, arg)
        _check_tensors(overlay, base, model, arg)
        check_recorded_base(overlay, base, fingerprint, "streaming_ft", arg)
        return cls(overlay, base, arg)

    def check_values(self) -> Overlay:
        """Every tensor of the overlay is finite (read one tensor at a time)."""
        refuse_nonfinite(self.path, nonfinite(iter_tensors(self.path)), self.arg, self.base)
        return self

    def copy_onto(self, model: AlpamayoVLA) -> list[str]:
        """Read the overlay, refuse NaN/inf in what was read, copy it onto ``model`` (loaded from the
        base). Returns the names copied."""
        state = read_safetensors_dir(self.path)
        refuse_nonfinite(self.path, nonfinite(state), self.arg, self.base)
        own = model.state_dict()
        with torch.no_grad():
            for k, v in state.items():
                own[k].copy_(v)
        return sorted(state)


def _check_config(overlay: Path, base: Path, cfg: VLAConfig, arg: str) -> None:
    d = read_config_json(overlay)
    want = json.loads(json.dumps(alpamayo_config(cfg)))  # the JSON form: tuples as lists
    have_flat = _flat({k: d.get(k) for k in OVERLAY_CONFIG_KEYS})
    want_flat = _flat({k: want.get(k) for k in OVERLAY_CONFIG_KEYS})

    def shown(d: dict[str, Any], k: str) -> str:
        return repr(d[k]) if k in d else "absent"

    diffs = [
        f"{k}: overlay {shown(have_flat, k)}, base {shown(want_flat, k)}"
        for k in sorted(set(have_flat) | set(want_flat))
        if have_flat.get(k) != want_flat.get(k)
    ]
    if diffs:
        raise CheckpointMismatchError(
            f"{arg}={overlay}: its config.json is not of base={base}'s architecture ({len(diffs)} fields "
            "differ):\n  " + "\n  ".join(diffs[:10])
        )


def _check_tensors(overlay: Path, base: Path, model: AlpamayoVLA, arg: str) -> None:
    expected = {k: tuple(v.shape) for k, v in overlay_state(model).items()}
    stored = {k: tuple(v.shape) for k, v in stored_tensors(overlay).items()}
    missing = sorted(set(expected) - set(stored))
    unexpected = sorted(set(stored) - set(expected))
    wrong = [
        f"{k}: overlay {list(stored[k])}, base {list(want)}"
        for k, want in expected.items()
        if stored.get(k, want) != want
    ]
    if missing or unexpected or wrong:
        lines = [f"{arg}={overlay}: not the action-head overlay ({', '.join(EXPERT_PARTS)}) of base={base}"]
        for title, items in (("missing", missing), ("unexpected", unexpected), ("wrong shape", wrong)):
            if items:
                more = f" (+{len(items) - 5} more)" if len(items) > 5 else ""
                lines.append(f"  {title} ({len(items)}): {', '.join(items[:5])}{more}")
        raise CheckpointMismatchError("\n".join(lines))
