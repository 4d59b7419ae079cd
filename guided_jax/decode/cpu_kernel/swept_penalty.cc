// The obstacle penalty of beam search's candidates (guided_jax/decode/beam.py, `score_predictive`)
// as one XLA FFI call on CPU (GuidedJaxSweptPenalty):
// for each of B beams' R candidates, Spheres.penalty of the swept step last -> cand plus that of
// the step after it, cand -> after, each sum_o active_o w_o max((grow r_o)^2 - d_o^2, 0) with
// d_o the distance from centre o to the segment. XLA CPU ran it as one scalar loop of ~90 us per
// beam-25 step here (3 spheres); this loop runs along the candidates.
//   last (3, B, 1), cand (3, B, R), after (3, B, R) f32: coordinate-major end-effector points (m)
//   center (O, 3), radius (O,), weight (O,), active (O,) f32 (active: 0 or 1)
// Result: penalty (B, R) f32.

#include "swept.h"

namespace {

using namespace guided_jax;

ffi::Error SweptPenaltyImpl(ffi::AnyBuffer last, ffi::AnyBuffer cand, ffi::AnyBuffer after, ffi::AnyBuffer center,
                            ffi::AnyBuffer radius, ffi::AnyBuffer weight, ffi::AnyBuffer active,
                            ffi::Result<ffi::AnyBuffer> penalty, float grow) {
  const auto cdims = cand.dimensions(), odims = radius.dimensions();
  if (cdims.size() < 3 || odims.size() < 1) return ffi::Error::InvalidArgument("swept_penalty: cand (3, B, R) and radius (O,) expected");
  const int64_t B = cdims[cdims.size() - 2], R = cdims[cdims.size() - 1], O = odims[odims.size() - 1];
  Batching batch;
  const auto pdims = penalty->dimensions();
  for (size_t a = 0; a + 2 < pdims.size(); ++a) batch.shape.push_back(pdims[a]), batch.count *= pdims[a];
  const Input inputs[] = {{last, 3, 3 * B},  {cand, 3, 3 * B * R}, {after, 3, 3 * B * R}, {center, 2, 3 * O},
                          {radius, 1, O},     {weight, 1, O},       {active, 1, O}};
  if (!inputs_fit(batch, inputs))
    return ffi::Error::InvalidArgument("swept_penalty: an input's shape does not match the candidates, spheres or batch");
  for (int64_t n = 0; n < batch.count; ++n) {
    int64_t at[7];
    batch_offsets(batch, inputs, n, at);
    const auto in = [&](int i) { return inputs[i].buffer.typed_data<float>() + at[i]; };
    swept_penalty(in(0), in(1), in(2), in(3), in(4), in(5), in(6), B, R, O, grow, penalty->typed_data<float>() + n * B * R);
  }
  return ffi::Error::Success();
}

}  // namespace

XLA_FFI_DEFINE_HANDLER_SYMBOL(GuidedJaxSweptPenalty, SweptPenaltyImpl,
                              ffi::Ffi::Bind()
                                  .Arg<ffi::AnyBuffer>()  // last
                                  .Arg<ffi::AnyBuffer>()  // cand
                                  .Arg<ffi::AnyBuffer>()  // after
                                  .Arg<ffi::AnyBuffer>()  // center
                                  .Arg<ffi::AnyBuffer>()  // radius
                                  .Arg<ffi::AnyBuffer>()  // weight
                                  .Arg<ffi::AnyBuffer>()  // active
                                  .Ret<ffi::AnyBuffer>()  // penalty
                                  .Attr<float>("grow"));
