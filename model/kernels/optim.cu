// The optimizer phase's kernels: AdamW over the flat f32 master (per part and
// multi-tensor, one launch over many parts), the squared norms of the gradient
// clipping, and the master written back into the parameters (moved out of
// fused.cu, compiled with the same flags: the same code and bits). All f32
// state; the update's arithmetic in IEEE round-to-nearest intrinsics
// (`__fdiv_rn`, ...).
#include "common.cuh"

// ---------------------------------------------------------------- AdamW (in place, flat fp32)
// state = [master | exp_avg | exp_avg_sq], each n values; g the gradient (f32,
// or bf16 straight from the gradient store: the conversion is exact) of the k
// elements off..off + k.
// One element's update (p, m, v in registers): the single definition every
// entry point uses. Each rounding is spelled out (the _rn intrinsics, which
// --use_fast_math neither approximates nor contracts into FMAs): with plain
// operators nvcc fused them differently where the update was inlined into
// the per-part and the multi-tensor kernels, and the two differed by an ulp
// (check-kernels' bit-for-bit row, on a device); now they are the same bits.
__device__ __forceinline__ void adamw_upd(float& p, float& m, float& v, float gi, float lr, float b1, float b2, float eps,
                                          float wd, float bc1, float bc2) {
  m = __fmaf_rn(b1, m, __fmul_rn(__fsub_rn(1.f, b1), gi));
  v = __fmaf_rn(b2, v, __fmul_rn(__fmul_rn(__fsub_rn(1.f, b2), gi), gi));
  float upd = __fdiv_rn(__fdiv_rn(m, bc1), __fadd_rn(__fsqrt_rn(__fdiv_rn(v, bc2)), eps));
  p = __fmaf_rn(-lr, upd, __fmul_rn(p, __fsub_rn(1.f, __fmul_rn(lr, wd))));
}
template <typename G>
__device__ void adamw(float* state, const G* g, size_t n, size_t off, size_t k, float lr, float b1, float b2, float eps,
                      float wd, float bc1, float bc2, float gscale) {
  size_t i = (size_t)blockIdx.x * blockDim.x + threadIdx.x;
  if (i >= k) return;
  size_t j = off + i;
  float p = state[j], m = state[n + j], v = state[2 * n + j];
  adamw_upd(p, m, v, __fmul_rn(tof(g[i]), gscale), lr, b1, b2, eps, wd, bc1, bc2);
  state[j] = p; state[n + j] = m; state[2 * n + j] = v;
}
#define ADAMW_ENTRY(G, S)                                                                                            \
  extern "C" __global__ void nf_adamw_##S(float* state, const G* g, size_t n, size_t off, size_t k, float lr, float b1, \
                                          float b2, float eps, float wd, float bc1, float bc2, float gscale) {         \
    adamw<G>(state, g, n, off, k, lr, b1, b2, eps, wd, bc1, bc2, gscale);                                              \
  }
ADAMW_ENTRY(float, f32)
ADAMW_ENTRY(bf16, bf16g)

