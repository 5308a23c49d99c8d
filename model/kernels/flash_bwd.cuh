// Flash attention (flash_attn.cu): the backward — the row dots D = dO·O, the
// key-tile kernel (dK, dV, and dQ by atomics or not at all), and the
// deterministic dQ kernel over query tiles.
#pragma once

// ---------------------------------------------------------------- backward
// Dv[b, h, q] = sum_d dO * O (f32), one warp per row.
__device__ void flash_bwd_dot(const bf16* __restrict__ dO, const bf16* __restrict__ O, float* __restrict__ Dv,
                              int B, int H, int L, int D) {
  int rowid = blockIdx.x * NWARPS + threadIdx.x / 32, lane = threadIdx.x % 32;
  if (rowid >= B * L * H) return;
  int h = rowid % H, q = (rowid / H) % L, b = rowid / (H * L);
  const bf16* a = dO + (size_t)rowid * D;
  const bf16* o = O + (size_t)rowid * D;
  float s = 0.0f;
  for (int d = lane; d < D; d += 32) s += __bfloat162float(a[d]) * __bfloat162float(o[d]);
  for (int x = 16; x > 0; x >>= 1) s += __shfl_xor_sync(0xffffffff, s, x);
  if (lane == 0) Dv[((size_t)b * H + h) * L + q] = s;
}

template <int D>
struct BwdCfg {
  // D = 128 takes 32-query tiles so dK, dV, S^T and dP^T fit in registers.
  static constexpr int BK = 16 * NWARPS, BQ = D > 64 ? 32 : 64, LD = D + 8, LDS = BQ + 8;
  // K, V, 2 x (Q, dO), dS^T, 2 x (lse, Dv)
  static constexpr int SMEM = (2 * BK + 4 * BQ) * LD * 2 + BK * LDS * 2 + 4 * BQ * 4;
};

__device__ __forceinline__ void atomic_add2(float* p, float a, float b) {
#if __CUDA_ARCH__ >= 900
  atomicAdd(reinterpret_cast<float2*>(p), make_float2(a, b));
#else
  atomicAdd(p, a);
  atomicAdd(p + 1, b);
#endif
}

// A key tile's walk over the query tiles that may attend it, in order: Q
// and dO double-buffered in shared memory with cp.async, the rows' LSE (log2
// units; -inf past Lq) and D beside them. The key-tile backward kernels. CM:
// Q and dO in the core-matrix layout of the wgmma kernels (load_tile_cm, LD
// = D, THREADS = NTHREADS), read by wgmma.
template <int D, int LD, int BQ, int THREADS, bool CM = false>
struct QWalk {
  static constexpr bool ASYNC_READS = CM;
  const bf16 *Q, *dO;
  const float *LSE, *Dv;
  bf16 *sQ, *sdO;       // [2][BQ][LD] each
  float *slse, *sdv;    // [2][BQ] each
  const int* qtag;
  TileSum ks;
  int b, h, H, Lq, ntiles, has_mask, window;

  __device__ __forceinline__ int next(int qt, bool& all) const {
    return walk_next<false>(qt, ntiles, ks, qtag, BQ, Lq, has_mask, window, all);
  }
  __device__ __forceinline__ void load(int qt, int buf) const {
    if constexpr (CM) {
      load_tile_cm<D, BQ>(sQ + buf * BQ * LD, Q, b, h, qt * BQ, Lq, H);
      load_tile_cm<D, BQ>(sdO + buf * BQ * LD, dO, b, h, qt * BQ, Lq, H);
    } else {
      load_tile<D, LD, BQ, THREADS>(sQ + buf * BQ * LD, Q, b, h, qt * BQ, Lq, H);
      load_tile<D, LD, BQ, THREADS>(sdO + buf * BQ * LD, dO, b, h, qt * BQ, Lq, H);
    }
    for (int i = threadIdx.x; i < BQ; i += THREADS) {
      const int q = qt * BQ + i;
      const bool in = q < Lq;
      slse[buf * BQ + i] = in ? LSE[((size_t)b * H + h) * Lq + q] * LOG2E : NEG_INF;
      sdv[buf * BQ + i] = in ? Dv[((size_t)b * H + h) * Lq + q] : 0.0f;
    }
  }
  __device__ __forceinline__ int start(bool& all) const { return walk_start(*this, 0, ntiles, all); }
  __device__ __forceinline__ int step(int cur, int it, bool& all) const { return walk_step(*this, cur, it, ntiles, all); }
  // iteration `it`'s buffers: Q, dO, the rows' LSE and D
  struct Tile {
    const bf16 *q, *dout;
    const float *lse, *dv;
  };
  __device__ __forceinline__ Tile tile(int it) const {
    const int o = (it & 1) * BQ;
    return {sQ + o * LD, sdO + o * LD, slse + o, sdv + o};
  }
};

