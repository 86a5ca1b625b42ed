"""Weight quantisation of the engine's transformer blocks through torchao: a row's ``quant`` switch.

  none            the weights as loaded
  int8            int8 weights with one scale per output row, activations in the engine's dtype
                  (torchao ``Int8WeightOnlyConfig``). Eager casts the whole int8 weight up to the
                  activations' dtype on every call: torchao 0.18's ``Int8Tensor`` runs a weight-only
                  linear as ``mm(x, qdata.t().to(x.dtype)) * scale`` and offers no layout or kernel
                  that reads int8 directly (its version-1 packed layouts are gone), so only a compiled
                  row avoids the cast, which inductor fuses into the matmul's loads; the eager row is
                  the accuracy row (``docs/engine.md`` gives its CPU cost)
  w4a8            the paper's W4A8 row (ParoQuant weights, Marlin kernels): 4-bit weights in groups of
                  ``group_size`` input channels, int8 activations per token. torchao 0.18 has no W4A8
                  kernel for any device, so this fails naming the device, rather than run slower than
                  ``none`` under the name of a speed-up
  w4a8_reference  the same numbers through torchao's reference path (``IntxUnpackedToInt8Tensor``:
                  activations quantised and dequantised per token, the int4 weight dequantised every
                  call): W4A8's accuracy on any device, none of its speed
  w4a8_fp8        W4A8 with a kernel that exists: FP8 (e4m3) activations per token x INT4 weights in
                  groups of 128 (torchao ``Float8DynamicActivationInt4WeightConfig`` over
                  fbgemm-gpu-genai's f8i4bf16 kernels; Hopper or newer, the wheel built for the
                  installed torch and CUDA)
  w4a8_fp8_reference  its numbers on any device (``Fp8Int4ReferenceLinear``): the weight rounded to
                  e4m3 per row, then to int4 per group of 128 under an e4m3 group scale, as fbgemm
                  quantises it; activations rounded to e4m3 per token; the product in fp32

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

from ..choices import QUANT_MODES

# device types with a kernel for each mode (torchao 0.18, fbgemm-gpu-genai for w4a8_fp8)
KERNELS = {
    "int8": {"cpu", "cuda"},
    "w4a8": set(),
    "w4a8_reference": {"cpu", "cuda", "mps", "xpu"},
    "w4a8_fp8": {"cuda"},
    "w4a8_fp8_reference": {"cpu", "cuda"},
}
FP8_GROUP = 128  # the f8i4 kernels' int4 group: fixed, whatever engine.quant_group_size says
E4M3_MAX = 448.0
_BLOCKS = re.compile(r"(^|\.)(language_model\.layers|visual\.blocks|expert\.layers)\.\d+\.")


def quantized_linears(model: nn.Module) -> list[str]:
    """The names of the linear layers a quantising mode replaces, in module order."""
    return [n for n, m in model.named_modules() if isinstance(m, nn.Linear) and _BLOCKS.search(n)]


def fp8_rows(x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Each row of x [M, K] scaled to e4m3's range and rounded to e4m3: (the rounded values as fp32,
    the row scales [M, 1]); fbgemm's dynamic per-row FP8 (the scale capped at 512 x 448)."""
    x = x.float()
    scale = (E4M3_MAX / x.abs().amax(-1, keepdim=True)).clamp(max=E4M3_MAX * 512)
    return (x * scale).to(torch.float8_e4m3fn).float(), scale.reciprocal()


