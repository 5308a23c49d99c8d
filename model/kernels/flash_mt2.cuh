// Flash attention with two 16-row query tiles a warp: included by
// flash_attn.cu (one PTX module), after the helpers it uses there.
#pragma once

// ---------------------------------------------------------------- two row tiles a warp
// The forward and the deterministic dQ kernel with MT 16-row tiles a warp
// (kernels.flash_mt2: MT = 2, 4 warps x 32 queries, 128-query tiles). At 16
// rows a warp every 16 x 16 K (or V) fragment a warp reads from shared
// memory with ldmatrix feeds one MMA of its row tile, 256 bytes an MMA, at
// 128 bytes a clock an SM about what the tensor cores take per MMA. That
// these reads bound the kernels is our reading of the figures, not yet a
// measurement: at wan5b's step attention ran at about 130 TFLOP/s (65.7 ms
// against PyTorch's 33.1, BENCHMARKS.md call [18]), and 128-query tiles of
// 8 warps of 16 rows, which halve the global loads but not these reads,
// were slower (call [20]). With two row tiles each fragment feeds two MMAs,
// as FlashAttention-2 arranges its warps; check-kernels' timing rows and
// profile-kernels' `mt2` step measure it.
//
// The same formulas as the 16-row kernels, not always the same bits: the
// forward scales S to log2 units inside the row max and the exponent
// (x -> x sl2 is monotonic, so the max of the scaled scores is the scaled
// max; no pass over S only to scale it), which the compiler may contract
// into one FMA, and at D = 128 its 32-key tiles step the online softmax
// twice as often. A 128-query tile's tile test is coarser, so it may visit
// key tiles the mask rules out for every one of its rows: their scores are
// -inf, their probabilities and dS exact zeros, which leave m, l, O and dQ
// as they were. The dQ kernel at D = 128 walks 32-key tiles (dQ, S and dP
// of 32 rows fit the 255 registers only so), summing dQ over the key
// slices of 16 in the same order. check-kernels holds both against the f32
// composite and the 16-row kernels, and demands two runs' bits equal.

// acc[m] (16 x BK per row tile) += a[m] · B^T over a BK-row tile B in shared
// memory (rows: keys), columns kk*16..+16 of the A rows: each B fragment
// loaded once for the MT row tiles
template <int MT, int NT, int LD>
__device__ __forceinline__ void mma_abt_mt(float (&acc)[MT][NT][4], const uint32_t (&a)[MT][4], const bf16* B, int kk,
                                           int lane) {
#pragma unroll
  for (int jj = 0; jj < NT / 2; jj++) {
    uint32_t bb[4];
    ldsm_x4(bb, B + (jj * 16 + (lane & 7) + ((lane >> 4) << 3)) * LD + kk * 16 + ((lane >> 3) & 1) * 8);
#pragma unroll
    for (int m = 0; m < MT; m++) {
      mma16816(acc[m][2 * jj], a[m], bb[0], bb[1]);
      mma16816(acc[m][2 * jj + 1], a[m], bb[2], bb[3]);
    }
  }
}

// acc[m] (16 x D) += p[m] (16 x BK, accumulator layout = A-operand layout) · B
// over a BK x D tile B in shared memory, each B fragment loaded once for the
// MT row tiles
template <int D, int MT, int NT, int LD>
__device__ __forceinline__ void mma_pb_mt(float (&acc)[MT][D / 8][4], const float (&p)[MT][NT][4], const bf16* B,
                                          int lane) {
#pragma unroll
  for (int kk = 0; kk < NT / 2; kk++) {
    uint32_t pa[MT][4];
#pragma unroll
    for (int m = 0; m < MT; m++) {
      pa[m][0] = pack_bf16(p[m][2 * kk][0], p[m][2 * kk][1]);
      pa[m][1] = pack_bf16(p[m][2 * kk][2], p[m][2 * kk][3]);
      pa[m][2] = pack_bf16(p[m][2 * kk + 1][0], p[m][2 * kk + 1][1]);
      pa[m][3] = pack_bf16(p[m][2 * kk + 1][2], p[m][2 * kk + 1][3]);
    }
#pragma unroll
    for (int dd = 0; dd < D / 16; dd++) {
      uint32_t bb[4];
      ldsm_x4_t(bb, B + (kk * 16 + (lane & 7) + ((lane >> 3) & 1) * 8) * LD + dd * 16 + (lane >> 4) * 8);
#pragma unroll
      for (int m = 0; m < MT; m++) {
        mma16816(acc[m][2 * dd], pa[m], bb[0], bb[1]);
        mma16816(acc[m][2 * dd + 1], pa[m], bb[2], bb[3]);
      }
    }
  }
}

