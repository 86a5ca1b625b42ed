"""Every real-run recipe run through the CLI as a user runs it, on NVIDIA-shaped inputs at tiny size.

The base is a release-shaped checkpoint (``helpers.release.write_release``: sharded bf16 safetensors,
no tokenizer, ``vlm_name_or_path`` a hub id resolved by ``backbone=<folder>``), the data a
PhysicalAI-AV-layout copy with the rig's 7 cameras (``physical_ai_av_writer``), of which the recipes
read 4. Each recipe runs with its own settings (prepare workers, precision, dtype, logger) except
sizes: 2 optimizer steps, batch 2, short decodes, the tiny target's layers as drafter taps, half the
clips held out; eval on 2 clips, velocity on 2 windows. Then bad inputs: each fails before any weight
is read or data is prepared, naming the file and the field, and leaves what was written alone.
"""

from __future__ import annotations

import hashlib
import json
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from helpers.cli import cli
from helpers.pai import smooth_clip
from helpers.release import write_release
from safetensors.torch import load_file

from flashdrive_train.data import physical_ai_av_writer
from flashdrive_train.data.samplers import _hash_unit
from flashdrive_train.model.cameras import CAMERAS

CLIPS = [f"c{i}" for i in range(4)]
SECONDS = 11.0  # a window needs 8 s of poses; the longest rollout (17) 1.6 s more
# trainer=default: the CPU trainer in place of the recipes' 8-GPU presets (trainer=fsdp / ddp)
SIZE = ["trainer=default", "trainer.max_steps=2", "data.batch_size=2"]
STREAMING_FT = [*SIZE, "eval.steps=6", "eval.warmup=2", "eval.max_clips=2", "eval.max_new_tokens=8"]
STREAMING_FT += ["streaming_ft.decode.max_new_tokens=8"]
DRAFTER = [*SIZE, "drafter.target_layer_ids=[0,1,2]", "drafter.decode.max_new_tokens=8"]
DRAFTER += ["eval.max_new_tokens=8", "eval.max_windows=2"]
EVAL = ["eval.max_clips=2", "eval.steps=6", "eval.warmup=2", "eval.max_new_tokens=8"]
VELOCITY = ["eval.max_windows=2", "eval.max_new_tokens=8"]
TIMES: dict[str, float] = {}  # wall seconds per run, printed at the end of the module (-s)


