// What the warp simulator's harnesses share: a seeded generator of test
// inputs.
#pragma once
#include <stdint.h>

namespace harness {

// xorshift64, its top 24 bits as a uniform in [-1, 1)
struct Rng {
  uint64_t s;
  explicit Rng(uint64_t seed) : s(seed * 0x9E3779B97F4A7C15ull + 1) {}
  uint32_t next() {
    s ^= s << 13, s ^= s >> 7, s ^= s << 17;
    return (uint32_t)(s >> 11);
  }
  float uniform() { return (next() & 0xffffff) / 16777216.0f * 2.0f - 1.0f; }
};

}  // namespace harness
