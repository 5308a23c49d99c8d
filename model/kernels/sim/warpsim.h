// A warp simulator: the project's CUDA kernels compiled as C++ and run on the
// CPU, every thread of a block a fiber, so kernels can be checked
// on a machine without a GPU (model/tests/kernel_sim.rs; the harnesses are
// the *_sim.cpp files beside this one).
//
// What it models, and how it holds the kernels to CUDA's rules:
// - One block at a time; its threads are fibers. A thread runs until it
//   waits at a collective, and the scheduler then resumes the first thread
//   that can go on, in thread order or from the last warp down
//   (`high_first`), so one warp runs ahead to the next barrier before the
//   others move: a missing `__syncthreads` lets it overwrite or read shared
//   memory the others have not finished with. The collectives:
//   `__syncthreads` (every live thread of the block), or a warp collective
//   (`__shfl_xor_sync`, `__reduce_{min,max}_sync`, `ldmatrix` x4 and
//   x4.trans, `mma.sync` m16n8k16 bf16 -> f32), which needs all 32 lanes of
//   the warp at the same kind of collective: a divergent or partial warp, or
//   a deadlock, stops the run with what each thread was doing.
// - `ldmatrix` and `mma` follow the PTX ISA's fragment layouts (lane l, group
//   g = l / 4, thread t = l % 4): A 16x16 row-major a0 (g, 2t..), a1 (g+8,
//   2t..), a2 (g, 2t+8..), a3 (g+8, 2t+8..); B 16x8 b0 (k = 2t.., n = g), b1
//   (k = 2t+8.., n = g); C/D c0,c1 (g, 2t..), c2,c3 (g+8, 2t..); ldmatrix
//   matrix j's row r addressed by lane 8j + r, lane l receiving row l / 4,
//   elements 2t, 2t+1 (transposed: column l / 4, rows 2t, 2t+1). The low
//   16 bits of a register are the lower index. Products are exact in f32 (bf16
//   inputs); sums in double, rounded once, where the tensor core's order and
//   rounding differ by a few f32 ulps.
// - `cp.async` lands its bytes either at issue (`eager`) or only when the
//   issuing thread's `cp.async.wait_group` retires its group (late): a kernel
//   that reads shared memory before its copies are waited for (by the thread
//   that issued them, then a barrier) reads stale bytes in the late mode, one
//   that refills a buffer another warp still reads overwrites it early in the
//   eager one; harnesses run eager copies with the first warp ahead and late
//   ones with the last warp ahead. Every ldmatrix and cp.async address is
//   checked against the dynamic shared memory the launch gave (16-byte
//   aligned, inside it), and that memory starts as 0xff bytes (NaN in bf16
//   and f32): a read of a row never written shows.
// - Global memory is the host's; atomics are plain (fibers do not preempt).
// Fast-math intrinsics are their IEEE counterparts; compile with
// -ffp-contract=off so `__fmul_rn` and friends round as written.
#pragma once
#define NF_KERNEL_SIM 1

#include <math.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <setjmp.h>
#include <ucontext.h>
#include <unistd.h>

#include <functional>
#include <vector>

#define __global__
#define __device__
#define __host__
#define __forceinline__ inline
#define __launch_bounds__(...)
#define __shared__ static
#define __align__(n) __attribute__((aligned(n)))
#define NF_DYN_SMEM(name) unsigned char* name = ::sim::dyn_smem()

// ---------------------------------------------------------------- CUDA's types and conversions
struct __nv_bfloat16 {
  uint16_t x;
};
struct __nv_bfloat162 {
  __nv_bfloat16 x, y;
};
struct float2 {
  float x, y;
};
struct float4 {
  float x, y, z, w;
};
struct uint4 {
  unsigned x, y, z, w;
};
inline float2 make_float2(float x, float y) { return {x, y}; }
inline float4 make_float4(float x, float y, float z, float w) { return {x, y, z, w}; }

namespace sim {
inline uint32_t fbits(float f) {
  uint32_t u;
  memcpy(&u, &f, 4);
  return u;
}
inline float bitsf(uint32_t u) {
  float f;
  memcpy(&f, &u, 4);
  return f;
}
}  // namespace sim

