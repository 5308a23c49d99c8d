// Block-masked flash attention, forward and backward (bf16 in, f32 accumulate).
//
// Layout: Q (B, Lq, H, D), K/V (B, Lk, H, D), O like Q, all bf16 contiguous;
// LSE (B, H, Lq) f32. The teacher-forcing mask is evaluated on the fly from
// one int tag per token, tag = block_id * 2 + noisy (nf_model::mask):
//   clean->clean b_k <= b_q; noisy->clean b_k < b_q; noisy->noisy b_k == b_q;
//   clean->noisy never; and |b_q - b_k| <= window.
// No L x L matrix is ever stored; a (query tile, key tile) pair that the mask
// rules out entirely is skipped. WMMA 16x16x16 tiles on tensor cores.
//
// Forward is two passes over the key tiles (row max/sum, then P·V with the
// final log-sum-exp), so the output accumulates in tensor-core fragments
// without per-row rescaling. Backward is FlashAttention-2's: one block per key
// tile, dK/dV in fragments, dQ by atomicAdd into an f32 buffer.
#include <cuda_bf16.h>
#include <mma.h>
#include <stdint.h>
using namespace nvcuda;
typedef __nv_bfloat16 bf16;

#define NWARPS 4
#define NTHREADS (NWARPS * 32)
#define NEG_INF (-__int_as_float(0x7f800000))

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

// Per-tile summary of tags: min/max block of its clean and noisy tokens.
struct TileSum { int cmin, cmax, nmin, nmax; };

__device__ __forceinline__ void tile_sum_init(TileSum* s) {
  if (threadIdx.x == 0) { s->cmin = 1 << 30; s->cmax = -(1 << 30); s->nmin = 1 << 30; s->nmax = -(1 << 30); }
}

__device__ __forceinline__ void tile_sum_add(TileSum* s, int tag) {
  int b = tag >> 1;
  if (tag & 1) { atomicMin(&s->nmin, b); atomicMax(&s->nmax, b); }
  else { atomicMin(&s->cmin, b); atomicMax(&s->cmax, b); }
}

// Can any query of tile q attend any key of tile k? (conservative)
__device__ __forceinline__ bool tiles_may_attend(const TileSum& q, const TileSum& k, int w) {
  bool qc = q.cmin <= q.cmax, qn = q.nmin <= q.nmax, kc = k.cmin <= k.cmax, kn = k.nmin <= k.nmax;
  bool cc = qc && kc && k.cmin <= q.cmax && k.cmax >= q.cmin - w;
  bool nc = qn && kc && k.cmin < q.nmax && k.cmax >= q.nmin - w;
  bool nn = qn && kn && k.nmin <= q.nmax && k.nmax >= q.nmin;
  return cc || nc || nn;
}

// rows x D bf16 tile from (B, L, H, D) at rows r0.. of head h into smem (ld = D); zeros past L.
template <int D>
__device__ __forceinline__ void load_rows(bf16* dst, const bf16* src, int b, int h, int r0, int rows, int L, int H) {
  const int vec = D / 8;  // 16-byte vectors per row
  for (int i = threadIdx.x; i < rows * vec; i += NTHREADS) {
    int r = i / vec, c = i % vec;
    uint4 v = make_uint4(0, 0, 0, 0);
    if (r0 + r < L) v = *reinterpret_cast<const uint4*>(src + ((size_t)(b * L + r0 + r) * H + h) * D + c * 8);
    *reinterpret_cast<uint4*>(dst + r * D + c * 8) = v;
  }
}

