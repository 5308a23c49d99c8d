// Fused elementwise / normalisation kernels of the Wan block, forward and
// backward. T is the activation dtype (bf16 or f32); statistics and
// accumulation in f32.
//
// Modulation is compact: e (B, G, 6, D) f32 holds the adaLN vectors of G
// groups of consecutive tokens that share a timestep (a latent frame's
// tokens); row_group (L) maps a token to its group, group_start (G + 1) gives
// each group's token range. Gradients with respect to e are reduced per group
// (one thread per (b, g, d) loops over the group's tokens: no atomics).
#include "common.cuh"

// ---------------------------------------------------------------- LN + modulate
// y[r, :] = LN(x[r, :]) * (1 + e[b, g, isc, :]) + e[b, g, ish, :], r = b*L + l, g = row_group[l].
// One warp per row; saves mean and rstd per row.
template <typename T>
__device__ void ln_mod_fwd(const T* x, const float* e, const uint32_t* row_group, T* y, float* mean_out, float* rstd_out,
                           int N, int L, int G, int D, int ish, int isc, float eps) {
  int r = blockIdx.x * 4 + threadIdx.x / 32, lane = threadIdx.x % 32;
  if (r >= N) return;
  const T* xr = x + (size_t)r * D;
  const bool v8 = (D & 7) == 0 && al16(x) && al16(y) && al16(e);
  float s = 0.f, s2 = 0.f;
  if (v8) {
    for (int d = lane * 8; d < D; d += 256) {
      float v[8]; load8(xr + d, v);
#pragma unroll
      for (int k = 0; k < 8; k++) { s += v[k]; s2 += v[k] * v[k]; }
    }
  } else {
    for (int d = lane; d < D; d += 32) { float v = tof(xr[d]); s += v; s2 += v * v; }
  }
  s = warp_sum(s); s2 = warp_sum(s2);
  float mean = s / D, var = fmaxf(s2 / D - mean * mean, 0.f), rstd = rsqrtf(var + eps);
  int b = r / L, l = r % L, g = row_group[l];
  const float* es = e + ((size_t)(b * G + g) * 6 + ish) * D;
  const float* ec = e + ((size_t)(b * G + g) * 6 + isc) * D;
  T* yr = y + (size_t)r * D;
  if (v8) {
    for (int d = lane * 8; d < D; d += 256) {
      float v[8], sc[8], sh[8]; load8(xr + d, v); load8(ec + d, sc); load8(es + d, sh);
#pragma unroll
      for (int k = 0; k < 8; k++) v[k] = (v[k] - mean) * rstd * (1.f + sc[k]) + sh[k];
      store8(yr + d, v);
    }
  } else {
    for (int d = lane; d < D; d += 32) yr[d] = fromf<T>((tof(xr[d]) - mean) * rstd * (1.f + ec[d]) + es[d]);
  }
  if (lane == 0) { mean_out[r] = mean; rstd_out[r] = rstd; }
}

template <typename T>
__device__ void ln_mod_bwd_dx(const T* x, const float* e, const uint32_t* row_group, const T* dy, const float* mean_in,
                              const float* rstd_in, T* dx, int N, int L, int G, int D, int isc) {
  int r = blockIdx.x * 4 + threadIdx.x / 32, lane = threadIdx.x % 32;
  if (r >= N) return;
  int b = r / L, l = r % L, g = row_group[l];
  const float* ec = e + ((size_t)(b * G + g) * 6 + isc) * D;
  const T* xr = x + (size_t)r * D;
  const T* dyr = dy + (size_t)r * D;
  float mean = mean_in[r], rstd = rstd_in[r];
  const bool v8 = (D & 7) == 0 && al16(x) && al16(dy) && al16(dx) && al16(e);
  float a = 0.f, bsum = 0.f;  // sum(dxhat), sum(dxhat * xhat)
  if (v8) {
    for (int d = lane * 8; d < D; d += 256) {
      float xv[8], gv[8], sc[8]; load8(xr + d, xv); load8(dyr + d, gv); load8(ec + d, sc);
#pragma unroll
      for (int k = 0; k < 8; k++) { float xh = (xv[k] - mean) * rstd, dxh = gv[k] * (1.f + sc[k]); a += dxh; bsum += dxh * xh; }
    }
  } else {
    for (int d = lane; d < D; d += 32) {
      float xh = (tof(xr[d]) - mean) * rstd, dxh = tof(dyr[d]) * (1.f + ec[d]);
      a += dxh; bsum += dxh * xh;
    }
  }
  a = warp_sum(a) / D; bsum = warp_sum(bsum) / D;
  T* dxr = dx + (size_t)r * D;
  if (v8) {
    for (int d = lane * 8; d < D; d += 256) {
      float xv[8], gv[8], sc[8]; load8(xr + d, xv); load8(dyr + d, gv); load8(ec + d, sc);
#pragma unroll
      for (int k = 0; k < 8; k++) { float xh = (xv[k] - mean) * rstd, dxh = gv[k] * (1.f + sc[k]); xv[k] = rstd * (dxh - a - xh * bsum); }
      store8(dxr + d, xv);
    }
  } else {
    for (int d = lane; d < D; d += 32) {
      float xh = (tof(xr[d]) - mean) * rstd, dxh = tof(dyr[d]) * (1.f + ec[d]);
      dxr[d] = fromf<T>(rstd * (dxh - a - xh * bsum));
    }
  }
}

