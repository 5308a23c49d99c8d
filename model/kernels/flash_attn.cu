// Block-masked flash attention, forward and backward (bf16 in, f32 accumulate).
//
// Layout: Q (B, Lq, H, D), K/V (B, Lk, H, D), O like Q, all bf16 contiguous;
// LSE (B, H, Lq) f32 (natural log). The teacher-forcing mask is evaluated on
// the fly from one int tag per token, tag = block_id * 2 + noisy
// (nf_model::mask):
//   clean->clean b_k <= b_q; noisy->clean b_k < b_q; noisy->noisy b_k == b_q;
//   clean->noisy never; and |b_q - b_k| <= window.
// No L x L matrix is ever stored; a (query tile, key tile) pair that the mask
// rules out entirely is skipped, and a pair it allows entirely skips the
// per-element test.
//
// FlashAttention-2 structure on mma.sync m16n8k16 (bf16 -> f32): each warp
// owns 16 rows; scores and probabilities stay in registers (the accumulator
// layout of S is the A-operand layout of P, so P·V needs no shared-memory
// round trip); one pass with an online softmax; K/V (forward) and Q/dO
// (backward) tiles are double-buffered with cp.async. Shared-memory rows are
// padded by 16 bytes so ldmatrix is free of bank conflicts.
//
// Forward: one block per query tile, 4 warps of MT 16-row tiles (MT = 1:
// 64 queries; MT = 2, the `_mt2` entries: 128, kernels.flash_mt2).
// Backward: one block per 64-key tile, 4 warps x 16 keys; dK/dV in registers,
// dS through shared memory for dQ, which is added to an f32 buffer atomically
// (the order of those f32 adds follows the blocks' timing: not the same bits
// in every run). Deterministic instead: the key-tile kernel without dQ, and
// flash_bwd_dq, one block per query tile (as the forward's) walking its key
// tiles in order (S and dP computed again), dQ summed in registers and
// stored once.
//
// One PTX module, in four files: this one (the entry points), flash_common.cuh
// (the constants, PTX wrappers, the mask, tile loads, the key-tile walk,
// row-tile MMAs), flash_fwd.cuh (forward, split-KV merge), flash_bwd.cuh (row
// dots, key-tile backward, deterministic dQ). flash_wgmma.cu, a second module
// (sm_90a), holds the forward and the deterministic backward on Hopper's
// warpgroup MMAs, from the same pieces. kernels/sim/warpsim.h runs them on
// the CPU (model/tests/kernel_sim.rs).
#include "flash_common.cuh"
#include "flash_fwd.cuh"
#include "flash_bwd.cuh"

// ---------------------------------------------------------------- entry points
// Shared-memory sizes (FwdCfg/BwdCfg/DqCfg::SMEM) are mirrored by nf_model::cuda::flash.
#define ENTRY(DD)                                                                                                \
  extern "C" __global__ void __launch_bounds__(NTHREADS) nf_flash_fwd_d##DD(                                     \
      const bf16* Q, const bf16* K, const bf16* V, bf16* O, float* LSE, const int* qtag, const int* ktag,        \
      int has_mask, int window, float scale, int H, int Lq, int Lk, int splits, float* Opart, float* Lpart) {    \
    flash_fwd<DD, 1>(Q, K, V, O, LSE, qtag, ktag, has_mask, window, scale, H, Lq, Lk, splits, Opart, Lpart);        \
  }                                                                                                              \
  extern "C" __global__ void __launch_bounds__(NTHREADS) nf_flash_bwd_d##DD(                                     \
      const bf16* Q, const bf16* K, const bf16* V, const bf16* dO, const float* LSE, const float* Dv, float* dQ, \
      bf16* dK, bf16* dV, const int* qtag, const int* ktag, int has_mask, int window, float scale, int H,        \
      int Lq, int Lk) {                                                                                          \
    flash_bwd<DD>(Q, K, V, dO, LSE, Dv, dQ, dK, dV, qtag, ktag, has_mask, window, scale, H, Lq, Lk);             \
  }                                                                                                              \
  extern "C" __global__ void __launch_bounds__(NTHREADS) nf_flash_bwd_dq_d##DD(                                  \
      const bf16* Q, const bf16* K, const bf16* V, const bf16* dO, const float* LSE, const float* Dv, bf16* dQ,  \
      const int* qtag, const int* ktag, int has_mask, int window, float scale, int H, int Lq, int Lk) {          \
    flash_bwd_dq<DD, 1>(Q, K, V, dO, LSE, Dv, dQ, qtag, ktag, has_mask, window, scale, H, Lq, Lk);                 \
  }                                                                                                              \
  extern "C" __global__ void __launch_bounds__(NTHREADS, 2) nf_flash_fwd_mt2_d##DD(                              \
      const bf16* Q, const bf16* K, const bf16* V, bf16* O, float* LSE, const int* qtag, const int* ktag,        \
      int has_mask, int window, float scale, int H, int Lq, int Lk, int splits, float* Opart, float* Lpart) {    \
    flash_fwd<DD, 2>(Q, K, V, O, LSE, qtag, ktag, has_mask, window, scale, H, Lq, Lk, splits, Opart, Lpart);  \
  }                                                                                                              \
  extern "C" __global__ void __launch_bounds__(NTHREADS, 2) nf_flash_bwd_dq_mt2_d##DD(                           \
      const bf16* Q, const bf16* K, const bf16* V, const bf16* dO, const float* LSE, const float* Dv, bf16* dQ,  \
      const int* qtag, const int* ktag, int has_mask, int window, float scale, int H, int Lq, int Lk) {          \
    flash_bwd_dq<DD, 2>(Q, K, V, dO, LSE, Dv, dQ, qtag, ktag, has_mask, window, scale, H, Lq, Lk);           \
  }
