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
// kernels/sim/warpsim.h runs these kernels on the CPU (model/tests/kernel_sim.rs).
#include <cuda_bf16.h>
#include <stdint.h>
typedef __nv_bfloat16 bf16;

#define NWARPS 4
#define NTHREADS (NWARPS * 32)
#define NEG_INF (-__int_as_float(0x7f800000))
#define LOG2E 1.4426950408889634f
#define LN2 0.6931471805599453f

// ---------------------------------------------------------------- PTX wrappers
// (kernels/sim/warpsim.h provides them, and the dynamic shared memory, where
// these kernels run on the CPU's warp simulator: model/tests/kernel_sim.rs)
#ifndef NF_KERNEL_SIM
#define NF_DYN_SMEM(name) extern __shared__ __align__(128) unsigned char name[]
__device__ __forceinline__ uint32_t smem_addr(const void* p) {
  return static_cast<uint32_t>(__cvta_generic_to_shared(p));
}

__device__ __forceinline__ void ldsm_x4(uint32_t (&r)[4], const bf16* p) {
  asm volatile("ldmatrix.sync.aligned.m8n8.x4.shared.b16 {%0,%1,%2,%3}, [%4];\n"
               : "=r"(r[0]), "=r"(r[1]), "=r"(r[2]), "=r"(r[3])
               : "r"(smem_addr(p)));
}

__device__ __forceinline__ void ldsm_x4_t(uint32_t (&r)[4], const bf16* p) {
  asm volatile("ldmatrix.sync.aligned.m8n8.x4.trans.shared.b16 {%0,%1,%2,%3}, [%4];\n"
               : "=r"(r[0]), "=r"(r[1]), "=r"(r[2]), "=r"(r[3])
               : "r"(smem_addr(p)));
}

// c += a (16x16, row) * b (16x8, col)
__device__ __forceinline__ void mma16816(float (&c)[4], const uint32_t (&a)[4], uint32_t b0, uint32_t b1) {
  asm volatile(
      "mma.sync.aligned.m16n8k16.row.col.f32.bf16.bf16.f32 {%0,%1,%2,%3}, {%4,%5,%6,%7}, {%8,%9}, "
      "{%0,%1,%2,%3};\n"
      : "+f"(c[0]), "+f"(c[1]), "+f"(c[2]), "+f"(c[3])
      : "r"(a[0]), "r"(a[1]), "r"(a[2]), "r"(a[3]), "r"(b0), "r"(b1));
}

// 16 bytes global -> shared, zero-filled when !valid (src is then not read).
__device__ __forceinline__ void cp_async16(void* dst, const void* src, bool valid) {
  int n = valid ? 16 : 0;
  asm volatile("cp.async.cg.shared.global [%0], [%1], 16, %2;\n" ::"r"(smem_addr(dst)), "l"(src), "r"(n));
}
__device__ __forceinline__ void cp_async_commit() { asm volatile("cp.async.commit_group;\n" ::); }
template <int N>
__device__ __forceinline__ void cp_async_wait() { asm volatile("cp.async.wait_group %0;\n" ::"n"(N)); }
#endif  // NF_KERNEL_SIM

template <int N>
__device__ __forceinline__ void zero(float (&a)[N][4]) {
#pragma unroll
  for (int j = 0; j < N; j++) a[j][0] = a[j][1] = a[j][2] = a[j][3] = 0.0f;
}

__device__ __forceinline__ uint32_t pack_bf16(float lo, float hi) {
  __nv_bfloat162 v = __floats2bfloat162_rn(lo, hi);
  return *reinterpret_cast<uint32_t*>(&v);
}

// rows x D tile of head h from (B, L, H, D) at rows r0.. into shared memory
// with row pitch LD elements; rows past L read as zeros.
template <int D, int LD, int ROWS>
__device__ __forceinline__ void load_tile(bf16* dst, const bf16* src, int b, int h, int r0, int L, int H) {
  constexpr int VEC = D / 8;
  for (int i = threadIdx.x; i < ROWS * VEC; i += NTHREADS) {
    int r = i / VEC, c = i % VEC;
    bool ok = r0 + r < L;
    const bf16* s = ok ? src + ((size_t)(b * L + r0 + r) * H + h) * D + c * 8 : src;
    cp_async16(dst + r * LD + c * 8, s, ok);
  }
}

