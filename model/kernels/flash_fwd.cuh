// Flash attention (flash_attn.cu): the forward over query tiles of MT
// 16-row tiles a warp, and the merge of a split-KV forward's partials.
#pragma once

template <int D, int MT, int BK_ = 64>
struct FwdCfg {
  static constexpr int BQ = 16 * MT * NWARPS, BK = BK_, LD = D + 8;
  static constexpr int SMEM = (BQ + 4 * BK) * LD * 2;  // Q, 2 x (K, V)
  // Q's fragments stay in registers where they fit beside MT row tiles of O
  // and S (at D = 128 and MT = 2 they would take 64 more): else ldmatrix'd
  // from shared memory for each key tile
  static constexpr bool Q_IN_REGS = MT == 1 || D <= 64;
};

// The max (MAX) or sum of this thread's 2 NT values of one row of a
// 16 x 8 NT accumulator tile (e = 0: row g, elements 0 and 1 of each 8-key
// tile; e = 2: row g + 8) as a pairwise tree, log2(2 NT) deep: the loop's
// running max and sum were chains of 16 dependent adds or maxima a row a
// key tile, in kernels that wait on such latencies (call [26]).
template <bool MAX, int NT>
__device__ __forceinline__ float row_reduce(const float (&s)[NT][4], int e) {
  static_assert((NT & (NT - 1)) == 0, "a power-of-two number of 8-key tiles");
  float v[NT];
#pragma unroll
  for (int j = 0; j < NT; j++) v[j] = MAX ? fmaxf(s[j][e], s[j][e + 1]) : s[j][e] + s[j][e + 1];
#pragma unroll
  for (int w = NT / 2; w > 0; w /= 2)
#pragma unroll
    for (int j = 0; j < w; j++) v[j] = MAX ? fmaxf(v[j], v[j + w]) : v[j] + v[j + w];
  return v[0];
}

// One key tile's scores S (MT 16-row tiles of 16 x BK, the mma.sync
// accumulator layout) masked and folded into the online softmax: the row
// maxima mx and sums ls (log2 units) updated, O rescaled, S replaced by
// P = exp2(S sl2 - m); t4 = lane % 4. The forward's (mma.sync and wgmma)
// per key tile.
template <int MT, int NT, int ND>
__device__ __forceinline__ void fwd_softmax(float (&s)[MT][NT][4], float (&o)[MT][ND][4], float (&mx)[MT][2],
                                            float (&ls)[MT][2], const RowRange (&qr)[MT][2], bool all,
                                            const int* __restrict__ ktag, int k0, int Lk, int has_mask, float sl2,
                                            int t4) {
  // mask, unless every pair attends (the scale to log2 units is applied in
  // the max and the exponent: x -> x sl2 is monotonic, so the row max of the
  // scaled scores is the scaled max, and no pass over S only to scale it)
  if (!all) {
#pragma unroll
    for (int j = 0; j < NT; j++) {
#pragma unroll
      for (int e = 0; e < 2; e++) {
        const int kt = row_tag(ktag, k0 + j * 8 + 2 * t4 + e, Lk, has_mask);
#pragma unroll
        for (int m = 0; m < MT; m++) {
          s[m][j][e] = row_allows(qr[m][0], kt) ? s[m][j][e] : NEG_INF;
          s[m][j][2 + e] = row_allows(qr[m][1], kt) ? s[m][j][2 + e] : NEG_INF;
        }
      }
    }
  }
  // online softmax, each row tile as the 16-row kernel's (rows g: s[.][.][0..1],
  // g + 8: s[.][.][2..3]; 4 lanes per row)
#pragma unroll
  for (int m = 0; m < MT; m++) {
    float mx0 = row_reduce<true, NT>(s[m], 0), mx1 = row_reduce<true, NT>(s[m], 2);
#pragma unroll
    for (int x = 1; x < 4; x <<= 1) {
      mx0 = fmaxf(mx0, __shfl_xor_sync(0xffffffff, mx0, x));
      mx1 = fmaxf(mx1, __shfl_xor_sync(0xffffffff, mx1, x));
    }
    const float n0 = fmaxf(mx[m][0], mx0 * sl2), n1 = fmaxf(mx[m][1], mx1 * sl2);
    const float u0 = n0 == NEG_INF ? 0.0f : n0, u1 = n1 == NEG_INF ? 0.0f : n1;
    const float a0 = ex2(mx[m][0] - u0), a1 = ex2(mx[m][1] - u1);
    mx[m][0] = n0;
    mx[m][1] = n1;
#pragma unroll
    for (int j = 0; j < NT; j++) {
      s[m][j][0] = ex2(s[m][j][0] * sl2 - u0);
      s[m][j][1] = ex2(s[m][j][1] * sl2 - u0);
      s[m][j][2] = ex2(s[m][j][2] * sl2 - u1);
      s[m][j][3] = ex2(s[m][j][3] * sl2 - u1);
    }
    ls[m][0] = ls[m][0] * a0 + row_reduce<false, NT>(s[m], 0);
    ls[m][1] = ls[m][1] * a1 + row_reduce<false, NT>(s[m], 2);
#pragma unroll
    for (int j = 0; j < ND; j++) {
      o[m][j][0] *= a0;
      o[m][j][1] *= a0;
      o[m][j][2] *= a1;
      o[m][j][3] *= a1;
    }
  }
}

