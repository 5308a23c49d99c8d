// Block-masked flash attention on Hopper's warpgroup MMA (wgmma, sm_90a; a
// module of its own, compiled for sm_90a: nf_model::cuda::flash loads it
// with kernels.flash_wgmma): the forward of flash_attn.cu's kernels with
// its two products on wgmma instead of mma.sync. Same arguments, grid and
// results as nf_flash_fwd_d{D} (its mask, online softmax and stores are the
// same code: fwd_softmax, fwd_store); what differs is how the products run:
// - one block is one warpgroup of 4 warps, 64 queries, each warp its 16 rows
//   (the accumulator layout of wgmma m64nN is mma.sync's per warp);
// - Q, K and V sit in shared memory in the core-matrix layout
//   (load_tile_cm), unpadded: S = Q K^T is one m64n64k16 per 16 columns of
//   D with both operands read from shared memory by the tensor cores, once
//   for the 4 warps (mma.sync's ldmatrix read each K fragment once a warp);
// - O += P V takes P from registers (S's accumulators packed to bf16) and V
//   from shared memory transposed (MN-major): one m64nDk16 per 16 keys.
// Each product is waited for before its result is used; no warp
// specialisation or overlap of softmax with the MMAs yet.
//
// The backward, deterministic (dQ by its own kernel, in order; the atomic
// dQ stays on flash_attn.cu's kernels), on the same operands:
// - flash_bwd_wg: a key tile of 64 (one warpgroup, each warp 16 keys)
//   walks the query tiles that may attend it (BQ 32 at D = 128, 64 at D =
//   64, as flash_bwd): S^T = K Q^T and dP^T = V dO^T from shared memory
//   (m64nBQ), then dV += P^T dO and dK += dS^T Q with P^T and dS^T from
//   registers and dO, Q transposed (m64nD);
// - flash_bwd_dq_wg: a query tile of 64 walks its key tiles: S = Q K^T and
//   dP = dO V^T (m64n64), dQ += dS K (dS from registers, K transposed).
#include "flash_common.cuh"
#include "flash_fwd.cuh"
#include "flash_bwd.cuh"
#include "flash_wgmma.cuh"

template <int D>
struct WgFwdCfg {
  static constexpr int BQ = 16 * NWARPS, BK = 64;
  static constexpr int SMEM = (BQ + 4 * BK) * D * 2;  // Q, 2 x (K, V), unpadded
};

// acc (the warpgroup's 64 x D) += P B: P this warp's 16 rows of NT 8-column
// tiles in the accumulator layout (the scores, or dS), packed to bf16 A
// fragments in registers; B a 8 NT x D tile in shared memory read MN-major;
// one batch, waited for. The forward's O += P V and the dQ kernel's dQ += dS K.
template <int NT, int D>
__device__ __forceinline__ void wg_acc_pb(float (&acc)[D / 8][4], const float (&p)[NT][4], const bf16* B) {
  uint32_t pa[NT / 2][4];
  pack_p<NT>(pa, p);
  wg_hold(acc);
  wg_fence();
#pragma unroll
  for (int kk = 0; kk < NT / 2; kk++) wgmma_rs_t<D>(acc, pa[kk], desc_mn<D>(B, kk), 1);
  wg_commit();
  wg_wait<0>();
  wg_hold(acc);
}