inline float __int_as_float(int i) { return sim::bitsf((uint32_t)i); }
inline float __bfloat162float(__nv_bfloat16 h) { return sim::bitsf((uint32_t)h.x << 16); }
// round to nearest even, NaN kept quiet
inline __nv_bfloat16 __float2bfloat16(float f) {
  uint32_t u = sim::fbits(f);
  if ((u & 0x7fffffffu) > 0x7f800000u) return {(uint16_t)((u >> 16) | 0x40)};
  u += 0x7fffu + ((u >> 16) & 1u);
  return {(uint16_t)(u >> 16)};
}
inline __nv_bfloat162 __floats2bfloat162_rn(float a, float b) { return {__float2bfloat16(a), __float2bfloat16(b)}; }
inline float2 __bfloat1622float2(__nv_bfloat162 h) { return {__bfloat162float(h.x), __bfloat162float(h.y)}; }

inline float __expf(float x) { return expf(x); }
inline float __logf(float x) { return logf(x); }
inline float __fmul_rn(float a, float b) { return a * b; }
inline float __fadd_rn(float a, float b) { return a + b; }
inline float __fsub_rn(float a, float b) { return a - b; }
inline float __fdiv_rn(float a, float b) { return a / b; }
inline float __fsqrt_rn(float a) { return sqrtf(a); }
inline float __fmaf_rn(float a, float b, float c) { return fmaf(a, b, c); }
inline unsigned __umulhi(unsigned a, unsigned b) { return (unsigned)(((uint64_t)a * b) >> 32); }
inline float __uint2float_rn(unsigned x) { return (float)x; }
template <typename T>
inline T __ldg(const T* p) { return *p; }
template <typename T>
inline T min(T a, T b) { return b < a ? b : a; }
template <typename T>
inline T max(T a, T b) { return a < b ? b : a; }
inline void atomicAdd(float* p, float v) { *p += v; }
inline void atomicAdd(float2* p, float2 v) { p->x += v.x, p->y += v.y; }

struct dim3s {
  unsigned x, y, z;
};