// A key tile's S^T and dP^T (16 keys x NQ 8-query tiles a warp, this
// thread's keys of tags kt0 and kt1) against one query tile (from q0, the
// rows' LSE in log2 units and D in shared memory): P^T and dS^T = P^T (dP^T
// - D) scale in their place. The key-tile backward's (mma.sync and wgmma).
template <int NQ>
__device__ __forceinline__ void bwd_p_ds(float (&st)[NQ][4], float (&dp)[NQ][4], const float* clse, const float* cdv,
                                         bool all, const int* __restrict__ qtag, int q0, int Lq, int kt0, int kt1,
                                         int has_mask, int window, float sl2, float scale, int t4) {
  const ColRange c0 = col_range(kt0, has_mask, window), c1 = col_range(kt1, has_mask, window);
#pragma unroll
  for (int j = 0; j < NQ; j++) {
#pragma unroll
    for (int e = 0; e < 2; e++) {
      const int c = j * 8 + 2 * t4 + e;
      const float lse = clse[c], dd = cdv[c];
      bool ok0 = lse != NEG_INF, ok1 = ok0;
      if (!all) {
        const int qt = row_tag(qtag, q0 + c, Lq, has_mask);
        ok0 = ok0 & col_allows(c0, qt);
        ok1 = ok1 & col_allows(c1, qt);
      }
      const float p0 = ok0 ? ex2(st[j][e] * sl2 - lse) : 0.0f;
      const float p1 = ok1 ? ex2(st[j][2 + e] * sl2 - lse) : 0.0f;
      st[j][e] = p0;
      st[j][2 + e] = p1;
      dp[j][e] = p0 * (dp[j][e] - dd) * scale;
      dp[j][2 + e] = p1 * (dp[j][2 + e] - dd) * scale;
    }
  }
}

// Rows r0 + 16 m + g and + 8 of a 16-row-tile accumulator (MT tiles of ND
// 8-column tiles, this thread's columns 2 t4, +1 of each) stored to a (B,
// L, H, D) bf16 tensor at head h; rows past L skipped.
template <int MT, int ND>
__device__ __forceinline__ void store_rows_bf16(const float (&acc)[MT][ND][4], bf16* __restrict__ out, int b, int h,
                                                int H, int L, int D, int r0, int g, int t4) {
#pragma unroll
  for (int m = 0; m < MT; m++) {
    const int qa = r0 + 16 * m + g, qb = qa + 8;
#pragma unroll
    for (int j = 0; j < ND; j++) {
      const int d = j * 8 + 2 * t4;
      if (qa < L)
        *reinterpret_cast<uint32_t*>(out + ((size_t)(b * L + qa) * H + h) * D + d) = pack_bf16(acc[m][j][0], acc[m][j][1]);
      if (qb < L)
        *reinterpret_cast<uint32_t*>(out + ((size_t)(b * L + qb) * H + h) * D + d) = pack_bf16(acc[m][j][2], acc[m][j][3]);
    }
  }
}