class Fp8Int4ReferenceLinear(nn.Module):
    """A linear layer with w4a8_fp8's numbers, without its kernel: the weight [N, K] is rounded to
    e4m3 per row, those values to int4 per group of ``FP8_GROUP`` (symmetric, the scale the group's
    largest magnitude / 8, then itself rounded to e4m3); each call rounds the activations to e4m3 per
    token and multiplies the dequantised values in fp32. One assumption about the kernel: it rounds
    each int4 x group-scale product to e4m3 before its fp8 matmul (the GPU test compares)."""

    def __init__(self, linear: nn.Linear) -> None:
        super().__init__()
        w8, row = fp8_rows(linear.weight.detach())
        N, K = w8.shape
        groups = w8.reshape(N, K // FP8_GROUP, FP8_GROUP)
        gscale = groups.abs().amax(-1, keepdim=True).clamp(min=1e-6) / 8
        self.register_buffer("qdata", (groups / gscale).round().clamp(-8, 7).to(torch.int8).reshape(N, K))
        self.register_buffer("group_scale", gscale.squeeze(-1).to(torch.float8_e4m3fn))  # [N, K / 128]
        self.register_buffer("row_scale", row.squeeze(-1))  # [N]
        self.bias = linear.bias
        self.in_features, self.out_features = K, N

    def dequantize(self) -> torch.Tensor:
        """The weight [N, K] the kernel multiplies, in fp32."""
        N, K = self.qdata.shape
        q = self.qdata.float().reshape(N, K // FP8_GROUP, FP8_GROUP)
        w = (q * self.group_scale.float()[..., None]).to(torch.float8_e4m3fn).float().reshape(N, K)
        return w * self.row_scale[:, None]

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x8, xs = fp8_rows(x.reshape(-1, x.shape[-1]))
        y = (x8 * xs) @ self.dequantize().t()
        if self.bias is not None:
            y = y + self.bias.float()
        return y.to(x.dtype).reshape(*x.shape[:-1], self.out_features)


def _apply_fp8_reference(model: nn.Module, names: list[str]) -> None:
    for name in names:
        parent, _, child = name.rpartition(".")
        owner = model.get_submodule(parent)
        setattr(owner, child, Fp8Int4ReferenceLinear(getattr(owner, child)))


def _check_fp8_kernel(device: torch.device) -> None:
    """w4a8_fp8 runs where fbgemm's f8i4 kernels do: a Hopper (sm_90) or newer GPU, fbgemm-gpu-genai."""
    if torch.cuda.get_device_capability(device) < (9, 0):
        name = torch.cuda.get_device_name(device)
        raise ValueError(f"engine quant=w4a8_fp8: the f8i4 kernels need sm_90 or newer, {name} is not")
    try:
        import fbgemm_gpu.experimental.gen_ai  # noqa: F401  (registers torch.ops.fbgemm.f8i4bf16_*)
    except ImportError as e:
        raise ImportError(
            "engine quant=w4a8_fp8 needs fbgemm-gpu-genai built for this torch and CUDA (its kernels "
            f"are torchao's): {e}; quant=w4a8_fp8_reference gives its numbers without it"
        ) from e


def _apply(model: nn.Module, names: list[str], mode: str, group_size: int) -> None:
    # torchao's CUDA-only extensions (mxfp8, cutlass) fail to load on a CPU build, one warning each
    logging.getLogger("torchao").setLevel(logging.ERROR)
    try:
        from torchao.quantization import (
            Float8DynamicActivationInt4WeightConfig,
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
    elif mode == "w4a8_fp8":
        config = Float8DynamicActivationInt4WeightConfig(int4_packing_format="preshuffled")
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
            + ("; quant=w4a8_fp8_reference gives its numbers" if mode == "w4a8_fp8" else "")
        )
    names = quantized_linears(model)
    if mode.startswith("w4a8"):
        fp8 = mode.startswith("w4a8_fp8")
        group = FP8_GROUP if fp8 else group_size
        modules = dict(model.named_modules())
        bad = [f"{n} ({modules[n].in_features})" for n in names if modules[n].in_features % group]
        if bad:
            what = f"the f8i4 kernels' group of {FP8_GROUP}" if fp8 else f"engine.quant_group_size={group}"
            raise ValueError(f"{what} does not divide the input width of {', '.join(bad)}")
    if mode == "w4a8_fp8":
        _check_fp8_kernel(weight.device)
    if mode == "w4a8_fp8_reference":
        _apply_fp8_reference(model, names)
    else:
        _apply(model, names, mode, group_size)
    return len(names)