template <int MT, int N>
__device__ __forceinline__ void zero_mt(float (&a)[MT][N][4]) {
#pragma unroll
  for (int m = 0; m < MT; m++) zero(a[m]);
}

template <int D, int MT, int BK_ = 64>
struct FwdMtCfg {
  static constexpr int BQ = 16 * MT * NWARPS, BK = BK_, LD = D + 8;
  static constexpr int SMEM = (BQ + 4 * BK) * LD * 2;  // Q, 2 x (K, V)
  // Q's fragments stay in registers where they fit beside MT row tiles of O
  // and S (at D = 128 and MT = 2 they would take 64 more): else ldmatrix'd
  // from shared memory for each key tile
  static constexpr bool Q_IN_REGS = MT == 1 || D <= 64;
};

template <int D, int MT, int BK_ = 64>
__device__ void flash_fwd_mt(const bf16* __restrict__ Q, const bf16* __restrict__ K, const bf16* __restrict__ V,
                             bf16* __restrict__ O, float* __restrict__ LSE, const int* __restrict__ qtag,
                             const int* __restrict__ ktag, int has_mask, int window, float scale, int H, int Lq, int Lk,
                             int splits, float* __restrict__ Opart, float* __restrict__ Lpart) {
  typedef FwdMtCfg<D, MT, BK_> C;
  constexpr int BQ = C::BQ, BK = C::BK, LD = C::LD, NT = BK / 8, ND = D / 8, KD = D / 16;
  constexpr int QR = C::Q_IN_REGS ? KD : 1;
  NF_DYN_SMEM(smem);
  bf16* sQ = reinterpret_cast<bf16*>(smem);
  bf16* sK = sQ + BQ * LD;      // [2][BK][LD]
  bf16* sV = sK + 2 * BK * LD;  // [2][BK][LD]
  const int split = blockIdx.x % splits;
  const int h = blockIdx.y, b = blockIdx.z, q0 = (blockIdx.x / splits) * BQ;
  const int warp = threadIdx.x >> 5, lane = threadIdx.x & 31, g = lane >> 2, t4 = lane & 3;
  const float sl2 = scale * LOG2E;

  const TileSum qs = tile_summary(qtag, q0, BQ, Lq, has_mask);
  const int all_tiles = (Lk + BK - 1) / BK, per = (all_tiles + splits - 1) / splits;
  const int kt_lo = split * per;
  const KvWalk<D, LD, BK> walk{K, V, sK, sV, ktag, qs, b, h, H, Lk, min(all_tiles, kt_lo + per), has_mask, window};

  load_tile<D, LD, BQ>(sQ, Q, b, h, q0, Lq, H);
  int cur = walk.start(kt_lo);

  // row tile m of this warp: rows w0 + 16 m .. + 16; this thread's rows
  // w0 + 16 m + g and + 8
  const int w0 = warp * 16 * MT;
  int qt[MT][2];
#pragma unroll
  for (int m = 0; m < MT; m++) {
    qt[m][0] = row_tag(qtag, q0 + w0 + 16 * m + g, Lq, has_mask);
    qt[m][1] = row_tag(qtag, q0 + w0 + 16 * m + g + 8, Lq, has_mask);
  }
  float o[MT][ND][4];
  zero_mt(o);
  float mx[MT][2], ls[MT][2];
#pragma unroll
  for (int m = 0; m < MT; m++) mx[m][0] = mx[m][1] = NEG_INF, ls[m][0] = ls[m][1] = 0.0f;
  uint32_t qf[QR][MT][4];
  bool qf_loaded = false;

  for (int it = 0; cur < walk.hi; it++) {
    const int nxt = walk.step(cur, it);
    if constexpr (C::Q_IN_REGS) {
      if (!qf_loaded) {
#pragma unroll
        for (int kk = 0; kk < KD; kk++)
#pragma unroll
          for (int m = 0; m < MT; m++)
            ldsm_x4(qf[kk][m], sQ + (w0 + 16 * m + (lane & 15)) * LD + kk * 16 + (lane >> 4) * 8);
        qf_loaded = true;
      }
    }
    const bf16* cK = walk.k(it);
    const bf16* cV = walk.v(it);
    const int k0 = cur * BK;

    // S = Q K^T (16 x BK per row tile)
    float s[MT][NT][4];
    zero_mt(s);
#pragma unroll
    for (int kk = 0; kk < KD; kk++) {
      if constexpr (C::Q_IN_REGS) {
        mma_abt_mt<MT, NT, LD>(s, qf[kk], cK, kk, lane);
      } else {
        uint32_t a[MT][4];
#pragma unroll
        for (int m = 0; m < MT; m++) ldsm_x4(a[m], sQ + (w0 + 16 * m + (lane & 15)) * LD + kk * 16 + (lane >> 4) * 8);
        mma_abt_mt<MT, NT, LD>(s, a, cK, kk, lane);
      }
    }
    // mask (the scale to log2 units is applied in the max and the exponent:
    // x -> x sl2 is monotonic, so the row max of the scaled scores is the
    // scaled max, and no pass over S only to scale it)
    if (!tiles_all_attend(qs, tile_summary(ktag, k0, BK, Lk, has_mask), window, has_mask)) {
#pragma unroll
      for (int j = 0; j < NT; j++) {
#pragma unroll
        for (int e = 0; e < 2; e++) {
          const int kt = row_tag(ktag, k0 + j * 8 + 2 * t4 + e, Lk, has_mask);
#pragma unroll
          for (int m = 0; m < MT; m++) {
            if (!pair_allowed(qt[m][0], kt, has_mask, window)) s[m][j][e] = NEG_INF;
            if (!pair_allowed(qt[m][1], kt, has_mask, window)) s[m][j][2 + e] = NEG_INF;
          }
        }
      }
    }
    // online softmax, each row tile as the 16-row kernel's (rows g: s[.][.][0..1],
    // g + 8: s[.][.][2..3]; 4 lanes per row)
#pragma unroll
    for (int m = 0; m < MT; m++) {
      float mx0 = NEG_INF, mx1 = NEG_INF;
#pragma unroll
      for (int j = 0; j < NT; j++) {
        mx0 = fmaxf(mx0, fmaxf(s[m][j][0], s[m][j][1]));
        mx1 = fmaxf(mx1, fmaxf(s[m][j][2], s[m][j][3]));
      }
#pragma unroll
      for (int x = 1; x < 4; x <<= 1) {
        mx0 = fmaxf(mx0, __shfl_xor_sync(0xffffffff, mx0, x));
        mx1 = fmaxf(mx1, __shfl_xor_sync(0xffffffff, mx1, x));
      }
      const float n0 = fmaxf(mx[m][0], mx0 * sl2), n1 = fmaxf(mx[m][1], mx1 * sl2);
      const float u0 = n0 == NEG_INF ? 0.0f : n0, u1 = n1 == NEG_INF ? 0.0f : n1;
      const float a0 = exp2f(mx[m][0] - u0), a1 = exp2f(mx[m][1] - u1);
      mx[m][0] = n0;
      mx[m][1] = n1;
      float sum0 = 0.0f, sum1 = 0.0f;
#pragma unroll
      for (int j = 0; j < NT; j++) {
        s[m][j][0] = exp2f(s[m][j][0] * sl2 - u0);
        s[m][j][1] = exp2f(s[m][j][1] * sl2 - u0);
        s[m][j][2] = exp2f(s[m][j][2] * sl2 - u1);
        s[m][j][3] = exp2f(s[m][j][3] * sl2 - u1);
        sum0 += s[m][j][0] + s[m][j][1];
        sum1 += s[m][j][2] + s[m][j][3];
      }
      ls[m][0] = ls[m][0] * a0 + sum0;
      ls[m][1] = ls[m][1] * a1 + sum1;
#pragma unroll
      for (int j = 0; j < ND; j++) {
        o[m][j][0] *= a0;
        o[m][j][1] *= a0;
        o[m][j][2] *= a1;
        o[m][j][3] *= a1;
      }
    }
    // O += P V
    mma_pb_mt<D, MT, NT, LD>(o, s, cV, lane);
    __syncthreads();  // this buffer is refilled two tiles on
    cur = nxt;
  }
  cp_async_wait<0>();

  const size_t ob = (size_t)split * gridDim.z * Lq * H * D;
  float* lse_out = splits > 1 ? Lpart + (size_t)split * gridDim.z * H * Lq : LSE;
  auto put = [&](int q, int d, float x0, float x1) {
    if (q >= Lq) return;
    const size_t i = ((size_t)(b * Lq + q) * H + h) * D + d;
    if (splits > 1) *reinterpret_cast<float2*>(Opart + ob + i) = make_float2(x0, x1);
    else *reinterpret_cast<uint32_t*>(O + i) = pack_bf16(x0, x1);
  };
#pragma unroll
  for (int m = 0; m < MT; m++) {
    float l0 = ls[m][0], l1 = ls[m][1];
#pragma unroll
    for (int x = 1; x < 4; x <<= 1) {
      l0 += __shfl_xor_sync(0xffffffff, l0, x);
      l1 += __shfl_xor_sync(0xffffffff, l1, x);
    }
    const float i0 = l0 > 0.0f ? 1.0f / l0 : 0.0f, i1 = l1 > 0.0f ? 1.0f / l1 : 0.0f;
    const int qa = q0 + w0 + 16 * m + g, qb = qa + 8;
#pragma unroll
    for (int j = 0; j < ND; j++) {
      const int d = j * 8 + 2 * t4;
      put(qa, d, o[m][j][0] * i0, o[m][j][1] * i0);
      put(qb, d, o[m][j][2] * i1, o[m][j][3] * i1);
    }
    if (t4 == 0) {
      if (qa < Lq) lse_out[((size_t)b * H + h) * Lq + qa] = l0 > 0.0f ? mx[m][0] * LN2 + __logf(l0) : NEG_INF;
      if (qb < Lq) lse_out[((size_t)b * H + h) * Lq + qb] = l1 > 0.0f ? mx[m][1] * LN2 + __logf(l1) : NEG_INF;
    }
  }
}