// C(M x N, f32, ld = N) = A(M x K) * B(K x N) over 16x16 fragments, fragments dealt round-robin to warps.
// a_row: A row-major (ld = lda) else col-major; b_row likewise.
template <int M, int N, int K, bool A_ROW, bool B_ROW>
__device__ __forceinline__ void mma_store(float* C, const bf16* A, int lda, const bf16* Bm, int ldb) {
  typedef typename std::conditional<A_ROW, wmma::row_major, wmma::col_major>::type LA;
  typedef typename std::conditional<B_ROW, wmma::row_major, wmma::col_major>::type LB;
  const int warp = threadIdx.x / 32;
  for (int f = warp; f < (M / 16) * (N / 16); f += NWARPS) {
    int fm = f / (N / 16), fn = f % (N / 16);
    wmma::fragment<wmma::accumulator, 16, 16, 16, float> acc;
    wmma::fill_fragment(acc, 0.0f);
    for (int kk = 0; kk < K / 16; kk++) {
      wmma::fragment<wmma::matrix_a, 16, 16, 16, bf16, LA> a;
      wmma::fragment<wmma::matrix_b, 16, 16, 16, bf16, LB> bfr;
      const bf16* ap = A_ROW ? A + fm * 16 * lda + kk * 16 : A + kk * 16 * lda + fm * 16;
      const bf16* bp = B_ROW ? Bm + kk * 16 * ldb + fn * 16 : Bm + fn * 16 * ldb + kk * 16;
      wmma::load_matrix_sync(a, ap, lda);
      wmma::load_matrix_sync(bfr, bp, ldb);
      wmma::mma_sync(acc, a, bfr, acc);
    }
    wmma::store_matrix_sync(C + fm * 16 * N + fn * 16, acc, N, wmma::mem_row_major);
  }
}

// Accumulating version: acc[] are this warp's fragments of an M x N result.
template <int M, int N, int K, bool A_ROW, bool B_ROW, int NF>
__device__ __forceinline__ void mma_accum(wmma::fragment<wmma::accumulator, 16, 16, 16, float> (&acc)[NF],
                                          const bf16* A, int lda, const bf16* Bm, int ldb) {
  typedef typename std::conditional<A_ROW, wmma::row_major, wmma::col_major>::type LA;
  typedef typename std::conditional<B_ROW, wmma::row_major, wmma::col_major>::type LB;
  const int warp = threadIdx.x / 32;
#pragma unroll
  for (int i = 0; i < NF; i++) {
    int f = warp + i * NWARPS;
    int fm = f / (N / 16), fn = f % (N / 16);
    for (int kk = 0; kk < K / 16; kk++) {
      wmma::fragment<wmma::matrix_a, 16, 16, 16, bf16, LA> a;
      wmma::fragment<wmma::matrix_b, 16, 16, 16, bf16, LB> bfr;
      const bf16* ap = A_ROW ? A + fm * 16 * lda + kk * 16 : A + kk * 16 * lda + fm * 16;
      const bf16* bp = B_ROW ? Bm + kk * 16 * ldb + fn * 16 : Bm + fn * 16 * ldb + kk * 16;
      wmma::load_matrix_sync(a, ap, lda);
      wmma::load_matrix_sync(bfr, bp, ldb);
      wmma::mma_sync(acc[i], a, bfr, acc[i]);
    }
  }
}

template <int NF, int M, int N>
__device__ __forceinline__ void frags_store(float* C, wmma::fragment<wmma::accumulator, 16, 16, 16, float> (&acc)[NF]) {
  const int warp = threadIdx.x / 32;
#pragma unroll
  for (int i = 0; i < NF; i++) {
    int f = warp + i * NWARPS;
    int fm = f / (N / 16), fn = f % (N / 16);
    wmma::store_matrix_sync(C + fm * 16 * N + fn * 16, acc[i], N, wmma::mem_row_major);
  }
}

__device__ __forceinline__ size_t align128(size_t x) { return (x + 127) & ~(size_t)127; }