namespace sim {

[[noreturn]] inline void die(const char* what);

enum Kind { K_NONE, K_SHFL, K_REDMIN, K_REDMAX, K_LDSM, K_LDSMT, K_MMA, K_BAR, K_WGMMA, K_WG_COMMIT, K_WG_WAIT };
inline const char* kind_name(int k) {
  static const char* n[] = {"running", "__shfl_xor_sync", "__reduce_min_sync", "__reduce_max_sync",
                            "ldmatrix.x4", "ldmatrix.x4.trans", "mma.sync", "__syncthreads",
                            "wgmma.mma_async", "wgmma.commit_group", "wgmma.wait_group"};
  return n[k];
}

struct Copy {
  void* dst;
  const void* src;
  int n;  // bytes read from src; the rest of the 16 zero-filled
};

struct Fiber {
  ucontext_t ctx;  // its first entry (makecontext); later switches by _setjmp / _longjmp
  jmp_buf jb;
  bool started;
  dim3s tid;
  int lane, warp;
  bool done;
  int waiting;  // Kind it waits in
  const unsigned* wait_gen;  // while *wait_gen == wait_val it cannot go on
  unsigned wait_val;
  std::vector<Copy> open;
  std::vector<std::vector<Copy>> groups;
};

struct Warp {
  int arrived, live, kind;
  unsigned gen;
  uint32_t in[32][10];
  uint32_t out[32][4];
  const unsigned char* addr[32];
};

// One wgmma.mma_async m64nNk16 (bf16 -> f32) of a warpgroup: its operands'
// descriptors (A's unused when it comes from registers), every thread's A
// fragment (register A) and accumulator registers.
struct WgOp {
  uint64_t da, db;
  int n;
  bool a_regs, tnsp_b, scale_d;
  uint32_t a[128][4];
  float* d[128];
};

// A warpgroup (4 consecutive warps, 128 threads): what its threads deposit
// at a wgmma collective, the operations issued and not yet committed, the
// committed groups not yet waited for, and each thread's wgmma.fence since
// the group's last wait.
struct WarpGroup {
  int arrived = 0, kind = 0;
  unsigned gen = 0;
  WgOp dep;
  int wait_n[128];
  bool fenced[128];
  std::vector<WgOp> open;
  std::vector<std::vector<WgOp>> groups;
};

struct State {
  std::vector<Fiber> fibers;
  std::vector<std::vector<char>> stacks;
  std::vector<Warp> warps;
  std::vector<WarpGroup> wgs;  // empty unless the block's threads are a multiple of 128
  ucontext_t sched;
  jmp_buf sched_jb;
  int cur = -1, live = 0, bar_arrived = 0;
  unsigned bar_gen = 0;
  std::function<void()> body;
  std::vector<unsigned char> smem;
  size_t smem_bytes = 0;
  bool eager = true;
  bool high_first = false;
  dim3s block{0, 0, 0}, grid{1, 1, 1}, block_dim{1, 1, 1};
  unsigned long long collectives = 0;
};
inline State& st() {
  static State s;
  return s;
}
inline Fiber& me() {
  State& s = st();
  if (s.cur < 0) die("a device function called outside a launch");
  return s.fibers[s.cur];
}

[[noreturn]] inline void die(const char* what) {
  State& s = st();
  fprintf(stderr, "warpsim: %s (block %u,%u,%u", what, s.block.x, s.block.y, s.block.z);
  if (s.cur >= 0) fprintf(stderr, ", thread %d", s.cur);
  fprintf(stderr, ")\n");
  for (size_t i = 0; i < s.fibers.size(); i++) {
    const Fiber& f = s.fibers[i];
    if (!f.done && (i % 32 == 0 || f.waiting != s.fibers[i - i % 32].waiting))
      fprintf(stderr, "  thread %zu (warp %d lane %d): %s\n", i, f.warp, f.lane, kind_name(f.waiting));
  }
  fflush(stdout);
  fflush(stderr);
  _exit(3);  // not exit(): this may run on a fiber's stack
}

inline unsigned char* dyn_smem() { return st().smem.data(); }
inline const dim3s& thread_idx() { return me().tid; }

// back to the scheduler until *gen moves on from `val`
inline void wait_for(const unsigned* gen, unsigned val) {
  State& s = st();
  Fiber& f = s.fibers[s.cur];
  f.wait_gen = gen;
  f.wait_val = val;
  while (*gen == val)
    if (!_setjmp(f.jb)) _longjmp(s.sched_jb, 1);
  f.wait_gen = nullptr;
}

// an address inside the launch's dynamic shared memory, `bytes` long, aligned
inline void check_smem(const void* p, size_t bytes, size_t align, const char* what) {
  State& s = st();
  const unsigned char* b = s.smem.data();
  const unsigned char* c = static_cast<const unsigned char*>(p);
  if (c < b || c + bytes > b + s.smem_bytes) {
    char m[160];
    snprintf(m, sizeof m, "%s at shared offset %td, %zu bytes: outside the launch's %zu bytes of dynamic shared memory",
             what, c - b, bytes, s.smem_bytes);
    die(m);
  }
  if (((uintptr_t)c & (align - 1)) != 0) die("misaligned shared-memory address");
}

inline void land(const Copy& c) {
  unsigned char tmp[16] = {0};
  if (c.n > 0) memcpy(tmp, c.src, c.n);
  memcpy(c.dst, tmp, 16);
}

inline void compute(Warp& w);

// every lane of the warp deposits `n` words (and an address); the last to
// arrive computes every lane's result; returns this lane's
inline const uint32_t* warp_collective(int kind, const uint32_t* v, int n, const void* addr) {
  State& s = st();
  Fiber& f = me();
  Warp& w = s.warps[f.warp];
  if (w.live != 32) die("a full-mask warp collective in a warp some of whose lanes have exited");
  if (w.arrived == 0) w.kind = kind;
  else if (w.kind != kind) die("lanes of one warp at different collectives (divergence)");
  memcpy(w.in[f.lane], v, n * 4);
  w.addr[f.lane] = static_cast<const unsigned char*>(addr);
  w.arrived++;
  const unsigned g = w.gen;
  if (w.arrived == 32) {
    compute(w);
    s.collectives++;
    w.arrived = 0;
    w.gen++;
  } else {
    f.waiting = kind;
    wait_for(&w.gen, g);
    f.waiting = K_NONE;
  }
  return w.out[f.lane];
}

inline uint32_t ldsm_word(const unsigned char* row, int word) {
  uint32_t x;
  memcpy(&x, row + 4 * word, 4);
  return x;
}
inline uint16_t ldsm_half(const unsigned char* row, int i) {
  uint16_t x;
  memcpy(&x, row + 2 * i, 2);
  return x;
}
inline float bf_lo(uint32_t r) { return __bfloat162float({(uint16_t)(r & 0xffff)}); }
inline float bf_hi(uint32_t r) { return __bfloat162float({(uint16_t)(r >> 16)}); }

inline void compute(Warp& w) {
  switch (w.kind) {
    case K_SHFL:
      for (int l = 0; l < 32; l++) {
        const int src = l ^ (int)w.in[l][1];
        w.out[l][0] = w.in[src][0];
      }
      break;
    case K_REDMIN:
    case K_REDMAX: {
      int r = (int)w.in[0][0];
      for (int l = 1; l < 32; l++) {
        const int x = (int)w.in[l][0];
        r = w.kind == K_REDMIN ? (x < r ? x : r) : (x > r ? x : r);
      }
      for (int l = 0; l < 32; l++) w.out[l][0] = (uint32_t)r;
      break;
    }
    case K_LDSM:
    case K_LDSMT:
      for (int l = 0; l < 32; l++) {
        for (int j = 0; j < 4; j++) {
          if (w.kind == K_LDSM) {
            w.out[l][j] = ldsm_word(w.addr[8 * j + l / 4], l % 4);
          } else {
            const uint32_t lo = ldsm_half(w.addr[8 * j + 2 * (l % 4)], l / 4);
            const uint32_t hi = ldsm_half(w.addr[8 * j + 2 * (l % 4) + 1], l / 4);
            w.out[l][j] = lo | (hi << 16);
          }
        }
      }
      break;
    case K_MMA: {
      float A[16][16], B[16][8], C[16][8];
      for (int l = 0; l < 32; l++) {
        const int g = l / 4, t = l % 4;
        const uint32_t* r = w.in[l];
        A[g][2 * t] = bf_lo(r[0]), A[g][2 * t + 1] = bf_hi(r[0]);
        A[g + 8][2 * t] = bf_lo(r[1]), A[g + 8][2 * t + 1] = bf_hi(r[1]);
        A[g][2 * t + 8] = bf_lo(r[2]), A[g][2 * t + 9] = bf_hi(r[2]);
        A[g + 8][2 * t + 8] = bf_lo(r[3]), A[g + 8][2 * t + 9] = bf_hi(r[3]);
        B[2 * t][g] = bf_lo(r[4]), B[2 * t + 1][g] = bf_hi(r[4]);
        B[2 * t + 8][g] = bf_lo(r[5]), B[2 * t + 9][g] = bf_hi(r[5]);
        C[g][2 * t] = bitsf(r[6]), C[g][2 * t + 1] = bitsf(r[7]);
        C[g + 8][2 * t] = bitsf(r[8]), C[g + 8][2 * t + 1] = bitsf(r[9]);
      }
      for (int l = 0; l < 32; l++) {
        const int g = l / 4, t = l % 4;
        const int rows[4] = {g, g, g + 8, g + 8}, cols[4] = {2 * t, 2 * t + 1, 2 * t, 2 * t + 1};
        for (int e = 0; e < 4; e++) {
          double acc = 0.0;
          for (int k = 0; k < 16; k++) acc += (double)A[rows[e]][k] * (double)B[k][cols[e]];
          w.out[l][e] = fbits((float)(acc + (double)C[rows[e]][cols[e]]));
        }
      }
      break;
    }
    default:
      die("unknown warp collective");
  }
}

inline void fiber_exit_check(Fiber& f) {
  if (!f.open.empty() || !f.groups.empty()) die("a thread exited with cp.async copies it never waited for");
}

inline void fiber_entry() {
  State& s = st();
  s.body();
  Fiber& f = s.fibers[s.cur];
  fiber_exit_check(f);
  f.done = true;
  s.live--;
  Warp& w = s.warps[f.warp];
  w.live--;
  if (w.arrived > 0) die("a lane exited while its warp waits in a collective");
  // a barrier the remaining threads wait at completes without this one
  if (s.bar_arrived > 0 && s.bar_arrived == s.live) {
    s.bar_arrived = 0;
    s.bar_gen++;
  }
  // to the scheduler for good (never returns: uc_link would resume the
  // scheduler where this fiber first started)
  _longjmp(s.sched_jb, 1);
}

// Runs `body` as every thread of every block of `grid` (blocks in order),
// `threads` threads a block (a multiple of 32), with `smem_bytes` of dynamic
// shared memory.
inline void launch(dim3s grid, unsigned threads, size_t smem_bytes, std::function<void()> body) {
  State& s = st();
  if (threads % 32 != 0 || threads == 0 || threads > 1024) die("a block's thread count must be a multiple of 32");
  constexpr size_t STACK = 256 << 10;
  while (s.stacks.size() < threads) s.stacks.emplace_back(STACK);
  s.body = std::move(body);
  s.grid = grid;
  s.block_dim = {threads, 1, 1};
  s.smem_bytes = smem_bytes;
  for (unsigned bz = 0; bz < grid.z; bz++)
    for (unsigned by = 0; by < grid.y; by++)
      for (unsigned bx = 0; bx < grid.x; bx++) {
        s.block = {bx, by, bz};
        s.smem.assign(smem_bytes + 16, 0xff);
        s.fibers.assign(threads, Fiber{});
        s.warps.assign(threads / 32, Warp{});
        for (auto& w : s.warps) w.live = 32;
        s.wgs.assign(threads % 128 == 0 ? threads / 128 : 0, WarpGroup{});
        s.live = threads;
        s.bar_arrived = 0;
        for (unsigned i = 0; i < threads; i++) {
          Fiber& f = s.fibers[i];
          f.tid = {i, 0, 0};
          f.lane = i % 32;
          f.warp = i / 32;
          f.done = false;
          f.waiting = K_NONE;
          f.wait_gen = nullptr;
          f.started = false;
          getcontext(&f.ctx);
          f.ctx.uc_stack.ss_sp = s.stacks[i].data();
          f.ctx.uc_stack.ss_size = STACK;
          f.ctx.uc_link = &s.sched;
          makecontext(&f.ctx, fiber_entry, 0);
        }
        // the first thread that can go on, in thread order or (high_first)
        // from the last warp down, lanes in order: one warp runs as far as
        // it can (to a barrier) before the others start
        auto ready = [&](unsigned i) {
          const Fiber& f = s.fibers[i];
          return !f.done && (f.wait_gen == nullptr || *f.wait_gen != f.wait_val);
        };
        while (s.live > 0) {
          int pick = -1;
          for (unsigned k = 0; k < threads && pick < 0; k++) {
            const unsigned i = s.high_first ? (threads / 32 - 1 - k / 32) * 32 + k % 32 : k;
            if (ready(i)) pick = (int)i;
          }
          if (pick < 0) {
            s.cur = -1;
            die("deadlock: no thread can go on");
          }
          s.cur = pick;
          // swapcontext saves and restores the signal mask (a system call
          // each way): only a fiber's first entry takes it
          Fiber& f = s.fibers[pick];
          if (!_setjmp(s.sched_jb)) {
            if (!f.started) {
              f.started = true;
              swapcontext(&s.sched, &f.ctx);
            } else {
              _longjmp(f.jb, 1);
            }
          }
          s.cur = -1;
        }
        for (const WarpGroup& g : s.wgs)
          if (!g.open.empty() || !g.groups.empty()) die("a warpgroup ended with wgmma operations never waited for");
      }
  s.cur = -1;
}

}  // namespace sim

