// lax.top_k's selection of one row (top_k.cc, beam_select.cc).
#pragma once

#include "ffi_common.h"

namespace guided_jax {

// A key whose unsigned order is the descending selection order: the float's total-order rank in
// the high word, the complement of its index in the low word (equal floats: the lower index wins).
GUIDED_JAX_INLINE uint64_t order_key(float value, int64_t index) {
  uint32_t bits;
  std::memcpy(&bits, &value, sizeof(bits));
  const uint32_t rank = (bits & 0x80000000u) ? ~bits : (bits | 0x80000000u);
  return (static_cast<uint64_t>(rank) << 32) | (0xFFFFFFFFu - static_cast<uint32_t>(index));
}

// The k (<= n) largest keys of one row, best first, kept as a sorted array: a value that does not
// beat the k-th best costs one comparison.
inline void top_k_row(const float* values, int64_t n, int64_t k, float* top, int32_t* index, uint64_t* best) {
  for (int64_t i = 0; i < k; ++i) best[i] = order_key(values[i], i);
  std::sort(best, best + k, [](uint64_t a, uint64_t b) { return a > b; });
  for (int64_t i = k; i < n; ++i) {
    const uint64_t key = order_key(values[i], i);
    if (key <= best[k - 1]) continue;
    int64_t at = k - 1;
    for (; at > 0 && best[at - 1] < key; --at) best[at] = best[at - 1];
    best[at] = key;
  }
  for (int64_t i = 0; i < k; ++i) {
    const int64_t from = 0xFFFFFFFFu - static_cast<uint32_t>(best[i]);
    index[i] = static_cast<int32_t>(from);
    top[i] = values[from];
  }
}

}  // namespace guided_jax