// Per-group column sums: a (32, 32) block covers 32 columns of one group;
// thread (x, y) sums the group's tokens y, y + 32, ... in order, then the 32
// partials are added in y order (a fixed order: the same bits on every run).
// One thread per column over a whole group gave wan5b's B = 1 only ~400
// blocks of serial, latency-bound loops, and the one-group LN (cross-attention
// norm, a 2176-token loop per thread) 24.
// The de kernels' column sums over each group's rows: block (32, S) covers
// columns [blockIdx.x·32·V, +32·V) of group blockIdx.y of sample blockIdx.z,
// V = 8 columns a thread where D % 8 == 0 (16-byte loads; S = 8 row slices),
// else V = 1 (S = 32): the host's `group_cfg` makes the same choice from D.
// Slice threadIdx.y takes rows group_start[g] + threadIdx.y + k·S; the slices'
// sums are added in slice order (the same bits every run).
#define GROUP_COLS 256
template <int V, typename T>
__device__ __forceinline__ void load_v(const T* p, float* v, bool aligned) {
  if (V == 8 && aligned) { load8(p, v); return; }
#pragma unroll
  for (int k = 0; k < V; k++) v[k] = tof(p[k]);
}
// Thread (x, 0) gets, for its V columns, the sum over the S slices of `v`
// (`sh`: 2 048 + 32 floats of shared memory, reused by the caller's next call).
template <int V>
__device__ __forceinline__ void group_total_v(float* sh, const float* v, float* t) {
  const int w = 32 * V + 1, S = blockDim.y;
#pragma unroll
  for (int k = 0; k < V; k++) sh[threadIdx.y * w + threadIdx.x * V + k] = v[k];
  __syncthreads();
  if (threadIdx.y == 0)
#pragma unroll
    for (int k = 0; k < V; k++) {
      float s = 0.f;
      for (int j = 0; j < S; j++) s += sh[j * w + threadIdx.x * V + k];
      t[k] = s;
    }
  __syncthreads();
}