#define threadIdx (::sim::thread_idx())
#define blockIdx (::sim::st().block)
#define blockDim (::sim::st().block_dim)
#define gridDim (::sim::st().grid)

// ---------------------------------------------------------------- collectives
inline void __syncthreads() {
  sim::State& s = sim::st();
  sim::Fiber& f = sim::me();
  s.bar_arrived++;
  const unsigned g = s.bar_gen;
  if (s.bar_arrived == s.live) {
    s.bar_arrived = 0;
    s.bar_gen++;
  } else {
    f.waiting = sim::K_BAR;
    sim::wait_for(&s.bar_gen, g);
    f.waiting = sim::K_NONE;
  }
}

inline float __shfl_xor_sync(unsigned mask, float v, int o) {
  if (mask != 0xffffffffu) sim::die("only full-mask shuffles are simulated");
  const uint32_t in[2] = {sim::fbits(v), (uint32_t)o};
  return sim::bitsf(sim::warp_collective(sim::K_SHFL, in, 2, nullptr)[0]);
}
inline int __shfl_xor_sync(unsigned mask, int v, int o) {
  if (mask != 0xffffffffu) sim::die("only full-mask shuffles are simulated");
  const uint32_t in[2] = {(uint32_t)v, (uint32_t)o};
  return (int)sim::warp_collective(sim::K_SHFL, in, 2, nullptr)[0];
}
inline int __reduce_min_sync(unsigned mask, int v) {
  if (mask != 0xffffffffu) sim::die("only full-mask reductions are simulated");
  const uint32_t in[1] = {(uint32_t)v};
  return (int)sim::warp_collective(sim::K_REDMIN, in, 1, nullptr)[0];
}
inline int __reduce_max_sync(unsigned mask, int v) {
  if (mask != 0xffffffffu) sim::die("only full-mask reductions are simulated");
  const uint32_t in[1] = {(uint32_t)v};
  return (int)sim::warp_collective(sim::K_REDMAX, in, 1, nullptr)[0];
}