// ---------------------------------------------------------------- forward
template <int D, int BQ, int BK>
__device__ void flash_fwd(const bf16* __restrict__ Q, const bf16* __restrict__ K, const bf16* __restrict__ V,
                          bf16* __restrict__ O, float* __restrict__ LSE, const int* __restrict__ qtag,
                          const int* __restrict__ ktag, int has_mask, int window, float scale, int H, int Lq, int Lk) {
  extern __shared__ __align__(128) unsigned char smem[];
  const int qt = blockIdx.x, h = blockIdx.y, b = blockIdx.z, q0 = qt * BQ;
  size_t off = 0;
  bf16* sQ = (bf16*)(smem + off); off = align128(off + BQ * D * 2);
  bf16* sK = (bf16*)(smem + off); off = align128(off + BK * D * 2);
  bf16* sV = (bf16*)(smem + off); off = align128(off + BK * D * 2);
  float* sS = (float*)(smem + off); off = align128(off + (BQ * (BK > D ? BK : D)) * 4);
  bf16* sP = (bf16*)(smem + off); off = align128(off + BQ * BK * 2);
  int* sqt = (int*)(smem + off); off = align128(off + BQ * 4);
  int* skt = (int*)(smem + off); off = align128(off + BK * 4);
  float* slse = (float*)(smem + off); off = align128(off + BQ * 4);
  TileSum* qs = (TileSum*)(smem + off); off = align128(off + sizeof(TileSum));
  TileSum* ks = (TileSum*)(smem + off);

  load_rows<D>(sQ, Q, b, h, q0, BQ, Lq, H);
  tile_sum_init(qs);
  __syncthreads();
  for (int i = threadIdx.x; i < BQ; i += NTHREADS) {
    int t = (q0 + i < Lq) ? (has_mask ? qtag[q0 + i] : 0) : -1;
    sqt[i] = t;
    if (t >= 0 && has_mask) tile_sum_add(qs, t);
  }
  __syncthreads();

  // Each row is owned by NTHREADS/BQ threads (adjacent lanes).
  const int TPR = NTHREADS / BQ;                 // threads per row
  const int row = threadIdx.x / TPR, part = threadIdx.x % TPR;
  const int CPT = BK / TPR;                      // columns per thread
  float m = NEG_INF, l = 0.0f;
  const int ntiles = (Lk + BK - 1) / BK;

  for (int pass = 0; pass < 2; pass++) {
    const int NFO = (BQ / 16) * (D / 16) / NWARPS;
    wmma::fragment<wmma::accumulator, 16, 16, 16, float> oacc[NFO > 0 ? NFO : 1];
    if (pass == 1) {
#pragma unroll
      for (int i = 0; i < NFO; i++) wmma::fill_fragment(oacc[i], 0.0f);
    }
    for (int kt = 0; kt < ntiles; kt++) {
      const int k0 = kt * BK;
      __syncthreads();
      tile_sum_init(ks);
      __syncthreads();
      for (int i = threadIdx.x; i < BK; i += NTHREADS) {
        int t = (k0 + i < Lk) ? (has_mask ? ktag[k0 + i] : 0) : -1;
        skt[i] = t;
        if (t >= 0 && has_mask) tile_sum_add(ks, t);
      }
      __syncthreads();
      if (has_mask && !tiles_may_attend(*qs, *ks, window)) continue;  // uniform across the block
      load_rows<D>(sK, K, b, h, k0, BK, Lk, H);
      if (pass == 1) load_rows<D>(sV, V, b, h, k0, BK, Lk, H);
      __syncthreads();
      mma_store<BQ, BK, D, true, false>(sS, sQ, D, sK, D);
      __syncthreads();
      const int qtr = sqt[row];
      if (pass == 0) {
        float tmax = NEG_INF;
        for (int c = part * CPT; c < (part + 1) * CPT; c++) {
          int ktc = skt[c];
          bool ok = qtr >= 0 && ktc >= 0 && (!has_mask || tag_allowed(qtr, ktc, window));
          float s = ok ? sS[row * BK + c] * scale : NEG_INF;
          sS[row * BK + c] = s;
          tmax = fmaxf(tmax, s);
        }
        for (int o = 1; o < TPR; o <<= 1) tmax = fmaxf(tmax, __shfl_xor_sync(0xffffffff, tmax, o));
        float mnew = fmaxf(m, tmax);
        float sum = 0.0f;
        if (mnew != NEG_INF) {
          for (int c = part * CPT; c < (part + 1) * CPT; c++) {
            float s = sS[row * BK + c];
            sum += (s == NEG_INF) ? 0.0f : __expf(s - mnew);
          }
        }
        for (int o = 1; o < TPR; o <<= 1) sum += __shfl_xor_sync(0xffffffff, sum, o);
        l = (m == NEG_INF ? 0.0f : l * __expf(m - mnew)) + sum;
        m = mnew;
      } else {
        const float lse = slse[row];
        for (int c = part * CPT; c < (part + 1) * CPT; c++) {
          int ktc = skt[c];
          bool ok = qtr >= 0 && ktc >= 0 && lse != NEG_INF && (!has_mask || tag_allowed(qtr, ktc, window));
          float p = ok ? __expf(sS[row * BK + c] * scale - lse) : 0.0f;
          sP[row * BK + c] = __float2bfloat16(p);
        }
        __syncthreads();
        mma_accum<BQ, D, BK, true, true, NFO>(oacc, sP, BK, sV, D);
      }
    }
    if (pass == 0) {
      if (part == 0) slse[row] = (l > 0.0f) ? m + __logf(l) : NEG_INF;
      __syncthreads();
    } else {
      __syncthreads();
      frags_store<NFO, BQ, D>(sS, oacc);
      __syncthreads();
      for (int i = threadIdx.x; i < BQ * D; i += NTHREADS) {
        int r = i / D, d = i % D;
        if (q0 + r < Lq) O[((size_t)(b * Lq + q0 + r) * H + h) * D + d] = __float2bfloat16(sS[r * D + d]);
      }
      for (int i = threadIdx.x; i < BQ; i += NTHREADS)
        if (q0 + i < Lq) LSE[((size_t)b * H + h) * Lq + q0 + i] = slse[i];
    }
  }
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

template <int D, int BQ, int BK>
__device__ void flash_bwd(const bf16* __restrict__ Q, const bf16* __restrict__ K, const bf16* __restrict__ V,
                          const bf16* __restrict__ dO, const float* __restrict__ LSE, const float* __restrict__ Dv,
                          float* __restrict__ dQ, float* __restrict__ dK, float* __restrict__ dV,
                          const int* __restrict__ qtag, const int* __restrict__ ktag, int has_mask, int window,
                          float scale, int H, int Lq, int Lk) {
  extern __shared__ __align__(128) unsigned char smem[];
  const int kt = blockIdx.x, h = blockIdx.y, b = blockIdx.z, k0 = kt * BK;
  size_t off = 0;
  bf16* sK = (bf16*)(smem + off); off = align128(off + BK * D * 2);
  bf16* sV = (bf16*)(smem + off); off = align128(off + BK * D * 2);
  bf16* sQ = (bf16*)(smem + off); off = align128(off + BQ * D * 2);
  bf16* sdO = (bf16*)(smem + off); off = align128(off + BQ * D * 2);
  float* sS = (float*)(smem + off); off = align128(off + BQ * BK * 4);
  float* sdP = (float*)(smem + off); off = align128(off + BQ * BK * 4);
  bf16* sPb = (bf16*)(smem + off); off = align128(off + BQ * BK * 2);
  bf16* sdS = (bf16*)(smem + off); off = align128(off + BQ * BK * 2);
  float* sT = (float*)(smem + off); off = align128(off + (BQ > BK ? BQ : BK) * D * 4);
  int* sqt = (int*)(smem + off); off = align128(off + BQ * 4);
  int* skt = (int*)(smem + off); off = align128(off + BK * 4);
  float* slse = (float*)(smem + off); off = align128(off + BQ * 4);
  float* sdv = (float*)(smem + off); off = align128(off + BQ * 4);
  TileSum* qs = (TileSum*)(smem + off); off = align128(off + sizeof(TileSum));
  TileSum* ks = (TileSum*)(smem + off);

  load_rows<D>(sK, K, b, h, k0, BK, Lk, H);
  load_rows<D>(sV, V, b, h, k0, BK, Lk, H);
  tile_sum_init(ks);
  __syncthreads();
  for (int i = threadIdx.x; i < BK; i += NTHREADS) {
    int t = (k0 + i < Lk) ? (has_mask ? ktag[k0 + i] : 0) : -1;
    skt[i] = t;
    if (t >= 0 && has_mask) tile_sum_add(ks, t);
  }
  const int NFK = (BK / 16) * (D / 16) / NWARPS;
  wmma::fragment<wmma::accumulator, 16, 16, 16, float> dk[NFK], dv[NFK];
#pragma unroll
  for (int i = 0; i < NFK; i++) { wmma::fill_fragment(dk[i], 0.0f); wmma::fill_fragment(dv[i], 0.0f); }
  const int nq = (Lq + BQ - 1) / BQ;
  for (int qi = 0; qi < nq; qi++) {
    const int q0 = qi * BQ;
    __syncthreads();
    tile_sum_init(qs);
    __syncthreads();
    for (int i = threadIdx.x; i < BQ; i += NTHREADS) {
      bool in = q0 + i < Lq;
      int t = in ? (has_mask ? qtag[q0 + i] : 0) : -1;
      sqt[i] = t;
      slse[i] = in ? LSE[((size_t)b * H + h) * Lq + q0 + i] : NEG_INF;
      sdv[i] = in ? Dv[((size_t)b * H + h) * Lq + q0 + i] : 0.0f;
      if (t >= 0 && has_mask) tile_sum_add(qs, t);
    }
    __syncthreads();
    if (has_mask && !tiles_may_attend(*qs, *ks, window)) continue;
    load_rows<D>(sQ, Q, b, h, q0, BQ, Lq, H);
    load_rows<D>(sdO, dO, b, h, q0, BQ, Lq, H);
    __syncthreads();
    // S = Q K^T
    mma_store<BQ, BK, D, true, false>(sS, sQ, D, sK, D);
    // dP = dO V^T
    mma_store<BQ, BK, D, true, false>(sdP, sdO, D, sV, D);
    __syncthreads();
    for (int i = threadIdx.x; i < BQ * BK; i += NTHREADS) {
      int r = i / BK, c = i % BK;
      int qtr = sqt[r], ktc = skt[c];
      float lse = slse[r];
      bool ok = qtr >= 0 && ktc >= 0 && lse != NEG_INF && (!has_mask || tag_allowed(qtr, ktc, window));
      float p = ok ? __expf(sS[i] * scale - lse) : 0.0f;
      float ds = p * (sdP[i] - sdv[r]) * scale;
      sPb[i] = __float2bfloat16(p);
      sdS[i] = __float2bfloat16(ds);
    }
    __syncthreads();
    // dV += P^T dO ; dK += dS^T Q
    mma_accum<BK, D, BQ, false, true, NFK>(dv, sPb, BK, sdO, D);
    mma_accum<BK, D, BQ, false, true, NFK>(dk, sdS, BK, sQ, D);
    // dQ += dS K
    mma_store<BQ, D, BK, true, true>(sT, sdS, BK, sK, D);
    __syncthreads();
    for (int i = threadIdx.x; i < BQ * D; i += NTHREADS) {
      int r = i / D, d = i % D;
      if (q0 + r < Lq) atomicAdd(dQ + ((size_t)(b * Lq + q0 + r) * H + h) * D + d, sT[i]);
    }
  }
  __syncthreads();
  frags_store<NFK, BK, D>(sT, dk);
  __syncthreads();
  for (int i = threadIdx.x; i < BK * D; i += NTHREADS) {
    int r = i / D, d = i % D;
    if (k0 + r < Lk) dK[((size_t)(b * Lk + k0 + r) * H + h) * D + d] = sT[i];
  }
  __syncthreads();
  frags_store<NFK, BK, D>(sT, dv);
  __syncthreads();
  for (int i = threadIdx.x; i < BK * D; i += NTHREADS) {
    int r = i / D, d = i % D;
    if (k0 + r < Lk) dV[((size_t)(b * Lk + k0 + r) * H + h) * D + d] = sT[i];
  }
}

// ---------------------------------------------------------------- entry points
#define FWD(DD, BQQ, BKK)                                                                                        \
  extern "C" __global__ void __launch_bounds__(NTHREADS) nf_flash_fwd_d##DD(                                     \
      const bf16* Q, const bf16* K, const bf16* V, bf16* O, float* LSE, const int* qtag, const int* ktag,        \
      int has_mask, int window, float scale, int H, int Lq, int Lk) {                                            \
    flash_fwd<DD, BQQ, BKK>(Q, K, V, O, LSE, qtag, ktag, has_mask, window, scale, H, Lq, Lk);                    \
  }
#define BWD(DD, BQQ, BKK)                                                                                        \
  extern "C" __global__ void __launch_bounds__(NTHREADS) nf_flash_bwd_d##DD(                                     \
      const bf16* Q, const bf16* K, const bf16* V, const bf16* dO, const float* LSE, const float* Dv, float* dQ, \
      float* dK, float* dV, const int* qtag, const int* ktag, int has_mask, int window, float scale, int H,      \
      int Lq, int Lk) {                                                                                          \
    flash_bwd<DD, BQQ, BKK>(Q, K, V, dO, LSE, Dv, dQ, dK, dV, qtag, ktag, has_mask, window, scale, H, Lq, Lk);   \
  }
FWD(16, 64, 64)
FWD(32, 64, 64)
FWD(64, 64, 64)
FWD(128, 64, 64)
BWD(16, 64, 64)
BWD(32, 64, 64)
BWD(64, 64, 64)
BWD(128, 64, 64)

extern "C" __global__ void __launch_bounds__(NTHREADS) nf_flash_bwd_dot(const bf16* dO, const bf16* O, float* Dv,
                                                                        int B, int H, int L, int D) {
  flash_bwd_dot(dO, O, Dv, B, H, L, D);
}
