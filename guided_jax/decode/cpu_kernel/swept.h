// The swept-step sphere penalty of beam search's candidates (swept_penalty.cc, beam_select.cc).
#pragma once

#include "ffi_common.h"

namespace guided_jax {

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
inline void swept_row(const float* __restrict x, const float* __restrict y, const float* __restrict z,
               const float* __restrict qx, const float* __restrict qy, const float* __restrict qz, const float* a,
               const float* c, float reach, float w, int64_t R, float* __restrict into, float* __restrict onward) {
  const float ax = a[0], ay = a[1], az = a[2], cx = c[0], cy = c[1], cz = c[2];
  for (int64_t r = 0; r < R; ++r) {
    into[r] += w * std::max(swept_depth(ax, ay, az, x[r], y[r], z[r], cx, cy, cz, reach), 0.0f);
    onward[r] += w * std::max(swept_depth(x[r], y[r], z[r], qx[r], qy[r], qz[r], cx, cy, cz, reach), 0.0f);
  }
}

inline void swept_penalty(const float* last, const float* cand, const float* after, const float* center,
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

}  // namespace guided_jax
