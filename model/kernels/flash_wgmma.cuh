// Flash attention on Hopper's warpgroup MMA (flash_wgmma.cu): the PTX
// wrappers of wgmma.mma_async (sm_90a) and the shared-memory descriptors of
// the no-swizzle core-matrix layout that load_tile_cm writes.
//
// A warpgroup is the block's 4 warps. wgmma m64nNk16 multiplies a 64 x 16
// A (shared memory, or each warp's 16 rows in registers as mma.sync's A
// fragment) by a 16 x N B read from shared memory once for all 4 warps, and
// adds into each thread's N / 2 f32 accumulators, laid out as N / 8
// mma.sync m16n8 tiles of the warp's 16 rows. It runs asynchronously:
// wg_fence before the first wgmma of a batch (registers written since are
// then seen), wg_commit closes a group, wg_wait<N> waits until at most N
// groups are pending; wg_hold keeps the compiler from moving accumulator
// reads or writes across either.
//
// Descriptors (PTX ISA, "matrix descriptor"): start address, leading byte
// offset (LBO: core matrices adjacent in K) and stride byte offset (SBO:
// adjacent in M or N), each >> 4; no swizzle, base offset 0: the ISA's
// canonical layouts K-major ((8,m),(T,2k)):((1T,SBO),(1,LBO)) and MN-major
// ((T,1,m),(8,k)):((1,T,SBO),(1T,LBO)), T = 8 bf16 elements. A tile of
// load_tile_cm with D columns has its core matrices of 8 rows x 8 columns
// 128 bytes apart along the columns and 16 D bytes apart along the rows:
// - K-major (rows M or N, columns K: Q and K for S = Q K^T): LBO 128, SBO
//   16 D; k-step kk starts 2 core matrices (128 elements) on;
// - MN-major (rows K, columns N: V for O = P V, imm-trans-b = 1): LBO 16 D,
//   SBO 128; k-step kk starts 2 row groups (16 D elements) on.
#pragma once

// (kernels/sim/warpsim.h provides these where the kernels run on the CPU)
#ifndef NF_KERNEL_SIM
template <int N>
__device__ __forceinline__ void wgmma_ss(float (&d)[N / 8][4], uint64_t da, uint64_t db, int scale_d);
template <int N>
__device__ __forceinline__ void wgmma_rs_t(float (&d)[N / 8][4], const uint32_t (&a)[4], uint64_t db, int scale_d);
__device__ __forceinline__ void wg_fence() { asm volatile("wgmma.fence.sync.aligned;\n" ::: "memory"); }
__device__ __forceinline__ void wg_commit() { asm volatile("wgmma.commit_group.sync.aligned;\n" ::: "memory"); }
template <int N>
__device__ __forceinline__ void wg_wait() {
  asm volatile("wgmma.wait_group.sync.aligned %0;\n" ::"n"(N) : "memory");
}
template <int N>
__device__ __forceinline__ void wg_hold(float (&d)[N][4]) {
#pragma unroll
  for (int j = 0; j < N; j++)
#pragma unroll
    for (int e = 0; e < 4; e++) asm volatile("" : "+f"(d[j][e])::"memory");
}

// The operands of the asm below: this thread's accumulators d[j .. j + 3]
// (16 f32, read and written) and its register A fragment.
#define WG_ACC(j) "+f"(d[j][0]), "+f"(d[j][1]), "+f"(d[j][2]), "+f"(d[j][3])
#define WG_ACC4(j) WG_ACC(j), WG_ACC(j + 1), WG_ACC(j + 2), WG_ACC(j + 3)
#define WG_A "r"(a[0]), "r"(a[1]), "r"(a[2]), "r"(a[3])