// O / l and the log-sum-exp (natural log) of this thread's rows (the row
// tiles from row r0, 16 a tile; lane group g, thread t4 of the group) stored:
// bf16 O, or the split's f32 partials.
template <int MT, int ND>
__device__ __forceinline__ void fwd_store(const float (&o)[MT][ND][4], const float (&mx)[MT][2],
                                          const float (&ls)[MT][2], bf16* __restrict__ O, float* __restrict__ LSE,
                                          float* __restrict__ Opart, float* __restrict__ Lpart, int b, int h, int H,
                                          int Lq, int D, int r0, int split, int splits, int g, int t4) {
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
    const int qa = r0 + 16 * m + g, qb = qa + 8;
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

template <int D, int MT, int BK_ = 64>
__device__ void flash_fwd(const bf16* __restrict__ Q, const bf16* __restrict__ K, const bf16* __restrict__ V,
                          bf16* __restrict__ O, float* __restrict__ LSE, const int* __restrict__ qtag,
                          const int* __restrict__ ktag, int has_mask, int window, float scale, int H, int Lq, int Lk,
                          int splits, float* __restrict__ Opart, float* __restrict__ Lpart) {
  typedef FwdCfg<D, MT, BK_> C;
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
  const int kt_lo = split_lo(Lk, BK, split, splits);
  const KvWalk<D, LD, BK> walk{K, V, sK, sV, ktag, qs, b, h, H, Lk, split_hi(Lk, BK, split, splits), has_mask, window};

  load_tile<D, LD, BQ>(sQ, Q, b, h, q0, Lq, H);
  bool all;
  int cur = walk.start(kt_lo, all);

  // row tile m of this warp: rows w0 + 16 m .. + 16; this thread's rows
  // w0 + 16 m + g and + 8
  const int w0 = warp * 16 * MT;
  RowRange qr[MT][2];
#pragma unroll
  for (int m = 0; m < MT; m++) {
    qr[m][0] = row_range(row_tag(qtag, q0 + w0 + 16 * m + g, Lq, has_mask), has_mask, window);
    qr[m][1] = row_range(row_tag(qtag, q0 + w0 + 16 * m + g + 8, Lq, has_mask), has_mask, window);
  }
  float o[MT][ND][4];
  zero_mt(o);
  float mx[MT][2], ls[MT][2];
#pragma unroll
  for (int m = 0; m < MT; m++) mx[m][0] = mx[m][1] = NEG_INF, ls[m][0] = ls[m][1] = 0.0f;
  uint32_t qf[QR][MT][4];
  bool qf_loaded = false;

  for (int it = 0; cur < walk.hi; it++) {
    bool nxt_all;
    const int nxt = walk.step(cur, it, nxt_all);
    if constexpr (C::Q_IN_REGS) {
      if (!qf_loaded) {
#pragma unroll
        for (int kk = 0; kk < KD; kk++)
#pragma unroll
          for (int m = 0; m < MT; m++)
            frag_a<LD>(qf[kk][m], sQ, w0 + 16 * m, kk * 16, lane);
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
        mma_abt<MT, NT, LD>(s, qf[kk], cK, kk, lane);
      } else {
        uint32_t a[MT][4];
#pragma unroll
        for (int m = 0; m < MT; m++) frag_a<LD>(a[m], sQ, w0 + 16 * m, kk * 16, lane);
        mma_abt<MT, NT, LD>(s, a, cK, kk, lane);
      }
    }
    fwd_softmax<MT, NT, ND>(s, o, mx, ls, qr, all, ktag, k0, Lk, has_mask, sl2, t4);
    // O += P V
    mma_pb<D, MT, NT, LD>(o, s, cV, lane);
    __syncthreads();  // this buffer is refilled two tiles on
    cur = nxt;
    all = nxt_all;
  }
  cp_async_wait<0>();

  fwd_store<MT, ND>(o, mx, ls, O, LSE, Opart, Lpart, b, h, H, Lq, D, q0 + w0, split, splits, g, t4);
}

// The splits of a split-KV forward merged: one warp per (b, query, head)
// row, lanes over D. LSE = log Σ_s e^{lse_s}; O = Σ_s e^{lse_s − LSE} O_s.
// A row no split attended (every lse_s = −∞) is 0 with LSE −∞, as unsplit.
__device__ void flash_fwd_combine(const float* __restrict__ Opart, const float* __restrict__ Lpart,
                                  bf16* __restrict__ O, float* __restrict__ LSE, int splits, int B, int H, int Lq, int D) {
  const int row = blockIdx.x * NWARPS + threadIdx.x / 32, lane = threadIdx.x % 32;
  if (row >= B * Lq * H) return;
  const int h = row % H, q = (row / H) % Lq, b = row / (H * Lq);
  const size_t lrow = ((size_t)b * H + h) * Lq + q, lstride = (size_t)B * H * Lq, ostride = (size_t)B * Lq * H * D;
  float m = NEG_INF;
  for (int s = 0; s < splits; s++) m = fmaxf(m, Lpart[s * lstride + lrow]);
  float sum = 0.0f;
  for (int s = 0; s < splits; s++) {
    const float l = Lpart[s * lstride + lrow];
    sum += l == NEG_INF ? 0.0f : __expf(l - m);
  }
  const float inv = sum > 0.0f ? 1.0f / sum : 0.0f;
  for (int d = lane; d < D; d += 32) {
    float acc = 0.0f;
    for (int s = 0; s < splits; s++) {
      const float l = Lpart[s * lstride + lrow];
      if (l != NEG_INF) acc += __expf(l - m) * Opart[s * ostride + (size_t)row * D + d];
    }
    O[(size_t)row * D + d] = __float2bfloat16(acc * inv);
  }
  if (lane == 0) LSE[lrow] = sum > 0.0f ? m + __logf(sum) : NEG_INF;
}
