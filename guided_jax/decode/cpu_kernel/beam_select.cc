// One beam-search step's candidates, scores and selection as one XLA FFI call on CPU
// (GuidedJaxBeamSelect): what guided_jax/decode/beam.py's `score_predictive`, `top_k` and the
// gathers of the chosen candidates compute for an end-effector model, in one pass instead of
// three calls (the normal quantile, the swept-step sphere penalty, the top-k) and ~12 small XLA
// ops between them (benchmarks/RESULTS.md, session 24).
//   samples (S, B, R, d) f32   quantile = 1: the candidates' uniform draws u of every step (sample
//                           j reads row min(max(j - 1, 0), S - 1): no XLA slice of them per step,
//                           ~3 us each in a profile); quantile = 0: the candidates themselves (S = 1,
//                           drawn by XLA: bounded predictives)
//   gmean, gstd (B, d) f32  each beam's guided predictive (std 0: a via point, the mean itself)
//   wide (B, R) pred        candidates drawn with the guided std times `widen`
//   mean, std, log_std (B, d) f32   the model's predictive, whose log-density scores the
//                           candidates (log std from XLA: its log, so that totals equal XLA's bit for bit)
//   last (B, d) f32         each beam's last sample
//   score (B,) f32          each beam's score so far
//   scale, offset (d,) f32  the normalisation: end-effector point (m) = x * scale + offset
//   goal (d,) f32           the last sample, where the step after sample `horizon - 2` leads
//   step () s32             j, the index of the sample drawn
//   center (O, 3), radius (O,), weight (O,), active (O,) f32: the spheres (swept.h)
// Per candidate (b, r): x = gmean + gstd' ndtri(u) (gstd' = gstd, times `widen` where wide), its
// log-density under N(mean, std²) summed over d, and total = score + log-density - penalty, the
// penalty of the step last -> x and of the step after it, x + a (x - last) with
// a = clip(horizon - 2 - j, 0, lookahead) (the goal from j = horizon - 2 on), spheres grown `grow`
// times. Results: the k best totals (k,) f32, their flat indices b R + r (k,) s32 (ties to the
// lower index: lax.top_k's order), their candidates (k, d) f32 and log-densities (k,) f32.
// Leading axes of any input are vmap's batch (broadcast where of size 1).

#include "normal.h"
#include "select.h"