// ---------------------------------------------------------------- multi-tensor (one launch over many tensors)
// Parts p = 0..np-1 cover elements off[p]..off[p+1] of one range (off[np] =
// the range's length), in order; ptr[p] is part p's device address. The part
// holding element i: found once per block (binary search for the block's
// first element, or its tile's), then advanced per thread (a block spans few parts).
__device__ __forceinline__ int find_part(const unsigned long long* off, int np, size_t i0) {
  int lo = 0, hi = np - 1;
  while (lo < hi) { int mid = (lo + hi + 1) >> 1; if (off[mid] <= i0) lo = mid; else hi = mid - 1; }
  return lo;
}
__device__ __forceinline__ int part_of_block(const unsigned long long* off, int np, size_t i0) {
  __shared__ int sp;
  if (threadIdx.x == 0) sp = find_part(off, np, i0);
  __syncthreads();
  return sp;
}
// AdamW over the master's n elements, gradient part p at ptr[p]; with
// WRITE, each new master value also goes, cast to D, into the parameter
// that holds it: destination q (dptr[q]) holds elements doff[q]..doff[q + 1],
// the destinations covering the master — one pass where the step and the
// write-back (nf_cast_from_f32_multi) read the master twice; the same
// conversion, so the same parameter bits.
// A block takes tiles of MULTI_PER · blockDim.x elements, grid-stride (any
// grid covers the range; the launch sizes it to one tile a block): one part
// search per tile instead of one per blockDim.x elements, and each thread
// loads its MULTI_PER elements before it updates any, so their loads are in
// flight together. The state's loads (12 of the 14 bytes read per element)
// do not depend on the part, so they are issued before the searches: the
// searches' dependent L2 round trips (one thread each, the gradient's in
// warp 0 and the destination's in warp 1 at once) run under them instead
// of before every byte of the tile.
// A whole tile of a state whose rows are 16-byte aligned (n % 4 == 0) is
// vectorised: each thread takes MULTI_PER = 8 consecutive elements, with
// 16-byte loads and stores of the state, and of its gradient and parameter
// where those 8 lie in one part at a 16-byte address (else element by
// element). The per-element arithmetic is the same on both paths, so the
// same bits; the vectors cut the load/store instructions 4–8× (the scalar
// step moved 2.25 TB/s on an H200, BENCHMARKS.md call [18]).
#define MULTI_PER 8
template <typename G, typename D, bool WRITE>
__device__ void adamw_multi(float* state, const unsigned long long* ptr, const unsigned long long* off, int np,
                            const unsigned long long* dptr, const unsigned long long* doff, int dnp, size_t n, float lr,
                            float b1, float b2, float eps, float wd, float bc1, float bc2, float gscale) {
  __shared__ int sp[2];
  const size_t tile = (size_t)blockDim.x * MULTI_PER;
  const unsigned qsearch = blockDim.x > 32 ? 32 : 0; // the thread that finds the tile's first destination
  const bool vstate = (n & 3) == 0 && al16(state);
  for (size_t t0 = (size_t)blockIdx.x * tile; t0 < n; t0 += (size_t)gridDim.x * tile) {
    const bool vec = vstate && t0 + tile <= n; // the same for every thread of the block
    const size_t i0 = t0 + (size_t)threadIdx.x * MULTI_PER; // the vector path's first element
    float gv[MULTI_PER], pv[MULTI_PER], mv[MULTI_PER], vv[MULTI_PER];
    if (vec) {
      load8(state + i0, pv); load8(state + n + i0, mv); load8(state + 2 * n + i0, vv);
    } else {
#pragma unroll
      for (int k = 0; k < MULTI_PER; k++) {
        size_t i = t0 + (size_t)k * blockDim.x + threadIdx.x;
        if (i < n) { pv[k] = state[i]; mv[k] = state[n + i]; vv[k] = state[2 * n + i]; }
      }
    }
    if (threadIdx.x == 0) sp[0] = find_part(off, np, t0);
    if (WRITE && threadIdx.x == qsearch) sp[1] = find_part(doff, dnp, t0);
    __syncthreads();
    int p = sp[0], q = WRITE ? sp[1] : 0;
    __syncthreads(); // every thread has read sp before the next tile's search
    if (vec) {
      while (p + 1 < np && i0 >= off[p + 1]) p++;
      const G* gp = reinterpret_cast<const G*>(ptr[p]) + (i0 - off[p]);
      if (i0 + MULTI_PER <= off[p + 1] && al16(gp)) {
        load8(gp, gv);
#pragma unroll
        for (int k = 0; k < MULTI_PER; k++) gv[k] = __fmul_rn(gv[k], gscale);
      } else {
#pragma unroll
        for (int k = 0; k < MULTI_PER; k++) {
          const size_t i = i0 + k;
          while (p + 1 < np && i >= off[p + 1]) p++;
          gv[k] = __fmul_rn(tof(reinterpret_cast<const G*>(ptr[p])[i - off[p]]), gscale);
        }
      }
#pragma unroll
      for (int k = 0; k < MULTI_PER; k++) adamw_upd(pv[k], mv[k], vv[k], gv[k], lr, b1, b2, eps, wd, bc1, bc2);
      store8(state + i0, pv); store8(state + n + i0, mv); store8(state + 2 * n + i0, vv);
      if (WRITE) {
        while (q + 1 < dnp && i0 >= doff[q + 1]) q++;
        D* dp = reinterpret_cast<D*>(dptr[q]) + (i0 - doff[q]);
        if (i0 + MULTI_PER <= doff[q + 1] && al16(dp)) {
          store8(dp, pv);
        } else {
#pragma unroll
          for (int k = 0; k < MULTI_PER; k++) {
            const size_t i = i0 + k;
            while (q + 1 < dnp && i >= doff[q + 1]) q++;
            reinterpret_cast<D*>(dptr[q])[i - doff[q]] = fromf<D>(pv[k]);
          }
        }
      }
      continue;
    }
#pragma unroll
    for (int k = 0; k < MULTI_PER; k++) {
      size_t i = t0 + (size_t)k * blockDim.x + threadIdx.x;
      if (i < n) {
        while (p + 1 < np && i >= off[p + 1]) p++;
        gv[k] = __fmul_rn(tof(reinterpret_cast<const G*>(ptr[p])[i - off[p]]), gscale);
      }
    }
#pragma unroll
    for (int k = 0; k < MULTI_PER; k++) {
      size_t i = t0 + (size_t)k * blockDim.x + threadIdx.x;
      if (i < n) {
        adamw_upd(pv[k], mv[k], vv[k], gv[k], lr, b1, b2, eps, wd, bc1, bc2);
        state[i] = pv[k]; state[n + i] = mv[k]; state[2 * n + i] = vv[k];
        if (WRITE) {
          while (q + 1 < dnp && i >= doff[q + 1]) q++;
          reinterpret_cast<D*>(dptr[q])[i - doff[q]] = fromf<D>(pv[k]);
        }
      }
    }
  }
}
#define ADAMW_MULTI_ENTRY(G, S)                                                                                        \
  extern "C" __global__ void nf_adamw_multi_##S(float* state, const unsigned long long* ptr, const unsigned long long* off, \
                                                int np, size_t n, float lr, float b1, float b2, float eps, float wd,     \
                                                float bc1, float bc2, float gscale) {                                    \
    adamw_multi<G, float, false>(state, ptr, off, np, nullptr, nullptr, 0, n, lr, b1, b2, eps, wd, bc1, bc2, gscale);   \
  }
