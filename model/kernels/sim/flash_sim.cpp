// flash_attn.cu's kernels run on the CPU warp simulator (warpsim.h) against
// an f64 reference of the block-masked attention, forward and backward: the
// 64-query kernels (MT = 1, run on GPUs since 2026-12-21: check-kernels) and
// the 128-query ones (MT = 2, the `_mt2` entries), launched with the grids and dynamic
// shared memory nf_model::cuda::flash gives them. A kernel whose results
// agree with the reference in both of warpsim's modes (eager copies with the
// first warp ahead, late copies with the last warp ahead) prints `ok`; any
// disagreement prints `FAIL` and the run exits 1 (model/tests/kernel_sim.rs).
//
//   c++ -std=c++17 -O2 -ffp-contract=off -fno-strict-aliasing -I model/kernels/sim
//     model/kernels/sim/flash_sim.cpp -o flash_sim && ./flash_sim [--quick]
#include "../flash_attn.cu"
#include "../flash_wgmma.cu"
#include "harness.h"

#include <string>

namespace {

typedef __nv_bfloat16 bf;

using harness::Rng;

std::vector<bf> random_bf(size_t n, Rng& r, float amp) {
  std::vector<bf> v(n);
  for (auto& x : v) x = __float2bfloat16(r.uniform() * amp);
  return v;
}
double f(bf x) { return (double)__bfloat162float(x); }

// the mask as DESIGN.md states it (nf_model::mask), not the kernel's helper
bool allowed(int qt, int kt, int window) {
  const int qb = qt >> 1, kb = kt >> 1;
  const bool qn = qt & 1, kn = kt & 1;
  bool ok = (!qn && !kn) ? kb <= qb : (qn && !kn) ? kb < qb : (qn && kn) ? kb == qb : false;
  return ok && std::abs(qb - kb) <= window;
}

struct Case {
  std::string name;
  int B, H, Lq, Lk, D;
  bool masked;
  int window;
  std::vector<int> qtag, ktag;
};

// teacher forcing's layout: every block's clean tokens, then every block's
// noisy ones (blocks of `per` tokens; the last block shorter)
std::vector<int> tf_tags(int L, int per) {
  std::vector<int> t(L);
  const int half = L / 2;
  for (int i = 0; i < L; i++) t[i] = i < half ? (i / per) * 2 : ((i - half) / per) * 2 + 1;
  return t;
}

struct Ref {
  std::vector<double> O, LSE, dQ, dK, dV;
};

Ref reference(const Case& c, const std::vector<bf>& Q, const std::vector<bf>& K, const std::vector<bf>& V,
              const std::vector<bf>& dO, float scale) {
  const int B = c.B, H = c.H, Lq = c.Lq, Lk = c.Lk, D = c.D;
  Ref r;
  r.O.assign((size_t)B * Lq * H * D, 0.0);
  r.LSE.assign((size_t)B * H * Lq, -INFINITY);
  r.dQ.assign(r.O.size(), 0.0);
  r.dK.assign((size_t)B * Lk * H * D, 0.0);
  r.dV.assign(r.dK.size(), 0.0);
  auto at = [&](int b, int l, int h, int L) { return ((size_t)(b * L + l) * H + h) * D; };
  std::vector<double> p(Lk), dp(Lk);
  for (int b = 0; b < B; b++)
    for (int h = 0; h < H; h++)
      for (int q = 0; q < Lq; q++) {
        double m = -INFINITY;
        for (int k = 0; k < Lk; k++) {
          if (c.masked && !allowed(c.qtag[q], c.ktag[k], c.window)) {
            p[k] = -INFINITY;
            continue;
          }
          double s = 0;
          for (int d = 0; d < D; d++) s += f(Q[at(b, q, h, Lq) + d]) * f(K[at(b, k, h, Lk) + d]);
          p[k] = s * scale;
          m = std::max(m, p[k]);
        }
        if (m == -INFINITY) continue;  // attends nothing: O = 0, LSE = -inf, no gradient
        double sum = 0;
        for (int k = 0; k < Lk; k++) sum += p[k] == -INFINITY ? 0.0 : std::exp(p[k] - m);
        r.LSE[((size_t)b * H + h) * Lq + q] = m + std::log(sum);
        for (int k = 0; k < Lk; k++) p[k] = p[k] == -INFINITY ? 0.0 : std::exp(p[k] - m) / sum;
        double dsum = 0;
        for (int k = 0; k < Lk; k++) {
          double o = 0;
          for (int d = 0; d < D; d++) o += f(dO[at(b, q, h, Lq) + d]) * f(V[at(b, k, h, Lk) + d]);
          dp[k] = o;
          dsum += p[k] * o;
        }
        for (int k = 0; k < Lk; k++) {
          if (p[k] == 0.0) continue;
          const double ds = p[k] * (dp[k] - dsum) * scale;
          for (int d = 0; d < D; d++) {
            r.O[at(b, q, h, Lq) + d] += p[k] * f(V[at(b, k, h, Lk) + d]);
            r.dV[at(b, k, h, Lk) + d] += p[k] * f(dO[at(b, q, h, Lq) + d]);
            r.dQ[at(b, q, h, Lq) + d] += ds * f(K[at(b, k, h, Lk) + d]);
            r.dK[at(b, k, h, Lk) + d] += ds * f(Q[at(b, q, h, Lq) + d]);
          }
        }
      }
  return r;
}

int failures = 0;

// max |x - ref| over max |ref| (rows attending nothing: ref 0, and an
// infinite LSE must be infinite in both)
template <typename T>
void compare(const char* kernel, const Case& c, const char* what, const std::vector<T>& x,
             const std::vector<double>& ref, double tol) {
  double err = 0, mag = 0;
  bool inf_ok = true;
  for (size_t i = 0; i < ref.size(); i++) {
    double v;
    if constexpr (std::is_same<T, bf>::value) v = f(x[i]);
    else v = (double)x[i];
    if (std::isinf(ref[i]) || std::isinf(v)) {
      inf_ok = inf_ok && std::isinf(ref[i]) && std::isinf(v) && (ref[i] < 0) == (v < 0);
      continue;
    }
    if (std::isnan(v)) {
      err = INFINITY;
      continue;
    }
    err = std::max(err, std::fabs(v - ref[i]));
    mag = std::max(mag, std::fabs(ref[i]));
  }
  const double rel = mag > 0 ? err / mag : err;
  const bool ok = rel <= tol && inf_ok;
  if (!ok) failures++;
  printf("%-4s %-26s %-34s %-4s rel err %.2e (tol %.0e)%s\n", ok ? "ok" : "FAIL", kernel, c.name.c_str(), what, rel,
         tol, inf_ok ? "" : ", infinite log-sum-exp rows differ");
}

constexpr unsigned T = NTHREADS;
dim3s grid(int n, const Case& c) { return {(unsigned)n, (unsigned)c.H, (unsigned)c.B}; }
int cdiv(int a, int b) { return (a + b - 1) / b; }

struct Out {
  std::vector<bf> O;
  std::vector<float> LSE;
};

typedef void (*FwdFn)(const bf*, const bf*, const bf*, bf*, float*, const int*, const int*, int, int, float, int, int,
                      int, int, float*, float*);
typedef void (*DqFn)(const bf*, const bf*, const bf*, const bf*, const float*, const float*, bf*, const int*,
                     const int*, int, int, float, int, int, int);
typedef void (*WgBwdFn)(const bf*, const bf*, const bf*, const bf*, const float*, const float*, bf*, bf*, const int*,
                        const int*, int, int, float, int, int, int);
typedef void (*BwdFn)(const bf*, const bf*, const bf*, const bf*, const float*, const float*, float*, bf*, bf*,
                      const int*, const int*, int, int, float, int, int, int);

template <int D>
struct Kernels {
  static FwdFn fwd() { return D == 16 ? nf_flash_fwd_d16 : D == 32 ? nf_flash_fwd_d32 : D == 64 ? nf_flash_fwd_d64 : nf_flash_fwd_d128; }
  static FwdFn fwd_mt2() {
    return D == 16 ? nf_flash_fwd_mt2_d16 : D == 32 ? nf_flash_fwd_mt2_d32 : D == 64 ? nf_flash_fwd_mt2_d64 : nf_flash_fwd_mt2_d128;
  }
  static DqFn dq() { return D == 16 ? nf_flash_bwd_dq_d16 : D == 32 ? nf_flash_bwd_dq_d32 : D == 64 ? nf_flash_bwd_dq_d64 : nf_flash_bwd_dq_d128; }
  static DqFn dq_mt2() {
    return D == 16 ? nf_flash_bwd_dq_mt2_d16 : D == 32 ? nf_flash_bwd_dq_mt2_d32 : D == 64 ? nf_flash_bwd_dq_mt2_d64 : nf_flash_bwd_dq_mt2_d128;
  }
  static BwdFn bwd() { return D == 16 ? nf_flash_bwd_d16 : D == 32 ? nf_flash_bwd_d32 : D == 64 ? nf_flash_bwd_d64 : nf_flash_bwd_d128; }
};

template <int D>
void run_case(const Case& c, bool quick) {
  Rng rng(1000 + c.Lq * 7 + c.Lk * 3 + D);
  const size_t nq = (size_t)c.B * c.Lq * c.H * D, nk = (size_t)c.B * c.Lk * c.H * D;
  const auto Q = random_bf(nq, rng, 1.5f), K = random_bf(nk, rng, 1.5f), V = random_bf(nk, rng, 1.0f),
             dO = random_bf(nq, rng, 1.0f);
  const float scale = 1.0f / sqrtf((float)D);
  const Ref ref = reference(c, Q, K, V, dO, scale);
  const int* qt = c.masked ? c.qtag.data() : nullptr;
  const int* kt = c.masked ? c.ktag.data() : nullptr;
  const int m = c.masked ? 1 : 0, B = c.B, H = c.H, Lq = c.Lq, Lk = c.Lk;
  const double tol_o = 1e-2, tol_g = 2e-2;

  for (bool eager : {true, false}) {
    sim::st().eager = eager;
    sim::st().high_first = !eager;
    const char* mode = eager ? "" : " late";
    auto label = [&](const char* k) {
      static std::string s;
      s = std::string(k) + "_d" + std::to_string(D) + mode;
      return s.c_str();
    };
    // forwards: the 64-query kernel (unsplit and split in 2 and 3 with the
    // combine), the 128-query ones
    // (smem: the padded tiles' unless given)
    auto fwd = [&](FwdFn fn, int rows, int keys, int splits, size_t smem = 0) {
      Out o{std::vector<bf>(nq, __float2bfloat16(NAN)), std::vector<float>((size_t)B * H * Lq, NAN)};
      std::vector<float> Op, Lp;
      if (splits > 1) Op.assign((size_t)splits * nq, NAN), Lp.assign((size_t)splits * B * H * Lq, NAN);
      if (smem == 0) smem = (size_t)(rows + 4 * keys) * (D + 8) * 2;
      sim::launch(grid(cdiv(Lq, rows) * splits, c), T, smem, [&] {
        fn(Q.data(), K.data(), V.data(), o.O.data(), o.LSE.data(), qt, kt, m, c.window, scale, H, Lq, Lk, splits,
           Op.data(), Lp.data());
      });
      if (splits > 1)
        sim::launch({(unsigned)cdiv(B * Lq * H, 4), 1, 1}, T, 0,
                    [&] { nf_flash_fwd_combine(Op.data(), Lp.data(), o.O.data(), o.LSE.data(), splits, B, H, Lq, D); });
      return o;
    };
    auto check_fwd = [&](const char* k, const Out& o) {
      compare(label(k), c, "O", o.O, ref.O, tol_o);
      compare(label(k), c, "LSE", o.LSE, ref.LSE, 1e-3);
    };
    check_fwd("fwd", fwd(Kernels<D>::fwd(), 64, 64, 1));
    if (!quick) {
      check_fwd("fwd split 2", fwd(Kernels<D>::fwd(), 64, 64, 2));
      check_fwd("fwd split 3", fwd(Kernels<D>::fwd(), 64, 64, 3));
    }
    check_fwd("fwd_mt2", fwd(Kernels<D>::fwd_mt2(), 128, 64, 1));
    if (D == 128) check_fwd("fwd_mt2k32", fwd(nf_flash_fwd_mt2k32_d128, 128, 32, 1));
    // one row tile a warp, 32-key tiles (kernels.flash_k32), split too (generation)
    if (D == 128) {
      check_fwd("fwd_k32", fwd(nf_flash_fwd_k32_d128, 64, 32, 1));
      if (!quick) check_fwd("fwd_k32 split 2", fwd(nf_flash_fwd_k32_d128, 64, 32, 2));
    }
    // the wgmma forward (flash_wgmma.cu), unpadded core-matrix tiles
    if constexpr (D == 64 || D == 128) {
      const FwdFn wg = D == 64 ? nf_flash_fwd_wg_d64 : nf_flash_fwd_wg_d128;
      const size_t wg_smem = (size_t)(64 + 4 * 64) * D * 2;
      if (wg_smem != (size_t)WgFwdCfg<D>::SMEM) {
        failures++;
        printf("FAIL the host's wgmma forward shared memory %zu != WgFwdCfg::SMEM %d\n", wg_smem, WgFwdCfg<D>::SMEM);
      }
      check_fwd("fwd_wg", fwd(wg, 64, 64, 1, wg_smem));
      if (!quick) check_fwd("fwd_wg split 2", fwd(wg, 64, 64, 2, wg_smem));
    }

    // backward from the reference's O (in bf16) and LSE, so that each kernel
    // is checked on its own: the row dots, the key-tile kernel with atomic dQ
    // and without, the dQ kernels
    Out base{std::vector<bf>(nq), std::vector<float>(ref.LSE.size())};
    for (size_t i = 0; i < nq; i++) base.O[i] = __float2bfloat16((float)ref.O[i]);
    for (size_t i = 0; i < ref.LSE.size(); i++) base.LSE[i] = (float)ref.LSE[i];
    std::vector<float> Dv((size_t)B * H * Lq, NAN);
    sim::launch({(unsigned)cdiv(B * Lq * H, 4), 1, 1}, T, 0,
                [&] { nf_flash_bwd_dot(dO.data(), base.O.data(), Dv.data(), B, H, Lq, D); });
    const int bq = D > 64 ? 32 : 64;
    const size_t bwd_smem = (size_t)(2 * 64 + 4 * bq) * (D + 8) * 2 + 64 * (bq + 8) * 2 + 4 * bq * 4;
    if (bwd_smem != (size_t)BwdCfg<D>::SMEM) {
      failures++;
      printf("FAIL the host's backward shared memory %zu != BwdCfg::SMEM %d\n", bwd_smem, BwdCfg<D>::SMEM);
    }
    auto bwd = [&](bool atomic, std::vector<float>& dq, std::vector<bf>& dk, std::vector<bf>& dv) {
      dk.assign(nk, __float2bfloat16(NAN));
      dv.assign(nk, __float2bfloat16(NAN));
      dq.assign(nq, 0.0f);
      sim::launch(grid(cdiv(Lk, 64), c), T, bwd_smem, [&] {
        Kernels<D>::bwd()(Q.data(), K.data(), V.data(), dO.data(), base.LSE.data(), Dv.data(),
                          atomic ? dq.data() : nullptr, dk.data(), dv.data(), qt, kt, m, c.window, scale, H, Lq, Lk);
      });
    };
    std::vector<float> dq32;
    std::vector<bf> dk, dv;
    bwd(true, dq32, dk, dv);
    compare(label("bwd atomic"), c, "dQ", dq32, ref.dQ, tol_g);
    compare(label("bwd atomic"), c, "dK", dk, ref.dK, tol_g);
    compare(label("bwd atomic"), c, "dV", dv, ref.dV, tol_g);
    if (!quick) {
      bwd(false, dq32, dk, dv);
      compare(label("bwd (no dQ)"), c, "dK", dk, ref.dK, tol_g);
      compare(label("bwd (no dQ)"), c, "dV", dv, ref.dV, tol_g);
    }
    // (smem: the padded tiles' unless given)
    auto dq = [&](DqFn fn, int rows, int keys, size_t smem = 0) {
      std::vector<bf> out(nq, __float2bfloat16(NAN));
      if (smem == 0) smem = (size_t)(2 * rows + 4 * keys) * (D + 8) * 2;
      sim::launch(grid(cdiv(Lq, rows), c), T, smem, [&] {
        fn(Q.data(), K.data(), V.data(), dO.data(), base.LSE.data(), Dv.data(), out.data(), qt, kt, m, c.window,
           scale, H, Lq, Lk);
      });
      return out;
    };
    compare(label("bwd_dq"), c, "dQ", dq(Kernels<D>::dq(), 64, 64), ref.dQ, tol_g);
    compare(label("bwd_dq_mt2"), c, "dQ", dq(Kernels<D>::dq_mt2(), 128, D > 64 ? 32 : 64), ref.dQ, tol_g);
    if (D == 128) compare(label("bwd_dq_k32"), c, "dQ", dq(nf_flash_bwd_dq_k32_d128, 64, 32), ref.dQ, tol_g);
    // the wgmma backward (flash_wgmma.cu): the key-tile kernel (dK, dV) and
    // the dQ kernel, unpadded core-matrix tiles
    if constexpr (D == 64 || D == 128) {
      const size_t wgb_smem = (size_t)(2 * 64 + 4 * bq) * D * 2 + 4 * bq * 4;
      const size_t wgq_smem = (size_t)(2 * 64 + 4 * 64) * D * 2;
      if (wgb_smem != (size_t)WgBwdCfg<D>::SMEM || wgq_smem != (size_t)WgDqCfg<D>::SMEM) {
        failures++;
        printf("FAIL the host's wgmma backward shared memory %zu, %zu != WgBwdCfg::SMEM %d, WgDqCfg::SMEM %d\n",
               wgb_smem, wgq_smem, WgBwdCfg<D>::SMEM, WgDqCfg<D>::SMEM);
      }
      const WgBwdFn wgb = D == 64 ? nf_flash_bwd_wg_d64 : nf_flash_bwd_wg_d128;
      dk.assign(nk, __float2bfloat16(NAN));
      dv.assign(nk, __float2bfloat16(NAN));
      sim::launch(grid(cdiv(Lk, 64), c), T, wgb_smem, [&] {
        wgb(Q.data(), K.data(), V.data(), dO.data(), base.LSE.data(), Dv.data(), dk.data(), dv.data(), qt, kt, m,
            c.window, scale, H, Lq, Lk);
      });
      compare(label("bwd_wg"), c, "dK", dk, ref.dK, tol_g);
      compare(label("bwd_wg"), c, "dV", dv, ref.dV, tol_g);
      const DqFn wgq = D == 64 ? nf_flash_bwd_dq_wg_d64 : nf_flash_bwd_dq_wg_d128;
      compare(label("bwd_dq_wg"), c, "dQ", dq(wgq, 64, 64, wgq_smem), ref.dQ, tol_g);
    }
  }
}

template <int D>
void cases(bool quick) {
  const int L = quick ? 150 : 300;
  // self-attention, teacher forcing's tags, blocks of 37 tokens (tiles mixed
  // and whole), a window of 2 blocks and one that allows all
  Case self{"self L" + std::to_string(L) + " w2", 1, 2, L, L, D, true, 2, tf_tags(L, 37), tf_tags(L, 37)};
  run_case<D>(self, quick);
  if (quick) return;
  Case wide = self;
  wide.name = "self L300 w64 B2";
  wide.window = 64;
  wide.B = 2;
  wide.H = 1;
  run_case<D>(wide, quick);
  // cross-attention: unmasked, 77 text keys
  Case cross{"cross 300x77", 1, 2, 300, 77, D, false, 0, {}, {}};
  run_case<D>(cross, quick);
  // generation: a noisy chunk's 70 queries (block 4) against a cache of 4
  // clean blocks of 40 and the chunk itself; then clean queries of block 0
  // against keys of blocks 1..: rows that attend nothing (LSE -inf, O 0)
  std::vector<int> kt;
  for (int i = 0; i < 160; i++) kt.push_back((i / 40) * 2);
  for (int i = 0; i < 70; i++) kt.push_back(4 * 2 + 1);
  Case gen{"cached chunk 70x230", 1, 2, 70, 230, D, true, 64, std::vector<int>(70, 4 * 2 + 1), kt};
  run_case<D>(gen, quick);
  std::vector<int> qt2(130, 0);
  for (int i = 100; i < 130; i++) qt2[i] = 2 * 2;  // the last 30 rows clean block 2: they attend
  std::vector<int> kt2(90);
  for (int i = 0; i < 90; i++) kt2[i] = (1 + i / 30) * 2;
  Case empty{"empty rows 130x90", 1, 1, 130, 90, D, true, 64, qt2, kt2};
  run_case<D>(empty, quick);
}

}  // namespace

