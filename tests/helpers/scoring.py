"""A stand-in engine with known outputs for ``inference.scoring.score_row``: step n (counting every
step, warm-up included) takes n**2 seconds per stage and accepts [1, 3]."""

from types import SimpleNamespace

import numpy as np
import torch

from flashdrive_train.inference.engine import STAGES, StepOutput, Switches
from flashdrive_train.inference.speculative import SpecStats


class Engine:
    """Step n (counting every step, warm-up included) takes n**2 seconds per stage and accepts [1, 3]."""

    def __init__(self):
        self.builder = SimpleNamespace(coc_ids=lambda text: [7, 8])
        self.switches = Switches(speculative=True)
        self.steps, self.resets = 0, 0

    def reset(self):
        self.resets += 1

    def step(self, w, noise):
        self.steps += 1
        xyz = torch.zeros(noise.shape[0], 64, 3)
        xyz[-1, :, 0] = float(w.fut_xyz[0, 0])  # the last sample lands on the future, sample 0 at 0
        return StepOutput([7, 9], xyz, {s: float(self.steps**2) for s in STAGES}, 3, SpecStats([1, 3]))


def window(clip: str, x: float):
    fut = np.zeros((64, 3), np.float32)
    fut[:, 0] = x
    return SimpleNamespace(clip_id=clip, coc="ref", fut_xyz=fut)


CLIPS = [[window("a", 1.0)] * 3, [window("b", 3.0)] * 3]
