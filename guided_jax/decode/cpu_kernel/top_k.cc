// jax.lax.top_k on CPU as one XLA FFI call (GuidedJaxTopK): the k largest of each row, in
// descending order, ties to the lower index first, floats in IEEE total order (+NaN above +inf,
// +0 above -0, -NaN below -inf): exactly what XLA's top_k returns (tested). XLA CPU's own runs a
// partial sort of every index under a comparator that reads the values (~10 us for beam-25's
// 625 candidates on this CPU); here each value is compared once against the k-th best so far.
//   values (..., N) f32, any leading axes (rows)
// Results: top (..., k) f32, index (..., k) s32.

#include "top_k.h"

namespace {

using namespace guided_jax;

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