ADAMW_MULTI_ENTRY(float, f32)
ADAMW_MULTI_ENTRY(bf16, bf16g)
// 128 threads (THREADS in model/src/cuda/mod.rs), and registers for 6 blocks an
// SM without spilling (ptxas gave 96 a thread, 5 blocks, unbounded).
#define ADAMW_MULTI_W_ENTRY(G, D, S)                                                                                      \
  extern "C" __global__ void __launch_bounds__(128, 6) nf_adamw_multi_w_##S(float* state, const unsigned long long* ptr, const unsigned long long* off, \
                                                  int np, const unsigned long long* dptr, const unsigned long long* doff,   \
                                                  int dnp, size_t n, float lr, float b1, float b2, float eps, float wd,     \
                                                  float bc1, float bc2, float gscale) {                                     \
    adamw_multi<G, D, true>(state, ptr, off, np, dptr, doff, dnp, n, lr, b1, b2, eps, wd, bc1, bc2, gscale);              \
  }
ADAMW_MULTI_W_ENTRY(float, float, f32_f32)
ADAMW_MULTI_W_ENTRY(float, bf16, f32_bf16)
ADAMW_MULTI_W_ENTRY(bf16, float, bf16g_f32)
ADAMW_MULTI_W_ENTRY(bf16, bf16, bf16g_bf16)

