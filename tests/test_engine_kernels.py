"""Masked GQA attention reaches a fused kernel on CUDA: the query heads sharing a KV head are packed as
its rows exactly where a tensor mask meets GQA (SDPA's memory-efficient kernel takes the mask, not
GQA), and the packed call is the same attention; on the CPU nothing changes (tests/test_gpu.py runs
the kernels)."""

import pytest
import torch
from torch.nn.attention.bias import causal_lower_right

from flashdrive_train.model import text
from flashdrive_train.model.text import attention, causal_mask


@pytest.mark.parametrize("T", [1, 5])
def test_expanded_kv_is_the_same_masked_gqa_attention(monkeypatch, T):
    g = torch.Generator().manual_seed(0)
    B, H, KV, D, S = 1, 8, 2, 16, 40
    q = torch.randn(B, H, T, D, generator=g)
    k, v = (torch.randn(B, KV, S, D, generator=g) for _ in range(2))
    mask = causal_mask(torch.arange(S - T, S), S) & (torch.rand(1, 1, 1, S, generator=g) > 0.3)
    plain = attention(q, k, v, mask, gqa=True)
    calls = []
    sdpa = torch.nn.functional.scaled_dot_product_attention

    def spy(q_, k_, v_, **kw):
        calls.append((q_.shape[1:3], k_.shape[1], kw.get("enable_gqa", False), kw["attn_mask"].shape))
        return sdpa(q_, k_, v_, **kw)

    monkeypatch.setattr(text, "pack_gqa", lambda q_, m: True)  # the CUDA decision, taken on the CPU
    monkeypatch.setattr(text.F, "scaled_dot_product_attention", spy)
    expanded = attention(q, k, v, mask, gqa=True)
    # the query heads of each KV head packed as its rows, k/v as they are: no GQA flag for the kernel
    # to refuse and no K/V copied
    assert calls == [((KV, H // KV * T), KV, False, (1, 1, H // KV * T, S))]
    torch.testing.assert_close(expanded, plain, atol=1e-6, rtol=1e-6)


def test_only_a_tensor_mask_on_cuda_expands():
    q = torch.zeros(1, 4, 3, 8)
    mask = torch.ones(1, 1, 3, 6, dtype=torch.bool)
    assert not text.pack_gqa(q, mask)  # the CPU: the math kernel repeats k/v itself
    cuda_like = type("Q", (), {"is_cuda": True})()
    assert text.pack_gqa(cuda_like, mask)
    assert not text.pack_gqa(cuda_like, None)  # flash takes GQA: no copy
    assert not text.pack_gqa(cuda_like, causal_lower_right(3, 6))  # flash too, nothing materialised
