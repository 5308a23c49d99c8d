// Flash attention (flash_attn.cu): what its kernels share — the PTX
// wrappers, the mask from tags, the tile loads and the query tile's walk
// over its key tiles, the row-tile MMAs of the forward and the dQ kernel.
#pragma once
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
// this thread's shared-memory writes made visible to the async proxy (the
// wgmma operands' reads), before the barrier that publishes them
__device__ __forceinline__ void wg_fence_proxy_async() { asm volatile("fence.proxy.async.shared::cta;\n" ::: "memory"); }
// 2^x, one MUFU.EX2, subnormal results flushed to zero: exp2f's handling of
// them (a compare and two multiplies an element) was 96 of the forward's
// ~830 instructions a key tile (call [24]); a probability under 2^-126 of
// the row maximum's adds nothing to the f32 sums or to bf16 P
__device__ __forceinline__ float ex2(float x) {
  float y;
  asm("ex2.approx.ftz.f32 %0, %1;" : "=f"(y) : "f"(x));
  return y;
}
#endif  // NF_KERNEL_SIM

// The mma.sync operands of a 16 x 16 block of a bf16 tile in shared memory
// (row pitch LD elements), read with one ldmatrix.x4; the block's first row
// and column are r0 and c0 of the tile as stored.
// A (16 x 16) of the block: rows of A = rows of the tile.
template <int LD>
__device__ __forceinline__ void frag_a(uint32_t (&r)[4], const bf16* t, int r0, int c0, int lane) {
  ldsm_x4(r, t + (r0 + (lane & 15)) * LD + c0 + (lane >> 4) * 8);
}
// A (16 x 16) of the block transposed: rows of A = columns of the tile.
template <int LD>
__device__ __forceinline__ void frag_a_t(uint32_t (&r)[4], const bf16* t, int r0, int c0, int lane) {
  ldsm_x4_t(r, t + (r0 + (lane & 7) + ((lane >> 4) << 3)) * LD + c0 + ((lane >> 3) & 1) * 8);
}
// B (k16 x n16, two n8 operands: r[0..1], r[2..3]) of the block transposed:
// the tile's rows are B's columns (n), its columns B's rows (k), as keys x D
// for S = Q K^T.
template <int LD>
__device__ __forceinline__ void frag_b_t(uint32_t (&r)[4], const bf16* t, int r0, int c0, int lane) {
  ldsm_x4(r, t + (r0 + (lane & 7) + ((lane >> 4) << 3)) * LD + c0 + ((lane >> 3) & 1) * 8);
}
// B (k16 x n16, two n8 operands) of the block: the tile's rows are B's rows
// (k), as keys x D for O = P V.
template <int LD>
__device__ __forceinline__ void frag_b(uint32_t (&r)[4], const bf16* t, int r0, int c0, int lane) {
  ldsm_x4_t(r, t + (r0 + (lane & 7) + ((lane >> 3) & 1) * 8) * LD + c0 + (lane >> 4) * 8);
}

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
// with row pitch LD elements, by a block of THREADS; rows past L read as zeros.
// Thread t copies the 16 bytes of column chunk t % (D / 8) of rows t / (D / 8)
// + k THREADS / (D / 8): one pointer and one row test per thread, then a
// fixed stride per copy (a loop over flat indices with their divisions and
// 64-bit offsets was 400 of the forward's 1 230 instructions a key tile,
// call [24]).
template <int D, int LD, int ROWS, int THREADS = NTHREADS>
__device__ __forceinline__ void load_tile(bf16* dst, const bf16* src, int b, int h, int r0, int L, int H) {
  constexpr int VEC = D / 8;
  static_assert(THREADS % VEC == 0 && (ROWS * VEC) % THREADS == 0, "whole passes of the block over the tile");
  constexpr int STEP = THREADS / VEC, PASSES = ROWS * VEC / THREADS;
  const int r = threadIdx.x / VEC, c = threadIdx.x % VEC;
  const size_t pitch = (size_t)H * D;
  const bf16* s = src + ((size_t)(b * L + r0 + r) * H + h) * D + c * 8;
  bf16* d = dst + r * LD + c * 8;
#pragma unroll
  for (int p = 0; p < PASSES; p++) {
    const bool ok = r0 + r + p * STEP < L;
    cp_async16(d + p * STEP * LD, ok ? s + p * STEP * pitch : src, ok);
  }
}