namespace {

using namespace guided_jax;

struct Scratch {
  std::vector<float> q, cand;  // q: the quantiles (N, d); cand: the candidates (d, N)
  SelectionScratch selection;
};

void beam_select(const Selection& c, bool quantile, float widen, const float* samples, const float* gmean,
                 const float* gstd, const bool* wide, const float* mean, const float* std_, const float* log_std,
                 const float* last, const float* score, const float* scale, const float* offset, const float* goal,
                 int64_t j, const float* center, const float* radius, const float* weight, const float* active,
                 float* top, int32_t* index, float* x_out, float* logp_out, Scratch& s) {
  const int64_t d = c.d, B = c.B, R = c.R, N = B * R;
  s.q.resize(d * N), s.cand.resize(d * N);
  float* cand = s.cand.data();  // dimension-major from here on: the loops below run along candidates
  const float* q = samples;
  if (quantile) {
    ndtri_all(samples, d * N, s.q.data());  // one flat loop: it vectorises (a loop over a row of R did not)
    q = s.q.data();
  }
  for (int64_t i = 0; i < d; ++i)
    for (int64_t b = 0; b < B; ++b) {
      const float m = gmean[b * d + i], sd = gstd[b * d + i], wider = sd * widen;
      const float* from = q + b * R * d + i;
      float* x = cand + (i * B + b) * R;
      const bool* w = wide + b * R;
      if (!quantile) {
        for (int64_t r = 0; r < R; ++r) x[r] = from[r * d];
        continue;
      }
      for (int64_t r = 0; r < R; ++r) {
        const float spread = w[r] ? wider : sd;
        x[r] = spread > 0.0f ? m + spread * from[r * d] : m;
      }
    }
  score_and_select(c, cand, mean, std_, log_std, last, score, scale, offset, goal, j, center, radius, weight, active,
                   top, index, x_out, logp_out, s.selection);
}

ffi::Error BeamSelectImpl(ffi::AnyBuffer samples, ffi::AnyBuffer gmean, ffi::AnyBuffer gstd, ffi::AnyBuffer wide,
                          ffi::AnyBuffer mean, ffi::AnyBuffer std_, ffi::AnyBuffer log_std, ffi::AnyBuffer last,
                          ffi::AnyBuffer score, ffi::AnyBuffer scale, ffi::AnyBuffer offset, ffi::AnyBuffer goal,
                          ffi::AnyBuffer step,
                          ffi::AnyBuffer center, ffi::AnyBuffer radius, ffi::AnyBuffer weight, ffi::AnyBuffer active,
                          ffi::Result<ffi::AnyBuffer> top, ffi::Result<ffi::AnyBuffer> index,
                          ffi::Result<ffi::AnyBuffer> x, ffi::Result<ffi::AnyBuffer> logp, int64_t quantile,
                          int64_t horizon, int64_t lookahead, float widen, float grow) {
  const auto sdims = samples.dimensions(), odims = radius.dimensions(), tdims = top->dimensions();
  if (sdims.size() < 4 || odims.size() < 1 || tdims.size() < 1)
    return ffi::Error::InvalidArgument("beam_select: samples (S, B, R, d), radius (O,) and top (k,) expected");
  const size_t rank = sdims.size();
  Selection c{sdims[rank - 1], sdims[rank - 3], sdims[rank - 2], odims[odims.size() - 1], tdims[tdims.size() - 1],
              horizon, lookahead, grow};
  const int64_t d = c.d, B = c.B, R = c.R, O = c.O, S = sdims[rank - 4];
  if (c.k < 1 || c.k > B * R || B * R > 0x7FFFFFFF || S < 1)
    return ffi::Error::InvalidArgument("beam_select: need 1 <= k <= B R < 2^31 and S >= 1");
  if (O > 0 && d != 3) return ffi::Error::InvalidArgument("beam_select: spheres need end-effector points (d = 3)");
  Batching batch;
  for (size_t a = 0; a + 1 < tdims.size(); ++a) batch.shape.push_back(tdims[a]), batch.count *= tdims[a];
  const auto s32 = ffi::DataType::S32, pred = ffi::DataType::PRED;
  const Input inputs[] = {{samples, 4, S * d * B * R}, {gmean, 2, B * d},   {gstd, 2, B * d},  {wide, 2, B * R, pred},
                          {mean, 2, B * d},        {std_, 2, B * d},    {log_std, 2, B * d}, {last, 2, B * d},
                          {score, 1, B},           {scale, 1, d},       {offset, 1, d},    {goal, 1, d},
                          {step, 0, 1, s32},       {center, 2, 3 * O},  {radius, 1, O},    {weight, 1, O},
                          {active, 1, O}};
  if (!inputs_fit(batch, inputs))
    return ffi::Error::InvalidArgument("beam_select: an input's type or shape does not match the beams, spheres or batch");
  thread_local Scratch scratch;
  const FlushDenormals flush;
  for (int64_t n = 0; n < batch.count; ++n) {
    int64_t at[17];
    batch_offsets(batch, inputs, n, at);
    const auto f = [&](int i) { return inputs[i].buffer.typed_data<float>() + at[i]; };
    const int64_t j = step.typed_data<int32_t>()[at[12]];
    const float* samples_of_j = f(0) + std::min(std::max<int64_t>(j - 1, 0), S - 1) * B * R * d;
    beam_select(c, quantile != 0, widen, samples_of_j, f(1), f(2), wide.typed_data<bool>() + at[3], f(4), f(5), f(6), f(7), f(8), f(9), f(10), f(11),
                j, f(13), f(14), f(15), f(16), top->typed_data<float>() + n * c.k,
                index->typed_data<int32_t>() + n * c.k, x->typed_data<float>() + n * c.k * d,
                logp->typed_data<float>() + n * c.k, scratch);
  }
  return ffi::Error::Success();
}

}  // namespace

XLA_FFI_DEFINE_HANDLER_SYMBOL(GuidedJaxBeamSelect, BeamSelectImpl,
                              ffi::Ffi::Bind()
                                  .Arg<ffi::AnyBuffer>()  // samples
                                  .Arg<ffi::AnyBuffer>()  // gmean
                                  .Arg<ffi::AnyBuffer>()  // gstd
                                  .Arg<ffi::AnyBuffer>()  // wide
                                  .Arg<ffi::AnyBuffer>()  // mean
                                  .Arg<ffi::AnyBuffer>()  // std
                                  .Arg<ffi::AnyBuffer>()  // log_std
                                  .Arg<ffi::AnyBuffer>()  // last
                                  .Arg<ffi::AnyBuffer>()  // score
                                  .Arg<ffi::AnyBuffer>()  // scale
                                  .Arg<ffi::AnyBuffer>()  // offset
                                  .Arg<ffi::AnyBuffer>()  // goal
                                  .Arg<ffi::AnyBuffer>()  // step
                                  .Arg<ffi::AnyBuffer>()  // center
                                  .Arg<ffi::AnyBuffer>()  // radius
                                  .Arg<ffi::AnyBuffer>()  // weight
                                  .Arg<ffi::AnyBuffer>()  // active
                                  .Ret<ffi::AnyBuffer>()  // top
                                  .Ret<ffi::AnyBuffer>()  // index
                                  .Ret<ffi::AnyBuffer>()  // x
                                  .Ret<ffi::AnyBuffer>()  // logp
                                  .Attr<int64_t>("quantile")
                                  .Attr<int64_t>("horizon")
                                  .Attr<int64_t>("lookahead")
                                  .Attr<float>("widen")
                                  .Attr<float>("grow"));