// de[b, g, ish, d] = sum_{l in g} dy; de[b, g, isc, d] = sum_{l in g} dy * xhat.
template <int V, typename T>
__device__ void ln_mod_bwd_de_v(const T* x, const T* dy, const float* mean_in, const float* rstd_in,
                                const uint32_t* group_start, float* de, int L, int G, int D, int ish, int isc) {
  const int S = blockDim.y, d0 = (blockIdx.x * 32 + threadIdx.x) * V, g = blockIdx.y, b = blockIdx.z;
  const bool aligned = al16(x) && al16(dy);
  float s0[V] = {}, s1[V] = {};
  if (d0 < D)
    for (uint32_t l = group_start[g] + threadIdx.y; l < group_start[g + 1]; l += S) {
      size_t r = (size_t)b * L + l;
      float xv[V], gv[V];
      load_v<V>(x + r * D + d0, xv, aligned); load_v<V>(dy + r * D + d0, gv, aligned);
      const float m = mean_in[r], rs = rstd_in[r];
#pragma unroll
      for (int k = 0; k < V; k++) {
        float xh = (xv[k] - m) * rs;
        s0[k] += gv[k]; s1[k] += gv[k] * xh;
      }
    }
  __shared__ float sh[8 * GROUP_COLS + 32];
  float t0[V], t1[V];
  group_total_v<V>(sh, s0, t0);
  group_total_v<V>(sh, s1, t1);
  if (threadIdx.y == 0 && d0 < D)
#pragma unroll
    for (int k = 0; k < V; k++) {
      de[((size_t)(b * G + g) * 6 + ish) * D + d0 + k] = t0[k];
      de[((size_t)(b * G + g) * 6 + isc) * D + d0 + k] = t1[k];
    }
}
template <typename T>
__device__ void ln_mod_bwd_de(const T* x, const T* dy, const float* mean_in, const float* rstd_in, const uint32_t* group_start,
                              float* de, int L, int G, int D, int ish, int isc) {
  if ((D & 7) == 0) ln_mod_bwd_de_v<8>(x, dy, mean_in, rstd_in, group_start, de, L, G, D, ish, isc);
  else ln_mod_bwd_de_v<1>(x, dy, mean_in, rstd_in, group_start, de, L, G, D, ish, isc);
}

// ---------------------------------------------------------------- gated residual
// out = x + y * e[b, g, ig, :]  (f32 arithmetic)
template <typename T>
__device__ void gated_fwd(const T* x, const T* y, const float* e, const uint32_t* row_group, T* out, int N, int L, int G, int D, int ig) {
  const size_t n = (size_t)N * D;
  if ((D & 7) == 0 && al16(x) && al16(y) && al16(out) && al16(e)) {
    GRID_STRIDE(u, n / 8) {
      size_t i = u * 8, r = i / D; int d = i % D;
      int b = r / L, l = r % L, g = row_group[l];
      float xv[8], yv[8], ev[8]; load8(x + i, xv); load8(y + i, yv); load8(e + ((size_t)(b * G + g) * 6 + ig) * D + d, ev);
#pragma unroll
      for (int k = 0; k < 8; k++) xv[k] = xv[k] + yv[k] * ev[k];
      store8(out + i, xv);
    }
    return;
  }
  GRID_STRIDE(i, n) {
    size_t r = i / D; int d = i % D;
    int b = r / L, l = r % L, g = row_group[l];
    out[i] = fromf<T>(tof(x[i]) + tof(y[i]) * e[((size_t)(b * G + g) * 6 + ig) * D + d]);
  }
}

template <typename T>
__device__ void gated_bwd_dy(const T* dout, const float* e, const uint32_t* row_group, T* dy, int N, int L, int G, int D, int ig) {
  const size_t n = (size_t)N * D;
  if ((D & 7) == 0 && al16(dout) && al16(dy) && al16(e)) {
    GRID_STRIDE(u, n / 8) {
      size_t i = u * 8, r = i / D; int d = i % D;
      int b = r / L, l = r % L, g = row_group[l];
      float gv[8], ev[8]; load8(dout + i, gv); load8(e + ((size_t)(b * G + g) * 6 + ig) * D + d, ev);
#pragma unroll
      for (int k = 0; k < 8; k++) gv[k] = gv[k] * ev[k];
      store8(dy + i, gv);
    }
    return;
  }
  GRID_STRIDE(i, n) {
    size_t r = i / D; int d = i % D;
    int b = r / L, l = r % L, g = row_group[l];
    dy[i] = fromf<T>(tof(dout[i]) * e[((size_t)(b * G + g) * 6 + ig) * D + d]);
  }
}