// the PTX wrappers of flash_attn.cu (which it compiles only for the GPU)
inline void ldsm_x4(uint32_t (&r)[4], const __nv_bfloat16* p) {
  sim::check_smem(p, 16, 16, "ldmatrix row");
  const uint32_t* o = sim::warp_collective(sim::K_LDSM, nullptr, 0, p);
  for (int j = 0; j < 4; j++) r[j] = o[j];
}
inline void ldsm_x4_t(uint32_t (&r)[4], const __nv_bfloat16* p) {
  sim::check_smem(p, 16, 16, "ldmatrix.trans row");
  const uint32_t* o = sim::warp_collective(sim::K_LDSMT, nullptr, 0, p);
  for (int j = 0; j < 4; j++) r[j] = o[j];
}
inline void mma16816(float (&c)[4], const uint32_t (&a)[4], uint32_t b0, uint32_t b1) {
  const uint32_t in[10] = {a[0], a[1], a[2], a[3], b0, b1, sim::fbits(c[0]), sim::fbits(c[1]), sim::fbits(c[2]),
                           sim::fbits(c[3])};
  const uint32_t* o = sim::warp_collective(sim::K_MMA, in, 10, nullptr);
  for (int e = 0; e < 4; e++) c[e] = sim::bitsf(o[e]);
}
inline void cp_async16(void* dst, const void* src, bool valid) {
  sim::check_smem(dst, 16, 16, "cp.async destination");
  const sim::Copy c{dst, src, valid ? 16 : 0};
  if (sim::st().eager) sim::land(c);
  else sim::me().open.push_back(c);
}
inline void cp_async_commit() {
  sim::Fiber& f = sim::me();
  f.groups.push_back(std::move(f.open));
  f.open.clear();
}
template <int N>
inline void cp_async_wait() {
  sim::Fiber& f = sim::me();
  while (f.groups.size() > (size_t)N) {
    for (const sim::Copy& c : f.groups.front()) sim::land(c);
    f.groups.erase(f.groups.begin());
  }
}

