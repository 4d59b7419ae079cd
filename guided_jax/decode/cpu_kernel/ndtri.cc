// jax.scipy.special.ndtri (the standard normal quantile) on CPU as one XLA FFI call
// (GuidedJaxNdtri), elementwise over a float32 array of any shape. The same piecewise rational
// approximation (Cephes ndtri, as jax writes it: the central branch for p in (exp(-2), 1 - exp(-2)),
// the tails by z = sqrt(-2 log p) with one of two rationals in 1/z), every branch computed
// and selected per element so that the loop vectorises (16 lanes with AVX-512); the logarithm
// is Cephes logf written branch-free. On this 2-core CPU, for the 1,875 draws of a beam-25 step:
// 30.3 µs against 69.5 for XLA's fusion of the same (both with ~13 µs of dispatch; on large
// arrays the two are alike, bound by the divisions). Results agree with jax's to a few
// float32 ulps (tested), not bit for bit: XLA's log is its own polynomial.
//   p (...) f32 -> x (...) f32; p = 0 -> -inf, p = 1 -> inf, p outside [0, 1] or NaN -> NaN.

#include "normal.h"

namespace {

using namespace guided_jax;

ffi::Error NdtriImpl(ffi::AnyBuffer p, ffi::Result<ffi::AnyBuffer> x) {
  if (p.element_type() != ffi::DataType::F32 || x->element_type() != ffi::DataType::F32)
    return ffi::Error::InvalidArgument("ndtri: float32 p expected");
  const int64_t n = static_cast<int64_t>(p.element_count());
  const float* in = p.typed_data<float>();
  float* out = x->typed_data<float>();
  ndtri_all(in, n, out);
  return ffi::Error::Success();
}

}  // namespace

XLA_FFI_DEFINE_HANDLER_SYMBOL(GuidedJaxNdtri, NdtriImpl,
                              ffi::Ffi::Bind()
                                  .Arg<ffi::AnyBuffer>()  // p
                                  .Ret<ffi::AnyBuffer>());  // x