template <int V, typename T>
__device__ void gated_bwd_de_v(const T* dout, const T* y, const uint32_t* group_start, float* de, int L, int G, int D, int ig) {
  const int S = blockDim.y, d0 = (blockIdx.x * 32 + threadIdx.x) * V, g = blockIdx.y, b = blockIdx.z;
  const bool aligned = al16(dout) && al16(y);
  float s[V] = {};
  if (d0 < D)
    for (uint32_t l = group_start[g] + threadIdx.y; l < group_start[g + 1]; l += S) {
      size_t r = (size_t)b * L + l;
      float gv[V], yv[V];
      load_v<V>(dout + r * D + d0, gv, aligned); load_v<V>(y + r * D + d0, yv, aligned);
#pragma unroll
      for (int k = 0; k < V; k++) s[k] += gv[k] * yv[k];
    }
  __shared__ float sh[8 * GROUP_COLS + 32];
  float t[V];
  group_total_v<V>(sh, s, t);
  if (threadIdx.y == 0 && d0 < D)
#pragma unroll
    for (int k = 0; k < V; k++) de[((size_t)(b * G + g) * 6 + ig) * D + d0 + k] = t[k];
}
template <typename T>
__device__ void gated_bwd_de(const T* dout, const T* y, const uint32_t* group_start, float* de, int L, int G, int D, int ig) {
  if ((D & 7) == 0) gated_bwd_de_v<8>(dout, y, group_start, de, L, G, D, ig);
  else gated_bwd_de_v<1>(dout, y, group_start, de, L, G, D, ig);
}

// ---------------------------------------------------------------- RMSNorm (+ RoPE)
// RoPE on interleaved pair p = (a, b) of a row at position l, in place (inv:
// its inverse, for the gradient); nothing without RoPE.
__device__ __forceinline__ void rope_pair(float& a, float& b, const float* cs, const float* sn, int l, int half, int p,
                                          int use_rope, bool inv) {
  if (!use_rope) return;
  int i = p % half;
  float c = cs[(size_t)l * half + i], s = sn[(size_t)l * half + i];
  if (inv) s = -s;
  float a0 = a;
  a = a0 * c - b * s; b = a0 * s + b * c;
}
// y = rope(x * rsqrt(mean(x^2) + eps) * w), x (N, D) with D = H * Dh, RoPE on interleaved
// pairs of each head with cos/sin (L, Dh/2) (skipped when use_rope = 0). y has x's layout,
// which is (B, L, H, Dh). One warp per row; saves rstd.
template <typename T>
__device__ void rms_rope_fwd(const T* x, const T* w, const float* cs, const float* sn, T* y, float* rstd_out,
                             int N, int L, int D, int Dh, int use_rope, float eps) {
  int r = blockIdx.x * 4 + threadIdx.x / 32, lane = threadIdx.x % 32;
  if (r >= N) return;
  const T* xr = x + (size_t)r * D;
  const bool v8 = (D & 7) == 0 && al16(x) && al16(w) && al16(y);
  float s2 = 0.f;
  if (v8) {
    for (int d0 = lane * 8; d0 < D; d0 += 256) {
      float v[8]; load8(xr + d0, v);
#pragma unroll
      for (int k = 0; k < 8; k++) s2 += v[k] * v[k];
    }
  } else {
    for (int d = lane; d < D; d += 32) { float v = tof(xr[d]); s2 += v * v; }
  }
  float rstd = rsqrtf(warp_sum(s2) / D + eps);
  int l = r % L, half = Dh / 2;
  T* yr = y + (size_t)r * D;
  if (v8) {
    for (int d0 = lane * 8; d0 < D; d0 += 256) {
      float v[8], wv[8]; load8(xr + d0, v); load8(w + d0, wv);
#pragma unroll
      for (int k = 0; k < 8; k += 2) {
        v[k] = v[k] * rstd * wv[k]; v[k + 1] = v[k + 1] * rstd * wv[k + 1];
        rope_pair(v[k], v[k + 1], cs, sn, l, half, (d0 + k) >> 1, use_rope, false);
      }
      store8(yr + d0, v);
    }
    if (lane == 0) rstd_out[r] = rstd;
    return;
  }
  for (int p = lane; p < D / 2; p += 32) {  // pair p = (2p, 2p+1)
    int d0 = 2 * p;
    float u0 = tof(xr[d0]) * rstd * tof(w[d0]), u1 = tof(xr[d0 + 1]) * rstd * tof(w[d0 + 1]);
    rope_pair(u0, u1, cs, sn, l, half, p, use_rope, false);
    yr[d0] = fromf<T>(u0); yr[d0 + 1] = fromf<T>(u1);
  }
  if (lane == 0) rstd_out[r] = rstd;
}