template <int D>
__device__ void flash_fwd_wg(const bf16* __restrict__ Q, const bf16* __restrict__ K, const bf16* __restrict__ V,
                             bf16* __restrict__ O, float* __restrict__ LSE, const int* __restrict__ qtag,
                             const int* __restrict__ ktag, int has_mask, int window, float scale, int H, int Lq,
                             int Lk, int splits, float* __restrict__ Opart, float* __restrict__ Lpart) {
  typedef WgFwdCfg<D> C;
  constexpr int BQ = C::BQ, BK = C::BK, NT = BK / 8, ND = D / 8, KD = D / 16;
  NF_DYN_SMEM(smem);
  bf16* sQ = reinterpret_cast<bf16*>(smem);
  bf16* sK = sQ + BQ * D;      // [2][BK][D]
  bf16* sV = sK + 2 * BK * D;  // [2][BK][D]
  const int split = blockIdx.x % splits;
  const int h = blockIdx.y, b = blockIdx.z, q0 = (blockIdx.x / splits) * BQ;
  const int warp = threadIdx.x >> 5, lane = threadIdx.x & 31, g = lane >> 2, t4 = lane & 3;
  const float sl2 = scale * LOG2E;

  const TileSum qs = tile_summary(qtag, q0, BQ, Lq, has_mask);
  const int kt_lo = split_lo(Lk, BK, split, splits);
  const KvWalk<D, D, BK, true> walk{K, V, sK, sV, ktag, qs, b, h, H, Lk, split_hi(Lk, BK, split, splits), has_mask,
                                    window};

  load_tile_cm<D, BQ>(sQ, Q, b, h, q0, Lq, H);
  bool all;
  int cur = walk.start(kt_lo, all);

  const int w0 = warp * 16;
  const RowRange qr[1][2] = {{row_range(row_tag(qtag, q0 + w0 + g, Lq, has_mask), has_mask, window),
                              row_range(row_tag(qtag, q0 + w0 + g + 8, Lq, has_mask), has_mask, window)}};
  float o[1][ND][4];
  zero_mt(o);
  float mx[1][2] = {{NEG_INF, NEG_INF}}, ls[1][2] = {{0.0f, 0.0f}};

  for (int it = 0; cur < walk.hi; it++) {
    bool nxt_all;
    const int nxt = walk.step(cur, it, nxt_all);
    const bf16* cK = walk.k(it);
    const bf16* cV = walk.v(it);

    // S = Q K^T (64 x BK)
    float s[1][NT][4];  // (the first k-step overwrites: scale-d 0)
    wg_fence();
#pragma unroll
    for (int kk = 0; kk < KD; kk++) wgmma_ss<BK>(s[0], desc_k<D>(sQ, kk), desc_k<D>(cK, kk), kk > 0);
    wg_commit();
    wg_wait<0>();
    wg_hold(s[0]);
    fwd_softmax<1, NT, ND>(s, o, mx, ls, qr, all, ktag, cur * BK, Lk, has_mask, sl2, t4);
    wg_acc_pb<NT, D>(o[0], s[0], cV);  // O += P V
    __syncthreads();  // this buffer is refilled two tiles on
    cur = nxt;
    all = nxt_all;
  }
  cp_async_wait<0>();

  fwd_store<1, ND>(o, mx, ls, O, LSE, Opart, Lpart, b, h, H, Lq, D, q0 + w0, split, splits, g, t4);
}

template <int D>
struct WgBwdCfg {
  static constexpr int BK = 16 * NWARPS, BQ = D > 64 ? 32 : 64;
  static constexpr int SMEM = (2 * BK + 4 * BQ) * D * 2 + 4 * BQ * 4;  // K, V, 2 x (Q, dO), 2 x (lse, Dv)
};

