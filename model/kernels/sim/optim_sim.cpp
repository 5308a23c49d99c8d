// optim.cu's multi-tensor AdamW run on the CPU warp simulator (warpsim.h):
// the tiled kernel (its 8-wide vector path and its element path, the part
// searches, the write-back into the parameters) against the per-part kernel
// nf_adamw_{f32,bf16g} bit for bit, and against an f64 AdamW within f32
// rounding. Parts of odd lengths at unaligned addresses, destinations split
// like the gradient or otherwise, states whose length is and is not a
// multiple of 4 (the vector path needs it), grids of one tile a block (the
// launch's) and smaller ones (the kernel strides). `ok` / `FAIL` rows; exit 1
// on any failure (model/tests/kernel_sim.rs).
#include "../optim.cu"
#include "harness.h"

#include <string>

namespace {

typedef __nv_bfloat16 bf;

using harness::Rng;

int failures = 0;
void report(bool ok, const std::string& what, const std::string& detail) {
  if (!ok) failures++;
  printf("%-4s %-58s %s\n", ok ? "ok" : "FAIL", what.c_str(), detail.c_str());
}

uint32_t bits(float x) {
  uint32_t u;
  memcpy(&u, &x, 4);
  return u;
}

constexpr float LR = 3e-4f, B1 = 0.9f, B2 = 0.95f, EPS = 1e-8f, WD = 0.1f, BC1 = 0.271f, BC2 = 0.0975f, GS = 0.73f;

// one buffer carved into parts at the given element offsets from 16-byte
// boundaries (so some parts start unaligned)
template <typename T>
struct Parts {
  std::vector<T> buf;
  std::vector<unsigned long long> ptr, off;
  Parts(const std::vector<size_t>& lens, const std::vector<int>& skew) {
    size_t total = 0;
    for (size_t i = 0; i < lens.size(); i++) total += lens[i] + 16;
    buf.resize(total + 16);
    size_t at = 0, o = 0;
    T* base = buf.data();
    while (((uintptr_t)base & 15) != 0) base++, at++;
    for (size_t i = 0; i < lens.size(); i++) {
      const size_t s = skew[i % skew.size()];
      ptr.push_back((unsigned long long)(uintptr_t)(buf.data() + at + s));
      off.push_back(o);
      o += lens[i];
      at += s + lens[i];
      at = (at + 15) & ~size_t(15);  // next part from a 16-element boundary, then skewed
    }
    off.push_back(o);
  }
  T* part(size_t p) { return reinterpret_cast<T*>((uintptr_t)ptr[p]); }
};

template <typename G>
G fromf_g(float x);
template <>
float fromf_g<float>(float x) { return x; }
template <>
bf fromf_g<bf>(float x) { return __float2bfloat16(x); }
float tof_g(float x) { return x; }
float tof_g(bf x) { return __bfloat162float(x); }

template <typename G, typename D>
void multi_case(const std::string& name, const std::vector<size_t>& lens, const std::vector<int>& gskew,
                const std::vector<size_t>& dlens, const std::vector<int>& dskew, int grid_div, bool first_warp_ahead) {
  Rng r(lens.size() * 131 + lens[0] + grid_div);
  Parts<G> g(lens, gskew);
  size_t n = 0;
  for (size_t l : lens) n += l;
  size_t dn = 0;
  for (size_t l : dlens) dn += l;
  if (dn != n) {
    report(false, name, "destinations do not cover the state");
    return;
  }
  Parts<D> dst(dlens, dskew);
  for (size_t p = 0; p < lens.size(); p++)
    for (size_t i = 0; i < lens[p]; i++) g.part(p)[i] = fromf_g<G>(r.uniform() * 2.0f);
  std::vector<float> state0(3 * n);
  for (size_t i = 0; i < n; i++) {
    state0[i] = r.uniform();
    state0[n + i] = r.uniform() * 0.1f;
    state0[2 * n + i] = fabsf(r.uniform()) * 0.01f;
  }
  // the per-part kernel, part by part (one element a thread)
  std::vector<float> want = state0;
  for (size_t p = 0; p < lens.size(); p++) {
    const size_t k = lens[p], off = g.off[p];
    sim::launch({(unsigned)((k + 127) / 128), 1, 1}, 128, 0, [&] {
      adamw<G>(want.data(), g.part(p), n, off, k, LR, B1, B2, EPS, WD, BC1, BC2, GS);
    });
  }
  // the multi-tensor kernel with write-back, 16-byte aligned state
  std::vector<float> state(3 * n + 4);
  float* st = state.data();
  while (((uintptr_t)st & 15) != 0) st++;
  memcpy(st, state0.data(), 3 * n * sizeof(float));
  const size_t blocks = (n + 128 * MULTI_PER - 1) / (128 * MULTI_PER);
  const unsigned grid = (unsigned)std::max<size_t>(1, blocks / grid_div);
  sim::st().high_first = !first_warp_ahead;
  sim::launch({grid, 1, 1}, 128, 0, [&] {
    adamw_multi<G, D, true>(st, g.ptr.data(), g.off.data(), (int)lens.size(), dst.ptr.data(), dst.off.data(),
                            (int)dlens.size(), n, LR, B1, B2, EPS, WD, BC1, BC2, GS);
  });
  size_t bad = 0, bad_w = 0, first = n;
  for (size_t i = 0; i < 3 * n; i++)
    if (bits(st[i]) != bits(want[i])) {
      bad++;
      if (first == n) first = i;
    }
  for (size_t q = 0; q < dlens.size(); q++)
    for (size_t i = 0; i < dlens[q]; i++) {
      const D got = dst.part(q)[i];
      const D exp = fromf<D>(st[dst.off[q] + i]);
      if (memcmp(&got, &exp, sizeof(D)) != 0) bad_w++;
    }
  // an f64 AdamW, from DESIGN's formula
  double worst = 0;
  for (size_t p = 0; p < lens.size(); p++)
    for (size_t i = 0; i < lens[p]; i++) {
      const size_t j = g.off[p] + i;
      const double gi = (double)tof_g(g.part(p)[i]) * GS;
      const double m = B1 * (double)state0[n + j] + (1 - (double)B1) * gi;
      const double v = B2 * (double)state0[2 * n + j] + (1 - (double)B2) * gi * gi;
      const double pn = (double)state0[j] * (1 - (double)LR * WD) - LR * (m / BC1) / (std::sqrt(v / BC2) + EPS);
      worst = std::max(worst, std::fabs(pn - st[j]) / std::max(1e-3, std::fabs(pn)));
    }
  char d[200];
  snprintf(d, sizeof d, "n %zu, %zu parts, grid %u%s: %zu state words differ (first %zd), %zu written back wrong, f64 rel %.1e",
           n, lens.size(), grid, first_warp_ahead ? "" : ", last warp first", bad, bad ? (ssize_t)first : -1, bad_w, worst);
  report(bad == 0 && bad_w == 0 && worst < 1e-5, name, d);
}

}  // namespace