// dx per row, and dw's partial over the block's rows written to part[block]
// (D floats), summed over the blocks in block order by nf_colsum_rows: no
// atomics, the same bits on every run. Block = 4 warps; warp w walks rows
// r0 + w, r0 + w + 4, ...; each warp has a private dw slice in shared memory
// (4 * D floats) whose pairs are owned by one lane each (pair p belongs to
// lane p % 32, stored as one float2: no bank conflict).
template <typename T>
__device__ void rms_rope_bwd(const T* x, const T* w, const float* cs, const float* sn, const T* dy, const float* rstd_in,
                             T* dx, float* part, int N, int L, int D, int Dh, int use_rope, int rows_per_block) {
  extern __shared__ float sdw[];  // [4][D]
  for (int d = threadIdx.x; d < 4 * D; d += blockDim.x) sdw[d] = 0.f;
  __syncthreads();
  int warp = threadIdx.x / 32, lane = threadIdx.x % 32, half = Dh / 2;
  float* my = sdw + warp * D;
  int r0 = blockIdx.x * rows_per_block;
  const bool v8 = (D & 7) == 0 && al16(x) && al16(w) && al16(dy) && al16(dx);
  for (int r = r0 + warp; r < min(N, r0 + rows_per_block); r += 4) {
    const T* xr = x + (size_t)r * D;
    const T* dyr = dy + (size_t)r * D;
    float rstd = rstd_in[r];
    int l = r % L;
    if (v8) {
      // lane-owned runs of 8: du = rope^-1(dy), n = x * rstd, dot = sum(du * w * n), dw slice += du * n
      float dot = 0.f;
      for (int d0 = lane * 8; d0 < D; d0 += 256) {
        float xv[8], gv[8], wv[8], acc[8]; load8(xr + d0, xv); load8(dyr + d0, gv); load8(w + d0, wv); load8(my + d0, acc);
#pragma unroll
        for (int k = 0; k < 8; k += 2) {
          float du0 = gv[k], du1 = gv[k + 1];
          rope_pair(du0, du1, cs, sn, l, half, (d0 + k) >> 1, use_rope, true);
          float n0 = xv[k] * rstd, n1 = xv[k + 1] * rstd;
          dot += du0 * wv[k] * n0 + du1 * wv[k + 1] * n1;
          acc[k] += du0 * n0; acc[k + 1] += du1 * n1;
        }
        store8(my + d0, acc);
      }
      dot = warp_sum(dot) / D;
      T* dxr = dx + (size_t)r * D;
      for (int d0 = lane * 8; d0 < D; d0 += 256) {
        float xv[8], gv[8], wv[8]; load8(xr + d0, xv); load8(dyr + d0, gv); load8(w + d0, wv);
#pragma unroll
        for (int k = 0; k < 8; k += 2) {
          float du0 = gv[k], du1 = gv[k + 1];
          rope_pair(du0, du1, cs, sn, l, half, (d0 + k) >> 1, use_rope, true);
          float n0 = xv[k] * rstd, n1 = xv[k + 1] * rstd;
          xv[k] = rstd * (du0 * wv[k] - n0 * dot); xv[k + 1] = rstd * (du1 * wv[k + 1] - n1 * dot);
        }
        store8(dxr + d0, xv);
      }
      continue;
    }
    // du = rope^-1(dy); n = x * rstd; dn = du * w; dot = sum(dn * n)
    float dot = 0.f;
    for (int p = lane; p < D / 2; p += 32) {
      int d0 = 2 * p;
      float du0 = tof(dyr[d0]), du1 = tof(dyr[d0 + 1]);
      rope_pair(du0, du1, cs, sn, l, half, p, use_rope, true);
      float n0 = tof(xr[d0]) * rstd, n1 = tof(xr[d0 + 1]) * rstd;
      dot += du0 * tof(w[d0]) * n0 + du1 * tof(w[d0 + 1]) * n1;
      float2 a = reinterpret_cast<float2*>(my)[p];
      a.x += du0 * n0; a.y += du1 * n1;
      reinterpret_cast<float2*>(my)[p] = a;
    }
    dot = warp_sum(dot) / D;
    T* dxr = dx + (size_t)r * D;
    for (int p = lane; p < D / 2; p += 32) {
      int d0 = 2 * p;
      float du0 = tof(dyr[d0]), du1 = tof(dyr[d0 + 1]);
      rope_pair(du0, du1, cs, sn, l, half, p, use_rope, true);
      float n0 = tof(xr[d0]) * rstd, n1 = tof(xr[d0 + 1]) * rstd;
      dxr[d0] = fromf<T>(rstd * (du0 * tof(w[d0]) - n0 * dot));
      dxr[d0 + 1] = fromf<T>(rstd * (du1 * tof(w[d0 + 1]) - n1 * dot));
    }
  }
  __syncthreads();
  float* pb = part + (size_t)blockIdx.x * D;
  for (int d = threadIdx.x; d < D; d += blockDim.x) pb[d] = sdw[d] + sdw[D + d] + sdw[2 * D + d] + sdw[3 * D + d];
}
// out[d] = sum over the R rows of part (R, D), in a fixed order: thread (x, y)
// of a 32 x 8 block sums rows y, y + 8, ... of column d, then the 8 sums are
// added in y order.
extern "C" __global__ void nf_colsum_rows(const float* part, float* out, int R, int D) {
  __shared__ float s[8][33];
  int d = blockIdx.x * 32 + threadIdx.x, y = threadIdx.y;
  float acc = 0.f;
  if (d < D)
    for (int r = y; r < R; r += 8) acc += part[(size_t)r * D + d];
  s[y][threadIdx.x] = acc;
  __syncthreads();
  if (y == 0 && d < D) {
    float t = 0.f;
    for (int k = 0; k < 8; k++) t += s[k][threadIdx.x];
    out[d] = t;
  }
}

