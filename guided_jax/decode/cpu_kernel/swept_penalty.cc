// The obstacle penalty of beam search's candidates (guided_jax/decode/beam.py, `score_predictive`)
// as one XLA FFI call on CPU (GuidedJaxSweptPenalty):
// for each of B beams' R candidates, Spheres.penalty of the swept step last -> cand plus that of
// the step after it, cand -> after, each sum_o active_o w_o max((grow r_o)^2 - d_o^2, 0) with
// d_o the distance from centre o to the segment. XLA CPU ran it as one scalar loop of ~90 us per
// beam-25 step here (3 spheres); this loop runs along the candidates.
//   last (3, B, 1), cand (3, B, R), after (3, B, R) f32: coordinate-major end-effector points (m)
//   center (O, 3), radius (O,), weight (O,), active (O,) f32 (active: 0 or 1)
// Result: penalty (B, R) f32.

#include "ffi_common.h"

namespace {

using namespace guided_jax;

GUIDED_JAX_INLINE float swept_depth(float ax, float ay, float az, float bx, float by, float bz, float cx, float cy,
                                    float cz, float reach) {
  const float abx = bx - ax, aby = by - ay, abz = bz - az;
  const float acx = cx - ax, acy = cy - ay, acz = cz - az;
  const float along = acx * abx + acy * aby + acz * abz, length = abx * abx + aby * aby + abz * abz;
  const float t = std::min(std::max(along / std::max(length, 1e-12f), 0.0f), 1.0f);
  const float dx = ax + t * abx - cx, dy = ay + t * aby - cy, dz = az + t * abz - cz;
  return reach - (dx * dx + dy * dy + dz * dz);
}

// One beam's R candidates against one sphere (restrict: so that the compiler vectorises along r).
void swept_row(const float* __restrict x, const float* __restrict y, const float* __restrict z,
               const float* __restrict qx, const float* __restrict qy, const float* __restrict qz, const float* a,
               const float* c, float reach, float w, int64_t R, float* __restrict into, float* __restrict onward) {
  const float ax = a[0], ay = a[1], az = a[2], cx = c[0], cy = c[1], cz = c[2];
  for (int64_t r = 0; r < R; ++r) {
    into[r] += w * std::max(swept_depth(ax, ay, az, x[r], y[r], z[r], cx, cy, cz, reach), 0.0f);
    onward[r] += w * std::max(swept_depth(x[r], y[r], z[r], qx[r], qy[r], qz[r], cx, cy, cz, reach), 0.0f);
  }
}

void swept_penalty(const float* last, const float* cand, const float* after, const float* center,
                   const float* radius, const float* weight, const float* active, int64_t B, int64_t R, int64_t O,
                   float grow, float* out) {
  const int64_t N = B * R;
  thread_local std::vector<float> onward_sum;  // the two penalties summed over spheres apart, as beam.py does
  onward_sum.assign(N, 0.0f);
  for (int64_t i = 0; i < N; ++i) out[i] = 0.0f;
  for (int64_t o = 0; o < O; ++o) {
    if (active[o] == 0.0f) continue;
    const float reach = (radius[o] * grow) * (radius[o] * grow);
    for (int64_t b = 0; b < B; ++b) {
      const float a[3] = {last[b], last[B + b], last[2 * B + b]};
      const float* p = cand + b * R;
      const float* q = after + b * R;
      swept_row(p, p + N, p + 2 * N, q, q + N, q + 2 * N, a, center + 3 * o, reach, weight[o], R, out + b * R,
                onward_sum.data() + b * R);
    }
  }
  for (int64_t i = 0; i < N; ++i) out[i] += onward_sum[i];
}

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
