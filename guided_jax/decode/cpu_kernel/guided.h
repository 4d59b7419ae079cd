// One beam's guided predictive of its next sample and the exact truncated-normal quantile of
// its draws (guided_select.cc): what generate.py's _guided and truncated.py's truncated_quantile
// compute, per dimension, in normalised units.
#pragma once

#include "normal.h"

namespace guided_jax {

// Up to V via points: sample indices, positions (V, d, normalised), sigmas (V,, data units), active.
struct ViaPoints {
  const int32_t* time;
  const float* position;
  const float* sigma;
  const bool* active;
  int64_t V;
  bool bridge;  // "bridge" (paper's Brownian bridge) or "gaussian"
};

// The constraints' boxes, normalised, per step: position, velocity, acceleration (d,) each.
struct Boxes {
  const float *position_lower, *position_upper, *velocity_lower, *velocity_upper, *acceleration_lower,
      *acceleration_upper;
};

// One beam's guided predictive (d,) fields; feasible: its bounds' interval was not empty.
struct GuidedPredictive {
  float *mean, *std, *lower, *upper;
  bool feasible;
};

// log Phi(x) in double: jax's log_ndtr's three segments (its asymptotic series of order 3 below -10).
inline double log_ndtr(double x) {
  const double root_half = 0.70710678118654752440;
  if (x > 5.0) return -0.5 * std::erfc(x * root_half);  // log(1 - q) ~ -q for the tiny upper tail
  if (x > -10.0) return std::log(0.5 * std::erfc(-x * root_half));
  const double x2 = x * x;  // the asymptotic series of jax's _log_ndtr_lower, order 3
  const double series = 1.0 - 1.0 / x2 + 3.0 / (x2 * x2) - 15.0 / (x2 * x2 * x2);
  return -0.5 * x2 - std::log(-x) - 0.91893853320467274178 + std::log(series);
}

// x with log Phi(x) = log_p in the deep lower tail: Newton's method in log space from the
// asymptotic start, six steps (truncated.py's _tail_quantile), in double.
inline float tail_quantile(float log_p) {
  const double lp = log_p, half_log_2pi = 0.91893853320467274178;
  const double t = std::sqrt(std::max(-2.0 * lp, 1.0));
  double x = -std::sqrt(std::max(t * t - 2.0 * std::log(t) - 2.0 * half_log_2pi, 1e-6));
  for (int step = 0; step < 6; ++step) {
    const double log_cdf = log_ndtr(x);
    x -= (log_cdf - lp) / std::exp(-0.5 * x * x - half_log_2pi - log_cdf);
  }
  return static_cast<float>(x);
}

// log Phi at an interval's end, exactly 0 or -inf at an absent (infinite) one.
inline float log_ndtr_of_bound(float x) {
  if (!std::isfinite(x)) return x > 0.0f ? 0.0f : -INFINITY;
  return static_cast<float>(log_ndtr(x));
}

// An interval [lower, upper] of N(0, 1) oriented towards the accurate lower tail (truncated.py's
// Truncation): flip, the oriented ends a, b and log Phi of them.
struct Interval {
  bool flip;
  float a, b, log_a, log_b;
  bool open() const { return log_a == -INFINITY && log_b == 0.0f; }
};

inline Interval interval(float lower, float upper) {
  Interval t;
  t.flip = (lower + upper) > 0.0f;
  t.a = t.flip ? -upper : lower;
  t.b = t.flip ? -lower : upper;
  t.log_a = log_ndtr_of_bound(t.a);
  t.log_b = log_ndtr_of_bound(t.b);
  return t;
}

// The N(0, 1) quantile truncated to t at u; all_open: every interval of the draw's array is open
// (then ndtri(u) alone, as truncated.py's lax.cond over the whole array decides).
inline float truncated_quantile(float u, const Interval& t, bool all_open) {
  float x;
  if (all_open) {
    x = ndtri_one(u);
  } else {
    const float log_p = t.log_b + std::log(u + (1.0f - u) * std::exp(t.log_a - t.log_b));
    x = log_p <= -30.0f ? tail_quantile(log_p) : ndtri_one(std::exp(std::max(log_p, -30.0f)));
  }
  x = std::min(std::max(x, t.a), t.b);
  return t.flip ? -x : x;
}

// The next via point's Gaussian on sample j (generate.py's _via_factor): mean and variance of
// dimension i; var is inf where no active via point lies at or after j.
inline void via_factor(const ViaPoints& via, const float* scale, int64_t j, const float* x_t, int64_t d, float* mean,
                       float* var) {
  int64_t index = 0;
  int32_t soonest = INT32_MAX;
  bool upcoming = false;
  for (int64_t v = 0; v < via.V; ++v)
    if (via.active[v] && via.time[v] >= j) {
      upcoming = true;
      if (via.time[v] < soonest) soonest = via.time[v], index = v;
    }
  const float remaining = static_cast<float>(via.time[index] - j);
  for (int64_t i = 0; i < d; ++i) {
    const float target = via.position[index * d + i], sigma = via.sigma[index] / scale[i], sigma2 = sigma * sigma;
    if (via.bridge) {
      mean[i] = x_t[i] + (target - x_t[i]) / (remaining + 1.0f);
      var[i] = sigma2 * remaining / (remaining + 1.0f);
    } else {
      mean[i] = target;
      var[i] = sigma2 * remaining;
    }
    if (!upcoming) var[i] = INFINITY;
  }
}

// One beam's guided predictive of sample j (generate.py's _guided) from the model's mean and std
// (d,), its last two samples, the temperature, the via points, the boxes, the goal (sample
// horizon - 1, kept reachable under the velocity and acceleration bounds) and the tolerance
// (data units) within which a crossed interval still counts as one point.
inline void guided_predictive(int64_t d, const float* mean, const float* std_, const float* x_t, const float* x_prev,
                              int64_t j, float temperature, const ViaPoints& via, const Boxes& box, const float* scale,
                              const float* goal, int64_t horizon, float tolerance, GuidedPredictive& g) {
  float via_mean[16], via_var[16];  // d <= 16 (checked by the handler)
  via_factor(via, scale, j, x_t, d, via_mean, via_var);
  bool motion_bounded = false;
  for (int64_t i = 0; i < d; ++i)
    motion_bounded |= std::isfinite(box.velocity_lower[i]) || std::isfinite(box.velocity_upper[i]) ||
                      std::isfinite(box.acceleration_lower[i]) || std::isfinite(box.acceleration_upper[i]);
  const float r = static_cast<float>(std::max<int64_t>(horizon - 1 - j, 1));
  g.feasible = true;
  for (int64_t i = 0; i < d; ++i) {
    const float sd = std_[i] * temperature, sd2 = sd * sd, vv = via_var[i];
    const bool exact = vv == 0.0f, none = std::isinf(vv);
    const float precision = 1.0f / sd2 + (none ? 0.0f : 1.0f / (exact ? 1.0f : vv));
    const float post = (mean[i] / sd2 + ((none || exact) ? 0.0f : via_mean[i] / vv)) / precision;
    g.mean[i] = exact ? via_mean[i] : none ? mean[i] : post;  // no via point ahead: the predictive itself
    g.std[i] = exact ? 0.0f : none ? sd : 1.0f / std::sqrt(precision);
    float lower = std::max(box.position_lower[i], std::max(x_t[i] + box.velocity_lower[i],
                                                           2.0f * x_t[i] - x_prev[i] + box.acceleration_lower[i]));
    float upper = std::min(box.position_upper[i], std::min(x_t[i] + box.velocity_upper[i],
                                                           2.0f * x_t[i] - x_prev[i] + box.acceleration_upper[i]));
    const float slack = tolerance / scale[i];
    g.feasible &= lower <= upper + slack;
    const float compromise = 0.5f * (lower + upper);
    if (!(lower <= upper)) lower = upper = compromise;
    float reach_lower = -INFINITY, reach_upper = INFINITY;
    if (motion_bounded) {  // generate.py's _goal_reach_lines: the lines of every k <= r
      const float gap = goal[i] - x_t[i];
      float low = -INFINITY, high = INFINITY;
      for (int64_t step = 0; step < horizon; ++step) {
        const float k = static_cast<float>(step);
        if (!(k <= r)) continue;
        const auto root = [&](float a, float v) {
          const float ramp = step == 0 ? 0.0f : a * (0.5f * k * (k + 1.0f));
          const float cruise = k == r ? 0.0f : v * (r - k);
          return (gap - ramp - cruise) / (1.0f + k);
        };
        low = std::max(low, root(box.acceleration_upper[i], box.velocity_upper[i]));
        high = std::min(high, root(box.acceleration_lower[i], box.velocity_lower[i]));
      }
      reach_lower = x_t[i] + low, reach_upper = x_t[i] + high;
    }
    g.feasible &= reach_lower <= upper + slack && reach_upper >= lower - slack;
    g.lower[i] = std::min(std::max(reach_lower, lower), upper);
    g.upper[i] = std::min(std::max(reach_upper, lower), upper);
  }
}

}  // namespace guided_jax
