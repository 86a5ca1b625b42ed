"""Checkpoints: the periodic ones are kept by ``callbacks.checkpoint.keep`` (the
newest N, deleting only what the callback wrote), and those of jobs with a frozen base hold the trained
parts only (``jobs.trained_state``), the frozen ones restored from the base on resume."""

import lightning as L
import pytest
import torch
from helpers.jobs import compose_job
from hydra.utils import instantiate

from flashdrive_train.jobs import streaming_ft
from flashdrive_train.jobs.callbacks import PeriodicCheckpoint
from flashdrive_train.jobs.trained_state import TrainedStateOnly
from flashdrive_train.model.overlay import overlay_state
from flashdrive_train.model.presets import load_preset
from flashdrive_train.model.vla import AlpamayoVLA
from flashdrive_train.schema import ConfigError, default_section, validate
from flashdrive_train.schema.sections import StreamingFTSection


class Line(L.LightningModule):
    def __init__(self):
        super().__init__()
        torch.manual_seed(0)
        self.layer = torch.nn.Linear(2, 1)

    def training_step(self, batch, batch_idx):
        return self.layer(batch).pow(2).mean()

    def configure_optimizers(self):
        return torch.optim.SGD(self.parameters(), lr=1e-2)


def _fit(out, max_steps: int, keep: int, ckpt=None) -> None:
    trainer = L.Trainer(
        max_steps=max_steps,
        max_epochs=-1,
        callbacks=[PeriodicCheckpoint(str(out), keep=keep, every_n_train_steps=1)],
        logger=False,
        enable_progress_bar=False,
        enable_model_summary=False,
        accelerator="cpu",
    )
    data = torch.utils.data.DataLoader([torch.ones(2)], batch_size=1)  # one batch an epoch
    trainer.fit(Line(), data, ckpt_path=ckpt, weights_only=True)


def test_periodic_checkpoints_keep_the_newest_and_delete_only_their_own(tmp_path):
    """contract: with callbacks.checkpoint.keep=N only the newest N periodic checkpoints stay, with
    last.ckpt; files the callback did not write (sigterm, last-good, trained, an older run's step
    file in the same folder, the folder a resume came from) are left as they were."""
    out = tmp_path / "run"
    out.mkdir()
    foreign = {n: n.encode() for n in ("sigterm.ckpt", "last-good.ckpt", "trained.ckpt", "step0000001.ckpt")}
    for name, data in foreign.items():
        (out / name).write_bytes(data)
    _fit(out, 5, keep=2)
    names = {p.name for p in out.iterdir()}
    assert names == {*foreign, "step0000004.ckpt", "step0000005.ckpt", "last.ckpt"}  # main: all 5 kept
    assert all((out / n).read_bytes() == data for n, data in foreign.items())
    _fit(tmp_path / "resumed", 7, keep=2, ckpt=out / "step0000004.ckpt")
    resumed = {p.name for p in (tmp_path / "resumed").iterdir()}
    assert resumed == {"step0000006.ckpt", "step0000007.ckpt", "last.ckpt"}
    assert {p.name for p in out.iterdir()} == names  # the resumed-from run dir untouched


def test_the_default_keeps_three_and_a_bad_keep_is_refused(tmp_path):
    """contract: the callbacks group's `checkpoint` keeps the newest 3 periodic checkpoints; a keep
    that is not an int >= -1 is refused by the config check, naming callbacks.checkpoint.keep."""
    cfg = compose_job("streaming_ft", tmp_path)
    cb = instantiate(cfg.callbacks.checkpoint)
    assert isinstance(cb, PeriodicCheckpoint) and cb.save_top_k == 3 and cb.save_last  # main: -1, all kept
    with pytest.raises(ConfigError, match=r"callbacks\.checkpoint\.keep=-2: expected an int >= -1"):
        validate(compose_job("streaming_ft", tmp_path, "callbacks.checkpoint.keep=-2"))


class Tuned(TrainedStateOnly, L.LightningModule):
    trained_prefixes = ("head.",)

    def __init__(self, head: int = 2, frozen_from: str | None = "base:a"):
        super().__init__()
        torch.manual_seed(0)
        self.body = torch.nn.Linear(4, 4).requires_grad_(False)
        self.head = torch.nn.Linear(4, head)
        self.frozen_from = frozen_from