// The same tile in the core-matrix layout that wgmma's no-swizzle
// descriptors read (flash_wgmma.cuh): element (r, c) at (r / 8) 8D +
// (c / 8) 64 + (r % 8) 8 + c % 8, so 8 rows of 16 bytes (a core matrix) are
// 128 contiguous bytes; thread i's 16 bytes land at 16 i, conflict-free.
// Copy p of thread t is chunk i = t + p NTHREADS: row (i / D) 8 + i % 8 =
// p (8 NTHREADS / D) + (t / D) 8 + t % 8 and column chunk (t / 8) % (D / 8)
// when NTHREADS is a multiple of D, so again one pointer and a fixed stride.
template <int D, int ROWS>
__device__ __forceinline__ void load_tile_cm(bf16* dst, const bf16* src, int b, int h, int r0, int L, int H) {
  constexpr int VEC = D / 8;
  static_assert(NTHREADS % D == 0 && (ROWS * VEC) % NTHREADS == 0, "whole passes of the block over the tile");
  constexpr int STEP = 8 * NTHREADS / D, PASSES = ROWS * VEC / NTHREADS;
  const int t = threadIdx.x, r = (t / D) * 8 + t % 8, c = (t / 8) % VEC;
  const size_t pitch = (size_t)H * D;
  const bf16* s = src + ((size_t)(b * L + r0 + r) * H + h) * D + c * 8;
#pragma unroll
  for (int p = 0; p < PASSES; p++) {
    const bool ok = r0 + r + p * STEP < L;
    cp_async16(dst + 8 * (t + p * NTHREADS), ok ? s + p * STEP * pitch : src, ok);
  }
}