// S (m64nN, A and B K-major from shared memory) and O (m64nN, A from
// registers, B MN-major): d = A B + (scale_d ? d : 0)
template <>
__device__ __forceinline__ void wgmma_ss<32>(float (&d)[4][4], uint64_t da, uint64_t db, int scale_d) {
  asm volatile(
      "{\n.reg .pred p;\nsetp.ne.b32 p, %18, 0;\n"
      "wgmma.mma_async.sync.aligned.m64n32k16.f32.bf16.bf16 {%0, %1, %2, %3, %4, %5, %6, %7, %8, %9, %10, %11, %12, %13, %14, %15}, %16, %17, p, 1, 1, 0, 0;\n}\n"
      : WG_ACC4(0)
      : "l"(da), "l"(db), "r"(scale_d));
}
template <>
__device__ __forceinline__ void wgmma_ss<64>(float (&d)[8][4], uint64_t da, uint64_t db, int scale_d) {
  asm volatile(
      "{\n.reg .pred p;\nsetp.ne.b32 p, %34, 0;\n"
      "wgmma.mma_async.sync.aligned.m64n64k16.f32.bf16.bf16 {%0, %1, %2, %3, %4, %5, %6, %7, %8, %9, %10, %11, %12, %13, %14, %15, %16, %17, %18, %19, %20, %21, %22, %23, %24, %25, %26, %27, %28, %29, %30, %31}, %32, %33, p, 1, 1, 0, 0;\n}\n"
      : WG_ACC4(0), WG_ACC4(4)
      : "l"(da), "l"(db), "r"(scale_d));
}
template <>
__device__ __forceinline__ void wgmma_rs_t<64>(float (&d)[8][4], const uint32_t (&a)[4], uint64_t db, int scale_d) {
  asm volatile(
      "{\n.reg .pred p;\nsetp.ne.b32 p, %37, 0;\n"
      "wgmma.mma_async.sync.aligned.m64n64k16.f32.bf16.bf16 {%0, %1, %2, %3, %4, %5, %6, %7, %8, %9, %10, %11, %12, %13, %14, %15, %16, %17, %18, %19, %20, %21, %22, %23, %24, %25, %26, %27, %28, %29, %30, %31}, {%32, %33, %34, %35}, %36, p, 1, 1, 1;\n}\n"
      : WG_ACC4(0), WG_ACC4(4)
      : WG_A, "l"(db), "r"(scale_d));
}
template <>
__device__ __forceinline__ void wgmma_rs_t<128>(float (&d)[16][4], const uint32_t (&a)[4], uint64_t db, int scale_d) {
  asm volatile(
      "{\n.reg .pred p;\nsetp.ne.b32 p, %69, 0;\n"
      "wgmma.mma_async.sync.aligned.m64n128k16.f32.bf16.bf16 {%0, %1, %2, %3, %4, %5, %6, %7, %8, %9, %10, %11, %12, %13, %14, %15, %16, %17, %18, %19, %20, %21, %22, %23, %24, %25, %26, %27, %28, %29, %30, %31, %32, %33, %34, %35, %36, %37, %38, %39, %40, %41, %42, %43, %44, %45, %46, %47, %48, %49, %50, %51, %52, %53, %54, %55, %56, %57, %58, %59, %60, %61, %62, %63}, {%64, %65, %66, %67}, %68, p, 1, 1, 1;\n}\n"
      : WG_ACC4(0), WG_ACC4(4), WG_ACC4(8), WG_ACC4(12)
      : WG_A, "l"(db), "r"(scale_d));
}
#else
template <int N>
inline void wg_hold(float (&)[N][4]) {}
#endif  // NF_KERNEL_SIM

__device__ __forceinline__ uint64_t wg_desc(const bf16* p, uint32_t lbo, uint32_t sbo) {
  return (uint64_t)((smem_addr(p) & 0x3ffff) >> 4) | (uint64_t)(lbo >> 4) << 16 | (uint64_t)(sbo >> 4) << 32;
}
// k-step kk (16 columns) of a K-major core-matrix tile of D columns
template <int D>
__device__ __forceinline__ uint64_t desc_k(const bf16* tile, int kk) {
  return wg_desc(tile + kk * 128, 128, 16 * D);
}
// k-step kk (16 rows) of an MN-major core-matrix tile of D columns
template <int D>
__device__ __forceinline__ uint64_t desc_mn(const bf16* tile, int kk) {
  return wg_desc(tile + kk * 16 * D, 16 * D, 128);
}

// P (16 x 16 k-step kk of the warp's rows, the accumulator layout of S) as
// the register A fragment of O += P V
template <int NT>
__device__ __forceinline__ void pack_p(uint32_t (&pa)[NT / 2][4], const float (&p)[NT][4]) {
#pragma unroll
  for (int kk = 0; kk < NT / 2; kk++) {
    pa[kk][0] = pack_bf16(p[2 * kk][0], p[2 * kk][1]);
    pa[kk][1] = pack_bf16(p[2 * kk][2], p[2 * kk][3]);
    pa[kk][2] = pack_bf16(p[2 * kk + 1][0], p[2 * kk + 1][1]);
    pa[kk][3] = pack_bf16(p[2 * kk + 1][2], p[2 * kk + 1][3]);
  }
}