template <int D>
__device__ void flash_bwd_wg(const bf16* __restrict__ Q, const bf16* __restrict__ K, const bf16* __restrict__ V,
                             const bf16* __restrict__ dO, const float* __restrict__ LSE, const float* __restrict__ Dv,
                             bf16* __restrict__ dK, bf16* __restrict__ dV, const int* __restrict__ qtag,
                             const int* __restrict__ ktag, int has_mask, int window, float scale, int H, int Lq,
                             int Lk) {
  typedef WgBwdCfg<D> C;
  constexpr int BQ = C::BQ, BK = C::BK, NQ = BQ / 8, ND = D / 8, KD = D / 16;
  NF_DYN_SMEM(smem);
  bf16* sK = reinterpret_cast<bf16*>(smem);
  bf16* sV = sK + BK * D;
  bf16* sQ = sV + BK * D;                                   // [2][BQ][D]
  bf16* sdO = sQ + 2 * BQ * D;                              // [2][BQ][D]
  float* slse = reinterpret_cast<float*>(sdO + 2 * BQ * D);  // [2][BQ], log2 units
  float* sdv = slse + 2 * BQ;                               // [2][BQ]
  const int h = blockIdx.y, b = blockIdx.z, k0 = blockIdx.x * BK;
  const int warp = threadIdx.x >> 5, lane = threadIdx.x & 31, g = lane >> 2, t4 = lane & 3;
  const float sl2 = scale * LOG2E;

  const TileSum ks = tile_summary(ktag, k0, BK, Lk, has_mask);
  const QWalk<D, D, BQ, NTHREADS, true> walk{Q, dO, LSE, Dv, sQ, sdO, slse, sdv, qtag, ks, b, h, H, Lq,
                                             (Lq + BQ - 1) / BQ, has_mask, window};

  load_tile_cm<D, BK>(sK, K, b, h, k0, Lk, H);
  load_tile_cm<D, BK>(sV, V, b, h, k0, Lk, H);
  bool all;
  int cur = walk.start(all);

  const int r0 = warp * 16 + g;  // this thread's keys r0 and r0 + 8 of the tile
  const int kt0 = row_tag(ktag, k0 + r0, Lk, has_mask), kt1 = row_tag(ktag, k0 + r0 + 8, Lk, has_mask);
  float dk[ND][4], dv[ND][4];
  zero(dk);
  zero(dv);

  for (int it = 0; cur < walk.ntiles; it++) {
    bool nxt_all;
    const int nxt = walk.step(cur, it, nxt_all);
    const auto [cQ, cdO, clse, cdv] = walk.tile(it);
    const int q0 = cur * BQ;

    // S^T = K Q^T and dP^T = V dO^T (64 keys x BQ queries)
    float st[NQ][4], dp[NQ][4];  // (the first k-step overwrites: scale-d 0)
    wg_fence();
#pragma unroll
    for (int kk = 0; kk < KD; kk++) {
      wgmma_ss<BQ>(st, desc_k<D>(sK, kk), desc_k<D>(cQ, kk), kk > 0);
      wgmma_ss<BQ>(dp, desc_k<D>(sV, kk), desc_k<D>(cdO, kk), kk > 0);
    }
    wg_commit();
    wg_wait<0>();
    wg_hold(st);
    wg_hold(dp);
    bwd_p_ds<NQ>(st, dp, clse, cdv, all, qtag, q0, Lq, kt0, kt1, has_mask, window, sl2, scale, t4);
    // dV += P^T dO, dK += dS^T Q
    uint32_t pa[NQ / 2][4], sa[NQ / 2][4];
    pack_p<NQ>(pa, st);
    pack_p<NQ>(sa, dp);
    wg_hold(dv);
    wg_hold(dk);
    wg_fence();
#pragma unroll
    for (int kq = 0; kq < BQ / 16; kq++) {
      wgmma_rs_t<D>(dv, pa[kq], desc_mn<D>(cdO, kq), 1);
      wgmma_rs_t<D>(dk, sa[kq], desc_mn<D>(cQ, kq), 1);
    }
    wg_commit();
    wg_wait<0>();
    wg_hold(dv);
    wg_hold(dk);
    __syncthreads();  // this Q/dO buffer is refilled two tiles on
    cur = nxt;
    all = nxt_all;
  }
  cp_async_wait<0>();

  store_kv_grads<ND>(dk, dv, dK, dV, b, h, H, Lk, D, k0 + warp * 16, g, t4);
}

template <int D>
struct WgDqCfg {
  static constexpr int BQ = 16 * NWARPS, BK = 64;
  static constexpr int SMEM = (2 * BQ + 4 * BK) * D * 2;  // Q, dO, 2 x (K, V), unpadded
};