def half_held_out(ids: list[str]) -> float:
    """A val_fraction that holds out exactly half of ``ids`` (the split hashes each id)."""
    u = sorted(_hash_unit(c, 0) for c in ids)
    return (u[len(u) // 2 - 1] + u[len(u) // 2]) / 2


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    root = tmp_path_factory.mktemp("real_runs")
    releases = {mt: write_release(root / mt, mt) for mt in ("alpamayo_r1", "alpamayo1_5")}
    clips = [smooth_clip(c, SECONDS, seed=i) for i, c in enumerate(CLIPS)]
    physical_ai_av_writer.write_dataset(clips, root / "pav")
    yield {"root": root, "releases": releases, "pav": root / "pav", "runs": {}}
    print("\nreal-run wall times (s):", json.dumps({k: round(v, 1) for k, v in TIMES.items()}))


def inputs(world, model_type: str, data_root: Path | None = None) -> list[str]:
    rel = world["releases"][model_type]
    return [
        f"base={rel.checkpoint}",
        f"backbone={rel.backbone}",
        f"data.root={data_root or world['pav']}",
        f"data.val_fraction={half_held_out(CLIPS)}",
        f"paths.cache_dir={world['root'] / 'cache'}",
    ]


def run_job(world, name: str, job: str, *args: str, timeout: int = 600) -> dict:
    """``python -m flashdrive_train JOB ARGS`` in its own root; its result.json and run dir."""
    root = world["root"] / "runs" / name
    t = time.perf_counter()
    proc = cli(job, *args, f"paths.root_dir={root}", timeout=timeout, env={"OMP_NUM_THREADS": "1"})
    TIMES[name] = time.perf_counter() - t
    assert proc.returncode == 0, proc.stderr[-4000:]
    (run_dir,) = (root / "logs" / job / "runs").iterdir()
    return {"dir": run_dir, "result": json.loads((run_dir / "result.json").read_text())}


def recipe_run(world, recipe: str) -> dict:
    """Each recipe runs once per module: eval reuses the streaming_ft and drafter runs' exports."""
    if recipe not in world["runs"]:
        job, name = recipe.split("/")
        model_type = "alpamayo_r1" if name == "alpamayo_r1" else "alpamayo1_5"
        size = STREAMING_FT if job == "streaming_ft" else DRAFTER
        world["runs"][recipe] = run_job(
            world, recipe, job, f"experiment={recipe}", *inputs(world, model_type), *size
        )
    return world["runs"][recipe]


def check_export(run: dict, job: str) -> dict:
    export = run["dir"] / "export"
    meta = json.loads((export / "metadata.json").read_text())
    assert meta["job"] == job and meta["step"] == 2
    return meta


def test_streaming_ft_alpamayo1_5(world):
    run = recipe_run(world, "streaming_ft/alpamayo1_5")
    meta = check_export(run, "streaming_ft")
    assert meta["parent_checkpoint"] == str(world["releases"]["alpamayo1_5"].checkpoint)
    tensors = load_file(str(run["dir"] / "export" / "model.safetensors"))
    assert {k.split(".")[0] for k in tensors} == {"expert", "action_in_proj", "action_out_proj"}
    assert all(v.dtype == torch.float32 for v in tensors.values())  # fp32 masters of the trained parts
    r = run["result"]
    assert r["summary"]["clips"] == 2 and r["summary"]["windows"] == 2 * 2  # steps 2 and 4 of 6
    assert r["data_fingerprint"] == meta["data_fingerprint"]
    assert all(np.isfinite(r[s]["minade_1"]) for s in ("full_base", "streaming_base", "streaming_ft"))


@pytest.mark.slow
def test_streaming_ft_alpamayo_r1(world):
    run = recipe_run(world, "streaming_ft/alpamayo_r1")
    check_export(run, "streaming_ft")


@pytest.mark.parametrize(
    "recipe,block",
    [
        ("drafter/alpamayo1_5", 8),
        pytest.param("drafter/alpamayo1_5_b16", 16, marks=pytest.mark.slow),
        pytest.param("drafter/alpamayo_r1", 8, marks=pytest.mark.slow),
    ],
)
def test_drafter(world, recipe, block):
    """The recipes' bf16 target (model.dtype=bfloat16) through training and the closed-loop eval."""
    run = recipe_run(world, recipe)
    meta = check_export(run, "drafter")
    cfg = json.loads((run["dir"] / "export" / "config.json").read_text())
    assert meta["block_size"] == cfg["block_size"] == block
    r = run["result"]
    assert r["windows"] == 2 and 1.0 <= r["tau"] <= r["tau_ceiling"] <= block


def _eval(world, *rows: str) -> dict:
    ft = recipe_run(world, "streaming_ft/alpamayo1_5")["dir"] / "export"
    drafter = recipe_run(world, "drafter/alpamayo1_5")["dir"] / "export"
    name = "eval" + ("" if not rows else "-uncompiled")
    return run_job(
        world,
        name,
        "eval",
        "model=alpamayo1_5",
        "data=physical_ai_av",
        "model.dtype=bfloat16",
        *inputs(world, "alpamayo1_5"),
        f"streaming_ft={ft}",
        f"drafter={drafter}",
        *EVAL,
        *rows,
    )


def test_eval_uncompiled_rows(world):
    """The baseline and the all-techniques row (streaming with the streaming_ft export, speculative with
    the drafter, adaptive steps, fused) without torch.compile, which on CPU costs ~80 s a row; with no
    compile to warm up, no warm-up clip."""
    rows = ["~rows.system", "~rows.streaming", "~rows.speculative", "~rows.adaptive_steps"]
    r = _eval(world, *rows, "rows.all.compile=false", "eval.warmup_clips=0")["result"]
    assert list(r["rows"]) == ["baseline", "all"]
    assert r["meta"]["clips"] == 2 and r["meta"]["windows"] == 2 * (6 - 2)
    assert r["rows"]["all"]["tau"] >= 1.0 and r["rows"]["baseline"]["tau"] is None


@pytest.mark.slow
def test_eval_default_rows(world):
    r = _eval(world)["result"]
    assert list(r["rows"]) == ["baseline", "system", "streaming", "speculative", "adaptive_steps", "all"]
    assert r["meta"]["clips"] == 2


# slow: test_adaptive.test_velocity_job_plots_and_scores_its_proposals runs the job in the default suite
@pytest.mark.slow
def test_velocity(world):
    args = ["model=alpamayo1_5", "data=physical_ai_av", "model.dtype=bfloat16", *inputs(world, "alpamayo1_5")]
    r = run_job(world, "velocity", "velocity", *args, *VELOCITY)["result"]
    assert r["windows"] == 2 and len(r["rel_to"]) == r["num_steps"] == 8
    assert r["base"] == str(world["releases"]["alpamayo1_5"].checkpoint)


# ---- frame size: prepared frames are not resized twice ----------------------------------------------


def test_prepared_frames_give_the_raw_frames_image_tokens():
    """A release config.json has no window, so the raw frame size is the preset's; under the tiny
    pixel budget (4096) a 270x480 frame smart-resizes to 32x64, and 32x64 again to 64x96. A prepared
    frame (stored at 32x64) must give what the processor gives the raw frame: the same grid, prompt and
    pixels (before: a [1, 8, 12] grid, three times the image tokens of the layout)."""
    import dataclasses

    from helpers.models import builder_for, clip_windows

    from flashdrive_train.model.image_processing import num_image_tokens, resize_frames, resized_size
    from flashdrive_train.model.presets import load_preset
    from flashdrive_train.model.vla import AlpamayoVLA

    cfg = load_preset("tiny")
    cfg = dataclasses.replace(cfg, window=dataclasses.replace(cfg.window, image_height=270, image_width=480))
    size = resized_size(270, 480, cfg.image, cfg.vlm.vision)
    assert size == (32, 64) and resized_size(*size, cfg.image, cfg.vlm.vision) == (64, 96)
    model = AlpamayoVLA(cfg).eval()
    builder = builder_for(model)
    raw = clip_windows(model, 1)
    # prepare's resize (data.prepare.clip_to_row): the processor's uint8 bicubic antialiased path
    x = torch.from_numpy(raw[0].frames).reshape(-1, 270, 480, 3).permute(0, 3, 1, 2)
    small = resize_frames(x, *size).permute(0, 2, 3, 1).numpy()
    prepared = [dataclasses.replace(raw[0], frames=small.reshape(*raw[0].frames.shape[:2], *size, 3))]
    a, b = builder(raw), builder(prepared)
    assert a.image_grid_thw.tolist() == b.image_grid_thw.tolist() == [[1, 4, 8]] * 16
    assert torch.equal(a.input_ids, b.input_ids) and torch.equal(a.pixel_values, b.pixel_values)
    per_image = num_image_tokens(270, 480, cfg.image, cfg.vlm.vision)
    layout = builder.generation_layout()
    assert per_image == 2 and int((b.input_ids[0] == cfg.vlm.image_token_id).sum()) == 16 * per_image
    assert list(layout.input_ids).count(cfg.vlm.image_token_id) == 16 * per_image


# ---- bad input fails before training ----------------------------------------------------------------


def tree_digest(*roots: Path) -> dict[str, str]:
    return {
        str(f): hashlib.sha256(f.read_bytes()).hexdigest()
        for root in roots
        for f in sorted(root.rglob("*"))
        if f.is_file()
    }


def copy_release(world, name: str) -> Path:
    import shutil

    src = world["releases"]["alpamayo1_5"].checkpoint
    dst = world["root"] / "bad" / name
    shutil.copytree(src, dst)
    return dst


def bad_dataset(world, name: str, cameras=CAMERAS, seconds: float = SECONDS) -> Path:
    root = world["root"] / "bad" / name
    clips = [smooth_clip(c, seconds, cameras=cameras, seed=i) for i, c in enumerate(CLIPS[:2])]
    physical_ai_av_writer.write_dataset(clips, root)
    return root


def _wrong_model_type(world):
    base = copy_release(world, "wrong_type")
    d = json.loads((base / "config.json").read_text())
    (base / "config.json").write_text(json.dumps({**d, "model_type": "qwen3_vl"}))
    return {"base": base}, [str(base / "config.json"), "model_type='qwen3_vl'"]


def _missing_shard(world):
    base = copy_release(world, "missing_shard")
    (base / "model-00003-of-00005.safetensors").unlink()
    return {"base": base}, ["model.safetensors.index.json", "model-00003-of-00005.safetensors"]


def _tokenizer_ids(world):
    """A backbone tokenizer one token longer than the checkpoint's traj_token_start_idx: Alpamayo's
    added tokens land one id off the checkpoint's."""
    import shutil

    from flashdrive_train.data.world.tokenizer import write_tiny_backbone_tokenizer

    rel = world["releases"]["alpamayo1_5"]
    backbone = world["root"] / "bad" / "backbone_plus_one"
    shutil.copytree(rel.backbone, backbone)
    write_tiny_backbone_tokenizer(backbone, base_vocab_size=rel.model.cfg.tokens.base_vocab_size + 1)
    return {"backbone": backbone}, [str(backbone / "tokenizer.json")]


def _missing_camera(world):
    root = bad_dataset(world, "no_tele", cameras=[c for c in CAMERAS if c != "camera_front_tele_30fov"])
    return {"data.root": root}, ["feature_presence.parquet", "camera_front_tele_30fov"]


def _too_few_frames(world):
    root = bad_dataset(world, "short", seconds=4.0)
    return {"data.root": root}, [str(root), "too_short", "needs 80 poses (8.0 s)"]


# one CLI run each (~15-25 s on the shared cores): the default suite keeps the release folder's kind
@pytest.mark.parametrize(
    "make",
    [
        _missing_shard,
        *(
            pytest.param(m, marks=pytest.mark.slow)
            for m in (_wrong_model_type, _tokenizer_ids, _missing_camera, _too_few_frames)
        ),
    ],
)
def test_bad_input_fails_before_training(world, make):
    """Config, base folder and dataset are checked before any weight loads; the error names the file
    and the field; the prepared data and exports already written are left exactly as they were."""
    recipe_run(world, "streaming_ft/alpamayo1_5")  # a prepared folder and an export to leave alone
    written = [world["root"] / "cache" / "prepared", world["root"] / "runs"]
    before = tree_digest(*written)
    bad, names = make(world)
    args = dict(a.split("=", 1) for a in inputs(world, "alpamayo1_5"))
    args |= {k: str(v) for k, v in bad.items()}
    root = world["root"] / "bad" / f"run-{make.__name__}"
    proc = cli(
        "streaming_ft",
        "experiment=streaming_ft/alpamayo1_5",
        *(f"{k}={v}" for k, v in args.items()),
        *STREAMING_FT,
        f"paths.root_dir={root}",
        env={"OMP_NUM_THREADS": "1"},
    )
    assert proc.returncode != 0
    err = proc.stderr
    for name in names:
        assert name in err, (name, err[-3000:])
    assert "streaming_ft: base" not in err  # logged once the weights are loaded
    assert "Trainer" not in err and not list(root.rglob("export"))
    after = tree_digest(*written)
    assert {f: after.get(f) for f in before} == before  # nothing already written changed or went