// dK and dV of this thread's keys r0 + g and + 8 (the key-tile kernels'
// accumulators) stored in bf16; keys past Lk skipped.
template <int ND>
__device__ __forceinline__ void store_kv_grads(const float (&dk)[ND][4], const float (&dv)[ND][4],
                                               bf16* __restrict__ dK, bf16* __restrict__ dV, int b, int h, int H,
                                               int Lk, int D, int r0, int g, int t4) {
  const int ka = r0 + g, kb = ka + 8;
#pragma unroll
  for (int j = 0; j < ND; j++) {
    const int d = j * 8 + 2 * t4;
    if (ka < Lk) {
      *reinterpret_cast<uint32_t*>(dK + ((size_t)(b * Lk + ka) * H + h) * D + d) = pack_bf16(dk[j][0], dk[j][1]);
      *reinterpret_cast<uint32_t*>(dV + ((size_t)(b * Lk + ka) * H + h) * D + d) = pack_bf16(dv[j][0], dv[j][1]);
    }
    if (kb < Lk) {
      *reinterpret_cast<uint32_t*>(dK + ((size_t)(b * Lk + kb) * H + h) * D + d) = pack_bf16(dk[j][2], dk[j][3]);
      *reinterpret_cast<uint32_t*>(dV + ((size_t)(b * Lk + kb) * H + h) * D + d) = pack_bf16(dv[j][2], dv[j][3]);
    }
  }
}

