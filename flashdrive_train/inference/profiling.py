"""Where each stage's time goes: torch.profiler over engine steps, op self-times grouped by stage.

The engine opens a ``record_function`` range per stage (``engine.STAGE_RANGE`` + the stage); every op
below one counts its self time there (device time on CUDA, CPU time elsewhere). What the range itself
keeps, time spent in no op, is Python and framework overhead: ``OVERHEAD``.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Callable

import torch
from torch.profiler import ProfilerActivity, profile

from .decode import HOST_RANGE
from .engine import STAGE_RANGE, STAGES

OVERHEAD = "(python / framework, no op)"
# where the host waits for the device's values: a scalar read (item, bool, int), a data-dependent
# shape (nonzero), a list copy (``decode.host_list``) and, on CUDA, the runtime's own waits
SYNCS = (
    "aten::_local_scalar_dense",
    "aten::nonzero",
    HOST_RANGE,
    "cudaStreamSynchronize",
    "cudaDeviceSynchronize",
)


def _stage_of(event) -> str | None:
    while event is not None:
        if event.name.startswith(STAGE_RANGE):
            return event.name[len(STAGE_RANGE) :]
        event = event.cpu_parent
    return None


def stage_times(
    run_step: Callable[[], object], device: torch.device, syncs: Counter | None = None
) -> dict[str, Counter]:
    """Profile one call of ``run_step`` (an engine step): per stage, microseconds of self time by op
    name; the stage's own range is ``OVERHEAD``. ``syncs`` counts each stage's host syncs (``SYNCS``),
    which on a CPU are counted, not felt."""
    cuda = device.type == "cuda"
    activities = [ProfilerActivity.CPU] + ([ProfilerActivity.CUDA] if cuda else [])
    with profile(activities=activities) as prof:
        run_step()
    per = {s: Counter() for s in STAGES}
    for ev in prof.events():
        stage = _stage_of(ev)
        if stage is None or ev.device_type != torch.autograd.DeviceType.CPU:
            continue
        name = OVERHEAD if ev.name.startswith(STAGE_RANGE) else ev.name
        if syncs is not None and name in SYNCS:
            syncs[stage] += 1
        per[stage][name] += ev.self_device_time_total if cuda else ev.self_cpu_time_total
    return per


def format_stage_tables(per: dict[str, Counter], steps: int, top: int = 8) -> str:
    """The ``top`` ops of each stage by self time, ms per step and share of the stage."""
    lines = []
    for stage, ops in per.items():
        total = sum(ops.values())
        lines.append(f"{stage}: {total / 1e3 / steps:.2f} ms per step")
        for name, us in ops.most_common(top):
            lines.append(f"  {us / 1e3 / steps:9.3f} ms  {100 * us / max(total, 1e-9):5.1f}%  {name}")
    return "\n".join(lines)
