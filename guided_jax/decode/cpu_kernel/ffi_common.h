// What the CPU kernels' XLA FFI handlers share: vmap's leading axes, input shape checks,
// denormal flushing, and a parallel loop on XLA's intra-op thread pool.
#pragma once

#include <algorithm>
#include <atomic>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <functional>
#include <memory>
#include <thread>
#include <vector>

#include "xla/ffi/api/ffi.h"

#ifdef __SSE__
#include <xmmintrin.h>
#endif

namespace ffi = xla::ffi;

#define GUIDED_JAX_INLINE inline __attribute__((always_inline))

namespace guided_jax {

// Denormals flushed to zero while in scope, as in XLA's own CPU ops (and ~2x faster here).
struct FlushDenormals {
#ifdef __SSE__
  unsigned int saved = _mm_getcsr();
  FlushDenormals() { _mm_setcsr(saved | 0x8040); }
  ~FlushDenormals() { _mm_setcsr(saved); }
#endif
};

// Leading (vmapped) axes: jax.vmap with vmap_method="expand_dims" gives every input as many
// leading axes as the results have, each of the results' size or 1 (broadcast).
struct Batching {
  std::vector<int64_t> shape;  // the results' leading axes
  int64_t count = 1;
  bool fits(const ffi::AnyBuffer::Dimensions& dims, int64_t core_rank) const {
    if (static_cast<int64_t>(dims.size()) != static_cast<int64_t>(shape.size()) + core_rank) return false;
    for (size_t a = 0; a < shape.size(); ++a)
      if (dims[a] != 1 && dims[a] != shape[a]) return false;
    return true;
  }
  // the offset of batch element n (row-major over `shape`) in an input of core size core_size
  int64_t offset(const ffi::AnyBuffer::Dimensions& dims, int64_t core_size, int64_t n) const {
    int64_t at = 0, stride = core_size;
    for (int64_t a = static_cast<int64_t>(shape.size()) - 1; a >= 0; --a) {
      const int64_t index = n % shape[a];
      n /= shape[a];
      if (dims[a] != 1) at += index * stride;
      stride *= dims[a];
    }
    return at;
  }
};

// The number of elements of dims' last `core_rank` axes.
inline int64_t product(const ffi::AnyBuffer::Dimensions& dims, int64_t core_rank) {
  int64_t n = 1;
  for (size_t a = dims.size() - core_rank; a < dims.size(); ++a) n *= dims[a];
  return n;
}

// One input of a handler: its buffer, the rank and element count of its core (unbatched) shape,
// and its element type.
struct Input {
  const ffi::AnyBuffer& buffer;
  int64_t core_rank, core_size;
  ffi::DataType dtype = ffi::DataType::F32;
};

// Whether every input has its element type, the core size expected and leading axes that fit the batch.
template <size_t N>
bool inputs_fit(const Batching& batch, const Input (&inputs)[N]) {
  for (const Input& input : inputs)
    if (input.buffer.element_type() != input.dtype || !batch.fits(input.buffer.dimensions(), input.core_rank) ||
        product(input.buffer.dimensions(), input.core_rank) != input.core_size)
      return false;
  return true;
}

// Where batch element n of each input starts (elements, not bytes).
template <size_t N>
void batch_offsets(const Batching& batch, const Input (&inputs)[N], int64_t n, int64_t (&at)[N]) {
  for (size_t i = 0; i < N; ++i) at[i] = batch.offset(inputs[i].buffer.dimensions(), inputs[i].core_size, n);
}

// run(item) for every item in [0, items), on up to `workers` threads of `pool`. The calling thread
// takes items too, and waits only for items another thread has taken: a helper task that starts
// late (its pool busy) finds none left, touching only the shared counters, which it co-owns. So
// the call never waits on a pool thread that has not started.
template <class Run>
void parallel_for(int64_t items, int64_t workers, ffi::ThreadPool& pool, const Run& run) {
  if (workers <= 1 || items <= 1) {
    for (int64_t item = 0; item < items; ++item) run(item);
    return;
  }
  struct Shared {
    std::atomic<int64_t> next{0}, done{0};
    std::function<void(int64_t)> run;
    int64_t items = 0;
  };
  auto shared = std::make_shared<Shared>();
  shared->run = run;
  shared->items = items;
  const auto work = [](Shared& sh) {
    for (int64_t item; (item = sh.next.fetch_add(1)) < sh.items;) {
      sh.run(item);
      sh.done.fetch_add(1, std::memory_order_release);
    }
  };
  for (int64_t t = 1; t < std::min(workers, items); ++t) pool.Schedule([shared, work] { work(*shared); });
  work(*shared);
  while (shared->done.load(std::memory_order_acquire) < items) std::this_thread::yield();
  shared->run = nullptr;  // its captures are the caller's; late helpers never call it
}

}  // namespace guided_jax