def test_trained_state_leaves_the_frozen_parts_out_and_loads_strictly_for_the_trained_ones():
    """contract: a TrainedStateOnly module's state_dict holds the trained parts only; loading refuses
    a missing trained tensor, a wrong shape or an unknown key (naming them), accepts absent frozen
    ones (they are the base's) and a full checkpoint's; a trained parameter outside the trained
    prefixes, and a checkpoint of another base, are refused."""
    module = Tuned()
    state = module.state_dict()
    assert set(state) == {"head.weight", "head.bias"}
    other = Tuned()
    other.head.weight.data.zero_()
    other.load_state_dict(state)
    assert torch.equal(other.head.weight, module.head.weight)
    with pytest.raises(RuntimeError, match=r"missing trained tensors head\.bias"):
        other.load_state_dict({"head.weight": state["head.weight"]})
    shapes = r"wrong shapes head\.weight \(checkpoint \[2, 4\], model \[3, 4\]\)"
    with pytest.raises(RuntimeError, match=shapes):
        Tuned(head=3).load_state_dict({**state, "head.bias": torch.zeros(3)})
    with pytest.raises(RuntimeError, match=r"keys this model does not have neck\.weight"):
        other.load_state_dict({**state, "neck.weight": torch.zeros(1)})
    full = {**state, "body.weight": torch.ones(4, 4), "body.bias": torch.ones(4)}
    other.load_state_dict(full)  # a checkpoint written before: its frozen tensors load too
    assert torch.equal(other.body.weight, torch.ones(4, 4))
    module.body.requires_grad_(True)
    with pytest.raises(RuntimeError, match=r"body\.weight, body\.bias are trained but not under"):
        module.state_dict()
    ckpt: dict = {}
    Tuned().on_save_checkpoint(ckpt)
    Tuned().on_load_checkpoint(ckpt)
    with pytest.raises(ValueError, match=r"fingerprint base:a, but this run's base has base:b"):
        Tuned(frozen_from="base:b").on_load_checkpoint(ckpt)


def test_a_streaming_ft_checkpoint_holds_the_trained_parts_only():
    """contract: streaming_ft's Lightning state is exactly its export's tensors (expert and action
    projections), whose parameters are all the module's trainable ones; no frozen VLM tensor."""
    model = AlpamayoVLA(load_preset("tiny"))
    ft = default_section("streaming_ft", "streaming_ft", StreamingFTSection)
    module = streaming_ft.StreamingFTModule(model, ft, total_steps=1, seed=0)
    state = module.state_dict()
    assert {k.removeprefix("model.") for k in state} == set(overlay_state(model))  # main: the VLM too
    params = dict(module.named_parameters())
    trainable = sum(p.numel() for p in module.parameters() if p.requires_grad)
    assert sum(v.numel() for k, v in state.items() if k in params) == trainable
    assert trainable < sum(p.numel() for p in module.parameters()) / 4


@pytest.mark.slow
def test_streaming_ft_resumes_exactly_from_a_checkpoint_without_the_vlm(ft_setup):
    """contract: a real streaming_ft run's periodic checkpoints hold only the expert's and the
    projections' parameters (as many as the model trains) and the newest 3 stay; a resume from one
    exports the same expert, bit for bit, as the uninterrupted run; a resume on another base is
    refused (the frozen VLM would differ)."""
    from helpers.jobs import compose_ft

    from flashdrive_train.jobs.common import vla_config
    from flashdrive_train.model import save_vla
    from flashdrive_train.model.loading import read_safetensors_dir

    tmp, _, base = ft_setup
    run = [f"base={base}", "trainer.max_steps=4", "callbacks.checkpoint.every_n_train_steps=1"]
    a, b = tmp / "slim_straight", tmp / "slim_resumed"
    streaming_ft.run(compose_ft(tmp, *run, f"paths.output_dir={a}"))
    kept = sorted(p.name for p in (a / "checkpoints").glob("step*.ckpt"))
    assert kept == ["step0000002.ckpt", "step0000003.ckpt", "step0000004.ckpt"]
    ckpt = torch.load(a / "checkpoints" / "step0000002.ckpt", map_location="cpu", weights_only=True)
    model = AlpamayoVLA(vla_config(compose_ft(tmp)))
    trained = {n: p for n, p in model.named_parameters() if streaming_ft.trained_part(n)}
    params = {k.removeprefix("model."): v for k, v in ckpt["state_dict"].items()}
    assert not any(k.startswith("vlm.") for k in params)
    assert sum(params[n].numel() for n in trained) == sum(p.numel() for p in trained.values())
    streaming_ft.run(
        compose_ft(tmp, *run, f"ckpt_path={a}/checkpoints/step0000002.ckpt", f"paths.output_dir={b}")
    )
    x, y = read_safetensors_dir(a / "export"), read_safetensors_dir(b / "export")
    assert set(x) == set(y) and all(torch.equal(x[k], y[k]) for k in x)
    torch.manual_seed(1)
    save_vla(AlpamayoVLA(vla_config(compose_ft(tmp))), tmp / "other_base")
    (tmp / "other_base" / "tokenizer.json").write_bytes((base / "tokenizer.json").read_bytes())
    other = [f"base={tmp}/other_base", "trainer.max_steps=4", f"paths.output_dir={tmp}/slim_other"]
    with pytest.raises(ValueError, match=r"trained on the base with fingerprint .* resume with base="):
        streaming_ft.run(compose_ft(tmp, *other, f"ckpt_path={a}/checkpoints/step0000002.ckpt"))