template <int D>
__device__ void flash_bwd(const bf16* __restrict__ Q, const bf16* __restrict__ K, const bf16* __restrict__ V,
                          const bf16* __restrict__ dO, const float* __restrict__ LSE, const float* __restrict__ Dv,
                          float* __restrict__ dQ, bf16* __restrict__ dK, bf16* __restrict__ dV,
                          const int* __restrict__ qtag, const int* __restrict__ ktag, int has_mask, int window,
                          float scale, int H, int Lq, int Lk) {
  typedef BwdCfg<D> C;
  constexpr int BQ = C::BQ, BK = C::BK, LD = C::LD, LDS = C::LDS, NQ = BQ / 8, ND = D / 8;
  // dQ: (BQ / 16) row tiles x WPM warps each, every warp DW columns of D
  constexpr int MT = BQ / 16, WPM = NWARPS / MT, DW = D / WPM;
  NF_DYN_SMEM(smem);
  bf16* sK = reinterpret_cast<bf16*>(smem);
  bf16* sV = sK + BK * LD;
  bf16* sQ = sV + BK * LD;        // [2][BQ][LD]
  bf16* sdO = sQ + 2 * BQ * LD;   // [2][BQ][LD]
  bf16* sdS = sdO + 2 * BQ * LD;  // [BK][LDS], dS^T
  float* slse = reinterpret_cast<float*>(sdS + BK * LDS);  // [2][BQ], log2 units
  float* sdv = slse + 2 * BQ;                              // [2][BQ]
  const int h = blockIdx.y, b = blockIdx.z, k0 = blockIdx.x * BK;
  const int warp = threadIdx.x >> 5, lane = threadIdx.x & 31, g = lane >> 2, t4 = lane & 3;
  const float sl2 = scale * LOG2E;

  const TileSum ks = tile_summary(ktag, k0, BK, Lk, has_mask);
  const QWalk<D, LD, BQ, NTHREADS> walk{Q, dO, LSE, Dv, sQ, sdO, slse, sdv, qtag, ks, b, h, H, Lq,
                                        (Lq + BQ - 1) / BQ, has_mask, window};

  load_tile<D, LD, BK>(sK, K, b, h, k0, Lk, H);
  load_tile<D, LD, BK>(sV, V, b, h, k0, Lk, H);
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

    // S^T = K Q^T and dP^T = V dO^T (16 keys x BQ queries per warp)
    float st[NQ][4], dp[NQ][4];
    zero(st);
    zero(dp);
#pragma unroll
    for (int kk = 0; kk < D / 16; kk++) {
      uint32_t ka[4], va[4];
      frag_a<LD>(ka, sK, warp * 16, kk * 16, lane);
      frag_a<LD>(va, sV, warp * 16, kk * 16, lane);
#pragma unroll
      for (int jj = 0; jj < NQ / 2; jj++) {
        uint32_t qb[4], ob[4];
        // frag_b_t's address, computed once for both tiles: through frag_b_t
        // nvcc 13.0 gave this kernel 234 registers at Dh 64 instead of 186
        const int off = (jj * 16 + (lane & 7) + ((lane >> 4) << 3)) * LD + kk * 16 + ((lane >> 3) & 1) * 8;
        ldsm_x4(qb, cQ + off);
        ldsm_x4(ob, cdO + off);
        mma16816(st[2 * jj], ka, qb[0], qb[1]);
        mma16816(st[2 * jj + 1], ka, qb[2], qb[3]);
        mma16816(dp[2 * jj], va, ob[0], ob[1]);
        mma16816(dp[2 * jj + 1], va, ob[2], ob[3]);
      }
    }
    bwd_p_ds<NQ>(st, dp, clse, cdv, all, qtag, q0, Lq, kt0, kt1, has_mask, window, sl2, scale, t4);
    // dV += P^T dO, dK += dS^T Q (A operands from registers); dS^T to shared memory
#pragma unroll
    for (int kq = 0; kq < BQ / 16; kq++) {
      uint32_t pa[4] = {pack_bf16(st[2 * kq][0], st[2 * kq][1]), pack_bf16(st[2 * kq][2], st[2 * kq][3]),
                        pack_bf16(st[2 * kq + 1][0], st[2 * kq + 1][1]), pack_bf16(st[2 * kq + 1][2], st[2 * kq + 1][3])};
      uint32_t sa[4] = {pack_bf16(dp[2 * kq][0], dp[2 * kq][1]), pack_bf16(dp[2 * kq][2], dp[2 * kq][3]),
                        pack_bf16(dp[2 * kq + 1][0], dp[2 * kq + 1][1]), pack_bf16(dp[2 * kq + 1][2], dp[2 * kq + 1][3])};
      if (dQ != nullptr) {
        *reinterpret_cast<uint32_t*>(sdS + r0 * LDS + kq * 16 + 2 * t4) = sa[0];
        *reinterpret_cast<uint32_t*>(sdS + (r0 + 8) * LDS + kq * 16 + 2 * t4) = sa[1];
        *reinterpret_cast<uint32_t*>(sdS + r0 * LDS + kq * 16 + 8 + 2 * t4) = sa[2];
        *reinterpret_cast<uint32_t*>(sdS + (r0 + 8) * LDS + kq * 16 + 8 + 2 * t4) = sa[3];
      }
#pragma unroll
      for (int dd = 0; dd < D / 16; dd++) {
        uint32_t ob[4], qb[4];
        frag_b<LD>(ob, cdO, kq * 16, dd * 16, lane);
        frag_b<LD>(qb, cQ, kq * 16, dd * 16, lane);
        mma16816(dv[2 * dd], pa, ob[0], ob[1]);
        mma16816(dv[2 * dd + 1], pa, ob[2], ob[3]);
        mma16816(dk[2 * dd], sa, qb[0], qb[1]);
        mma16816(dk[2 * dd + 1], sa, qb[2], qb[3]);
      }
    }
    // dQ (BQ x D) += dS K over this block's keys: warp -> row tile mt, columns
    // [dw0, dw0 + DW); skipped with dQ = null (flash_bwd_dq computes it, in order)
    if (dQ != nullptr) {
      __syncthreads();
      const int mt = warp % MT, dw0 = (warp / MT) * DW;
      float dq[DW / 8][4];
      zero(dq);
#pragma unroll
      for (int kk = 0; kk < BK / 16; kk++) {
        uint32_t a[4];
        frag_a_t<LDS>(a, sdS, kk * 16, mt * 16, lane);
#pragma unroll
        for (int dd = 0; dd < DW / 16; dd++) {
          uint32_t kb[4];
          frag_b<LD>(kb, sK, kk * 16, dw0 + dd * 16, lane);
          mma16816(dq[2 * dd], a, kb[0], kb[1]);
          mma16816(dq[2 * dd + 1], a, kb[2], kb[3]);
        }
      }
      const int qa = q0 + mt * 16 + g, qb = qa + 8;
#pragma unroll
      for (int j = 0; j < DW / 8; j++) {
        const int d = dw0 + j * 8 + 2 * t4;
        if (qa < Lq) atomic_add2(dQ + ((size_t)(b * Lq + qa) * H + h) * D + d, dq[j][0], dq[j][1]);
        if (qb < Lq) atomic_add2(dQ + ((size_t)(b * Lq + qb) * H + h) * D + d, dq[j][2], dq[j][3]);
      }
    }
    __syncthreads();  // dS^T and this Q/dO buffer are rewritten on
    cur = nxt;
    all = nxt_all;
  }
  cp_async_wait<0>();

  store_kv_grads<ND>(dk, dv, dK, dV, b, h, H, Lk, D, k0 + warp * 16, g, t4);
}

