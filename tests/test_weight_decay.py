"""Every job's optimizer leaves norm gains and biases undecayed and decays every other trained weight,
decided on the real module tree by module type (the action encoder's RMSNorms at
``action_in_proj.encoder.trunk.{2,5}`` have no "norm" in their names, so a name list would decay them)."""

from helpers.models import builder_for, make_model

from flashdrive_train.jobs import drafter as drafter_job
from flashdrive_train.jobs import sft, streaming_ft
from flashdrive_train.model.drafter import Drafter, drafter_config_for
from flashdrive_train.model.vla import EXPERT_PARTS
from flashdrive_train.schema import default_section
from flashdrive_train.schema.sections import DrafterSection, SftSection, StreamingFTSection

WD = 0.05


def expected_no_decay(root) -> set[str]:
    """The oracle, by class name rather than by the implementation's type list."""
    out = set()
    for prefix, module in root.named_modules():
        for local, _ in module.named_parameters(recurse=False):
            if type(module).__name__ in ("RMSNorm", "LayerNorm") or local == "bias":
                out.add(f"{prefix}.{local}" if prefix else local)
    return out


def split(groups, root, prefix=""):
    """(decayed names, undecayed names) of the optimizer's groups, checked to be the two kinds."""
    name = {id(p): prefix + n for n, p in root.named_parameters()}
    decayed, undecayed = [], []
    for g in groups:
        (decayed if g["weight_decay"] > 0 else undecayed).extend(name[id(p)] for p in g["params"])
        assert g["weight_decay"] in (0.0, WD)
    assert len(set(decayed)) == len(decayed) and len(set(undecayed)) == len(undecayed)
    return set(decayed), set(undecayed)


def check(decayed, undecayed, trained, no_decay):
    assert decayed | undecayed == trained and not decayed & undecayed
    assert undecayed == trained & no_decay
    assert decayed == trained - no_decay
    assert len(undecayed) == len(trained & no_decay) and len(decayed) == len(trained - no_decay)


def test_streaming_ft_decays_no_norm_gain_or_bias():
    model = make_model(layers=2)
    opts = {"lr": 1e-3, "weight_decay": WD, "betas": [0.9, 0.999], "eps": 1e-8}
    ft = default_section("streaming_ft", "streaming_ft", StreamingFTSection, optimizer=opts, warmup=1)
    module = streaming_ft.StreamingFTModule(model, ft, total_steps=2, seed=0)
    opt = module.configure_optimizers()["optimizer"]
    decayed, undecayed = split(opt.param_groups, model)
    trained = {n for n, _ in model.named_parameters() if n.split(".", 1)[0] in EXPERT_PARTS}
    check(decayed, undecayed, trained, expected_no_decay(model))
    # the gains a name rule would decay, and a q/k-norm of the expert
    for k in (2, 5):
        assert f"action_in_proj.encoder.trunk.{k}.weight" in undecayed
    assert any(".q_norm." in n for n in undecayed) and any(".k_norm." in n for n in undecayed)
    assert "action_in_proj.encoder.trunk.3.weight" in decayed  # the Linear after the gain


def test_sft_decays_no_norm_gain_or_bias():
    model = make_model(layers=2)
    stage = {"lr": 1e-3, "weight_decay": WD, "warmup": 1}
    opts = default_section("sft", "sft", SftSection, stage1_fraction=0.5, stage1=stage, stage2=stage)
    opt = sft.SFTModule(model, opts, max_steps=4, seed=0).configure_optimizers()["optimizer"]
    vlm = {id(p) for p in model.vlm.parameters()}
    vlm_groups = [g for g in opt.param_groups if all(id(p) in vlm for p in g["params"])]
    expert_groups = [g for g in opt.param_groups if g not in vlm_groups]
    assert len(vlm_groups) == len(expert_groups) == 2
    no_decay = expected_no_decay(model)
    check(
        *split(vlm_groups, model.vlm, "vlm."), {"vlm." + n for n, _ in model.vlm.named_parameters()}, no_decay
    )
    trained = {n for n, _ in model.named_parameters() if n.split(".", 1)[0] in EXPERT_PARTS}
    decayed, undecayed = split(expert_groups, model)
    check(decayed, undecayed, trained, no_decay)
    assert {"action_in_proj.encoder.trunk.2.weight", "action_in_proj.encoder.trunk.5.weight"} <= undecayed


def test_drafter_decays_no_norm_gain_or_bias():
    target = make_model(layers=2)
    d = Drafter(drafter_config_for(target.cfg, block_size=4, num_hidden_layers=1))
    rates = {"lr": 1e-3, "weight_decay": WD, "warmup": 1}
    opts = default_section("drafter", "drafter", DrafterSection, optimizer=rates)
    module = drafter_job.DrafterModule(target, d, builder_for(target), opts, total_steps=2, max_new_tokens=4)
    decayed, undecayed = split(module.configure_optimizers()["optimizer"].param_groups, d)
    check(decayed, undecayed, {n for n, _ in d.named_parameters()}, expected_no_decay(d))
    assert {"norm.weight", "hidden_norm.weight"} <= undecayed and "fc.weight" in decayed