// ---------------------------------------------------------------- wgmma (sm_90a)
// wgmma.mma_async m64nNk16 bf16 -> f32 for the 4 warps of a warpgroup, its
// operands' shared-memory descriptors in the no-swizzle canonical layouts
// (the PTX ISA's "matrix descriptor": start address, leading and stride
// byte offsets >> 4 in bits 0-13, 16-29, 32-45; base offset and swizzle
// mode 0). A core matrix is 8 rows of 16 bytes, 128 contiguous bytes:
// - K-major (A, and B without transpose): rows along M (or N), 8 elements
//   of K in a row; the core matrices adjacent in K are LBO bytes apart,
//   those adjacent in M/N SBO bytes.
// - MN-major (B transposed, imm-trans-b = 1): rows along K, 8 elements of
//   N in a row; K-adjacent core matrices LBO apart, N-adjacent SBO.
// The accumulator of a thread (warp w, lane l, g = l / 4, t = l % 4) is
// d[j][0..1] at row 16w + g, columns 8j + 2t, +1 and d[j][2..3] at row +8;
// a register A fragment is mma.sync's A of the warp's 16 rows.
// Asynchrony: an operation issued by every thread of the warpgroup runs at
// issue when copies are eager and only at the wgmma.wait_group that retires
// its group when they are late, reading shared memory then: a kernel that
// reads its accumulators before the wait, or rewrites an operand's shared
// memory before it, computes with the wrong values in one of the two modes.
// Every thread must have issued a wgmma.fence since its warpgroup's last
// wait before it issues a wgmma (stricter than the ISA, which asks for it
// only where the registers were touched in between). The generic-to-async
// proxy fence is a no-op here.
namespace sim {
inline uint32_t smem_offset(const void* p) {
  return (uint32_t)(static_cast<const unsigned char*>(p) - st().smem.data());
}

inline WarpGroup& my_wg(int& t) {
  State& s = st();
  me();
  if (s.wgs.empty()) die("a wgmma instruction in a block whose thread count is not a multiple of 128");
  t = s.cur % 128;
  return s.wgs[s.cur / 128];
}

// one element of an operand in shared memory: `mn` its row of A (M) or
// column of B (N), `k` along K
inline float wg_elem(uint64_t desc, int mn, int k, bool mn_major) {
  const size_t start = (desc & 0x3fff) << 4, lbo = ((desc >> 16) & 0x3fff) << 4, sbo = ((desc >> 32) & 0x3fff) << 4;
  if ((desc >> 49) & 7) die("a wgmma descriptor with a base offset (only 0 is simulated)");
  if ((desc >> 62) & 3) die("a swizzled wgmma descriptor (only the no-swizzle layout is simulated)");
  const size_t core = start + (size_t)(mn / 8) * sbo + (size_t)(k / 8) * lbo;
  const size_t off = core + (mn_major ? (size_t)(k % 8) * 16 + (mn % 8) * 2 : (size_t)(mn % 8) * 16 + (k % 8) * 2);
  State& s = st();
  if (off + 2 > s.smem_bytes) {
    char m[160];
    snprintf(m, sizeof m, "wgmma operand element at shared offset %zu: outside the launch's %zu bytes", off,
             s.smem_bytes);
    die(m);
  }
  uint16_t h;
  memcpy(&h, s.smem.data() + off, 2);
  return __bfloat162float({h});
}

inline void wg_exec(const WgOp& op) {
  static float A[64][16], B[16][256];
  for (int m = 0; m < 64; m++)
    for (int k = 0; k < 16; k++) {
      if (op.a_regs) {
        // thread of row m: warp m / 16, group (m % 16) % 8; register by row half and k half
        const int w = m / 16, g = m % 8, hi_row = (m % 16) / 8, kh = k / 8, t = (k % 8) / 2;
        const uint32_t r = op.a[w * 32 + g * 4 + t][hi_row + 2 * kh];
        A[m][k] = k % 2 ? bf_hi(r) : bf_lo(r);
      } else {
        A[m][k] = wg_elem(op.da, m, k, false);
      }
    }
  for (int k = 0; k < 16; k++)
    for (int n = 0; n < op.n; n++) B[k][n] = wg_elem(op.db, n, k, op.tnsp_b);
  for (int t = 0; t < 128; t++) {
    const int w = t / 32, l = t % 32, g = l / 4, t4 = l % 4;
    for (int i = 0; i < op.n / 2; i++) {
      const int j = i / 4, e = i % 4, row = 16 * w + g + 8 * (e / 2), col = 8 * j + 2 * t4 + e % 2;
      double acc = 0.0;
      for (int k = 0; k < 16; k++) acc += (double)A[row][k] * (double)B[k][col];
      float* d = op.d[t] + i;
      *d = (float)(acc + (op.scale_d ? (double)*d : 0.0));
    }
  }
}

// every thread of the warpgroup arrives (having deposited its operands);
// the last one completes the instruction
inline void wg_collective(WarpGroup& g, int kind) {
  Fiber& f = me();
  if (g.arrived == 0) g.kind = kind;
  else if (g.kind != kind) die("threads of one warpgroup at different wgmma instructions");
  g.arrived++;
  const unsigned gen = g.gen;
  if (g.arrived < 128) {
    f.waiting = kind;
    wait_for(&g.gen, gen);
    f.waiting = K_NONE;
    return;
  }
  State& s = st();
  switch (kind) {
    case K_WGMMA:
      if (s.eager) wg_exec(g.dep);
      else g.open.push_back(g.dep);
      break;
    case K_WG_COMMIT:
      g.groups.push_back(std::move(g.open));
      g.open.clear();
      break;
    case K_WG_WAIT:
      for (int t = 1; t < 128; t++)
        if (g.wait_n[t] != g.wait_n[0]) die("wgmma.wait_group with different counts in one warpgroup");
      while (g.groups.size() > (size_t)g.wait_n[0]) {
        for (const WgOp& op : g.groups.front()) wg_exec(op);
        g.groups.erase(g.groups.begin());
      }
      for (bool& x : g.fenced) x = false;
      break;
  }
  s.collectives++;
  g.arrived = 0;
  g.gen++;
}

inline void wgmma(float* d, int n, uint64_t da, const uint32_t* a, uint64_t db, bool tnsp_b, int scale_d) {
  int t;
  WarpGroup& g = my_wg(t);
  if (!g.fenced[t]) die("wgmma.mma_async without a wgmma.fence since the warpgroup's last wait");
  WgOp& op = g.dep;
  if (g.arrived == 0) {
    op.da = da, op.db = db, op.n = n, op.a_regs = a != nullptr, op.tnsp_b = tnsp_b, op.scale_d = scale_d != 0;
  } else if (op.da != (a ? op.da : da) || op.db != db || op.n != n || op.a_regs != (a != nullptr) ||
             op.tnsp_b != tnsp_b || op.scale_d != (scale_d != 0)) {
    die("wgmma operands (descriptors, shape, scale-d) that differ between the threads of a warpgroup");
  }
  if (a) memcpy(op.a[t], a, 16);
  op.d[t] = d;
  wg_collective(g, K_WGMMA);
}
}  // namespace sim

