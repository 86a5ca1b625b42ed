"""Peak host memory of a bf16 load of a release-shaped checkpoint, against the checkpoint's size.

Measured in a fresh subprocess from the kernel's own accounting: the peak RSS (``VmHWM`` in
/proc/self/status, reset to the current RSS just before ``load_vla`` through /proc/self/clear_refs)
minus the RSS at that moment, after every import and torch's one-time lazy initialisation. Why this
and not the alternatives: tracemalloc sees only allocations made through Python's allocator, while
tensor storage comes from torch's C++ allocator, so it would miss exactly the memory in question; and
``ru_maxrss`` carries the parent's (pytest's) RSS across fork+exec, so it reads hundreds of MB high.
Peak RSS counts every byte the process had resident (tensor storage, the shard pages safetensors
maps), so it is an upper bound on what the load needed. The checkpoint is ~100 MB, so the
interpreter's few MB of noise stays far below the 30 % margin; an fp32 load of the same files is
measured too, to show the measurement tells the two apart.
"""

import json
import subprocess
import sys
from dataclasses import replace

import pytest
from helpers.release import write_release

from flashdrive_train.model.presets import load_preset

SCRIPT = r"""
import json, sys
import torch, safetensors.torch, tokenizers, huggingface_hub  # every import the load makes, first
from flashdrive_train.model import load_vla

def status(field):
    with open("/proc/self/status") as f:
        return next(int(line.split()[1]) * 1024 for line in f if line.startswith(field + ":"))


def reset_peak():
    with open("/proc/self/clear_refs", "w") as f:
        f.write("5")  # 5: reset the peak RSS to the current RSS (Linux >= 4.0)

from flashdrive_train.model.presets import load_preset
from flashdrive_train.model.vla import AlpamayoVLA

with torch.device("meta"):  # torch's one-time lazy initialisation (~80 MB), whatever the model size
    AlpamayoVLA(load_preset("tiny"))
path, backbone, dtype = sys.argv[1:4]
reset_peak()
before = status("VmRSS")
model = load_vla(path, backbone=backbone, dtype=dtype)
# safetensors may hand back tensors over its file mapping, paged in on first use: touch every page
# (a reduction allocates no copy) so the measurement covers the whole model resident
for t in model.state_dict().values():
    t.reshape(-1).view(torch.uint8).max()
peak = status("VmHWM")
held = sum(t.numel() * t.element_size() for t in model.state_dict().values())
print(json.dumps({"before": before, "peak": peak, "held": held}))
"""


def _medium_cfg():
    """The tiny preset widened to ~55M parameters (text and expert), so sizes stand above noise."""
    tiny = load_preset("tiny")
    text = replace(
        tiny.vlm.text,
        hidden_size=512,
        intermediate_size=2048,
        num_hidden_layers=6,
        num_attention_heads=8,
        num_key_value_heads=2,
        head_dim=64,
        mrope_section=(12, 10, 10),
    )
    vision = replace(tiny.vlm.vision, out_hidden_size=512)
    expert = replace(tiny.expert, hidden_size=512, intermediate_size=2048, num_attention_heads=8, head_dim=64)
    return replace(tiny, vlm=replace(tiny.vlm, text=text, vision=vision), expert=expert)


def _measure(fx, dtype):
    out = subprocess.run(
        [sys.executable, "-c", SCRIPT, str(fx.checkpoint), str(fx.backbone), dtype],
        capture_output=True,
        text=True,
        check=True,
        timeout=300,
    )
    return json.loads(out.stdout.strip().splitlines()[-1])


@pytest.fixture(scope="module")
def medium(tmp_path_factory):
    return write_release(tmp_path_factory.mktemp("medium"), "alpamayo1_5", cfg=_medium_cfg())


def test_bf16_load_peak_is_within_1_3x_the_checkpoint(medium):
    size = sum(f.stat().st_size for f in medium.checkpoint.glob("*.safetensors"))
    assert size > 80e6
    bf16 = _measure(medium, "bfloat16")
    assert bf16["held"] <= size  # bf16 all the way through (1.5's rebuilt buffers are a few bytes)
    ratio = (bf16["peak"] - bf16["before"]) / size
    print(f"bf16 load: peak {ratio:.2f}x of {size / 1e6:.0f} MB")
    assert ratio <= 1.3, f"bf16 load peaked at {ratio:.2f}x the checkpoint's {size / 1e6:.0f} MB"
    fp32 = _measure(medium, "float32")  # the same files widened: the measurement must see the difference
    print(f"fp32 load: peak {(fp32['peak'] - fp32['before']) / size:.2f}x")
    assert (fp32["peak"] - fp32["before"]) / size > 1.9