template <int D, int MT>
struct DqMtCfg {
  static constexpr int BQ = 16 * MT * NWARPS, BK = MT > 1 && D > 64 ? 32 : 64, LD = D + 8;
  static constexpr int SMEM = (2 * BQ + 4 * BK) * LD * 2;  // Q, dO, 2 x (K, V)
};

template <int D, int MT>
__device__ void flash_bwd_dq_mt(const bf16* __restrict__ Q, const bf16* __restrict__ K, const bf16* __restrict__ V,
                                const bf16* __restrict__ dO, const float* __restrict__ LSE,
                                const float* __restrict__ Dv, bf16* __restrict__ dQ, const int* __restrict__ qtag,
                                const int* __restrict__ ktag, int has_mask, int window, float scale, int H, int Lq,
                                int Lk) {
  typedef DqMtCfg<D, MT> C;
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
  int cur = walk.start(0);

  const int w0 = warp * 16 * MT;
  const size_t row = ((size_t)b * H + h) * Lq;
  int qt[MT][2];
  float lse[MT][2], dd[MT][2];
#pragma unroll
  for (int m = 0; m < MT; m++) {
#pragma unroll
    for (int r = 0; r < 2; r++) {
      const int q = q0 + w0 + 16 * m + g + 8 * r;
      qt[m][r] = row_tag(qtag, q, Lq, has_mask);
      // the row's log-sum-exp in log2 units (-inf: the row attends nothing, P = 0) and D
      lse[m][r] = q < Lq ? LSE[row + q] * LOG2E : NEG_INF;
      dd[m][r] = q < Lq ? Dv[row + q] : 0.0f;
    }
  }
  float dq[MT][ND][4];
  zero_mt(dq);

  for (int it = 0; cur < walk.hi; it++) {
    const int nxt = walk.step(cur, it);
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
        const int aoff = (w0 + 16 * m + (lane & 15)) * LD + kk * 16 + (lane >> 4) * 8;
        ldsm_x4(qf[m], sQ + aoff);
        ldsm_x4(of[m], sdO + aoff);
      }
      mma_abt_mt<MT, NT, LD>(s, qf, cK, kk, lane);
      mma_abt_mt<MT, NT, LD>(dp, of, cV, kk, lane);
    }
    // dS = P (dP - D) scale, in place of s
    const bool all = tiles_all_attend(qs, tile_summary(ktag, k0, BK, Lk, has_mask), window, has_mask);
