// y = x @ W + b on Intel AMX tiles (Sapphire Rapids and later), near float32 accuracy: x and W
// split into bfloat16 high and low parts, y = hi(x) hi(W) + hi(x) lo(W) + lo(x) hi(W), summed in
// float32 (what is dropped, lo(x) lo(W), is ~2^-16 of each product: results within ~1e-5
// relative of float32's). The decoder's dense products take 2x less time than the AVX-512 float32
// loops (benchmarks/RESULTS.md, session 23).
//
// W's tile blocks are packed by guided_jax/decode/cpu_kernel/__init__.py (`_tile_blocks`): for
// W (inp, out), inp % 32 == 0 and out % 16 == 0 (`tile_shape`), block (kb, nb) is W[32 kb .. 32 kb
// + 32, 16 nb .. 16 nb + 16] as 16 rows of 16 column pairs, high part then low part:
//   blocks[(((kb NB + nb) 2 + part) 16 + kk) 32 + 2 n + e] = part(W[32 kb + 2 kk + e, 16 nb + n])
// (the layout TDPBF16PS reads B in), NB = out / 16.
#pragma once
#include "ffi_common.h"

#if defined(__AMX_TILE__) && defined(__AMX_BF16__) && defined(__AVX512BF16__) && defined(__linux__)
#define GUIDED_JAX_AMX 1
#include <immintrin.h>
#include <sys/syscall.h>
#include <unistd.h>
#endif

