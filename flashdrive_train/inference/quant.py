"""Weight quantisation of the engine's transformer blocks through torchao: a row's ``quant`` switch.

  none            the weights as loaded
  int8            int8 weights with one scale per output row, activations in the engine's dtype
                  (torchao ``Int8WeightOnlyConfig``; eager casts the int8 weight up on every call,
                  torch.compile fuses that cast into the matmul's loads)
  w4a8            the paper's W4A8 row (ParoQuant weights, Marlin kernels): 4-bit weights in groups of
                  ``group_size`` input channels, int8 activations per token. torchao 0.18 has no W4A8
                  kernel for any device, so this fails naming the device, rather than run slower than
                  ``none`` under the name of a speed-up
  w4a8_reference  the same numbers through torchao's reference path (``IntxUnpackedToInt8Tensor``:
                  activations quantised and dequantised per token, the int4 weight dequantised every
                  call): W4A8's accuracy on any device, none of its speed

Quantised are the linear layers inside the transformer blocks, the vision tower's, the language
model's and the action expert's (their fused QKV and gate/up where the row is fused): not the patch
embedding, the mergers, the token embeddings, norms, ``lm_head`` or the action projections, which are
small and sit where the error would reach every token. The drafter keeps its weights: it only
proposes, and the verify keeps the output the quantised target's own greedy CoC.
"""

from __future__ import annotations

import logging
import re

import torch
from torch import nn

QUANT_MODES = ("none", "int8", "w4a8", "w4a8_reference")
# device types with a torchao kernel for each mode (torchao 0.18)
KERNELS = {"int8": {"cpu", "cuda"}, "w4a8": set(), "w4a8_reference": {"cpu", "cuda", "mps", "xpu"}}
_BLOCKS = re.compile(r"(^|\.)(language_model\.layers|visual\.blocks|expert\.layers)\.\d+\.")


def quantized_linears(model: nn.Module) -> list[str]:
    """The names of the linear layers a quantising mode replaces, in module order."""
    return [n for n, m in model.named_modules() if isinstance(m, nn.Linear) and _BLOCKS.search(n)]


def _apply(model: nn.Module, names: list[str], mode: str, group_size: int) -> None:
    # torchao's CUDA-only extensions (mxfp8, cutlass) fail to load on a CPU build, one warning each
    logging.getLogger("torchao").setLevel(logging.ERROR)
    try:
        from torchao.quantization import (
            Int8DynamicActivationIntxWeightConfig,
            Int8WeightOnlyConfig,
            quantize_,
        )
        from torchao.quantization.granularity import PerGroup
    except ImportError as e:
        raise ImportError(
            f"engine quant={mode} needs torchao (pip install 'flashdrive_train[quant]'): {e}"
        ) from e
    if mode == "int8":
        # torchao would otherwise switch on inductor's coordinate-descent tuning (and two more flags)
        # for the whole process: every row compiled after this one, quantised or not
        config = Int8WeightOnlyConfig(set_inductor_config=False)
    else:
        config = Int8DynamicActivationIntxWeightConfig(
            weight_dtype=torch.int4, weight_granularity=PerGroup(group_size)
        )
    chosen = set(names)
    quantize_(model, config, filter_fn=lambda m, fqn: fqn in chosen)


def quantize(model: nn.Module, mode: str, group_size: int = 32) -> int:
    """Quantise ``model``'s transformer-block linear layers in place for ``mode`` (``QUANT_MODES``) on
    the device its weights are on; returns how many layers were quantised. Fails, before changing
    anything, on an unknown mode, a device without a kernel for it, or (w4a8) a layer whose input
    width ``group_size`` does not divide."""
    if mode not in QUANT_MODES:
        raise ValueError(f"engine quant={mode!r}: expected one of {', '.join(QUANT_MODES)}")
    if mode == "none":
        return 0
    weight = next(model.parameters())
    if weight.dtype not in (torch.float32, torch.bfloat16, torch.float16):
        raise ValueError(
            f"engine quant={mode}: torchao quantises float32, bfloat16 or float16 weights, not {weight.dtype}"
        )
    device = weight.device.type
    if device not in KERNELS[mode]:
        hint = "; quant=w4a8_reference runs its reference path (W4A8's accuracy, not its speed)"
        raise ValueError(
            f"engine quant={mode}: torchao has no {mode} kernel for device {device!r}"
            + (hint if mode == "w4a8" else "")
        )
    names = quantized_linears(model)
    if mode.startswith("w4a8"):
        modules = dict(model.named_modules())
        bad = [f"{n} ({modules[n].in_features})" for n in names if modules[n].in_features % group_size]
        if bad:
            raise ValueError(
                f"engine.quant_group_size={group_size} does not divide the input width of {', '.join(bad)}"
            )
    _apply(model, names, mode, group_size)
    return len(names)