// dQ alone, in a fixed order (the deterministic backward): the forward's
// structure — one block per query tile, 4 warps of MT 16-row tiles, K/V
// tiles double-buffered — recomputing S = Q K^T and dP = dO V^T per key
// tile, then P = exp(S - LSE), dS = P (dP - D) scale and dQ += dS K, all in
// registers (dS's accumulator layout is the A-operand layout, as P's in the
// forward); dQ stored once in bf16. Same formulas as flash_bwd's dQ; only the
// order of the f32 sums differs (key tiles in order, not as blocks finish).
template <int D, int MT, int BK_ = (MT > 1 && D > 64 ? 32 : 64)>
struct DqCfg {
  static constexpr int BQ = 16 * MT * NWARPS, BK = BK_, LD = D + 8;
  static constexpr int SMEM = (2 * BQ + 4 * BK) * LD * 2;  // Q, dO, 2 x (K, V)
};

// A query tile's S and dP against one key tile (from k0; MT 16-row tiles of
// NT 8-key tiles a warp, this thread's rows' tags, LSE in log2 units and D):
// dS = P (dP - D) scale in place of S. The dQ kernels' (mma.sync and wgmma).
template <int MT, int NT>
__device__ __forceinline__ void dq_ds(float (&s)[MT][NT][4], const float (&dp)[MT][NT][4], const RowRange (&qr)[MT][2],
                                      const float (&lse)[MT][2], const float (&dd)[MT][2], bool all,
                                      const int* __restrict__ ktag, int k0, int Lk, int has_mask, float sl2,
                                      float scale, int t4) {
#pragma unroll
  for (int j = 0; j < NT; j++) {
#pragma unroll
    for (int e = 0; e < 2; e++) {
      const int kt = all ? 0 : row_tag(ktag, k0 + j * 8 + 2 * t4 + e, Lk, has_mask);
#pragma unroll
      for (int m = 0; m < MT; m++) {
        const bool ok0 = (lse[m][0] != NEG_INF) & (all | row_allows(qr[m][0], kt));
        const bool ok1 = (lse[m][1] != NEG_INF) & (all | row_allows(qr[m][1], kt));
        const float p0 = ok0 ? ex2(s[m][j][e] * sl2 - lse[m][0]) : 0.0f;
        const float p1 = ok1 ? ex2(s[m][j][2 + e] * sl2 - lse[m][1]) : 0.0f;
        s[m][j][e] = p0 * (dp[m][j][e] - dd[m][0]) * scale;
        s[m][j][2 + e] = p1 * (dp[m][j][2 + e] - dd[m][1]) * scale;
      }
    }
  }
}

// The dQ kernels' row state of this thread's rows r0 + 16 m and + 8: their
// tags, log-sum-exp in log2 units (-inf: the row attends nothing, P = 0; and
// past Lq) and D.
template <int MT>
__device__ __forceinline__ void dq_rows(RowRange (&qr)[MT][2], float (&lse)[MT][2], float (&dd)[MT][2],
                                        const int* __restrict__ qtag, const float* __restrict__ LSE,
                                        const float* __restrict__ Dv, int b, int h, int H, int Lq, int r0,
                                        int has_mask, int window) {
  const size_t row = ((size_t)b * H + h) * Lq;
#pragma unroll
  for (int m = 0; m < MT; m++) {
#pragma unroll
    for (int r = 0; r < 2; r++) {
      const int q = r0 + 16 * m + 8 * r;
      qr[m][r] = row_range(row_tag(qtag, q, Lq, has_mask), has_mask, window);
      lse[m][r] = q < Lq ? LSE[row + q] * LOG2E : NEG_INF;
      dd[m][r] = q < Lq ? Dv[row + q] : 0.0f;
    }
  }
}