int main() {
  // the same partition for gradients and parameters (the trainer's), parts of
  // every kind of length, the second part's gradient 1 element off a
  // 16-byte boundary
  const std::vector<size_t> mixed = {5, 1024, 3, 4103, 17, 8, 8, 2000, 1, 64, 2051, 7};  // n = 9291
  const std::vector<size_t> mixed4 = {5, 1024, 3, 4103, 17, 8, 8, 2000, 1, 64, 2051, 4};  // n = 9288, n % 4 == 0
  const std::vector<size_t> big = {8192, 8192, 4096, 1024};                               // aligned, whole tiles
  const std::vector<int> aligned = {0}, skewed = {0, 1, 0, 3, 2};
  for (bool first : {true, false}) {
    multi_case<float, bf>("f32 grads -> bf16 params, n % 4 != 0", mixed, skewed, mixed, skewed, 1, first);
    multi_case<float, bf>("f32 grads -> bf16 params, n % 4 == 0", mixed4, skewed, mixed4, skewed, 1, first);
    multi_case<bf, bf>("bf16 grads -> bf16 params, n % 4 == 0", mixed4, skewed, mixed4, aligned, 1, first);
    multi_case<bf, float>("bf16 grads -> f32 params, n % 4 == 0", mixed4, aligned, mixed4, skewed, 1, first);
    multi_case<float, float>("f32 -> f32, aligned whole tiles", big, aligned, big, aligned, 1, first);
    multi_case<float, bf>("f32 -> bf16, aligned, grid / 3 (strides)", big, aligned, big, aligned, 3, first);
    multi_case<float, bf>("f32 -> bf16, n % 4 == 0, grid / 4", mixed4, skewed, mixed4, skewed, 4, first);
    // destinations split elsewhere than the gradient (the kernel allows it)
    multi_case<bf, bf>("bf16 -> bf16, other destination split", mixed4, aligned,
                       {4000, 1000, 9, 4279}, {0, 2, 1}, 1, first);
  }
  printf("%s: %d failure(s)\n", failures ? "FAIL" : "ok", failures);
  return failures ? 1 : 0;
}
