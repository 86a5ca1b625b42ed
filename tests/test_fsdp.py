"""FSDP of the trained layers (jobs.sharding.TrainedPartsFSDP's wrapping) on two CPU ranks (gloo).

torch's FSDP1 shards on CPU with gloo (``device_id=cpu``). Each rank takes half of a batch; the
sharded expert's gradients, gathered, equal one process's gradients of the mean loss over the whole
batch (what DDP trains on), and its loss on each half equals the unsharded model's. The frozen VLM
is left out of the wrapping (``ignored_modules``) and stays whole on every rank.
"""

from __future__ import annotations

import functools
import os
import socket

import pytest
import torch
import torch.distributed as dist
import torch.multiprocessing as mp
from helpers.models import tiny_inputs, tiny_vla

from flashdrive_train.jobs.sharding import _trained_layer, frozen_modules
from flashdrive_train.model.kv_cache import KVCache
from flashdrive_train.model.vla import action_positions

BATCH = 4


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class FlowLoss(torch.nn.Module):
    """The VLA behind a forward FSDP's root unit can hook: streaming_ft's loss on given inputs."""

    def __init__(self, model):
        super().__init__()
        self.model = model

    def forward(self, actions, cache, pos, visible, noise, t):
        return self.model.flow_matching_loss(actions, cache, pos, visible, noise=noise, t=t)


def _inputs(model, rows: slice):
    input_ids, pv, grid, layouts = tiny_inputs(model, batch=BATCH)
    cache = KVCache(model.cfg.vlm.text.num_hidden_layers, input_ids.shape[1] + model.n_waypoints)
    with torch.no_grad():
        model.vlm(input_ids=input_ids, pixel_values=pv, image_grid_thw=grid, cache=cache)
    tfs = torch.tensor([lay.traj_future_start for lay in layouts])
    pos = action_positions(cache.positions, tfs, model.n_waypoints)
    g = torch.Generator().manual_seed(3)
    actions, noise = (torch.randn(BATCH, model.n_waypoints, 2, generator=g) for _ in range(2))
    t = torch.rand(BATCH, generator=g)
    # each rank's rows only: the cache sliced like a DataLoader shard would have built it
    part = KVCache(len(cache.keys), cache.capacity)
    part.write_positions(cache.positions[:, rows])
    for i, (k, v) in enumerate(zip(cache.keys, cache.values, strict=True)):
        part.update(i, k[rows], v[rows])
    visible = torch.ones(input_ids[rows].shape, dtype=torch.bool)
    return actions[rows], part, pos[:, rows], visible, noise[rows], t[rows]


def _model():
    model = tiny_vla(seed=0)
    model.vlm.requires_grad_(False)
    return model


def _rank(rank: int, world: int, port: int, out: str) -> None:
    from torch.distributed.fsdp import FullyShardedDataParallel as FSDP
    from torch.distributed.fsdp import MixedPrecision, ShardingStrategy
    from torch.distributed.fsdp.wrap import lambda_auto_wrap_policy

    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port))
    dist.init_process_group("gloo", rank=rank, world_size=world)
    torch.set_num_threads(1)
    root = FlowLoss(_model())
    full = sum(p.numel() for p in root.model.parameters() if p.requires_grad)
    ignored = frozen_modules(root)
    wrapped = FSDP(
        root,
        sharding_strategy=ShardingStrategy.SHARD_GRAD_OP,
        auto_wrap_policy=functools.partial(lambda_auto_wrap_policy, lambda_fn=_trained_layer),
        ignored_modules=ignored,
        mixed_precision=MixedPrecision(),
        device_id=torch.device("cpu"),
        use_orig_params=True,
    )
    units = [m for m in wrapped.modules() if isinstance(m, FSDP)]
    half = BATCH // world
    loss = wrapped(*_inputs(root.model, slice(rank * half, (rank + 1) * half)))
    loss.backward()
    # each rank keeps its shard of the gradients (flat pieces of the parameters' gradients)
    sharded = sum(p.grad.numel() for p in wrapped.parameters() if p.grad is not None)
    with FSDP.summon_full_params(wrapped, with_grads=True):
        grads = {
            n.replace("_fsdp_wrapped_module.", ""): p.grad.clone()
            for n, p in root.model.named_parameters()
            if p.requires_grad
        }
    torch.save(
        {
            "loss": loss.detach(),
            "grads": grads if rank == 0 else None,
            "units": len(units),
            "ignored": [type(m).__name__ for m in ignored],
            "local_grads": sharded,
            "trained": full,
        },
        f"{out}/rank{rank}.pt",
    )
    dist.destroy_process_group()


