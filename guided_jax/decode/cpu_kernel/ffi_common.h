// What the CPU kernels' XLA FFI handlers share: vmap's leading axes, input shape checks,
// denormal flushing, and a parallel loop on XLA's intra-op thread pool.
#pragma once

#include <algorithm>
#include <atomic>
#include <chrono>
#include <cmath>
#include <cstdint>
#include <cstdlib>
#include <cstring>
#include <functional>
#include <memory>
#include <thread>
#include <vector>

#include "xla/ffi/api/ffi.h"

#ifdef __SSE__
#include <xmmintrin.h>
#endif
#ifdef __SSE2__
#include <emmintrin.h>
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

// One parallel_for's work: items claimed by counter, `run` called for each.
struct ParallelJob {
  std::atomic<int64_t> next{0}, done{0};
  std::function<void(int64_t)> run;
  int64_t items = 0;
  void work() {
    for (int64_t item; (item = next.fetch_add(1)) < items;) {
      run(item);
      done.fetch_add(1, std::memory_order_release);
    }
  }
};

// Pool threads that helped with a parallel_for linger for the next one, spinning up to this many
// microseconds (GUIDED_JAX_KERNEL_LINGER_US, default 200; 0: never) before they return to the
// pool: a beam search calls the step every ~100 us with ~30 us of XLA ops between calls, and a
// pool thread woken afresh started ~40 us into the calling thread's ~90 us share (measured by
// rdtsc on this 2-core VM, session 24), which then waited for it.
inline int64_t linger_micros() {
  static const int64_t micros = [] {
    const char* value = std::getenv("GUIDED_JAX_KERNEL_LINGER_US");
    return value ? std::max<int64_t>(0, std::atoll(value)) : 200;
  }();
  return micros;
}

struct Lingering {
  std::shared_ptr<ParallelJob> job;  // the latest job (read and written under std::atomic_load/store)
  std::atomic<int64_t> generation{0};
  std::atomic<int64_t> threads{0};  // pool threads lingering now
};

inline Lingering& lingering() {
  static Lingering state;
  return state;
}

// A helper's loop: the job it was scheduled for, then each newer one that appears while it
// lingers (at most `workers` - 1 helpers linger at once), until none appears for linger_micros().
inline void help(std::shared_ptr<ParallelJob> job, int64_t seen, int64_t workers) {
  Lingering& l = lingering();
  for (;;) {
    job->work();
    job.reset();
    int64_t count = l.threads.load();
    do {
      if (count >= workers - 1 || linger_micros() == 0) return;
    } while (!l.threads.compare_exchange_weak(count, count + 1));
    const auto until = std::chrono::steady_clock::now() + std::chrono::microseconds(linger_micros());
    int64_t now = l.generation.load();
    for (int spins = 0; now == seen; now = l.generation.load()) {
#ifdef __SSE2__
      _mm_pause();
#endif
      if (++spins % 64 == 0 && std::chrono::steady_clock::now() > until) break;
    }
    l.threads.fetch_sub(1);
    now = l.generation.load();  // a job published as we stopped: still ours
    if (now == seen) return;
    seen = now;
    job = std::atomic_load(&l.job);
    if (!job) return;
  }
}

// run(item) for every item in [0, items), on up to `workers` threads of `pool`. The calling thread
// takes items too, and waits only for items another thread has taken: a helper that starts late
// (its pool busy) finds none left, touching only the job, which it co-owns. So the call never
// waits on a pool thread that has not started. Helpers linger for the next call (linger_micros()),
// which schedules new ones only for threads not lingering.
template <class Run>
void parallel_for(int64_t items, int64_t workers, ffi::ThreadPool& pool, const Run& run) {
  if (workers <= 1 || items <= 1) {
    for (int64_t item = 0; item < items; ++item) run(item);
    return;
  }
  auto job = std::make_shared<ParallelJob>();
  job->run = run;
  job->items = items;
  Lingering& l = lingering();
  std::atomic_store(&l.job, job);
  const int64_t generation = l.generation.fetch_add(1) + 1;
  const int64_t wanted = std::min(workers, items) - 1;
  for (int64_t t = std::min(wanted, l.threads.load()); t < wanted; ++t)
    pool.Schedule([job, generation, workers] { help(job, generation, workers); });
  job->work();
  while (job->done.load(std::memory_order_acquire) < items) std::this_thread::yield();
  std::atomic_store(&l.job, std::shared_ptr<ParallelJob>());  // lingering helpers must not take it again
  job->run = nullptr;  // its captures are the caller's; late helpers never call it
}

}  // namespace guided_jax