#pragma unroll
    for (int j = 0; j < NT; j++) {
#pragma unroll
      for (int e = 0; e < 2; e++) {
        const int kt = all ? 0 : row_tag(ktag, k0 + j * 8 + 2 * t4 + e, Lk, has_mask);
#pragma unroll
        for (int m = 0; m < MT; m++) {
          const bool ok0 = lse[m][0] != NEG_INF && (all || pair_allowed(qt[m][0], kt, has_mask, window));
          const bool ok1 = lse[m][1] != NEG_INF && (all || pair_allowed(qt[m][1], kt, has_mask, window));
          const float p0 = ok0 ? exp2f(s[m][j][e] * sl2 - lse[m][0]) : 0.0f;
          const float p1 = ok1 ? exp2f(s[m][j][2 + e] * sl2 - lse[m][1]) : 0.0f;
          s[m][j][e] = p0 * (dp[m][j][e] - dd[m][0]) * scale;
          s[m][j][2 + e] = p1 * (dp[m][j][2 + e] - dd[m][1]) * scale;
        }
      }
    }
    // dQ += dS K
    mma_pb_mt<D, MT, NT, LD>(dq, s, cK, lane);
    __syncthreads();  // this buffer is refilled two tiles on
    cur = nxt;
  }
  cp_async_wait<0>();

#pragma unroll
  for (int m = 0; m < MT; m++) {
    const int qa = q0 + w0 + 16 * m + g, qb = qa + 8;
#pragma unroll
    for (int j = 0; j < ND; j++) {
      const int d = j * 8 + 2 * t4;
      if (qa < Lq)
        *reinterpret_cast<uint32_t*>(dQ + ((size_t)(b * Lq + qa) * H + h) * D + d) = pack_bf16(dq[m][j][0], dq[m][j][1]);
      if (qb < Lq)
        *reinterpret_cast<uint32_t*>(dQ + ((size_t)(b * Lq + qb) * H + h) * D + d) = pack_bf16(dq[m][j][2], dq[m][j][3]);
    }
  }
}
