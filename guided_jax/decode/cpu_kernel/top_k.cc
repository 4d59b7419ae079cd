// jax.lax.top_k on CPU as one XLA FFI call (GuidedJaxTopK): the k largest of each row, in
// descending order, ties to the lower index first, floats in IEEE total order (+NaN above +inf,
// +0 above -0, -NaN below -inf): exactly what XLA's top_k returns (tested). XLA CPU's own runs a
// partial sort of every index under a comparator that reads the values (~10 us for beam-25's
// 625 candidates on this CPU); here each value is compared once against the k-th best so far.
//   values (..., N) f32, any leading axes (rows)
// Results: top (..., k) f32, index (..., k) s32.

#include "ffi_common.h"

namespace {

using namespace guided_jax;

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
void top_k_row(const float* values, int64_t n, int64_t k, float* top, int32_t* index, uint64_t* best) {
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

ffi::Error TopKImpl(ffi::AnyBuffer values, ffi::Result<ffi::AnyBuffer> top, ffi::Result<ffi::AnyBuffer> index,
                    int64_t k) {
  const auto dims = values.dimensions();
  if (dims.size() == 0 || values.element_type() != ffi::DataType::F32)
    return ffi::Error::InvalidArgument("top_k: values (..., N) f32 expected");
  const int64_t n = dims[dims.size() - 1];
  if (k < 1 || k > n || n > 0x7FFFFFFF) return ffi::Error::InvalidArgument("top_k: need 1 <= k <= N < 2^31");
  const int64_t rows = n == 0 ? 0 : static_cast<int64_t>(values.element_count()) / n;
  std::vector<uint64_t> best(k);
  for (int64_t r = 0; r < rows; ++r)
    top_k_row(values.typed_data<float>() + r * n, n, k, top->typed_data<float>() + r * k,
              index->typed_data<int32_t>() + r * k, best.data());
  return ffi::Error::Success();
}

}  // namespace

XLA_FFI_DEFINE_HANDLER_SYMBOL(GuidedJaxTopK, TopKImpl,
                              ffi::Ffi::Bind()
                                  .Arg<ffi::AnyBuffer>()  // values
                                  .Ret<ffi::AnyBuffer>()  // top
                                  .Ret<ffi::AnyBuffer>()  // index
                                  .Attr<int64_t>("k"));