// The kernels' per-element mask (row_range / row_allows for a query row,
// col_range / col_allows for a key column) against the rule above for every
// pair of tags from -1 (past L) to 41 at windows from -1 to past every block
// distance; unmasked, where row_tag gives every token tag 0 (-1 past L), for
// those two
void mask_ranges() {
  int bad = 0, pairs = 0;
  for (int has_mask = 0; has_mask < 2; has_mask++)
    for (int w : {-1, 0, 1, 2, 3, 7, 20, 2147483647})
      for (int qt = -1; qt < (has_mask ? 42 : 1); qt++)
        for (int kt = -1; kt < (has_mask ? 42 : 1); kt++) {
          const bool want = qt >= 0 && kt >= 0 && (!has_mask || (w >= 0 && allowed(qt, kt, w)));
          const bool by_row = row_allows(row_range(qt, has_mask, w), kt);
          const bool by_col = col_allows(col_range(kt, has_mask, w), qt);
          if (by_row != want || by_col != want) {
            if (bad++ < 5)
              printf("mask mismatch: qt %d kt %d w %d has_mask %d: rule %d, row range %d, column range %d\n", qt, kt,
                     w, has_mask, want, by_row, by_col);
          }
          pairs++;
        }
  printf("%s mask ranges: %d pairs, %d mismatches\n", bad ? "FAIL" : "ok", pairs, bad);
  if (bad) failures++;
}

int main(int argc, char** argv) {
  const bool quick = argc > 1 && std::string(argv[1]) == "--quick";
  mask_ranges();
  // every case at the head widths the presets run (small and the study 64,
  // wan5b 128), the first at 16 and 32
  cases<16>(true);
  cases<32>(true);
  cases<64>(quick);
  cases<128>(quick);
  printf("%s: %d failure(s), %llu warp collectives simulated\n", failures ? "FAIL" : "ok", failures,
         sim::st().collectives);
  return failures ? 1 : 0;
}