// the wrappers of flash_wgmma.cuh (which it compiles only for the GPU)
inline uint32_t smem_addr(const void* p) { return sim::smem_offset(p); }
inline void wg_fence() {
  int t;
  sim::my_wg(t).fenced[t] = true;
}
inline void wg_fence_proxy_async() {}
// ex2.approx.ftz.f32: subnormal inputs and results flushed to zero
inline float ex2(float x) {
  const float y = exp2f(std::fpclassify(x) == FP_SUBNORMAL ? 0.0f : x);
  return std::fpclassify(y) == FP_SUBNORMAL ? 0.0f : y;
}
template <int N>
inline void wgmma_ss(float (&d)[N / 8][4], uint64_t da, uint64_t db, int scale_d) {
  sim::wgmma(&d[0][0], N, da, nullptr, db, false, scale_d);
}
template <int N>
inline void wgmma_rs_t(float (&d)[N / 8][4], const uint32_t (&a)[4], uint64_t db, int scale_d) {
  sim::wgmma(&d[0][0], N, 0, a, db, true, scale_d);
}
inline void wg_commit() {
  int t;
  sim::WarpGroup& g = sim::my_wg(t);
  sim::wg_collective(g, sim::K_WG_COMMIT);
}
template <int N>
inline void wg_wait() {
  int t;
  sim::WarpGroup& g = sim::my_wg(t);
  g.wait_n[t] = N;
  sim::wg_collective(g, sim::K_WG_WAIT);
}