// ---------------------------------------------------------------- the mask
__device__ __forceinline__ bool tag_allowed(int qt, int kt, int window) {
  int qn = qt & 1, kn = kt & 1, qb = qt >> 1, kb = kt >> 1;
  bool ok;
  if (!qn && !kn) ok = kb <= qb;
  else if (qn && !kn) ok = kb < qb;
  else if (qn && kn) ok = kb == qb;
  else ok = false;
  int d = qb - kb;
  d = d < 0 ? -d : d;
  return ok && d <= window;
}

// Summary of a tile's tags: min/max block of its clean and of its noisy
// tokens, and whether every row of the tile is in range.
struct TileSum {
  int cmin, cmax, nmin, nmax;
  bool complete;
};

// Computed by every warp on its own (warp reductions, no shared memory).
__device__ __forceinline__ TileSum tile_summary(const int* tag, int r0, int rows, int L, int has_mask) {
  int cmin = 1 << 30, cmax = -(1 << 30), nmin = 1 << 30, nmax = -(1 << 30);
  const int lane = threadIdx.x & 31;
  for (int i = lane; i < rows; i += 32) {
    if (r0 + i >= L) continue;
    int t = has_mask ? __ldg(tag + r0 + i) : 0, blk = t >> 1;
    if (t & 1) { nmin = min(nmin, blk); nmax = max(nmax, blk); }
    else { cmin = min(cmin, blk); cmax = max(cmax, blk); }
  }
  TileSum s;
  s.cmin = __reduce_min_sync(0xffffffff, cmin);
  s.cmax = __reduce_max_sync(0xffffffff, cmax);
  s.nmin = __reduce_min_sync(0xffffffff, nmin);
  s.nmax = __reduce_max_sync(0xffffffff, nmax);
  s.complete = r0 + rows <= L;
  return s;
}

// Can any query of tile q attend any key of tile k? (conservative)
__device__ __forceinline__ bool tiles_may_attend(const TileSum& q, const TileSum& k, int w) {
  bool qc = q.cmin <= q.cmax, qn = q.nmin <= q.nmax, kc = k.cmin <= k.cmax, kn = k.nmin <= k.nmax;
  bool cc = qc && kc && k.cmin <= q.cmax && k.cmax >= q.cmin - w;
  bool nc = qn && kc && k.cmin < q.nmax && k.cmax >= q.nmin - w;
  bool nn = qn && kn && k.nmin <= q.nmax && k.nmax >= q.nmin;
  return cc || nc || nn;
}

// Does every query of tile q attend every key of tile k? (exact for the
// cases it accepts; mixed tiles take the per-element path)
__device__ __forceinline__ bool tiles_all_attend(const TileSum& q, const TileSum& k, int w, int has_mask) {
  if (!q.complete || !k.complete) return false;
  if (!has_mask) return true;
  bool qc = q.cmin <= q.cmax, qn = q.nmin <= q.nmax, kc = k.cmin <= k.cmax, kn = k.nmin <= k.nmax;
  if (qc && !qn && kc && !kn) return k.cmax <= q.cmin && q.cmax - k.cmin <= w;
  if (!qc && qn && kc && !kn) return k.cmax < q.nmin && q.nmax - k.cmin <= w;
  if (!qc && qn && !kc && kn) return q.nmin == q.nmax && k.nmin == k.nmax && q.nmin == k.nmin;
  return false;
}

// Tag of row r (or -1 past L); 0 for every row when unmasked.
__device__ __forceinline__ int row_tag(const int* tag, int r, int L, int has_mask) {
  return r < L ? (has_mask ? __ldg(tag + r) : 0) : -1;
}

__device__ __forceinline__ bool pair_allowed(int qt, int kt, int has_mask, int window) {
  return qt >= 0 && kt >= 0 && (!has_mask || tag_allowed(qt, kt, window));
}

// ---------------------------------------------------------------- a query tile's walk over its key tiles
// The key tiles [lo, hi) one 64-query tile may attend (the mask's tile test),
// in order, K and V double-buffered in shared memory with cp.async: the
// forward and the deterministic dQ kernel.
template <int D, int LD, int BK>
struct KvWalk {
  const bf16 *K, *V;
  bf16 *sK, *sV;  // [2][BK][LD] each
  const int* ktag;
  TileSum qs;
  int b, h, H, Lk, hi, has_mask, window;

