"""PyTorch's attention on the shapes of `worker check-kernels`' timing rows,
fwd+bwd, median of 10 after warm-up (bf16, (B, H, L, D) SDPA):

  masked   the teacher-forcing boolean mask (bench/torch_ref.block_mask;
           SDPA takes its memory-efficient kernel), as PyTorch eager runs it
  unmasked no mask (SDPA's FlashAttention-2 kernel)

    python3 bench/attn_torch.py
"""
import statistics
import time

import torch
import torch.nn.functional as F

from torch_ref import block_mask


def bench(fn):
    for _ in range(3):
        fn()
    torch.cuda.synchronize()
    ts = []
    for _ in range(10):
        t0 = time.perf_counter()
        fn()
        torch.cuda.synchronize()
        ts.append(time.perf_counter() - t0)
    return statistics.median(ts) * 1e3


def case(b, h, d, mask):
    l = mask.shape[0]
    q, k, v = (torch.randn(b, h, l, d, device="cuda", dtype=torch.bfloat16, requires_grad=True) for _ in range(3))
    for name, m in (("masked", mask), ("unmasked", None)):
        def step():
            o = F.scaled_dot_product_attention(q, k, v, attn_mask=m)
            o.float().sum().backward()
        print(f"torch SDPA {name} B={b} L={l} H={h} Dh={d} bf16 (fwd+bwd): {bench(step):.3f} ms")


if __name__ == "__main__":
    # small preset's layout: 8 frames x 120 video + 16 action tokens, M = 2, window 64 (L = 2176)
    mask = block_mask(8, 120, 16, 2, 64, "cuda")
    case(2, 16, 64, mask)
    case(2, 8, 128, mask)