// ---------------------------------------------------------------- squared norms
// out[r] = sum of x[i]^2 over row r of SUMSQ_ROW values (the last row shorter),
// in f32, one block per row, in a fixed order (the same bits on every run).
// Each thread keeps 8 sums and issues 8 independent loads per round: with one
// sum and one load in flight, a row was 256 dependent global-memory round
// trips, so a part's few blocks made the whole gradient norm latency-bound
// at world 1 (bench/results/LOG.md). Which sum a value joins depends on its
// index alone, never on the address.
#define SUMSQ_ROW 8192
template <typename T>
__device__ void sumsq_row(const T* x, size_t n, size_t row, float* out) {
  const size_t a = row * SUMSQ_ROW, e = min(n, a + SUMSQ_ROW), st = blockDim.x;
  float acc[8] = {0.f, 0.f, 0.f, 0.f, 0.f, 0.f, 0.f, 0.f};
  size_t i = a + threadIdx.x;
  for (; i + 7 * st < e; i += 8 * st) {
    float v[8];
#pragma unroll
    for (int k = 0; k < 8; k++) v[k] = tof(x[i + k * st]);
#pragma unroll
    for (int k = 0; k < 8; k++) acc[k] += v[k] * v[k];
  }
  // the rest: fewer than 8 rounds (the k-th into sum k; unrolled, so the sums stay in registers)
#pragma unroll
  for (int k = 0; k < 8; k++)
    if (i + k * st < e) { float v = tof(x[i + k * st]); acc[k] += v * v; }
  float s = ((acc[0] + acc[1]) + (acc[2] + acc[3])) + ((acc[4] + acc[5]) + (acc[6] + acc[7]));
  __shared__ float ws[32];
  s = warp_sum(s);
  if ((threadIdx.x & 31) == 0) ws[threadIdx.x >> 5] = s;
  __syncthreads();
  if (threadIdx.x < 32) {
    s = threadIdx.x < (blockDim.x >> 5) ? ws[threadIdx.x] : 0.f;
    s = warp_sum(s);
    if (threadIdx.x == 0) *out = s;
  }
}
template <typename T>
__device__ void sumsq_rows(const T* x, size_t n, float* out) { sumsq_row<T>(x, n, blockIdx.x, out + blockIdx.x); }
// One block per row of every part: part p (ptr[p], len[p] values) has rows
// rowb[p]..rowb[p+1]; the same rows, and bits, as one launch per part.
template <typename T>
__device__ void sumsq_rows_multi(const unsigned long long* ptr, const unsigned long long* len, const unsigned long long* rowb,
                                 int np, float* out) {
  int p = part_of_block(rowb, np, blockIdx.x);
  sumsq_row<T>(reinterpret_cast<const T*>(ptr[p]), len[p], blockIdx.x - rowb[p], out + blockIdx.x);
}
extern "C" __global__ void nf_sumsq_rows_multi_f32(const unsigned long long* ptr, const unsigned long long* len,
                                                   const unsigned long long* rowb, int np, float* out) {
  sumsq_rows_multi<float>(ptr, len, rowb, np, out);
}
extern "C" __global__ void nf_sumsq_rows_multi_bf16(const unsigned long long* ptr, const unsigned long long* len,
                                                    const unsigned long long* rowb, int np, float* out) {
  sumsq_rows_multi<bf16>(ptr, len, rowb, np, out);
}
extern "C" __global__ void nf_sumsq_rows_f32(const float* x, size_t n, float* out) { sumsq_rows<float>(x, n, out); }
extern "C" __global__ void nf_sumsq_rows_bf16(const bf16* x, size_t n, float* out) { sumsq_rows<bf16>(x, n, out); }

// ---------------------------------------------------------------- master -> parameter
// dst[i] = src[i] (f32 master values into a parameter of dtype T, in place).
template <typename T>
__device__ void cast_from_f32(T* dst, const float* src, size_t n) {
  size_t i = (size_t)blockIdx.x * blockDim.x + threadIdx.x;
  if (i < n) dst[i] = fromf<T>(src[i]);
}
extern "C" __global__ void nf_cast_from_f32_f32(float* dst, const float* src, size_t n) { cast_from_f32<float>(dst, src, n); }
extern "C" __global__ void nf_cast_from_f32_bf16(bf16* dst, const float* src, size_t n) { cast_from_f32<bf16>(dst, src, n); }
// The master's n values into every parameter at once: parameter p (ptr[p])
// holds elements off[p]..off[p+1].
template <typename T>
__device__ void cast_from_f32_multi(const unsigned long long* ptr, const unsigned long long* off, int np, const float* src, size_t n) {
  size_t i0 = (size_t)blockIdx.x * blockDim.x, i = i0 + threadIdx.x;
  int p = part_of_block(off, np, i0);
  if (i >= n) return;
  while (p + 1 < np && i >= off[p + 1]) p++;
  reinterpret_cast<T*>(ptr[p])[i - off[p]] = fromf<T>(src[i]);
}
extern "C" __global__ void nf_cast_from_f32_multi_f32(const unsigned long long* ptr, const unsigned long long* off, int np,
                                                      const float* src, size_t n) {
  cast_from_f32_multi<float>(ptr, off, np, src, n);
}
extern "C" __global__ void nf_cast_from_f32_multi_bf16(const unsigned long long* ptr, const unsigned long long* off, int np,
                                                       const float* src, size_t n) {
  cast_from_f32_multi<bf16>(ptr, off, np, src, n);
}

