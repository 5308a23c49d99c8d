// Counter-based normals: Philox4x32-10 and Box–Muller in f32, the device
// half of model/src/philox.rs (which documents the layout and computes the
// same values on the host). Compiled WITHOUT --use_fast_math (build.rs), so
// logf / sincosf / sqrtf are the accurate ones and the uniforms' fma is the
// host's mul_add.

#include <stdint.h>

__device__ __forceinline__ uint4 philox4x32_10(uint4 c, uint2 k) {
    const unsigned M0 = 0xD2511F53u, M1 = 0xCD9E8D57u, W0 = 0x9E3779B9u, W1 = 0xBB67AE85u;
#pragma unroll
    for (int r = 0; r < 10; ++r) {
        if (r > 0) {
            k.x += W0;
            k.y += W1;
        }
        unsigned hi0 = __umulhi(M0, c.x), lo0 = M0 * c.x;
        unsigned hi1 = __umulhi(M1, c.z), lo1 = M1 * c.z;
        c = make_uint4(hi1 ^ c.y ^ k.x, lo1, hi0 ^ c.w ^ k.y, lo0);
    }
    return c;
}

__device__ __forceinline__ float nf_uniform(unsigned x) {
    const float INV32 = 2.3283064365386963e-10f; // 2^-32
    return __fmaf_rn(__uint2float_rn(x), INV32, INV32 * 0.5f);
}

__device__ __forceinline__ uint4 nf_block(uint2 key, unsigned long long sample, unsigned long long g) {
    return philox4x32_10(make_uint4((unsigned)g, (unsigned)(g >> 32), (unsigned)sample, (unsigned)(sample >> 32)), key);
}

// One Box–Muller pair from two words (philox.rs `block_normals`): the cosine branch, then the sine.
__device__ __forceinline__ void nf_box_muller(unsigned a, unsigned b, float& c, float& s) {
    const float r = sqrtf(-2.0f * logf(nf_uniform(a)));
    float sn, cs;
    sincosf(6.28318548202514648f * nf_uniform(b), &sn, &cs);
    c = r * cs;
    s = r * sn;
}

// out[s·per_sample + j] for s < samples, j < per_sample: a thread per
// Philox block (4 values), grid-stride.
extern "C" __global__ void nf_philox_normal_f32(float* out, unsigned key_lo, unsigned key_hi,
                                                unsigned long long first_sample, unsigned long long samples,
                                                unsigned long long per_sample) {
    const uint2 key = make_uint2(key_lo, key_hi);
    const unsigned long long groups = (per_sample + 3) / 4, total = groups * samples;
    for (unsigned long long i = blockIdx.x * (unsigned long long)blockDim.x + threadIdx.x; i < total;
         i += (unsigned long long)gridDim.x * blockDim.x) {
        const unsigned long long s = i / groups, g = i % groups;
        const uint4 x = nf_block(key, first_sample + s, g);
        float v[4];
        nf_box_muller(x.x, x.y, v[0], v[1]);
        nf_box_muller(x.z, x.w, v[2], v[3]);
        float* o = out + s * per_sample + 4 * g;
        const unsigned long long left = per_sample - 4 * g;
#pragma unroll
        for (int t = 0; t < 4; ++t)
            if ((unsigned long long)t < left) o[t] = v[t];
    }
}

// The raw words: out[(s·groups + g)·4 + t], as Span::bits_host.
extern "C" __global__ void nf_philox_bits(unsigned* out, unsigned key_lo, unsigned key_hi,
                                          unsigned long long first_sample, unsigned long long samples,
                                          unsigned long long per_sample) {
    const uint2 key = make_uint2(key_lo, key_hi);
    const unsigned long long groups = (per_sample + 3) / 4, total = groups * samples;
    for (unsigned long long i = blockIdx.x * (unsigned long long)blockDim.x + threadIdx.x; i < total;
         i += (unsigned long long)gridDim.x * blockDim.x) {
        const uint4 x = nf_block(key, first_sample + i / groups, i % groups);
        out[4 * i] = x.x;
        out[4 * i + 1] = x.y;
        out[4 * i + 2] = x.z;
        out[4 * i + 3] = x.w;
    }
}