  __device__ __forceinline__ bool visits(int kt) const {
    return !has_mask || tiles_may_attend(qs, tile_summary(ktag, kt * BK, BK, Lk, has_mask), window);
  }
  __device__ __forceinline__ int next(int kt) const {
    while (kt < hi && !visits(kt)) kt++;
    return kt;
  }
  __device__ __forceinline__ void load(int kt, int buf) const {
    load_tile<D, LD, BK>(sK + buf * BK * LD, K, b, h, kt * BK, Lk, H);
    load_tile<D, LD, BK>(sV + buf * BK * LD, V, b, h, kt * BK, Lk, H);
  }
  // the first tile from lo, its load started (with the caller's own loads, one group)
  __device__ __forceinline__ int start(int lo) const {
    const int cur = next(lo);
    if (cur < hi) load(cur, 0);
    cp_async_commit();
    return cur;
  }
  // iteration `it` on tile `cur`: the next tile's load started into the other
  // buffer, this one's waited for; returns the next tile
  __device__ __forceinline__ int step(int cur, int it) const {
    const int nxt = next(cur + 1);
    if (nxt < hi) load(nxt, (it + 1) & 1);
    cp_async_commit();
    cp_async_wait<1>();
    __syncthreads();
    return nxt;
  }
  __device__ __forceinline__ const bf16* k(int it) const { return sK + (it & 1) * BK * LD; }
  __device__ __forceinline__ const bf16* v(int it) const { return sV + (it & 1) * BK * LD; }
};

// ---------------------------------------------------------------- row tiles
// The forward and the deterministic dQ kernel take MT 16-row tiles a warp.
// At MT = 1 every 16 x 16 K (or V) fragment a warp reads from shared memory
// with ldmatrix feeds one MMA of its row tile, 256 bytes an MMA, at 128
// bytes a clock an SM about what the tensor cores take per MMA. That these
// reads bound the kernels is our reading of the figures, not yet a
// measurement: at wan5b's step attention ran at about 130 TFLOP/s (65.7 ms
// against PyTorch's 33.1, BENCHMARKS.md call [18]), and 128-query tiles of
// 8 warps of 16 rows, which halve the global loads but not these reads,
// were slower (call [20]). At MT = 2 (kernels.flash_mt2, 128-query tiles)
// each fragment feeds two MMAs, as FlashAttention-2 arranges its warps;
// check-kernels' timing rows and profile-kernels' `mt2` step measure it.
//
// The row tiles of one warp are independent (their own m, l, O or dQ), so
// MT = 2 computes what MT = 1 does for each. Not always the same bits: at
// D = 128 the MT = 2 forward takes 32-key tiles and steps the online
// softmax twice as often. A 128-query tile's tile test is coarser, so it may
// visit key tiles the mask rules out for every one of its rows: their scores
// are -inf, their probabilities and dS exact zeros, which leave m, l, O and
// dQ as they were. The dQ kernel at D = 128 walks 32-key tiles at MT = 2
// (dQ, S and dP of 32 rows fit the 255 registers only so), summing dQ over
// the key slices of 16 in the same order. check-kernels holds both against
// the f32 composite and the 16-row kernels, and demands two runs' bits
// equal. The forward scales S to log2 units inside the row max and the
// exponent (x -> x sl2 is monotonic, so the max of the scaled scores is the
// scaled max; no pass over S only to scale it).