template <int D, int MT, int BK_ = DqCfg<D, MT>::BK>
__device__ void flash_bwd_dq(const bf16* __restrict__ Q, const bf16* __restrict__ K, const bf16* __restrict__ V,
                             const bf16* __restrict__ dO, const float* __restrict__ LSE,
                             const float* __restrict__ Dv, bf16* __restrict__ dQ, const int* __restrict__ qtag,
                             const int* __restrict__ ktag, int has_mask, int window, float scale, int H, int Lq,
                             int Lk) {
  typedef DqCfg<D, MT, BK_> C;
  constexpr int BQ = C::BQ, BK = C::BK, LD = C::LD, NT = BK / 8, ND = D / 8;
  NF_DYN_SMEM(smem);
  bf16* sQ = reinterpret_cast<bf16*>(smem);
  bf16* sdO = sQ + BQ * LD;
  bf16* sK = sdO + BQ * LD;     // [2][BK][LD]
  bf16* sV = sK + 2 * BK * LD;  // [2][BK][LD]
  const int h = blockIdx.y, b = blockIdx.z, q0 = blockIdx.x * BQ;
  const int warp = threadIdx.x >> 5, lane = threadIdx.x & 31, g = lane >> 2, t4 = lane & 3;
  const float sl2 = scale * LOG2E;

  const TileSum qs = tile_summary(qtag, q0, BQ, Lq, has_mask);
  const KvWalk<D, LD, BK> walk{K, V, sK, sV, ktag, qs, b, h, H, Lk, (Lk + BK - 1) / BK, has_mask, window};

  load_tile<D, LD, BQ>(sQ, Q, b, h, q0, Lq, H);
  load_tile<D, LD, BQ>(sdO, dO, b, h, q0, Lq, H);
  bool all;
  int cur = walk.start(0, all);

  const int w0 = warp * 16 * MT;
  RowRange qr[MT][2];
  float lse[MT][2], dd[MT][2];
  dq_rows<MT>(qr, lse, dd, qtag, LSE, Dv, b, h, H, Lq, q0 + w0 + g, has_mask, window);
  float dq[MT][ND][4];
  zero_mt(dq);

  for (int it = 0; cur < walk.hi; it++) {
    bool nxt_all;
    const int nxt = walk.step(cur, it, nxt_all);
    const bf16* cK = walk.k(it);
    const bf16* cV = walk.v(it);
    const int k0 = cur * BK;

    // S = Q K^T and dP = dO V^T (16 x BK per row tile)
    float s[MT][NT][4], dp[MT][NT][4];
    zero_mt(s);
    zero_mt(dp);
#pragma unroll
    for (int kk = 0; kk < D / 16; kk++) {
      uint32_t qf[MT][4], of[MT][4];
#pragma unroll
      for (int m = 0; m < MT; m++) {
        frag_a<LD>(qf[m], sQ, w0 + 16 * m, kk * 16, lane);
        frag_a<LD>(of[m], sdO, w0 + 16 * m, kk * 16, lane);
      }
      mma_abt<MT, NT, LD>(s, qf, cK, kk, lane);
      mma_abt<MT, NT, LD>(dp, of, cV, kk, lane);
    }
    dq_ds<MT, NT>(s, dp, qr, lse, dd, all, ktag, k0, Lk, has_mask, sl2, scale, t4);
    // dQ += dS K
    mma_pb<D, MT, NT, LD>(dq, s, cK, lane);
    __syncthreads();  // this buffer is refilled two tiles on
    cur = nxt;
    all = nxt_all;
  }
  cp_async_wait<0>();

  store_rows_bf16<MT, ND>(dq, dQ, b, h, H, Lq, D, q0 + w0, g, t4);
}