// ---------------------------------------------------------------- the mask
// A token's tag is 2 block + noisy (mask.rs), -1 past L, 0 for every token
// when unmasked. A clean query of block b attends the clean keys of blocks
// b - w .. b; a noisy one those of b - w .. b - 1 and the noisy keys of its
// own block. Per element the kernels test ranges of tags (a branchy
// evaluation of these rules was 960 of the forward's instructions on a key
// tile the mask cuts, call [24]):
// - a query row's: the clean keys (even tags) in [lo, hi], and the noisy tag sp;
// - a key column's (the key-tile backward's): the queries in [lo, hi] but ex.
struct RowRange {
  int lo, hi, sp;
};
__device__ __forceinline__ RowRange row_range(int qt, int has_mask, int window) {
  if (qt < 0 || (has_mask && window < 0)) return {1, 0, -2};
  if (!has_mask) return {0, 0, -2};
  const int qb = qt >> 1, qn = qt & 1;
  return {qb > window ? 2 * (qb - window) : 0, 2 * qb - 2 * qn, qn ? qt : -2};
}
// noisy key tags and -1 (past Lk) fall outside every [lo, hi] as INT_MIN
__device__ __forceinline__ bool row_allows(const RowRange& r, int kt) {
  const int kc = (kt & 1) ? (-2147483647 - 1) : kt;
  return ((kc >= r.lo) & (kc <= r.hi)) | (kt == r.sp);
}
struct ColRange {
  int lo, hi, ex;
};
// a clean key of block b: clean queries of blocks b .. b + w (tags 2b, 2b + 2, ..,
// 2b + 2w) and noisy ones of b + 1 .. b + w (2b + 3, .., 2b + 2w + 1): every tag
// in [2b, 2b + 2w + 1] but 2b + 1; a noisy key: the noisy queries of its block
__device__ __forceinline__ ColRange col_range(int kt, int has_mask, int window) {
  if (kt < 0 || (has_mask && window < 0)) return {1, 0, -2};
  if (!has_mask) return {0, 0, -2};
  if (kt & 1) return {kt, kt, -2};
  return {kt, window > (2147483647 - 1 - kt) / 2 ? 2147483647 : kt + 2 * window + 1, kt + 1};
}
__device__ __forceinline__ bool col_allows(const ColRange& c, int qt) {
  return (qt >= c.lo) & (qt <= c.hi) & (qt != c.ex);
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

// ---------------------------------------------------------------- double-buffered tile walks
// The first tile from t on (of `rows` rows each, up to end) that may attend
// or be attended by the walk's own tile (`own`: the query tile when
// OWN_IS_QUERY, else the key tile), with `all` set: the walks' `next`.
template <bool OWN_IS_QUERY>
__device__ __forceinline__ int walk_next(int t, int end, const TileSum& own, const int* __restrict__ tag, int rows,
                                         int L, int has_mask, int window, bool& all) {
  for (; t < end; t++) {
    if (!has_mask) {
      all = own.complete && (t + 1) * rows <= L;
      return t;
    }
    const TileSum other = tile_summary(tag, t * rows, rows, L, has_mask);
    const TileSum& q = OWN_IS_QUERY ? own : other;
    const TileSum& k = OWN_IS_QUERY ? other : own;
    if (tiles_may_attend(q, k, window)) {
      all = tiles_all_attend(q, k, window, has_mask);
      return t;
    }
  }
  all = false;
  return t;
}
// A walk (KvWalk, QWalk) over the tiles [from, end) its `next` keeps, each
// loaded by its `load(tile, buffer)` into one of two shared buffers. start:
// the first tile's load started (with the caller's own loads, one group);
// step, iteration `it` on tile `cur`: the next tile's load started into the
// other buffer, this one's waited for; each returns the tile it moved to,
// and in `all` whether every row of the walk's own tile attends every row of
// that one (the tile test's summary taken once a tile: the element mask is
// skipped where it holds).
template <class Walk>
__device__ __forceinline__ int walk_start(const Walk& w, int from, int end, bool& all) {
  const int cur = w.next(from, all);
  if (cur < end) w.load(cur, 0);
  cp_async_commit();
  return cur;
}
// A walk whose tiles wgmma reads (Walk::ASYNC_READS) fences its copies to
// the async proxy before the barrier.
template <class Walk>
__device__ __forceinline__ int walk_step(const Walk& w, int cur, int it, int end, bool& all) {
  const int nxt = w.next(cur + 1, all);
  if (nxt < end) w.load(nxt, (it + 1) & 1);
  cp_async_commit();
  cp_async_wait<1>();
  if constexpr (Walk::ASYNC_READS) wg_fence_proxy_async();
  __syncthreads();
  return nxt;
}

// The key tiles [split_lo, split_hi) of split `split` of `splits` (the
// forward's split-KV: each split an equal share of the BK-key tiles).
__device__ __forceinline__ int split_lo(int Lk, int BK, int split, int splits) {
  return split * (((Lk + BK - 1) / BK + splits - 1) / splits);
}
__device__ __forceinline__ int split_hi(int Lk, int BK, int split, int splits) {
  return min((Lk + BK - 1) / BK, split_lo(Lk, BK, split + 1, splits));
}

// ---------------------------------------------------------------- a query tile's walk over its key tiles
// The key tiles [lo, hi) one 64-query tile may attend (the mask's tile test),
// in order, K and V double-buffered in shared memory with cp.async: the
// forward and the deterministic dQ kernel. CM: the tiles in the core-matrix
// layout of the wgmma kernels (load_tile_cm, LD = D), read by wgmma.
template <int D, int LD, int BK, bool CM = false>
struct KvWalk {
  static constexpr bool ASYNC_READS = CM;
  const bf16 *K, *V;
  bf16 *sK, *sV;  // [2][BK][LD] each
  const int* ktag;
  TileSum qs;
  int b, h, H, Lk, hi, has_mask, window;

  __device__ __forceinline__ int next(int kt, bool& all) const {
    return walk_next<true>(kt, hi, qs, ktag, BK, Lk, has_mask, window, all);
  }
  __device__ __forceinline__ void load(int kt, int buf) const {
    if constexpr (CM) {
      load_tile_cm<D, BK>(sK + buf * BK * LD, K, b, h, kt * BK, Lk, H);
      load_tile_cm<D, BK>(sV + buf * BK * LD, V, b, h, kt * BK, Lk, H);
    } else {
      load_tile<D, LD, BK>(sK + buf * BK * LD, K, b, h, kt * BK, Lk, H);
      load_tile<D, LD, BK>(sV + buf * BK * LD, V, b, h, kt * BK, Lk, H);
    }
  }
  __device__ __forceinline__ int start(int lo, bool& all) const { return walk_start(*this, lo, hi, all); }
  __device__ __forceinline__ int step(int cur, int it, bool& all) const { return walk_step(*this, cur, it, hi, all); }
  __device__ __forceinline__ const bf16* k(int it) const { return sK + (it & 1) * BK * LD; }
  __device__ __forceinline__ const bf16* v(int it) const { return sV + (it & 1) * BK * LD; }
};

// ---------------------------------------------------------------- row tiles
// The forward and the deterministic dQ kernel take MT 16-row tiles a warp.
// At MT = 1 every 16 x 16 K (or V) fragment a warp reads from shared memory
// with ldmatrix feeds one MMA of its row tile, 256 bytes an MMA, at 128
// bytes a clock an SM about what the tensor cores take per MMA. We took
// these reads to bound the kernels (attention at about 130 TFLOP/s in
// wan5b's step, 65.7 ms against PyTorch's 33.1, BENCHMARKS.md call [18]);
// the measurement says otherwise. At MT = 2 (kernels.flash_mt2, 128-query
// tiles) each fragment feeds two MMAs, as FlashAttention-2 arranges its
// warps, and the attention alone took 1.2-1.4x as long on an H200 (call
// [21]); a key-tile backward on 2-D warp tiles (2-4 MMAs a read) was
// slower too, and was removed. check-kernels' timing rows and
// profile-kernels' `mt2` step measure MT = 2.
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
    frag_b_t<LD>(bb, B, jj * 16, kk * 16, lane);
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
      frag_b<LD>(bb, B, kk * 16, dd * 16, lane);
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
