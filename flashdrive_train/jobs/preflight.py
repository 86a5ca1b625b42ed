"""The paths a job will read, checked when it starts (``common.start``), before it prepares data, builds
a cached base or loads a weight: each exists and is of its kind, so a mistyped ``ckpt_path`` fails in a
second, not after minutes of prepare and a base build. What each holds is checked where it is read
(``Base.check``, ``Base.check_overlay``), except the checkpoint, whose check is cheap (``ckpt_check``)."""

from __future__ import annotations

from pathlib import Path

from omegaconf import DictConfig

from ..ckpt_check import LIGHTNING_NAMES, check_checkpoint_file
from ..data.prepared_folder import check_prepared_dir

# key -> what the folder it names must be (a checkpoint or export: config.json and weights)
CHECKPOINT_DIRS = {
    "base": "an Alpamayo checkpoint directory (config.json + *.safetensors), e.g. a local "
    "Alpamayo-R1-10B or a run's export/",
    "backbone": "a Hugging Face-layout Qwen3-VL folder (config.json, tokenizer.json, "
    "preprocessor_config.json)",
    "streaming_ft": "a `streaming_ft` export directory (config.json + model.safetensors)",
    "drafter": "a `drafter` export directory (config.json + model.safetensors)",
}


def _folder_problem(key: str, value: str, what: str) -> str | None:
    path = Path(value)
    if not path.exists():
        return f"{key}={value}: no such folder; expected {what}"
    if not path.is_dir():
        return f"{key}={value} is a file; expected {what}"
    if not (path / "config.json").is_file():
        return f"{key}={value} has no config.json; expected {what}"
    return None


def check_inputs(cfg: DictConfig) -> None:
    """Refuse a job whose input paths are missing or of the wrong kind, naming every one: ``ckpt_path``
    (a whole checkpoint of this job), ``base``, ``backbone`` and the ``streaming_ft`` / ``drafter``
    exports (folders with a config.json), ``data.root`` (a PhysicalAI-AV copy) and ``data.prepared_dir``
    / ``eval_data.prepared_dir`` (new, empty or prepare's own)."""
    problems = []
    for key, what in CHECKPOINT_DIRS.items():
        value = cfg.get(key)
        if isinstance(value, str) and value:  # streaming_ft/drafter are sections in their own jobs
            problems.append(_folder_problem(key, value, what))
    data = cfg.get("data") or {}
    root = data.get("root")
    if data.get("source") == "physical_ai_av" and root and not Path(root).is_dir():
        problems.append(f"data.root={root}: no such folder; expected a local copy of PhysicalAI-AV")
    problems = [p for p in problems if p]
    if problems:
        many = "cannot start:\n  " + "\n  ".join(problems)
        raise FileNotFoundError(many if len(problems) > 1 else problems[0])
    for section in ("data", "eval_data"):
        prepared = (cfg.get(section) or {}).get("prepared_dir")
        if prepared:
            check_prepared_dir(Path(prepared), f"{section}.prepared_dir")
    ckpt = cfg.get("ckpt_path")
    if ckpt and str(ckpt) not in LIGHTNING_NAMES:
        check_checkpoint_file(ckpt, job=cfg.get("job"))