// ---------------------------------------------------------------- GELU (tanh)
__device__ __forceinline__ float gelu_f(float x) {
  const float k = 0.7978845608028654f;  // sqrt(2/pi)
  return 0.5f * x * (1.f + tanhf(k * (x + 0.044715f * x * x * x)));
}
__device__ __forceinline__ float gelu_grad(float x) {
  const float k = 0.7978845608028654f;
  float u = k * (x + 0.044715f * x * x * x), t = tanhf(u);
  return 0.5f * (1.f + t) + 0.5f * x * (1.f - t * t) * k * (1.f + 3.f * 0.044715f * x * x);
}
template <typename T>
__device__ void gelu_fwd(const T* x, T* y, size_t n) {
  if ((n & 7) == 0 && al16(x) && al16(y)) {
    GRID_STRIDE(u, n / 8) {
      float v[8]; load8(x + u * 8, v);
#pragma unroll
      for (int k = 0; k < 8; k++) v[k] = gelu_f(v[k]);
      store8(y + u * 8, v);
    }
    return;
  }
  GRID_STRIDE(i, n) y[i] = fromf<T>(gelu_f(tof(x[i])));
}
template <typename T>
__device__ void gelu_bwd(const T* x, const T* dy, T* dx, size_t n) {
  if ((n & 7) == 0 && al16(x) && al16(dy) && al16(dx)) {
    GRID_STRIDE(u, n / 8) {
      float v[8], g[8]; load8(x + u * 8, v); load8(dy + u * 8, g);
#pragma unroll
      for (int k = 0; k < 8; k++) v[k] = g[k] * gelu_grad(v[k]);
      store8(dx + u * 8, v);
    }
    return;
  }
  GRID_STRIDE(i, n) dx[i] = fromf<T>(tof(dy[i]) * gelu_grad(tof(x[i])));
}

// ---------------------------------------------------------------- bias add (Linear)
// y = x + b over rows of D (b broadcast); the sum in f32, rounded once, as candle's add.
template <typename T>
__device__ void bias_add(const T* x, const T* b, T* y, size_t n, unsigned D) {
  size_t i = (size_t)blockIdx.x * blockDim.x + threadIdx.x;
  if (i < n) y[i] = fromf<T>(tof(x[i]) + tof(b[(unsigned)(i % D)]));
}
// db = column sums of dy (N, D) in f32, in a fixed order: partial sums over
// chunks of BG_ROWS rows (grid.y = chunk), then over the chunks (nf_colsum_rows).
#define BG_ROWS 64
template <typename T>
__device__ void bias_grad_part(const T* dy, float* part, int N, int D) {
  int col = blockIdx.x * blockDim.x + threadIdx.x, c = blockIdx.y;
  if (col >= D) return;
  int r0 = c * BG_ROWS, r1 = min(N, r0 + BG_ROWS);
  float s = 0.f;
  for (int r = r0; r < r1; r++) s += tof(dy[(size_t)r * D + col]);
  part[(size_t)c * D + col] = s;
}
#define BIAS_ENTRIES(T, S)                                                                                  \
  extern "C" __global__ void nf_bias_add_##S(const T* x, const T* b, T* y, size_t n, unsigned D) {           \
    bias_add<T>(x, b, y, n, D);                                                                              \
  }                                                                                                          \
  extern "C" __global__ void nf_bias_grad_part_##S(const T* dy, float* part, int N, int D) {                 \
    bias_grad_part<T>(dy, part, N, D);                                                                       \
  }
