// The standard normal quantile, as jax.scipy.special.ndtri computes it, for one float32 element,
// branch-free so that loops over it vectorise (ndtri.cc, beam_select.cc). Cephes ndtri as jax
// writes it: the central branch for p in (exp(-2), 1 - exp(-2)), the tails by z = sqrt(-2 log p)
// with one of two rationals in 1/z; the logarithm is Cephes logf written branch-free.
#pragma once

#include "ffi_common.h"

namespace guided_jax {

GUIDED_JAX_INLINE float bits_to_float(int32_t bits) {
  float f;
  std::memcpy(&f, &bits, sizeof(f));
  return f;
}

GUIDED_JAX_INLINE int32_t float_to_bits(float f) {
  int32_t bits;
  std::memcpy(&bits, &f, sizeof(bits));
  return bits;
}

// log(x) for finite x > 0 (Cephes logf, ~1 ulp), branch-free: x = m 2^e with m in [sqrt(1/2), sqrt(2)).
GUIDED_JAX_INLINE float log_positive(float x) {
  const bool tiny = x < 1.17549435e-38f;  // a denormal: scaled into the normal range first
  x = tiny ? x * 16777216.0f : x;
  const int32_t bits = float_to_bits(x);
  int32_t e = ((bits >> 23) & 0xFF) - 126;           // x = f 2^e, f in [0.5, 1)
  float f = bits_to_float((bits & 0x007FFFFF) | 0x3F000000);
  const bool low = f < 0.707106781186547524f;
  e = low ? e - 1 : e;
  f = low ? f + f - 1.0f : f - 1.0f;
  const float fe = static_cast<float>(e) - (tiny ? 24.0f : 0.0f);
  const float z = f * f;
  float y = 7.0376836292e-2f;
  y = y * f - 1.1514610310e-1f;
  y = y * f + 1.1676998740e-1f;
  y = y * f - 1.2420140846e-1f;
  y = y * f + 1.4249322787e-1f;
  y = y * f - 1.6668057665e-1f;
  y = y * f + 2.0000714765e-1f;
  y = y * f - 2.4999993993e-1f;
  y = y * f + 3.3333331174e-1f;
  y = y * f * z;
  y += -2.12194440e-4f * fe;
  y += -0.5f * z;
  return f + y + 0.693359375f * fe;
}

template <int N>
GUIDED_JAX_INLINE float polyval(const float (&c)[N], float x) {  // c[0] x^(N-1) + ... + c[N-1], as jnp.polyval
  float y = 0.0f;
  for (int i = 0; i < N; ++i) y = y * x + c[i];
  return y;
}

constexpr float kP0[5] = {-5.99633501014107895267e1f, 9.80010754185999661536e1f, -5.66762857469070293439e1f,
                          1.39312609387279679503e1f, -1.23916583867381258016e0f};
constexpr float kQ0[9] = {1.0f, 1.95448858338141759834e0f, 4.67627912898881538453e0f, 8.63602421390890590575e1f,
                          -2.25462687854119370527e2f, 2.00260212380060660359e2f, -8.20372256168333339912e1f,
                          1.59056225126211695515e1f, -1.18331621121330003142e0f};
constexpr float kP1[9] = {4.05544892305962419923e0f, 3.15251094599893866154e1f, 5.71628192246421288162e1f,
                          4.40805073893200834700e1f, 1.46849561928858024014e1f, 2.18663306850790267539e0f,
                          -1.40256079171354495875e-1f, -3.50424626827848203418e-2f, -8.57456785154685413611e-4f};
constexpr float kQ1[9] = {1.0f, 1.57799883256466749731e1f, 4.53907635128879210584e1f, 4.13172038254672030440e1f,
                          1.50425385692907503408e1f, 2.50464946208309415979e0f, -1.42182922854787788574e-1f,
                          -3.80806407691578277194e-2f, -9.33259480895457427372e-4f};
constexpr float kP2[9] = {3.23774891776946035970e0f, 6.91522889068984211695e0f, 3.93881025292474443415e0f,
                          1.33303460815807542389e0f, 2.01485389549179081538e-1f, 1.23716634817820021358e-2f,
                          3.01581553508235416007e-4f, 2.65806974686737550832e-6f, 6.23974539184983293730e-9f};
constexpr float kQ2[9] = {1.0f, 6.02427039364742014255e0f, 3.67983563856160859403e0f, 1.37702099489081330271e0f,
                          2.16236993594496635890e-1f, 1.34204006088543189037e-2f, 3.28014464682127739104e-4f,
                          2.89247864745380683936e-6f, 6.79019408009981274425e-9f};

// jax's _ndtri for one element (branch-free: both branches computed, one selected).
GUIDED_JAX_INLINE float ndtri_one(float p) {
  const float upper = 0.864664716763387308f;  // 1 - exp(-2)
  const float mcp = p > upper ? 1.0f - p : p;   // the smaller tail's probability
  const float q = (mcp > 0.0f && mcp <= 1.0f) ? mcp : 0.5f;  // a harmless value where it is unused
  // central branch: x / sqrt(2 pi) = w + w^3 P0(w^2) / Q0(w^2)
  const float w = q - 0.5f, ww = w * w;
  const float big = (w + w * ww * (polyval(kP0, ww) / polyval(kQ0, ww))) * -2.50662827463100050242f;
  // tails: x = z - log(z) / z - (1/z) P(1/z) / Q(1/z), z = sqrt(-2 log q)
  const float z = std::sqrt(-2.0f * log_positive(q)), r = 1.0f / z;
  const float first = z - log_positive(z) / z;
  const float second = z >= 8.0f ? polyval(kP2, r) / polyval(kQ2, r) / z : polyval(kP1, r) / polyval(kQ1, r) / z;
  float x = q > 0.135335283236612692f ? big : first - second;  // exp(-2)
  x = p > upper ? x : -x;
  x = p == 0.0f ? -INFINITY : x;
  x = p == 1.0f ? INFINITY : x;
  return (p >= 0.0f && p <= 1.0f) ? x : NAN;  // NaN p fails both comparisons
}

// x[i] = ndtri_one(p[i]) for i < n (vectorised by the compiler: checked with -fopt-info-vec).
inline void ndtri_all(const float* __restrict p, int64_t n, float* __restrict x) {
  for (int64_t i = 0; i < n; ++i) x[i] = ndtri_one(p[i]);
}

}  // namespace guided_jax