ENTRY(16)
ENTRY(32)
ENTRY(64)
ENTRY(128)

// D = 128 with 32-key tiles: O and S of two row tiles fit the 255 registers
// without spilling (the 64-key kernel spills ~100 bytes a thread); each Q
// fragment then serves 32 keys, not 64 (kernels.flash_mt2 picks by
// NF_FLASH_MT2_FWD_KEYS)
extern "C" __global__ void __launch_bounds__(NTHREADS, 2) nf_flash_fwd_mt2k32_d128(
    const bf16* Q, const bf16* K, const bf16* V, bf16* O, float* LSE, const int* qtag, const int* ktag, int has_mask,
    int window, float scale, int H, int Lq, int Lk, int splits, float* Opart, float* Lpart) {
  flash_fwd<128, 2, 32>(Q, K, V, O, LSE, qtag, ktag, has_mask, window, scale, H, Lq, Lk, splits, Opart, Lpart);
}

// D = 128, one row tile a warp, 32-key tiles (kernels.flash_k32): 168
// registers and 51 KB (forward) / 68 KB (dQ) of shared memory, so 3 blocks
// (12 warps) share an SM where the 64-key kernels' 85 / 104 KB allow 2 —
// for kernels bound by latency at 8 warps an SM (call [26]: 0.29
// instructions issued a cycle a scheduler)
extern "C" __global__ void __launch_bounds__(NTHREADS, 3) nf_flash_fwd_k32_d128(
    const bf16* Q, const bf16* K, const bf16* V, bf16* O, float* LSE, const int* qtag, const int* ktag, int has_mask,
    int window, float scale, int H, int Lq, int Lk, int splits, float* Opart, float* Lpart) {
  flash_fwd<128, 1, 32>(Q, K, V, O, LSE, qtag, ktag, has_mask, window, scale, H, Lq, Lk, splits, Opart, Lpart);
}
extern "C" __global__ void __launch_bounds__(NTHREADS, 3) nf_flash_bwd_dq_k32_d128(
    const bf16* Q, const bf16* K, const bf16* V, const bf16* dO, const float* LSE, const float* Dv, bf16* dQ,
    const int* qtag, const int* ktag, int has_mask, int window, float scale, int H, int Lq, int Lk) {
  flash_bwd_dq<128, 1, 32>(Q, K, V, dO, LSE, Dv, dQ, qtag, ktag, has_mask, window, scale, H, Lq, Lk);
}

extern "C" __global__ void __launch_bounds__(NTHREADS) nf_flash_bwd_dot(const bf16* dO, const bf16* O, float* Dv,
                                                                        int B, int H, int L, int D) {
  flash_bwd_dot(dO, O, Dv, B, H, L, D);
}

extern "C" __global__ void __launch_bounds__(NTHREADS) nf_flash_fwd_combine(const float* Opart, const float* Lpart,
                                                                            bf16* O, float* LSE, int splits, int B,
                                                                            int H, int Lq, int D) {
  flash_fwd_combine(Opart, Lpart, O, LSE, splits, B, H, Lq, D);
}