@pytest.mark.slow  # two processes importing torch: ~15 s on two cores
def test_two_cpu_ranks_shard_the_expert_and_match_one_process(tmp_path):
    mp.spawn(_rank, args=(2, _free_port(), str(tmp_path)), nprocs=2)
    ranks = [torch.load(tmp_path / f"rank{r}.pt", weights_only=False) for r in (0, 1)]
    model = _model()
    losses = [FlowLoss(model)(*_inputs(model, slice(r * 2, r * 2 + 2))) for r in (0, 1)]
    ((losses[0] + losses[1]) / 2).backward()  # DDP's objective: the mean over the ranks
    want = {n: p.grad for n, p in model.named_parameters() if p.requires_grad}
    for r in (0, 1):
        torch.testing.assert_close(ranks[r]["loss"], losses[r].detach(), rtol=0, atol=0)
    got = ranks[0]["grads"]
    assert set(got) == set(want)
    for name, g in want.items():
        torch.testing.assert_close(got[name], g, rtol=1e-5, atol=1e-6, msg=name)
    # one unit per expert layer plus the root; the VLM ignored; each rank holds about half
    assert ranks[0]["units"] == model.cfg.expert_text.num_hidden_layers + 1
    assert ranks[0]["ignored"] == ["VLM"]
    assert ranks[0]["local_grads"] + ranks[1]["local_grads"] == ranks[0]["trained"]
    assert max(r["local_grads"] for r in ranks) <= ranks[0]["trained"] // 2 + 64


@pytest.mark.parametrize("name", ["fsdp_shard_grad_op", "fsdp_full_shard"])
def test_trainer_strategy_names_build_the_trained_parts_fsdp(name):
    import lightning as L

    from flashdrive_train.jobs.sharding import TrainedPartsFSDP, register_strategies

    register_strategies()  # what build_trainer calls: importing the module registers nothing
    trainer = L.Trainer(strategy=name, accelerator="cpu", devices=1, logger=False, enable_progress_bar=False)
    assert isinstance(trainer.strategy, TrainedPartsFSDP)
    assert trainer.strategy.sharding_strategy.name == name.removeprefix("fsdp_").upper()


def _ft_run(tmp, base, name: str, strategy: str, steps: int, *extra: str):
    from helpers.cli import cli

    run = tmp / name
    r = cli(
        "streaming_ft",
        f"base={base}",
        f"paths.root_dir={tmp}",
        f"paths.cache_dir={tmp}/cache",
        "logger=none",
        "data.num_clips=3",
        "eval_data.num_clips=2",
        "data.world.duration_s=10",
        "data.batch_size=2",
        f"trainer.max_steps={steps}",
        "trainer.accelerator=cpu",
        "trainer.devices=2",
        f"trainer.strategy={strategy}",
        "streaming_ft.rollout=[3,4]",
        "streaming_ft.decode.max_new_tokens=4",
        "streaming_ft.activation_checkpointing=true",
        "eval.steps=5",
        "eval.warmup=2",
        "eval.num_samples=2",
        "eval.max_new_tokens=4",
        "eval.max_clips=1",
        f"hydra.run.dir={run}",
        *extra,
        timeout=900,
    )
    assert r.returncode == 0, r.stderr[-4000:]
    return run


@pytest.mark.slow  # four two-rank CPU runs, ~1-2 min each on two cores
def test_streaming_ft_under_fsdp_exports_the_ddp_weights_and_resumes_exactly(ft_setup):
    """The job with trainer.strategy=fsdp_shard_grad_op on two CPU ranks: its export equals the same
    run's under DDP (float tolerance: reduce-scatter and all-reduce sum in other orders); its
    checkpoint holds the trained parts whole (the export's values); a run stopped after step 1 and
    resumed from that sharded run's last.ckpt exports exactly the uninterrupted run's weights."""
    from safetensors.torch import load_file

    tmp, _, base = ft_setup
    fsdp = _ft_run(tmp, base, "fsdp", "fsdp_shard_grad_op", 2)
    ddp = _ft_run(tmp, base, "ddp", "ddp", 2)
    first = _ft_run(tmp, base, "fsdp_1", "fsdp_shard_grad_op", 1)
    resumed = _ft_run(
        tmp, base, "fsdp_resumed", "fsdp_shard_grad_op", 2, f"ckpt_path={first}/checkpoints/last.ckpt"
    )
    exports = {run.name: load_file(str(run / "export" / "model.safetensors")) for run in (fsdp, ddp, resumed)}
    assert set(exports["fsdp"]) == set(exports["ddp"]) and exports["fsdp"]
    for name, value in exports["ddp"].items():
        torch.testing.assert_close(exports["fsdp"][name], value, rtol=1e-5, atol=1e-6, msg=name)
    assert all(torch.equal(exports["fsdp_resumed"][k], v) for k, v in exports["fsdp"].items())
    ckpt = torch.load(fsdp / "checkpoints" / "last.ckpt", map_location="cpu", weights_only=True)["state_dict"]
    trained = {k.removeprefix("model."): v for k, v in ckpt.items()}
    assert set(trained) == set(exports["fsdp"])
    assert all(torch.equal(trained[k], v) for k, v in exports["fsdp"].items())
    moved = [
        k
        for k, v in exports["fsdp"].items()
        if not torch.equal(v, load_file(str(base / "model.safetensors"))[k])
    ]
    assert moved  # two steps trained something
