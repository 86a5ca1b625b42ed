"""What CUDA-graph trees need of the engine, checked on the CPU by imitating them over its compiled
parts (``Engine.compiled_parts``), in eager:

  * ``torch.compiler.cudagraph_mark_step_begin`` is called once per step, before its first compiled
    call: one generation per step, so a module's outputs are not freed while the next module of the
    step reads them;
  * at the marker the trees reuse every earlier step's graph outputs: here they are overwritten with
    NaN, and the clip must come out exactly as without (nothing a step keeps or returns is one);
  * the decode stage's compiled calls (decode tokens, verify blocks, drafts) and the first action call
    find no earlier compiled output alive, so they start at the tree's root and record one graph per
    shape, not one per history of live outputs.
"""

import copy
from contextlib import contextmanager

import pytest
import torch
from helpers.models import builder_for, clip_windows, make_model
from torch.multiprocessing.reductions import StorageWeakRef

from flashdrive_train.inference.engine import Engine, EngineConfig, Switches
from flashdrive_train.inference.prefill import Prefilled
from flashdrive_train.model.drafter import Drafter, drafter_config_for

STEPS = 3


@pytest.fixture(scope="module")
def world():
    model = make_model(layers=2)
    torch.manual_seed(1)
    drafter = Drafter(drafter_config_for(model.cfg, block_size=4)).eval()
    windows = clip_windows(model, STEPS, seed=3)
    noise = torch.randn(STEPS, 1, model.n_waypoints, 2, generator=torch.Generator().manual_seed(0))
    return model, builder_for(model), drafter, windows, noise


def tensors(x):
    if isinstance(x, torch.Tensor):
        yield x
    elif isinstance(x, (tuple, list)):
        for y in x:
            yield from tensors(y)
    elif hasattr(x, "__dataclass_fields__"):
        for name in x.__dataclass_fields__:
            yield from tensors(getattr(x, name))


class Trees:
    """Records the engine's compiled calls as CUDA-graph trees would see them: ``poison`` keeps each
    step's graph outputs and overwrites them at the next marker; otherwise only weak references to
    their storages are kept (a storage is live while any view of it is, as the trees count)."""

    def __init__(self, engine: Engine, monkeypatch, poison: bool = False) -> None:
        self.events: list[str] = []
        self.outputs: list[torch.Tensor] = []  # poison: this step's graph outputs
        self.live: list[tuple[str, str, StorageWeakRef]] = []  # (stage, part, output storage)
        self.stage = None
        self.violations: list[tuple[str, str, str]] = []
        self.poison = poison
        for part in engine.compiled_parts():
            name = type(part).__name__
            part.register_forward_pre_hook(lambda mod, args, n=name: self._call(n))
            part.register_forward_hook(lambda mod, args, out, n=name: self._out(n, out))
        self._real = torch.compiler.cudagraph_mark_step_begin
        monkeypatch.setattr(torch.compiler, "cudagraph_mark_step_begin", self._mark)
        stage = engine._stage

        @contextmanager
        def staged(name):
            self.stage = name
            with stage(name):
                yield

        monkeypatch.setattr(engine, "_stage", staged)

    def _mark(self) -> None:
        self.events.append("mark")
        for t in self.outputs:  # the trees hand these outputs' memory to the new generation's graphs
            t.fill_(float("nan")) if t.is_floating_point() else t.fill_(-1)
        self.outputs.clear()
        self.live.clear()
        self._real()

    def _call(self, part: str) -> None:
        self.events.append(part)
        first_action = self.stage == "action" and not any(s == "action" for s, _, _ in self.live)
        if self.stage == "decode" or first_action:
            for stage, src, ref in self.live:
                if not ref.expired():
                    self.violations.append((self.stage, part, f"{stage}:{src}"))

    def _out(self, part: str, out) -> None:
        for t in tensors(out):
            if self.poison:
                self.outputs.append(t)
            else:
                self.live.append((self.stage, part, StorageWeakRef(t.untyped_storage())))


SWITCHES = {
    "baseline": Switches(),
    "all": Switches(streaming=True, speculative=True, adaptive_steps=True, fused=True),
}


@pytest.mark.parametrize("row", list(SWITCHES))
def test_one_generation_per_step_and_no_graph_output_outlives_it(world, monkeypatch, row):
    model, builder, drafter, windows, noise = world
    cfg = EngineConfig(max_new_tokens=10)

    def engine() -> Engine:
        return Engine(copy.deepcopy(model), builder, SWITCHES[row], cfg, copy.deepcopy(drafter))

    plain = engine()
    ref = [plain.step(w, noise[i]) for i, w in enumerate(windows)]
    e = engine()
    trees = Trees(e, monkeypatch, poison=True)
    outs = [e.step(w, noise[i]) for i, w in enumerate(windows)]
    # once per step, before the step's first compiled call (the vision tower)
    marks = [i for i, ev in enumerate(trees.events) if ev == "mark"]
    assert len(marks) == STEPS and marks[0] == 0
    assert all(trees.events[i + 1] == "VisionModel" for i in marks)
    # earlier steps' graph outputs were overwritten at each marker: nothing read them, nothing kept them
    for a, b in zip(ref, outs, strict=True):
        assert a.coc == b.coc and torch.equal(a.xyz, b.xyz)
    e = engine()
    trees = Trees(e, monkeypatch)
    for i, w in enumerate(windows):
        e.step(w, noise[i])
    assert not trees.violations, trees.violations


def test_the_live_output_probe_sees_a_kept_prefill_output(world, monkeypatch):
    """The probe above can fail: the prefill's hidden states kept through the decode stage are seen."""
    model, builder, drafter, windows, noise = world
    sw = Switches(speculative=True)
    e = Engine(copy.deepcopy(model), builder, sw, EngineConfig(max_new_tokens=10), copy.deepcopy(drafter))
    trees = Trees(e, monkeypatch)
    kept = []
    context = Prefilled.drafter_context
    monkeypatch.setattr(
        Prefilled, "drafter_context", lambda pre, cfg: (kept.append(pre.hidden), context(pre, cfg))[1]
    )
    e.step(windows[0], noise[0])
    assert any(src == "prefill:TextModel" for _, _, src in trees.violations)