namespace guided_jax {

// Whether a product (inp, out) has tile blocks.
inline bool tile_shape(int64_t inp, int64_t out) { return inp % 32 == 0 && out % 16 == 0 && inp <= 4096; }

#ifdef GUIDED_JAX_AMX
// Whether Linux lets this process use the tiles (asked once: arch_prctl ARCH_REQ_XCOMP_PERM for
// XTILEDATA; without it a tile instruction faults). Linux >= 5.16.
inline bool amx_permitted() {
  static const bool permitted = syscall(SYS_arch_prctl, 0x1023, 18) == 0;
  return permitted;
}

// This thread's tiles configured while in scope (8 tiles of 16 rows x 64 bytes), released after:
// a thread holding tile state saves 8 KB more on every context switch.
struct TileScope {
  static inline thread_local bool active = false;
  bool entered = false;
  explicit TileScope(bool wanted) {
    if (!wanted || active || !amx_permitted()) return;
    struct alignas(64) {
      uint8_t palette, start_row, reserved[14];
      uint16_t bytes_per_row[16];
      uint8_t rows[16];
    } config = {};
    config.palette = 1;
    for (int t = 0; t < 8; ++t) config.bytes_per_row[t] = 64, config.rows[t] = 16;
    asm volatile("" : : "r"(&config) : "memory");  // the stores above are read by ldtilecfg
    _tile_loadconfig(&config);
    active = entered = true;
  }
  ~TileScope() {
    if (!entered) return;
    _tile_release();
    active = false;
  }
};

// y (rows, out) = x (rows, inp) @ W + bias from W's tile blocks (see the header), 16 rows and 64
// columns (4 result tiles) at a time. Call within a TileScope.
inline void dense_tiles(const float* x, int64_t rows, int64_t inp, const uint16_t* blocks, const float* bias,
                        int64_t out, float* y) {
  thread_local std::vector<uint16_t> split;  // x's high and low parts, rows rounded up to 16
  const int64_t padded = (rows + 15) / 16 * 16;
  if (static_cast<int64_t>(split.size()) < 2 * padded * inp) split.assign(2 * padded * inp, 0);  // pad rows: finite
  uint16_t *high = split.data(), *low = split.data() + padded * inp;
  for (int64_t i = 0; i < rows * inp; i += 16) {
    const __m512 v = _mm512_loadu_ps(x + i);
    const __m256i h = (__m256i)_mm512_cvtneps_pbh(v);
    const __m512 back = _mm512_castsi512_ps(_mm512_slli_epi32(_mm512_cvtepu16_epi32(h), 16));
    _mm256_storeu_si256((__m256i*)(high + i), h);
    _mm256_storeu_si256((__m256i*)(low + i), (__m256i)_mm512_cvtneps_pbh(_mm512_sub_ps(v, back)));
  }
  alignas(64) float tile_out[16 * 64];
  const int64_t KB = inp / 32, NB = out / 16, stride = inp * 2;
  for (int64_t r0 = 0; r0 < rows; r0 += 16) {
    const int64_t valid = std::min<int64_t>(16, rows - r0);
    for (int64_t n0 = 0; n0 < NB; n0 += 4) {
      const int64_t tiles = std::min<int64_t>(4, NB - n0);
      _tile_zero(0); _tile_zero(1); _tile_zero(2); _tile_zero(3);
      for (int64_t kb = 0; kb < KB; ++kb) {
        _tile_loadd(4, high + r0 * inp + kb * 32, stride);
        _tile_loadd(5, low + r0 * inp + kb * 32, stride);
        const uint16_t* block = blocks + (kb * NB + n0) * 1024;  // 2 parts x 512 per block
#define GUIDED_JAX_TILE(c)                                                      \
  if (c < tiles) {                                                              \
    _tile_loadd(6, block + c * 1024, 64);                                       \
    _tile_loadd(7, block + c * 1024 + 512, 64);                                 \
    _tile_dpbf16ps(c, 4, 6); _tile_dpbf16ps(c, 5, 6); _tile_dpbf16ps(c, 4, 7);  \
  }
        GUIDED_JAX_TILE(0) GUIDED_JAX_TILE(1) GUIDED_JAX_TILE(2) GUIDED_JAX_TILE(3)
#undef GUIDED_JAX_TILE
      }
      _tile_stored(0, tile_out, 256);
      if (tiles > 1) _tile_stored(1, tile_out + 16, 256);
      if (tiles > 2) _tile_stored(2, tile_out + 32, 256);
      if (tiles > 3) _tile_stored(3, tile_out + 48, 256);
      const float* b = bias + n0 * 16;
      for (int64_t r = 0; r < valid; ++r) {
        float* yr = y + (r0 + r) * out + n0 * 16;
        for (int64_t j = 0; j < tiles * 16; ++j) yr[j] = tile_out[r * 64 + j] + b[j];
      }
    }
  }
}

// W (inp, out)'s tile blocks (the header's layout) into blocks (2 inp out): each pair of rows
// 2 kk, 2 kk + 1 of a block, 16 columns at a time, rounded to bfloat16 (to nearest even), the
// remainder rounded again, the two rows' values interleaved.
inline void pack_tile_blocks(const float* w, int64_t inp, int64_t out, uint16_t* blocks) {
  const int64_t NB = out / 16;
  const auto parts = [](const float* x, __m512i& high, __m512i& low) {  // 16 values -> 16-bit parts in 32-bit lanes
    const __m512 v = _mm512_loadu_ps(x);
    high = _mm512_cvtepu16_epi32((__m256i)_mm512_cvtneps_pbh(v));
    low = _mm512_cvtepu16_epi32((__m256i)_mm512_cvtneps_pbh(_mm512_sub_ps(v, _mm512_castsi512_ps(_mm512_slli_epi32(high, 16)))));
  };
  for (int64_t k = 0; k < inp; k += 2)
    for (int64_t nb = 0; nb < NB; ++nb) {
      __m512i high0, low0, high1, low1;
      parts(w + k * out + nb * 16, high0, low0);
      parts(w + (k + 1) * out + nb * 16, high1, low1);
      uint16_t* block = blocks + ((k / 32) * NB + nb) * 1024 + (k % 32) / 2 * 32;
      _mm512_storeu_si512(block, _mm512_or_si512(high0, _mm512_slli_epi32(high1, 16)));
      _mm512_storeu_si512(block + 512, _mm512_or_si512(low0, _mm512_slli_epi32(low1, 16)));
    }
}
#else
inline bool amx_permitted() { return false; }
struct TileScope {
  static constexpr bool active = false;
  explicit TileScope(bool) {}
};
inline void dense_tiles(const float*, int64_t, int64_t, const uint16_t*, const float*, int64_t, float*) {}
#endif

}  // namespace guided_jax