template <int D>
__device__ void flash_bwd_dq_wg(const bf16* __restrict__ Q, const bf16* __restrict__ K, const bf16* __restrict__ V,
                                const bf16* __restrict__ dO, const float* __restrict__ LSE,
                                const float* __restrict__ Dv, bf16* __restrict__ dQ, const int* __restrict__ qtag,
                                const int* __restrict__ ktag, int has_mask, int window, float scale, int H, int Lq,
                                int Lk) {
  typedef WgDqCfg<D> C;
  constexpr int BQ = C::BQ, BK = C::BK, NT = BK / 8, ND = D / 8, KD = D / 16;
  NF_DYN_SMEM(smem);
  bf16* sQ = reinterpret_cast<bf16*>(smem);
  bf16* sdO = sQ + BQ * D;
  bf16* sK = sdO + BQ * D;     // [2][BK][D]
  bf16* sV = sK + 2 * BK * D;  // [2][BK][D]
  const int h = blockIdx.y, b = blockIdx.z, q0 = blockIdx.x * BQ;
  const int warp = threadIdx.x >> 5, lane = threadIdx.x & 31, g = lane >> 2, t4 = lane & 3;
  const float sl2 = scale * LOG2E;

  const TileSum qs = tile_summary(qtag, q0, BQ, Lq, has_mask);
  const KvWalk<D, D, BK, true> walk{K, V, sK, sV, ktag, qs, b, h, H, Lk, (Lk + BK - 1) / BK, has_mask, window};

  load_tile_cm<D, BQ>(sQ, Q, b, h, q0, Lq, H);
  load_tile_cm<D, BQ>(sdO, dO, b, h, q0, Lq, H);
  bool all;
  int cur = walk.start(0, all);

  const int w0 = warp * 16;
  RowRange qr[1][2];
  float lse[1][2], dd[1][2];
  dq_rows<1>(qr, lse, dd, qtag, LSE, Dv, b, h, H, Lq, q0 + w0 + g, has_mask, window);
  float dq[1][ND][4];
  zero_mt(dq);

  for (int it = 0; cur < walk.hi; it++) {
    bool nxt_all;
    const int nxt = walk.step(cur, it, nxt_all);
    const bf16* cK = walk.k(it);
    const bf16* cV = walk.v(it);
    const int k0 = cur * BK;

    // S = Q K^T and dP = dO V^T (64 x BK)
    float s[1][NT][4], dp[1][NT][4];  // (the first k-step overwrites: scale-d 0)
    wg_fence();
#pragma unroll
    for (int kk = 0; kk < KD; kk++) {
      wgmma_ss<BK>(s[0], desc_k<D>(sQ, kk), desc_k<D>(cK, kk), kk > 0);
      wgmma_ss<BK>(dp[0], desc_k<D>(sdO, kk), desc_k<D>(cV, kk), kk > 0);
    }
    wg_commit();
    wg_wait<0>();
    wg_hold(s[0]);
    wg_hold(dp[0]);
    dq_ds<1, NT>(s, dp, qr, lse, dd, all, ktag, k0, Lk, has_mask, sl2, scale, t4);
    wg_acc_pb<NT, D>(dq[0], s[0], cK);  // dQ += dS K
    __syncthreads();  // this buffer is refilled two tiles on
    cur = nxt;
    all = nxt_all;
  }
  cp_async_wait<0>();

  store_rows_bf16<1, ND>(dq, dQ, b, h, H, Lq, D, q0 + w0, g, t4);
}

// Shared-memory sizes (WgFwdCfg, WgBwdCfg, WgDqCfg ::SMEM) are mirrored by nf_model::cuda::flash.
#define WG_ENTRY(DD)                                                                                          \
  extern "C" __global__ void __launch_bounds__(NTHREADS) nf_flash_fwd_wg_d##DD(                               \
      const bf16* Q, const bf16* K, const bf16* V, bf16* O, float* LSE, const int* qtag, const int* ktag,     \
      int has_mask, int window, float scale, int H, int Lq, int Lk, int splits, float* Opart, float* Lpart) { \
    flash_fwd_wg<DD>(Q, K, V, O, LSE, qtag, ktag, has_mask, window, scale, H, Lq, Lk, splits, Opart, Lpart);  \
  }
#define WG_BWD_ENTRY(DD)                                                                                       \
  extern "C" __global__ void __launch_bounds__(NTHREADS) nf_flash_bwd_wg_d##DD(                                \
      const bf16* Q, const bf16* K, const bf16* V, const bf16* dO, const float* LSE, const float* Dv, bf16* dK, \
      bf16* dV, const int* qtag, const int* ktag, int has_mask, int window, float scale, int H, int Lq, int Lk) { \
    flash_bwd_wg<DD>(Q, K, V, dO, LSE, Dv, dK, dV, qtag, ktag, has_mask, window, scale, H, Lq, Lk);            \
  }                                                                                                            \
  extern "C" __global__ void __launch_bounds__(NTHREADS) nf_flash_bwd_dq_wg_d##DD(                             \
      const bf16* Q, const bf16* K, const bf16* V, const bf16* dO, const float* LSE, const float* Dv, bf16* dQ, \
      const int* qtag, const int* ktag, int has_mask, int window, float scale, int H, int Lq, int Lk) {         \
    flash_bwd_dq_wg<DD>(Q, K, V, dO, LSE, Dv, dQ, qtag, ktag, has_mask, window, scale, H, Lq, Lk);             \
  }
WG_ENTRY(64)
WG_ENTRY(128)
WG_BWD_ENTRY(64)
WG_BWD_ENTRY(128)