// acc[m] (16 x BK per row tile) += a[m] · B^T over a BK-row tile B in shared
// memory (rows: keys), columns kk*16..+16 of the A rows: each B fragment
// loaded once for the MT row tiles
template <int MT, int NT, int LD>
__device__ __forceinline__ void mma_abt(float (&acc)[MT][NT][4], const uint32_t (&a)[MT][4], const bf16* B, int kk,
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
__device__ __forceinline__ void mma_pb(float (&acc)[MT][D / 8][4], const float (&p)[MT][NT][4], const bf16* B,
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
struct FwdCfg {
  static constexpr int BQ = 16 * MT * NWARPS, BK = BK_, LD = D + 8;
  static constexpr int SMEM = (BQ + 4 * BK) * LD * 2;  // Q, 2 x (K, V)
  // Q's fragments stay in registers where they fit beside MT row tiles of O
  // and S (at D = 128 and MT = 2 they would take 64 more): else ldmatrix'd
  // from shared memory for each key tile
  static constexpr bool Q_IN_REGS = MT == 1 || D <= 64;
};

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
        mma_abt<MT, NT, LD>(s, qf[kk], cK, kk, lane);
      } else {
        uint32_t a[MT][4];
#pragma unroll
        for (int m = 0; m < MT; m++) ldsm_x4(a[m], sQ + (w0 + 16 * m + (lane & 15)) * LD + kk * 16 + (lane >> 4) * 8);
        mma_abt<MT, NT, LD>(s, a, cK, kk, lane);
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
    mma_pb<D, MT, NT, LD>(o, s, cV, lane);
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
  const int ntiles = (Lq + BQ - 1) / BQ;
  auto visits = [&](int qt) { return !has_mask || tiles_may_attend(tile_summary(qtag, qt * BQ, BQ, Lq, has_mask), ks, window); };
  auto next_tile = [&](int qt) { while (qt < ntiles && !visits(qt)) qt++; return qt; };
  auto load_q = [&](int qt, int buf) {
    load_tile<D, LD, BQ>(sQ + buf * BQ * LD, Q, b, h, qt * BQ, Lq, H);
    load_tile<D, LD, BQ>(sdO + buf * BQ * LD, dO, b, h, qt * BQ, Lq, H);
    for (int i = threadIdx.x; i < BQ; i += NTHREADS) {
      int q = qt * BQ + i;
      bool in = q < Lq;
      slse[buf * BQ + i] = in ? LSE[((size_t)b * H + h) * Lq + q] * LOG2E : NEG_INF;
      sdv[buf * BQ + i] = in ? Dv[((size_t)b * H + h) * Lq + q] : 0.0f;
    }
  };

  load_tile<D, LD, BK>(sK, K, b, h, k0, Lk, H);
  load_tile<D, LD, BK>(sV, V, b, h, k0, Lk, H);
  int cur = next_tile(0);
  if (cur < ntiles) load_q(cur, 0);
  cp_async_commit();

  const int r0 = warp * 16 + g;  // this thread's keys r0 and r0 + 8 of the tile
  const int kt0 = row_tag(ktag, k0 + r0, Lk, has_mask), kt1 = row_tag(ktag, k0 + r0 + 8, Lk, has_mask);
  float dk[ND][4], dv[ND][4];
  zero(dk);
  zero(dv);

  for (int it = 0; cur < ntiles; it++) {
    const int nxt = next_tile(cur + 1);
    if (nxt < ntiles) load_q(nxt, (it + 1) & 1);
    cp_async_commit();
    cp_async_wait<1>();
    __syncthreads();
    const bf16* cQ = sQ + (it & 1) * BQ * LD;
    const bf16* cdO = sdO + (it & 1) * BQ * LD;
    const float* clse = slse + (it & 1) * BQ;
    const float* cdv = sdv + (it & 1) * BQ;
    const int q0 = cur * BQ;

    // S^T = K Q^T and dP^T = V dO^T (16 keys x BQ queries per warp)
    float st[NQ][4], dp[NQ][4];
    zero(st);
    zero(dp);
#pragma unroll
    for (int kk = 0; kk < D / 16; kk++) {
      uint32_t ka[4], va[4];
      ldsm_x4(ka, sK + (warp * 16 + (lane & 15)) * LD + kk * 16 + (lane >> 4) * 8);
      ldsm_x4(va, sV + (warp * 16 + (lane & 15)) * LD + kk * 16 + (lane >> 4) * 8);
#pragma unroll
      for (int jj = 0; jj < NQ / 2; jj++) {
        uint32_t qb[4], ob[4];
        const int off = (jj * 16 + (lane & 7) + ((lane >> 4) << 3)) * LD + kk * 16 + ((lane >> 3) & 1) * 8;
        ldsm_x4(qb, cQ + off);
        ldsm_x4(ob, cdO + off);
        mma16816(st[2 * jj], ka, qb[0], qb[1]);
        mma16816(st[2 * jj + 1], ka, qb[2], qb[3]);
        mma16816(dp[2 * jj], va, ob[0], ob[1]);
        mma16816(dp[2 * jj + 1], va, ob[2], ob[3]);
      }
    }
    // P^T and dS^T = P^T (dP^T - D) * scale, in place of st and dp
    const bool all = tiles_all_attend(tile_summary(qtag, q0, BQ, Lq, has_mask), ks, window, has_mask);
#pragma unroll
    for (int j = 0; j < NQ; j++) {
#pragma unroll
      for (int e = 0; e < 2; e++) {
        const int c = j * 8 + 2 * t4 + e;
        const float lse = clse[c], dd = cdv[c];
        bool ok0 = lse != NEG_INF, ok1 = ok0;
        if (!all) {
          int qt = row_tag(qtag, q0 + c, Lq, has_mask);
          ok0 = ok0 && pair_allowed(qt, kt0, has_mask, window);
          ok1 = ok1 && pair_allowed(qt, kt1, has_mask, window);
        }
        const float p0 = ok0 ? exp2f(st[j][e] * sl2 - lse) : 0.0f;
        const float p1 = ok1 ? exp2f(st[j][2 + e] * sl2 - lse) : 0.0f;
        st[j][e] = p0;
        st[j][2 + e] = p1;
        dp[j][e] = p0 * (dp[j][e] - dd) * scale;
        dp[j][2 + e] = p1 * (dp[j][2 + e] - dd) * scale;
      }
    }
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
        const int off = (kq * 16 + (lane & 7) + ((lane >> 3) & 1) * 8) * LD + dd * 16 + (lane >> 4) * 8;
        ldsm_x4_t(ob, cdO + off);
        ldsm_x4_t(qb, cQ + off);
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
        ldsm_x4_t(a, sdS + (kk * 16 + (lane & 7) + ((lane >> 4) << 3)) * LDS + mt * 16 + ((lane >> 3) & 1) * 8);
#pragma unroll
        for (int dd = 0; dd < DW / 16; dd++) {
          uint32_t kb[4];
          ldsm_x4_t(kb, sK + (kk * 16 + (lane & 7) + ((lane >> 3) & 1) * 8) * LD + dw0 + dd * 16 + (lane >> 4) * 8);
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
  }
  cp_async_wait<0>();

  const int ka = k0 + r0, kb = ka + 8;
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

// dQ alone, in a fixed order (the deterministic backward): the forward's
// structure — one block per query tile, 4 warps of MT 16-row tiles, K/V
// tiles double-buffered — recomputing S = Q K^T and dP = dO V^T per key
// tile, then P = exp(S - LSE), dS = P (dP - D) scale and dQ += dS K, all in
// registers (dS's accumulator layout is the A-operand layout, as P's in the
// forward); dQ stored once in bf16. Same formulas as flash_bwd's dQ; only the
// order of the f32 sums differs (key tiles in order, not as blocks finish).
template <int D, int MT>
struct DqCfg {
  static constexpr int BQ = 16 * MT * NWARPS, BK = MT > 1 && D > 64 ? 32 : 64, LD = D + 8;
  static constexpr int SMEM = (2 * BQ + 4 * BK) * LD * 2;  // Q, dO, 2 x (K, V)
};

template <int D, int MT>
__device__ void flash_bwd_dq(const bf16* __restrict__ Q, const bf16* __restrict__ K, const bf16* __restrict__ V,
                             const bf16* __restrict__ dO, const float* __restrict__ LSE,
                             const float* __restrict__ Dv, bf16* __restrict__ dQ, const int* __restrict__ qtag,
                             const int* __restrict__ ktag, int has_mask, int window, float scale, int H, int Lq,
                             int Lk) {
  typedef DqCfg<D, MT> C;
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
      mma_abt<MT, NT, LD>(s, qf, cK, kk, lane);
      mma_abt<MT, NT, LD>(dp, of, cV, kk, lane);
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
    mma_pb<D, MT, NT, LD>(dq, s, cK, lane);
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

extern "C" __global__ void __launch_bounds__(NTHREADS) nf_flash_bwd_dot(const bf16* dO, const bf16* O, float* Dv,
                                                                        int B, int H, int L, int D) {
  flash_bwd_dot(dO, O, Dv, B, H, L, D);
}

extern "C" __global__ void __launch_bounds__(NTHREADS) nf_flash_fwd_combine(const float* Opart, const float* Lpart,
                                                                            bf16* O, float* LSE, int splits, int B,
                                                                            int H, int Lq, int D) {
  flash_fwd_combine(Opart, Lpart, O, LSE, splits, B, H, Lq, D);
}