BIAS_ENTRIES(float, f32)
BIAS_ENTRIES(bf16, bf16)

// ---------------------------------------------------------------- entry points
#define LN_ENTRIES(T, S)                                                                                              \
  extern "C" __global__ void nf_ln_mod_fwd_##S(const T* x, const float* e, const uint32_t* rg, T* y, float* mu, float* rs, \
                                               int N, int L, int G, int D, int ish, int isc, float eps) {            \
    ln_mod_fwd<T>(x, e, rg, y, mu, rs, N, L, G, D, ish, isc, eps);                                                    \
  }                                                                                                                   \
  extern "C" __global__ void nf_ln_mod_bwd_dx_##S(const T* x, const float* e, const uint32_t* rg, const T* dy,        \
                                                  const float* mu, const float* rs, T* dx, int N, int L, int G, int D, int isc) { \
    ln_mod_bwd_dx<T>(x, e, rg, dy, mu, rs, dx, N, L, G, D, isc);                                                      \
  }                                                                                                                   \
  extern "C" __global__ void nf_ln_mod_bwd_de_##S(const T* x, const T* dy, const float* mu, const float* rs,          \
                                                  const uint32_t* gs, float* de, int L, int G, int D, int ish, int isc) { \
    ln_mod_bwd_de<T>(x, dy, mu, rs, gs, de, L, G, D, ish, isc);                                                       \
  }                                                                                                                   \
  extern "C" __global__ void nf_gated_fwd_##S(const T* x, const T* y, const float* e, const uint32_t* rg, T* out,     \
                                              int N, int L, int G, int D, int ig) {                                    \
    gated_fwd<T>(x, y, e, rg, out, N, L, G, D, ig);                                                                   \
  }                                                                                                                   \
  extern "C" __global__ void nf_gated_bwd_dy_##S(const T* dout, const float* e, const uint32_t* rg, T* dy, int N,     \
                                                 int L, int G, int D, int ig) {                                       \
    gated_bwd_dy<T>(dout, e, rg, dy, N, L, G, D, ig);                                                                 \
  }                                                                                                                   \
  extern "C" __global__ void nf_gated_bwd_de_##S(const T* dout, const T* y, const uint32_t* gs, float* de, int L,     \
                                                 int G, int D, int ig) {                                              \
    gated_bwd_de<T>(dout, y, gs, de, L, G, D, ig);                                                                    \
  }                                                                                                                   \
  extern "C" __global__ void nf_rms_rope_fwd_##S(const T* x, const T* w, const float* cs, const float* sn, T* y,      \
                                                 float* rs, int N, int L, int D, int Dh, int use_rope, float eps) {   \
    rms_rope_fwd<T>(x, w, cs, sn, y, rs, N, L, D, Dh, use_rope, eps);                                                 \
  }                                                                                                                   \
  extern "C" __global__ void nf_rms_rope_bwd_##S(const T* x, const T* w, const float* cs, const float* sn, const T* dy, \
                                                 const float* rs, T* dx, float* dw, int N, int L, int D, int Dh,      \
                                                 int use_rope, int rows_per_block) {                                  \
    rms_rope_bwd<T>(x, w, cs, sn, dy, rs, dx, dw, N, L, D, Dh, use_rope, rows_per_block);                            \
  }                                                                                                                   \
  extern "C" __global__ void nf_gelu_fwd_##S(const T* x, T* y, size_t n) { gelu_fwd<T>(x, y, n); }                    \
  extern "C" __global__ void nf_gelu_bwd_##S(const T* x, const T* dy, T* dx, size_t n) { gelu_bwd<T>(x, dy, dx, n); }

LN_ENTRIES(float, f32)
LN_ENTRIES(bf16, bf16)
