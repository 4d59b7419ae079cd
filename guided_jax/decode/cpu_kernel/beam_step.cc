// One KV-cached decoder step of every beam of a beam search, as one XLA FFI call on CPU.
//
// The same function as guided_jax/decode/cache.py's `_advance` in the ancestry layout (tested
// against it): the parents' ancestor rows and last tokens, the token features and embedding,
// every layer (causal self-attention onto the cache read through the ancestor table, the
// cross-attention onto z, the MLP; post- or pre-norm), the Gaussian head. XLA CPU runs that step
// as ~170 small ops of ~1 us each (benchmarks/RESULTS.md, session 10); here it is one call.
//
// Shapes (one problem; leading axes of any input are vmap's batch, broadcast where of size 1):
//   weights (W,) f32      every decoder weight, packed by guided_jax/decode/cpu_kernel.py
//   token, previous (B, d) f32   the beams' new tokens; the last tokens before them (by parent)
//   parent (B,) s32       beam b continues from beam parent[b]
//   ancestors (B, S) s32  beam b's position s is cache row ancestors[b, s] (before the parent gather)
//   goal (d,) f32
//   step (2,) s32         position p written by this step (the cache holds 0 .. p-1; -1: no step,
//                         the cache kept, the ancestors copied, mean 0 and std 1), time index
//   context_out (L, D) f32         one latent: each layer's cross-attention output
//   context_keys (L, H, dh, K) f32    several latents: the keys onto z (latent index last)
//   context_values (L, H, K, dh) f32  and their values (latent index first: cache._kernel_layout)
//   cache (S, L, 2, B, D) f32      keys (0) and values (1) of positions 0 .. p-1, heads in D
// Results:
//   mean, std (B, d) f32  the predictive of the next sample
//   ancestors_out (B, S) s32       the ancestor table after this step (row b at position p)
//   cache_out (S, L, 2, B, D) f32  the cache with this step's keys and values at position p: the
//                                  cache's own buffer (aliased by the caller), so that only
//                                  position p is written (an XLA update of it cost ~8 us per step)

#include "amx_dense.h"
#include "ffi_common.h"

#if defined(__AVX2__) && defined(__FMA__)
#include <immintrin.h>
#define GUIDED_JAX_AVX2 1
#endif

namespace {

using namespace guided_jax;

struct Dims {
  int64_t beams, capacity, data_dim, features, dim, heads, head_dim, layers, hidden, latents, max_horizon;
  bool velocity, goal_offset, pre_norm;
  float eps, std_floor;
};

// The decoder's dims from the attributes beam_step and pack_tiles share.
Dims decoder_dims(int64_t data_dim, int64_t dim, int64_t heads, int64_t layers, int64_t hidden, int64_t max_horizon,
                  int64_t velocity, int64_t goal_offset, int64_t pre_norm) {
  Dims m{};
  m.data_dim = data_dim, m.dim = dim, m.heads = heads, m.head_dim = dim / heads, m.layers = layers, m.hidden = hidden;
  m.max_horizon = max_horizon, m.velocity = velocity != 0, m.goal_offset = goal_offset != 0, m.pre_norm = pre_norm != 0;
  m.features = m.data_dim * (1 + m.velocity + m.goal_offset);
  return m;
}

// exp on [-87, 88] by 2^n * P(r), the Cephes single-precision polynomial: branch-free, so the
// compiler vectorises the loops that call it (relative error ~1e-7).
GUIDED_JAX_INLINE float fast_exp(float x) {
  x = std::min(std::max(x, -87.0f), 88.0f);
  const float n = std::floor(x * 1.44269504088896341f + 0.5f);
  const float r = x - n * 0.693359375f + n * 2.12194440e-4f;
  const float r2 = r * r;
  float y = 1.9875691500e-4f;
  y = y * r + 1.3981999507e-3f;
  y = y * r + 8.3334519073e-3f;
  y = y * r + 4.1665795894e-2f;
  y = y * r + 1.6666665459e-1f;
  y = y * r + 5.0000001201e-1f;
  y = y * r2 + r + 1.0f;
  const int32_t bits = (static_cast<int32_t>(n) + 127) << 23;
  float scale;
  std::memcpy(&scale, &bits, sizeof(scale));
  return y * scale;
}

// jax.nn.gelu (approximate=True): 0.5 x (1 + tanh(c (x + 0.044715 x^3))) = x / (1 + exp(-2c (...))).
GUIDED_JAX_INLINE float gelu(float x) {
  const float inner = 0.7978845608028654f * (x + 0.044715f * x * x * x);
  return x / (1.0f + fast_exp(-2.0f * inner));
}

// Rows [r, r + R) of y = x @ w + bias, columns [j, j + 16 C): R x C accumulators of 16 lanes that
// share each load of w (fixed sizes, so that the compiler keeps them in vector registers). Each
// product is an explicit fma: with `a += x * w` a row's result depended by an ulp on the tile
// size it fell in (measured), i.e. on how the beams were split over threads.
template <int R, int C>
inline void dense_tile(const float* __restrict x, int64_t r, int64_t inp, const float* __restrict w,
                       const float* __restrict bias, int64_t out, int64_t j, float* __restrict y) {
  float acc[R][C * 16];
  for (int i = 0; i < R; ++i)
    for (int t = 0; t < C * 16; ++t) acc[i][t] = bias[j + t];
  for (int64_t k = 0; k < inp; ++k) {
    const float* wk = w + k * out + j;
    for (int i = 0; i < R; ++i) {
      const float xi = x[(r + i) * inp + k];
      for (int t = 0; t < C * 16; ++t) acc[i][t] = std::fma(xi, wk[t], acc[i][t]);
    }
  }
  for (int i = 0; i < R; ++i)
    for (int t = 0; t < C * 16; ++t) y[(r + i) * out + j + t] = acc[i][t];
}

template <int R>
inline void dense_rows(const float* x, int64_t r, int64_t inp, const float* w, const float* bias, int64_t out,
                       float* y) {
  int64_t j = 0;
#if defined(__AVX512F__)
  for (; j + 64 <= out; j += 64) dense_tile<R, 4>(x, r, inp, w, bias, out, j, y);  // 4 R of the 32 registers
#endif
  for (; j + 32 <= out; j += 32) dense_tile<R, 2>(x, r, inp, w, bias, out, j, y);
  for (; j + 16 <= out; j += 16) dense_tile<R, 1>(x, r, inp, w, bias, out, j, y);
  for (; j < out; ++j)  // a last few columns (the head's 2 d outputs)
    for (int i = 0; i < R; ++i) {
      float acc = bias[j];
      for (int64_t k = 0; k < inp; ++k) acc = std::fma(x[(r + i) * inp + k], w[k * out + j], acc);
      y[(r + i) * out + j] = acc;
    }
}

// y (rows, out) = x (rows, inp) @ w (inp, out) + bias: on AMX tiles from w's tile blocks where
// they are packed and this thread holds its tiles (amx_dense.h); otherwise by blocks of at most
// 6 rows (5 without AVX-512's 32 registers) of as even sizes as can be: 13 rows 5 + 4 + 4, 12
// rows 6 + 6, where 5 + 5 + 2 + 1 and 5 + 5 + 2 read the weights as often for less work (the
// halves of 25 beams on two threads: 100 -> 91 and 86 -> 78 us per step at width 64, session 21).
void dense(const float* x, int64_t rows, int64_t inp, const float* w, const float* bias, int64_t out, float* y,
           const uint16_t* tiles = nullptr) {
  if (tiles != nullptr && TileScope::active) return dense_tiles(x, rows, inp, tiles, bias, out, y);
#if defined(__AVX512F__)
  constexpr int64_t kMaxRows = 6;
#else
  constexpr int64_t kMaxRows = 5;
#endif
  const int64_t blocks = (rows + kMaxRows - 1) / kMaxRows;
  for (int64_t b = 0, r = 0; b < blocks; ++b) {
    const int64_t size = rows / blocks + (b < rows % blocks);
    switch (size) {
      case 6: dense_rows<6>(x, r, inp, w, bias, out, y); break;
      case 5: dense_rows<5>(x, r, inp, w, bias, out, y); break;
      case 4: dense_rows<4>(x, r, inp, w, bias, out, y); break;
      case 3: dense_rows<3>(x, r, inp, w, bias, out, y); break;
      case 2: dense_rows<2>(x, r, inp, w, bias, out, y); break;
      default: dense_rows<1>(x, r, inp, w, bias, out, y); break;
    }
    r += size;
  }
}

// Sum of x[0 .. n) by 8 partial sums (a reduction the compiler vectorises; a plain running sum it
// may not reorder).
GUIDED_JAX_INLINE float sum8(const float* x, int64_t n) {
  float part[8] = {0, 0, 0, 0, 0, 0, 0, 0};
  int64_t i = 0;
  for (; i + 8 <= n; i += 8)
    for (int j = 0; j < 8; ++j) part[j] += x[i + j];
  float total = 0.0f;
  for (; i < n; ++i) total += x[i];
  return total + ((part[0] + part[4]) + (part[1] + part[5])) + ((part[2] + part[6]) + (part[3] + part[7]));
}

// LayerNorm over the last axis of x (rows, dim), into y (may be x); dim <= 1024. The rows' inverse
// standard deviations are computed together, 64 rows at a time: one row's sqrt and divide
// after another was a serial chain (a third of the norm's time, measured).
void layer_norm(const float* x, int64_t rows, int64_t dim, const float* scale, const float* offset, float eps,
                float* y) {
  constexpr int64_t kChunk = 64;
  float centred[1024], squares[1024], means[kChunk], inv[kChunk];
  for (int64_t r0 = 0; r0 < rows; r0 += kChunk) {
    const int64_t count = std::min(kChunk, rows - r0);
    for (int64_t r = 0; r < count; ++r) {
      const float* xr = x + (r0 + r) * dim;
      const float mean = sum8(xr, dim) / static_cast<float>(dim);
      for (int64_t i = 0; i < dim; ++i) centred[i] = xr[i] - mean;
      for (int64_t i = 0; i < dim; ++i) squares[i] = centred[i] * centred[i];
      means[r] = mean, inv[r] = sum8(squares, dim) / static_cast<float>(dim) + eps;
    }
    for (int64_t r = 0; r < count; ++r) inv[r] = 1.0f / std::sqrt(inv[r]);
    for (int64_t r = 0; r < count; ++r) {
      const float* xr = x + (r0 + r) * dim;
      float* yr = y + (r0 + r) * dim;
      for (int64_t i = 0; i < dim; ++i) yr[i] = (xr[i] - means[r]) * inv[r] * scale[i] + offset[i];
    }
  }
}

// Consecutive slices of the packed weight vector, in the order cpu_kernel.pack_decoder writes them.
struct Reader {
  const float* at;
  const float* take(int64_t n) {
    const float* out = at;
    at += n;
    return out;
  }
};

// The products' tile blocks after the float32 weights, where pack_decoder appended them (AMX):
// each product of a tile shape, in the order read, 2 inp out bfloat16 (inp out floats).
struct TileReader {
  const uint16_t* at;
  const uint16_t* take(int64_t inp, int64_t out) {  // nullptr for a product without blocks
    if (!tile_shape(inp, out)) return nullptr;
    const uint16_t* blocks = at;
    at += 2 * inp * out;
    return blocks;
  }
};

struct Block {  // one residual block's norm and its two products (attention: query and out), their tile blocks
  const float *norm_scale, *norm_offset, *w_in, *b_in, *w_kv, *b_kv, *w_out, *b_out;
  const uint16_t *t_in = nullptr, *t_kv = nullptr, *t_out = nullptr;
};

struct Layer {
  Block self_attention, cross_attention, mlp;
};

struct Weights {
  const float *embed_w, *embed_b, *positions;
  std::vector<Layer> layers;
  const float *final_scale, *final_offset;
  const float *head_w1, *head_b1, *head_w2, *head_b2;
  const uint16_t *embed_t = nullptr, *head_t1 = nullptr, *head_t2 = nullptr;
  int64_t size;  // floats read: the float32 weights, then any tile blocks
  bool tiles = false;
};

// f(weight, inp, out, its tile blocks' pointer) for every product, in the order of their tile blocks.
template <class F>
void for_each_product(const Dims& m, Weights& w, const F& f) {
  const int64_t D = m.dim;
  f(w.embed_w, m.features, D, w.embed_t);
  for (Layer& layer : w.layers) {
    Block &sa = layer.self_attention, &ca = layer.cross_attention, &mlp = layer.mlp;
    f(sa.w_in, D, D, sa.t_in), f(sa.w_kv, D, 2 * D, sa.t_kv), f(sa.w_out, D, D, sa.t_out);
    f(ca.w_in, D, D, ca.t_in), f(ca.w_out, D, D, ca.t_out);
    f(mlp.w_in, D, m.hidden, mlp.t_in), f(mlp.w_out, m.hidden, D, mlp.t_out);
  }
  f(w.head_w1, D, D, w.head_t1), f(w.head_w2, D, 2 * m.data_dim, w.head_t2);
}

// The weights in `packed` (size floats): the float32 ones, then, where size says so, the tile
// blocks (from the float32 part's size rounded up to 16 floats, 64-byte aligned). w.size is
// what was read, for the caller to check against `size`.
Weights read_weights(const Dims& m, const float* packed, int64_t size) {
  Reader r{packed};
  Weights w;
  const int64_t D = m.dim;
  w.embed_w = r.take(m.features * D);
  w.embed_b = r.take(D);
  w.positions = r.take(m.max_horizon * D);
  for (int64_t l = 0; l < m.layers; ++l) {
    Layer layer;
    Block& sa = layer.self_attention;
    sa.norm_scale = r.take(D), sa.norm_offset = r.take(D);
    sa.w_in = r.take(D * D), sa.b_in = r.take(D);
    sa.w_kv = r.take(D * 2 * D), sa.b_kv = r.take(2 * D);
    sa.w_out = r.take(D * D), sa.b_out = r.take(D);
    Block& ca = layer.cross_attention;
    ca.norm_scale = r.take(D), ca.norm_offset = r.take(D);
    ca.w_in = r.take(D * D), ca.b_in = r.take(D);
    ca.w_kv = ca.b_kv = nullptr;  // the keys/values onto z come precomputed
    ca.w_out = r.take(D * D), ca.b_out = r.take(D);
    Block& mlp = layer.mlp;
    mlp.norm_scale = r.take(D), mlp.norm_offset = r.take(D);
    mlp.w_in = r.take(D * m.hidden), mlp.b_in = r.take(m.hidden);
    mlp.w_kv = mlp.b_kv = nullptr;
    mlp.w_out = r.take(m.hidden * D), mlp.b_out = r.take(D);
    w.layers.push_back(layer);
  }
  w.final_scale = w.final_offset = nullptr;
  if (m.pre_norm) w.final_scale = r.take(D), w.final_offset = r.take(D);
  w.head_w1 = r.take(D * D), w.head_b1 = r.take(D);
  w.head_w2 = r.take(D * 2 * m.data_dim), w.head_b2 = r.take(2 * m.data_dim);
  w.size = r.at - packed;
  if (size == w.size) return w;
  const int64_t start = (w.size + 15) / 16 * 16;
  TileReader t{reinterpret_cast<const uint16_t*>(packed + start)};
  for_each_product(m, w, [&](const float*, int64_t inp, int64_t out, const uint16_t*& tiles) { tiles = t.take(inp, out); });
  w.size = start + (reinterpret_cast<const float*>(t.at) - (packed + start));
  w.tiles = true;
  return w;
}

struct Scratch {
  std::vector<float> features, velocity, h, x, q, kv, mixed, out, hidden, head, scores;
  std::vector<const float*> row_pointers;
  void reserve(const Dims& m) {
    const int64_t B = m.beams, D = m.dim;
    features.resize(B * m.features), velocity.resize(B * m.data_dim), h.resize(B * D), x.resize(B * D), q.resize(B * D), kv.resize(B * 2 * D);
    mixed.resize(B * D), out.resize(B * D), hidden.resize(B * std::max(m.hidden, D)), head.resize(B * 2 * m.data_dim);
    scores.resize(B * (std::max(m.capacity, m.latents) + 8) * m.heads);
    row_pointers.resize(2 * m.capacity);
  }
};

// h <- LayerNorm(h + out) (post-norm) or h + out (pre-norm).
void residual(const Dims& m, const Block& block, float* h, const float* out, int64_t rows) {
  const int64_t n = rows * m.dim;
  for (int64_t i = 0; i < n; ++i) h[i] += out[i];
  if (!m.pre_norm) layer_norm(h, rows, m.dim, block.norm_scale, block.norm_offset, m.eps, h);
}

// The block's input: LayerNorm(h) (pre-norm) or h itself.
const float* block_input(const Dims& m, const Block& block, const float* h, float* x, int64_t rows) {
  if (!m.pre_norm) return h;
  layer_norm(h, rows, m.dim, block.norm_scale, block.norm_offset, m.eps, x);
  return x;
}

// The largest of x[0 .. n) (n >= 1), by 8 partial maxima (a reduction the compiler vectorises).
GUIDED_JAX_INLINE float max8(const float* x, int64_t n) {
  float part[8];
  for (int j = 0; j < 8; ++j) part[j] = x[0];
  int64_t i = 0;
  for (; i + 8 <= n; i += 8)
    for (int j = 0; j < 8; ++j) part[j] = std::max(part[j], x[i + j]);
  float top = x[0];
  for (; i < n; ++i) top = std::max(top, x[i]);
  for (int j = 0; j < 8; ++j) top = std::max(top, part[j]);
  return top;
}

// Softmax of each head's scores sc[h * n .. h * n + n) in place, unnormalised: exp(s - max); their
// sums in totals (H). The exps in their own loop, summed by sum8: all of it vectorises.
void softmax_rows(float* sc, int64_t n, int64_t H, float* totals) {
  for (int64_t hd = 0; hd < H; ++hd) {
    float* row = sc + hd * n;
    const float top = max8(row, n);
    for (int64_t t = 0; t < n; ++t) row[t] = fast_exp(row[t] - top);
    totals[hd] = sum8(row, n);
  }
}

// Row r's scores onto the K latents of head h, 16 latents at a time in W-lane accumulators (the
// dense_tile pattern: the compiler keeps them in vector registers): row[k] = sum_i q[i] key[i, k].
template <int W>
GUIDED_JAX_INLINE void latent_scores_tile(const float* q, const float* keys, int64_t dh, int64_t K, int64_t k0,
                                          float scale, float* row) {
  float acc[W];
  for (int t = 0; t < W; ++t) acc[t] = 0.0f;
  for (int64_t i = 0; i < dh; ++i) {
    const float qi = q[i] * scale;
    const float* key = keys + i * K + k0;
    for (int t = 0; t < W; ++t) acc[t] = std::fma(qi, key[t], acc[t]);
  }
  for (int t = 0; t < W; ++t) row[k0 + t] = acc[t];
}

// out (DH) = inv * sum_k p[k] values_t[k, :] (values_t (K, DH)), by two accumulators (even and
// odd k) of DH lanes: a chain of K fmas per lane was latency-bound.
template <int DH>
GUIDED_JAX_INLINE void mix_latents(const float* p, const float* values_t, int64_t K, float inv, float* out) {
  float even[DH], odd[DH];
  for (int i = 0; i < DH; ++i) even[i] = odd[i] = 0.0f;
  int64_t k = 0;
  for (; k + 2 <= K; k += 2) {
    for (int i = 0; i < DH; ++i) even[i] = std::fma(p[k], values_t[k * DH + i], even[i]);
    for (int i = 0; i < DH; ++i) odd[i] = std::fma(p[k + 1], values_t[(k + 1) * DH + i], odd[i]);
  }
  for (; k < K; ++k)
    for (int i = 0; i < DH; ++i) even[i] = std::fma(p[k], values_t[k * DH + i], even[i]);
  for (int i = 0; i < DH; ++i) out[i] = (even[i] + odd[i]) * inv;
}

void mix_latents_any(const float* p, const float* values_t, int64_t K, int64_t dh, float inv, float* out) {
  for (int64_t i = 0; i < dh; ++i) out[i] = 0.0f;
  for (int64_t k = 0; k < K; ++k)
    for (int64_t i = 0; i < dh; ++i) out[i] = std::fma(p[k], values_t[k * dh + i], out[i]);
  for (int64_t i = 0; i < dh; ++i) out[i] *= inv;
}

// The cross-attention of n queries q (n, H dh) onto K precomputed keys (H, dh, K) (latent index
// last: the scores run along K in vector lanes) and values (H, K, dh) (latent index first), into
// mixed (n, H dh); sc: H K scratch.
void attend_latents(const float* q, int64_t n, const float* keys, const float* values_t, int64_t H, int64_t dh,
                    int64_t K, float scale, float* sc, float* mixed) {
  float totals[256];  // H <= 256 (checked)
  const int64_t D = H * dh;
  for (int64_t r = 0; r < n; ++r) {
    const float* qr = q + r * D;
    for (int64_t hd = 0; hd < H; ++hd) {
      float* row = sc + hd * K;
      int64_t k0 = 0;
      for (; k0 + 16 <= K; k0 += 16) latent_scores_tile<16>(qr + hd * dh, keys + hd * dh * K, dh, K, k0, scale, row);
      for (; k0 < K; ++k0) latent_scores_tile<1>(qr + hd * dh, keys + hd * dh * K, dh, K, k0, scale, row);
    }
    softmax_rows(sc, K, H, totals);
    for (int64_t hd = 0; hd < H; ++hd) {
      const float *p = sc + hd * K, *vt = values_t + hd * K * dh;
      float* out = mixed + r * D + hd * dh;
      const float inv = 1.0f / totals[hd];
      if (dh == 8) mix_latents<8>(p, vt, K, inv, out);
      else if (dh == 16) mix_latents<16>(p, vt, K, inv, out);
      else if (dh == 32) mix_latents<32>(p, vt, K, inv, out);
      else mix_latents_any(p, vt, K, dh, inv, out);
    }
  }
}

// Where one layer's causal self-attention reads. own (B, 2 D): this step's keys and values
// (position p); cache: the layer's (B, D) key block of position 0, positions `stride` floats
// apart, the value block B * D after each key block; rows[b * S + t]: the cache row of beam b's
// position t (its ancestor there). Beam by beam, each reads its own history's rows, scattered
// over the beams' rows (measured: 2x faster than all beams per position). It attends for the
// `count` beams first .. first + count - 1; b below counts from `first` (own and q are theirs).
struct Attention {
  int64_t B, H, dh, S, p, stride;
  const float* cache;
  const int32_t* rows;
  int64_t first, count;
  const float** row_pointers;  // scratch of 2 S: one beam's key and value rows, looked up once
  const float* key(int64_t b, int64_t t, const float* own) const {
    return t == p ? own + b * 2 * H * dh : cache + t * stride + rows[(first + b) * S + t] * H * dh;
  }
  const float* value(int64_t b, int64_t t, const float* own) const {
    return t == p ? own + b * 2 * H * dh + H * dh
                  : cache + t * stride + B * H * dh + rows[(first + b) * S + t] * H * dh;
  }
  // key(b, t) and value(b, t) for t = 0 .. p into row_pointers[t] and row_pointers[p + 1 + t],
  // the fields read into locals first: through the stores, which could alias the struct, the
  // compiler loaded them again for every position (with the softmax's exp over whole blocks:
  // 77.0-77.9 -> 66.4-69.9 us per harness step at width 32, session 20)
  template <int64_t D>  // = H dh, known where it is called
  void beam_rows(int64_t b, const float* own) const {
    const int64_t value_offset = B * D, last = p, step = stride;
    const float* base = cache;
    const int32_t* row = rows + (first + b) * S;
    const float** keys = row_pointers;
    const float** values = row_pointers + last + 1;
    for (int64_t t = 0; t < last; ++t) {
      const float* k = base + t * step + row[t] * D;
      keys[t] = k, values[t] = k + value_offset;
    }
    keys[last] = own + b * 2 * D, values[last] = own + b * 2 * D + D;
  }
};

#ifdef GUIDED_JAX_AVX2
// The sums of eight vectors' lanes: r[j] = sum(a[j]).
GUIDED_JAX_INLINE __m256 lane_sums(const __m256* a) {
  const __m256 t0 = _mm256_hadd_ps(a[0], a[1]), t1 = _mm256_hadd_ps(a[2], a[3]);
  const __m256 t2 = _mm256_hadd_ps(a[4], a[5]), t3 = _mm256_hadd_ps(a[6], a[7]);
  const __m256 u0 = _mm256_hadd_ps(t0, t1), u1 = _mm256_hadd_ps(t2, t3);
  return _mm256_add_ps(_mm256_permute2f128_ps(u0, u1, 0x20), _mm256_permute2f128_ps(u0, u1, 0x31));
}

#if defined(__AVX512F__) && defined(__AVX512DQ__)
// Eight vectors p[j] of two heads' products, lanes [A | B] of 8 each -> the sums of each head's
// 8 lanes for j = 0..7: lanes [A's sums for j = 0..7 | B's].
GUIDED_JAX_INLINE __m512 pair_lane_sums(const __m512* p) {
  __m512 x[4];  // per 128-bit lane: [p2i(e0+e2), p2i+1(e0+e2), p2i(e1+e3), p2i+1(e1+e3)]
  for (int i = 0; i < 4; ++i)
    x[i] = _mm512_add_ps(_mm512_unpacklo_ps(p[2 * i], p[2 * i + 1]), _mm512_unpackhi_ps(p[2 * i], p[2 * i + 1]));
  const auto pairs = [](__m512 a, __m512 b) {  // per 128-bit lane: the four lanes' sums of p0..3 (or p4..7)
    const __m512d da = _mm512_castps_pd(a), db = _mm512_castps_pd(b);
    return _mm512_add_ps(_mm512_castpd_ps(_mm512_unpacklo_pd(da, db)), _mm512_castpd_ps(_mm512_unpackhi_pd(da, db)));
  };
  const __m512 low = pairs(x[0], x[1]), high = pairs(x[2], x[3]);  // 128-bit lanes: A, A, B, B halves
  const __m512 sums = _mm512_add_ps(_mm512_shuffle_f32x4(low, high, _MM_SHUFFLE(2, 0, 2, 0)),
                                    _mm512_shuffle_f32x4(low, high, _MM_SHUFFLE(3, 1, 3, 1)));  // A0-3 B0-3 A4-7 B4-7
  return _mm512_shuffle_f32x4(sums, sums, _MM_SHUFFLE(3, 1, 2, 0));
}

// mixed (H DH) = inv[h] * sum_t sc[h * width + t] values[t][h DH ..], DH = 8 CH, in 16-lane registers,
// even and odd positions in two sets of accumulators (two fma chains). CH = 2: a head per register,
// its weight broadcast. CH = 1 (H even): two heads per register; per 8 positions the pair's weights
// are loaded into one register [head 2c | head 2c + 1] and each position's [w, .., w | w', .., w']
// permuted out of it (one permute in place of two broadcasts, one fma in place of two).
template <int H, int CH>
GUIDED_JAX_INLINE void mix_values_avx512(const float* const* values, const float* sc, int64_t width, int64_t n,
                                         const float* inv, float* mixed) {
  constexpr int R = CH == 2 ? H : H / 2;  // 16-lane registers per value row
  __m512 acc[2][R];
#pragma GCC unroll 16
  for (int c = 0; c < R; ++c) acc[0][c] = acc[1][c] = _mm512_setzero_ps();
  if constexpr (CH == 2) {
    int64_t t = 0;
    const auto add_position = [&](__m512* into, int64_t t) {
      const float* v = values[t];
#pragma GCC unroll 16
      for (int h = 0; h < H; ++h)
        into[h] = _mm512_fmadd_ps(_mm512_set1_ps(sc[h * width + t]), _mm512_loadu_ps(v + 16 * h), into[h]);
    };
    for (; t + 2 <= n; t += 2) add_position(acc[0], t), add_position(acc[1], t + 1);
    if (t < n) add_position(acc[0], t);
  } else {
    __m512i pick[8];  // lanes 0-7: element j, lanes 8-15: element 8 + j
#pragma GCC unroll 8
    for (int j = 0; j < 8; ++j)
      pick[j] = _mm512_inserti64x4(_mm512_set1_epi32(j), _mm256_set1_epi32(8 + j), 1);
    for (int64_t t0 = 0; t0 < n; t0 += 8) {
      __m512 weights[R];
#pragma GCC unroll 16
      for (int c = 0; c < R; ++c)
        weights[c] = _mm512_insertf32x8(_mm512_castps256_ps512(_mm256_loadu_ps(sc + 2 * c * width + t0)),
                                        _mm256_loadu_ps(sc + (2 * c + 1) * width + t0), 1);
      const int64_t count = std::min<int64_t>(8, n - t0);
#pragma GCC unroll 8
      for (int j = 0; j < 8; ++j) {
        if (j >= count) break;
        const float* v = values[t0 + j];
#pragma GCC unroll 16
        for (int c = 0; c < R; ++c)
          acc[j & 1][c] = _mm512_fmadd_ps(_mm512_permutexvar_ps(pick[j], weights[c]), _mm512_loadu_ps(v + 16 * c),
                                          acc[j & 1][c]);
      }
    }
  }
#pragma GCC unroll 16
  for (int c = 0; c < R; ++c) {
    const __m512 scale = CH == 2 ? _mm512_set1_ps(inv[c])
                                 : _mm512_insertf32x8(_mm512_set1_ps(inv[2 * c]), _mm256_set1_ps(inv[2 * c + 1]), 1);
    _mm512_storeu_ps(mixed + 16 * c, _mm512_mul_ps(_mm512_add_ps(acc[0][c], acc[1][c]), scale));
  }
}
#endif

// One beam's attention, H heads of 8 CH lanes, by AVX2: the scores of 8 positions of a head at a
// time (their products, then one transposing sum; with AVX-512 and heads of 8 lanes, two heads
// per register), the softmax along positions, and the mixed values accumulated in H CH vector
// registers. sc: H rows of n rounded up to 8.
template <int H, int CH>
void attend_beam_avx2(const Attention& a, int64_t b, const float* q, const float* own, float* sc, float* mixed) {
  constexpr int DH = 8 * CH;
  const int64_t n = a.p + 1, width = (n + 7) / 8 * 8;
  // the rows' addresses first: computed in the loops below, their multiplies and table loads
  // were a chain ahead of every load of a row (the value loop ran at a fraction of its fma rate)
  a.beam_rows<H * DH>(b, own);
  const float *const *keys = a.row_pointers, *const *values = a.row_pointers + n;
#if defined(__AVX512F__) && defined(__AVX512DQ__)
  if constexpr (CH == 1 && H % 2 == 0) {  // two heads of 8 lanes per 16-lane register: half the reductions
    __m512 query[H / 2];
    for (int c = 0; c < H / 2; ++c) query[c] = _mm512_loadu_ps(q + 16 * c);
    for (int64_t t0 = 0; t0 < n; t0 += 8) {
      const float* rows[8];
      for (int j = 0; j < 8; ++j) rows[j] = keys[std::min(t0 + j, n - 1)];  // past n: repeated, unused
      for (int c = 0; c < H / 2; ++c) {
        __m512 products[8];
        for (int j = 0; j < 8; ++j) products[j] = _mm512_mul_ps(query[c], _mm512_loadu_ps(rows[j] + 16 * c));
        const __m512 sums = pair_lane_sums(products);
        _mm256_storeu_ps(sc + (2 * c) * width + t0, _mm512_castps512_ps256(sums));
        _mm256_storeu_ps(sc + (2 * c + 1) * width + t0, _mm512_extractf32x8_ps(sums, 1));
      }
    }
  } else
#endif
  {
    __m256 query[H * CH];
    for (int c = 0; c < H * CH; ++c) query[c] = _mm256_loadu_ps(q + 8 * c);
    for (int64_t t0 = 0; t0 < n; t0 += 8) {
      const float* rows[8];
      for (int j = 0; j < 8; ++j) rows[j] = keys[std::min(t0 + j, n - 1)];  // past n: repeated, unused
      for (int h = 0; h < H; ++h) {
        __m256 products[8];
        for (int j = 0; j < 8; ++j) {
          __m256 acc = _mm256_mul_ps(query[h * CH], _mm256_loadu_ps(rows[j] + h * DH));
          for (int c = 1; c < CH; ++c) acc = _mm256_fmadd_ps(query[h * CH + c], _mm256_loadu_ps(rows[j] + h * DH + 8 * c), acc);
          products[j] = acc;
        }
        _mm256_storeu_ps(sc + h * width + t0, lane_sums(products));
      }
    }
  }
  float inv[H];
  for (int h = 0; h < H; ++h) {
    float* row = sc + h * width;
    __m256 top = _mm256_loadu_ps(row);
    for (int64_t t = 8; t + 8 <= n; t += 8) top = _mm256_max_ps(top, _mm256_loadu_ps(row + t));
    float lanes[8];
    _mm256_storeu_ps(lanes, top);
    float best = lanes[0];
    for (int j = 1; j < 8 && j < n; ++j) best = std::max(best, lanes[j]);
    for (int64_t t = n / 8 * 8; t < n; ++t) best = std::max(best, row[t]);
    for (int64_t t = 0; t < width; ++t) row[t] = fast_exp(row[t] - best);  // past n: finite, unused
    inv[h] = 1.0f / sum8(row, n);
  }
#if defined(__AVX512F__) && defined(__AVX512DQ__)
  if constexpr (CH == 2 || (CH == 1 && H % 2 == 0)) {  // the weighted values in 16-lane registers
    mix_values_avx512<H, CH>(values, sc, width, n, inv, mixed);
    return;
  }
#endif
  // the weighted values, even and odd positions in two sets of accumulators (two fma chains)
  __m256 acc[2][H * CH];
#pragma GCC unroll 16
  for (int c = 0; c < H * CH; ++c) acc[0][c] = acc[1][c] = _mm256_setzero_ps();
  const auto add_position = [&](__m256* into, int64_t t) {
    const float* v = values[t];
#pragma GCC unroll 16
    for (int h = 0; h < H; ++h) {
      const __m256 w = _mm256_broadcast_ss(sc + h * width + t);
#pragma GCC unroll 16
      for (int c = 0; c < CH; ++c) into[h * CH + c] = _mm256_fmadd_ps(w, _mm256_loadu_ps(v + h * DH + 8 * c), into[h * CH + c]);
    }
  };
  int64_t t = 0;
  for (; t + 2 <= n; t += 2) add_position(acc[0], t), add_position(acc[1], t + 1);
  if (t < n) add_position(acc[0], t);
#pragma GCC unroll 16
  for (int h = 0; h < H; ++h)
#pragma GCC unroll 16
    for (int c = 0; c < CH; ++c)
      _mm256_storeu_ps(mixed + h * DH + 8 * c,
                       _mm256_mul_ps(_mm256_add_ps(acc[0][h * CH + c], acc[1][h * CH + c]), _mm256_set1_ps(inv[h])));
}

template <int H, int CH>
void attend_avx2(const Attention& a, const float* q, const float* own, float* sc, float* mixed) {
  const int64_t D = a.H * a.dh;
  for (int64_t b = 0; b < a.count; ++b) attend_beam_avx2<H, CH>(a, b, q + b * D, own, sc, mixed + b * D);
}
#endif

void scores_any(const Attention& a, const float* q, const float* own, float* sc) {
  const int64_t n = a.p + 1;
  for (int64_t t = 0; t < n; ++t)
    for (int64_t b = 0; b < a.count; ++b) {
      const float* k = a.key(b, t, own);
      const float* qb = q + b * a.H * a.dh;
      for (int64_t h = 0; h < a.H; ++h) {
        float acc = 0.0f;
        for (int64_t i = 0; i < a.dh; ++i) acc += qb[h * a.dh + i] * k[h * a.dh + i];
        sc[(b * a.H + h) * n + t] = acc;
      }
    }
}

// mixed (B, D) = softmax(scores) @ values, per beam and head (generic sizes; scores sc (B, H, n)).
void attend_any(const Attention& a, const float* q, const float* own, float* sc, float* mixed) {
  const int64_t n = a.p + 1, D = a.H * a.dh;
  scores_any(a, q, own, sc);
  float totals[256];  // H <= 256 (checked)
  for (int64_t b = 0; b < a.count; ++b) {  // each (beam, head) row, then normalised
    float* rows = sc + b * a.H * n;
    softmax_rows(rows, n, a.H, totals);
    for (int64_t h = 0; h < a.H; ++h)
      for (int64_t t = 0; t < n; ++t) rows[h * n + t] /= totals[h];
  }
  for (int64_t i = 0; i < a.count * D; ++i) mixed[i] = 0.0f;
  for (int64_t t = 0; t < n; ++t)
    for (int64_t b = 0; b < a.count; ++b) {
      const float* v = a.value(b, t, own);
      float* out = mixed + b * D;
      for (int64_t h = 0; h < a.H; ++h) {
        const float w = sc[(b * a.H + h) * n + t];
        for (int64_t i = 0; i < a.dh; ++i) out[h * a.dh + i] += w * v[h * a.dh + i];
      }
    }
}

void attend_layer(const Attention& a, const float* q, const float* own, float* sc, float* mixed) {
#ifdef GUIDED_JAX_AVX2
#define GUIDED_JAX_HEADS(h, ch) \
  if (a.H == h && a.dh == 8 * ch) return attend_avx2<h, ch>(a, q, own, sc, mixed);
  GUIDED_JAX_HEADS(4, 1)  // compact, width 32
  GUIDED_JAX_HEADS(4, 2)  // compact, width 64 (the shipped models)
  GUIDED_JAX_HEADS(4, 4)  // compact, width 128
  GUIDED_JAX_HEADS(2, 1)  // wide heads
  GUIDED_JAX_HEADS(2, 2)
  GUIDED_JAX_HEADS(8, 1)
  GUIDED_JAX_HEADS(8, 2)
  GUIDED_JAX_HEADS(1, 1)
  GUIDED_JAX_HEADS(1, 2)
#undef GUIDED_JAX_HEADS
#endif
  attend_any(a, q, own, sc, mixed);
}

// One problem's step (see the header) for its beams first .. first + count - 1: each beam's step
// reads only its own rows of the per-beam inputs and writes only its own rows of the results
// (the scratch rows count from `first`), so disjoint ranges run on different threads.
void beam_step(const Dims& m, const Weights& w, const float* token, const float* previous, const int32_t* parent,
               const int32_t* ancestors, const float* goal, int64_t p, int64_t time, const float* context_out,
               const float* context_keys, const float* context_values, const float* cache, float* mean,
               float* std_out, int32_t* ancestors_out, float* cache_at_p, int64_t first, int64_t count, Scratch& s) {
  const int64_t B = m.beams, S = m.capacity, d = m.data_dim, D = m.dim, H = m.heads, dh = m.head_dim;
  const int64_t n = count;  // rows of the scratch buffers: row r is beam first + r
  const float scale = 1.0f / std::sqrt(static_cast<float>(dh));
  for (int64_t b = first; b < first + n; ++b) {
    const int32_t from = parent[b];
    for (int64_t t = 0; t < S; ++t) ancestors_out[b * S + t] = t == p ? static_cast<int32_t>(b) : ancestors[from * S + t];
  }
  // features [token, velocity, goal - token] and the velocity of the constant-velocity residual
  std::vector<float>& velocity = s.velocity;  // (n, d)
  for (int64_t r = 0; r < n; ++r) {
    const float* tok = token + (first + r) * d;
    const float* prev = previous + parent[first + r] * d;
    float* f = s.features.data() + r * m.features;
    int64_t at = 0;
    for (int64_t i = 0; i < d; ++i) f[at++] = tok[i];
    for (int64_t i = 0; i < d; ++i) velocity[r * d + i] = m.velocity && p >= 2 ? tok[i] - prev[i] : 0.0f;
    if (m.velocity)
      for (int64_t i = 0; i < d; ++i) f[at++] = velocity[r * d + i];
    if (m.goal_offset)
      for (int64_t i = 0; i < d; ++i) f[at++] = goal[i] - tok[i];
  }
  float* h = s.h.data();
  dense(s.features.data(), n, m.features, w.embed_w, w.embed_b, D, h, w.embed_t);
  const float* position = w.positions + time * D;
  for (int64_t r = 0; r < n; ++r)
    for (int64_t i = 0; i < D; ++i) h[r * D + i] += position[i];
  const int64_t row_stride = m.layers * 2 * B * D;  // one position of the cache
  for (int64_t l = 0; l < m.layers; ++l) {
    const Layer& layer = w.layers[l];
    // causal self-attention: positions 0 .. p-1 from the cache through the ancestor table, p from kv
    const Block& sa = layer.self_attention;
    const float* x = block_input(m, sa, h, s.x.data(), n);
    dense(x, n, D, sa.w_in, sa.b_in, D, s.q.data(), sa.t_in);
    dense(x, n, D, sa.w_kv, sa.b_kv, 2 * D, s.kv.data(), sa.t_kv);
    for (int64_t r = 0; r < n; ++r) {
      std::memcpy(cache_at_p + ((l * 2 + 0) * B + first + r) * D, s.kv.data() + r * 2 * D, D * sizeof(float));
      std::memcpy(cache_at_p + ((l * 2 + 1) * B + first + r) * D, s.kv.data() + r * 2 * D + D, D * sizeof(float));
    }
    for (int64_t i = 0; i < n * D; ++i) s.q[i] *= scale;
    const Attention attention{B, H, dh, S, p, row_stride, cache + l * 2 * B * D, ancestors_out, first, n,
                              s.row_pointers.data()};
    attend_layer(attention, s.q.data(), s.kv.data(), s.scores.data(), s.mixed.data());
    dense(s.mixed.data(), n, D, sa.w_out, sa.b_out, D, s.out.data(), sa.t_out);
    residual(m, sa, h, s.out.data(), n);
    // cross-attention onto z
    const Block& ca = layer.cross_attention;
    if (m.latents == 1) {  // one key: its softmax weight is 1, the output is the same for every query
      for (int64_t r = 0; r < n; ++r) std::memcpy(s.out.data() + r * D, context_out + l * D, D * sizeof(float));
    } else {
      const int64_t K = m.latents;
      const float* ck = context_keys + l * D * K;  // (H, dh, K)
      const float* xc = block_input(m, ca, h, s.x.data(), n);
      dense(xc, n, D, ca.w_in, ca.b_in, D, s.q.data(), ca.t_in);
      attend_latents(s.q.data(), n, ck, context_values + l * D * K, H, dh, K, scale, s.scores.data(), s.mixed.data());
      dense(s.mixed.data(), n, D, ca.w_out, ca.b_out, D, s.out.data(), ca.t_out);
    }
    residual(m, ca, h, s.out.data(), n);
    // MLP
    const Block& mlp = layer.mlp;
    const float* xm = block_input(m, mlp, h, s.x.data(), n);
    dense(xm, n, D, mlp.w_in, mlp.b_in, m.hidden, s.hidden.data(), mlp.t_in);
    for (int64_t i = 0; i < n * m.hidden; ++i) s.hidden[i] = gelu(s.hidden[i]);
    dense(s.hidden.data(), n, m.hidden, mlp.w_out, mlp.b_out, D, s.out.data(), mlp.t_out);
    residual(m, mlp, h, s.out.data(), n);
  }
  if (m.pre_norm) layer_norm(h, n, D, w.final_scale, w.final_offset, m.eps, h);
  dense(h, n, D, w.head_w1, w.head_b1, D, s.hidden.data(), w.head_t1);
  for (int64_t i = 0; i < n * D; ++i) s.hidden[i] = gelu(s.hidden[i]);
  dense(s.hidden.data(), n, D, w.head_w2, w.head_b2, 2 * d, s.head.data(), w.head_t2);
  for (int64_t r = 0; r < n; ++r)
    for (int64_t i = 0; i < d; ++i) {
      const int64_t b = first + r;
      const float delta = s.head[r * 2 * d + i], raw = s.head[r * 2 * d + d + i];
      mean[b * d + i] = token[b * d + i] + velocity[r * d + i] + delta;
      // jax.nn.softplus: log(1 + exp(raw)), stable for either sign
      std_out[b * d + i] = std::max(raw, 0.0f) + std::log1p(std::exp(-std::fabs(raw))) + m.std_floor;
    }
}

ffi::Error BeamStepImpl(ffi::AnyBuffer weights, ffi::AnyBuffer token, ffi::AnyBuffer previous, ffi::AnyBuffer parent,
                        ffi::AnyBuffer ancestors, ffi::AnyBuffer goal, ffi::AnyBuffer step, ffi::AnyBuffer context_out,
                        ffi::AnyBuffer context_keys, ffi::AnyBuffer context_values, ffi::AnyBuffer cache,
                        ffi::Result<ffi::AnyBuffer> mean, ffi::Result<ffi::AnyBuffer> std_out,
                        ffi::Result<ffi::AnyBuffer> ancestors_out, ffi::Result<ffi::AnyBuffer> cache_out, int64_t dim,
                        int64_t heads, int64_t layers, int64_t hidden, int64_t latents, int64_t max_horizon,
                        int64_t velocity, int64_t goal_offset, int64_t pre_norm, float eps, float std_floor,
                        int64_t threads, ffi::ThreadPool pool) {
  const auto tdims = token.dimensions();
  const auto adims = ancestors.dimensions();
  if (tdims.size() < 2 || adims.size() < 2) return ffi::Error::InvalidArgument("beam_step: token and ancestors need (B, d) and (B, S)");
  Dims m = decoder_dims(tdims[tdims.size() - 1], dim, heads, layers, hidden, max_horizon, velocity, goal_offset, pre_norm);
  m.beams = tdims[tdims.size() - 2], m.capacity = adims[adims.size() - 1];
  m.latents = latents, m.eps = eps, m.std_floor = std_floor;
  if (m.heads > 256 || m.dim > 1024) return ffi::Error::InvalidArgument("beam_step: at most 256 heads and width 1024");
  Batching batch;
  const auto mdims = mean->dimensions();
  for (size_t a = 0; a + 2 < mdims.size(); ++a) batch.shape.push_back(mdims[a]), batch.count *= mdims[a];
  const int64_t B = m.beams, d = m.data_dim, S = m.capacity, D = m.dim, L = m.layers, K = m.latents;
  const auto wdims = weights.dimensions();
  const int64_t wsize = wdims[wdims.size() - 1];
  const auto s32 = ffi::DataType::S32;
  const Input inputs[] = {{weights, 1, wsize},          {token, 2, B * d},          {previous, 2, B * d},
                          {parent, 1, B, s32},          {ancestors, 2, B * S, s32}, {goal, 1, d},
                          {step, 1, 2, s32},            {context_out, 2, L * D},    {context_keys, 4, L * D * K},
                          {context_values, 4, L * D * K}, {cache, 5, S * L * 2 * B * D}};
  if (!inputs_fit(batch, inputs))
    return ffi::Error::InvalidArgument("beam_step: an input's type or shape does not match the beams, dims or batch");
  const auto cdims = cache.dimensions();  // updated in place: one cache per problem
  for (size_t a = 0; a < batch.shape.size(); ++a)
    if (cdims[a] != batch.shape[a]) return ffi::Error::InvalidArgument("beam_step: the cache must be batched like the results");
  if (cache_out->untyped_data() != cache.untyped_data())
    return ffi::Error::InvalidArgument("beam_step: the cache result must alias the cache (input_output_aliases)");
  // the weights of each problem (read once where they are not batched, the usual vmap) and
  // every problem's position, checked before any work starts
  std::vector<Weights> problem_weights;
  std::vector<int64_t> weights_of(batch.count);
  const float* read_from = nullptr;
  for (int64_t n = 0; n < batch.count; ++n) {
    const float* packed = weights.typed_data<float>() + batch.offset(wdims, wsize, n);
    if (packed != read_from) {
      problem_weights.push_back(read_weights(m, packed, wsize));
      read_from = packed;
      if (problem_weights.back().size != wsize) return ffi::Error::InvalidArgument("beam_step: the packed weights do not match the dims");
    }
    weights_of[n] = static_cast<int64_t>(problem_weights.size()) - 1;
    const int32_t* st = step.typed_data<int32_t>() + batch.offset(step.dimensions(), 2, n);
    if (st[0] < -1 || st[0] >= S || st[1] < 0 || st[1] >= m.max_horizon)
      return ffi::Error::InvalidArgument("beam_step: position or time index out of range");
  }
  // Work items: whole problems where there are at least as many as threads, else each problem's
  // beams in `parts` contiguous ranges of at least 4 beams. threads: 0, the pool's size.
  const int64_t workers = threads > 0 ? threads : std::max<int64_t>(1, pool.num_threads());
  const int64_t parts = batch.count >= workers ? 1 : std::max<int64_t>(1, std::min(workers, B / 4));
  const int64_t items = batch.count * parts;
  const auto run = [&](int64_t item) {
    const int64_t n = item / parts, part = item % parts;
    const int64_t first = B * part / parts, last = B * (part + 1) / parts;
    int64_t at[11];
    batch_offsets(batch, inputs, n, at);
    const int32_t* st = step.typed_data<int32_t>() + at[6];
    if (st[0] < 0) {  // no step (a stream past its end): the cache kept, the ancestors copied
      const int32_t* from = ancestors.typed_data<int32_t>() + at[4];
      int32_t* to = ancestors_out->typed_data<int32_t>() + n * B * S;
      std::copy(from + first * S, from + last * S, to + first * S);
      std::fill(mean->typed_data<float>() + (n * B + first) * d, mean->typed_data<float>() + (n * B + last) * d, 0.0f);
      std::fill(std_out->typed_data<float>() + (n * B + first) * d, std_out->typed_data<float>() + (n * B + last) * d, 1.0f);
      return;
    }
    thread_local Scratch scratch;
    scratch.reserve(m);
    const FlushDenormals flush;  // per thread: the pool's threads have their own MXCSR
    // and their own tiles, for items of at least 6 beams: fewer rows fill too little of a tile
    // (the float32 loops were faster at 4 rows, the tiles at 6: 3.28 / 3.62 and 4.20 / 3.77 us per
    // width-64 layer, session 23)
    const TileScope tiles(problem_weights[weights_of[n]].tiles && last - first >= 6);
    beam_step(m, problem_weights[weights_of[n]], token.typed_data<float>() + at[1], previous.typed_data<float>() + at[2],
              parent.typed_data<int32_t>() + at[3], ancestors.typed_data<int32_t>() + at[4],
              goal.typed_data<float>() + at[5], st[0], st[1], context_out.typed_data<float>() + at[7],
              context_keys.typed_data<float>() + at[8], context_values.typed_data<float>() + at[9],
              cache.typed_data<float>() + at[10], mean->typed_data<float>() + n * B * d,
              std_out->typed_data<float>() + n * B * d, ancestors_out->typed_data<int32_t>() + n * B * S,
              cache_out->typed_data<float>() + (n * S + st[0]) * L * 2 * B * D, first, last - first, scratch);
  };
  parallel_for(items, workers, pool, run);
  return ffi::Error::Success();
}

// The cache of B beams that all hold the goal (position 0) and the start (position 1), and the
// predictive of the sample after the start: cache.py's `init_cache` and `_kernel_layout` in one
// call. The two steps run for beam 0 alone and write only its rows of positions 0 and 1: every
// beam's ancestor table starts at row 0, so no beam reads another row there, and no step reads a
// position at or after its own, so the rest of the cache is left as XLA allocated it (the
// broadcast of beam 0's rows into the others cost ~0.3 ms of a ~10 ms beam-25 generate).
//   weights (W,) f32, goal, start (d,) f32, time () s32: the goal's time index (horizon - 1),
//   context_out, context_keys, context_values: as beam_step's
// Results: mean, std (d,) f32; cache (S, L, 2, B, D) f32 (positions 0 and 1 of beam 0 written).
ffi::Error BeamPrefixImpl(ffi::AnyBuffer weights, ffi::AnyBuffer goal, ffi::AnyBuffer start, ffi::AnyBuffer time,
                          ffi::AnyBuffer context_out, ffi::AnyBuffer context_keys, ffi::AnyBuffer context_values,
                          ffi::Result<ffi::AnyBuffer> mean, ffi::Result<ffi::AnyBuffer> std_out,
                          ffi::Result<ffi::AnyBuffer> cache_out, int64_t dim, int64_t heads, int64_t layers,
                          int64_t hidden, int64_t latents, int64_t max_horizon, int64_t velocity, int64_t goal_offset,
                          int64_t pre_norm, float eps, float std_floor) {
  const auto gdims = goal.dimensions(), cdims = cache_out->dimensions();
  if (gdims.size() < 1 || cdims.size() < 5) return ffi::Error::InvalidArgument("beam_prefix: goal (d,) and cache (S, L, 2, B, D) expected");
  Dims m = decoder_dims(gdims[gdims.size() - 1], dim, heads, layers, hidden, max_horizon, velocity, goal_offset, pre_norm);
  const size_t rank = cdims.size();
  m.beams = cdims[rank - 2], m.capacity = cdims[rank - 5];
  m.latents = latents, m.eps = eps, m.std_floor = std_floor;
  if (m.heads > 256 || m.dim > 1024) return ffi::Error::InvalidArgument("beam_prefix: at most 256 heads and width 1024");
  const int64_t B = m.beams, d = m.data_dim, S = m.capacity, D = m.dim, L = m.layers, K = m.latents;
  if (cdims[rank - 4] != L || cdims[rank - 3] != 2 || cdims[rank - 1] != D || S < 2)
    return ffi::Error::InvalidArgument("beam_prefix: the cache's shape does not match the dims");
  Batching batch;
  const auto mdims = mean->dimensions();
  for (size_t a = 0; a + 1 < mdims.size(); ++a) batch.shape.push_back(mdims[a]), batch.count *= mdims[a];
  const auto wdims = weights.dimensions();
  const int64_t wsize = wdims[wdims.size() - 1];
  const Input inputs[] = {{weights, 1, wsize},       {goal, 1, d},        {start, 1, d},
                          {time, 0, 1, ffi::DataType::S32}, {context_out, 2, L * D}, {context_keys, 4, L * D * K},
                          {context_values, 4, L * D * K}};
  if (!inputs_fit(batch, inputs))
    return ffi::Error::InvalidArgument("beam_prefix: an input's type or shape does not match the dims or batch");
  thread_local Scratch scratch;
  scratch.reserve(m);
  const FlushDenormals flush;
  std::vector<int32_t> ancestors(S, 0), ancestors_out(S);
  const int32_t parent = 0;
  std::vector<float> unused(2 * d);
  const float* read_from = nullptr;
  Weights w;
  for (int64_t n = 0; n < batch.count; ++n) {
    int64_t at[7];
    batch_offsets(batch, inputs, n, at);
    if (weights.typed_data<float>() + at[0] != read_from) {
      read_from = weights.typed_data<float>() + at[0];
      w = read_weights(m, read_from, wsize);
      if (w.size != wsize) return ffi::Error::InvalidArgument("beam_prefix: the packed weights do not match the dims");
    }
    const int32_t t = time.typed_data<int32_t>()[at[3]];
    if (t < 0 || t >= m.max_horizon) return ffi::Error::InvalidArgument("beam_prefix: time index out of range");
    const float *g = goal.typed_data<float>() + at[1], *x1 = start.typed_data<float>() + at[2];
    const float *co = context_out.typed_data<float>() + at[4], *ck = context_keys.typed_data<float>() + at[5];
    const float* cv = context_values.typed_data<float>() + at[6];
    float* cache = cache_out->typed_data<float>() + n * S * L * 2 * B * D;
    const TileScope tiles(w.tiles);  // one row on tiles: their blocks are the ones the steps keep warm
    beam_step(m, w, g, g, &parent, ancestors.data(), g, 0, t, co, ck, cv, cache, unused.data(), unused.data() + d,
              ancestors_out.data(), cache, 0, 1, scratch);  // the goal at position 0, time index `t`
    beam_step(m, w, x1, g, &parent, ancestors.data(), g, 1, 0, co, ck, cv, cache, mean->typed_data<float>() + n * d,
              std_out->typed_data<float>() + n * d, ancestors_out.data(), cache + L * 2 * B * D, 0, 1, scratch);
  }
  return ffi::Error::Success();
}

// packed (..., W') = the float32 weights (..., W) padded to a multiple of 16 floats, then the tile
// blocks of each product of a tile shape (amx_dense.h), for read_weights to find.
ffi::Error PackTilesImpl(ffi::AnyBuffer weights, ffi::Result<ffi::AnyBuffer> packed, int64_t data_dim, int64_t dim,
                         int64_t heads, int64_t layers, int64_t hidden, int64_t max_horizon, int64_t velocity,
                         int64_t goal_offset, int64_t pre_norm) {
#ifndef GUIDED_JAX_AMX
  return ffi::Error::InvalidArgument("pack_tiles: this kernel was built without AMX tiles");
#else
  const Dims m = decoder_dims(data_dim, dim, heads, layers, hidden, max_horizon, velocity, goal_offset, pre_norm);
  const auto wdims = weights.dimensions(), pdims = packed->dimensions();
  if (weights.element_type() != ffi::DataType::F32 || wdims.size() == 0 || pdims.size() != wdims.size())
    return ffi::Error::InvalidArgument("pack_tiles: float32 weights (..., W) expected");
  const int64_t W = wdims[wdims.size() - 1], P = pdims[pdims.size() - 1], count = weights.element_count() / std::max<int64_t>(W, 1);
  const float* from = weights.typed_data<float>();
  float* to = packed->typed_data<float>();
  for (int64_t n = 0; n < count; ++n, from += W, to += P) {
    Weights w = read_weights(m, from, W);
    if (w.size != W) return ffi::Error::InvalidArgument("pack_tiles: the weights do not match the dims");
    std::memcpy(to, from, W * sizeof(float));
    const int64_t start = (W + 15) / 16 * 16;
    std::fill(to + W, to + start, 0.0f);
    uint16_t* blocks = reinterpret_cast<uint16_t*>(to + start);
    const uint16_t* end = reinterpret_cast<const uint16_t*>(to + P);
    bool fits = true;
    for_each_product(m, w, [&](const float* x, int64_t inp, int64_t out, const uint16_t*&) {
      if (!tile_shape(inp, out)) return;
      if (blocks + 2 * inp * out > end) {
        fits = false;
        return;
      }
      pack_tile_blocks(x, inp, out, blocks);
      blocks += 2 * inp * out;
    });
    if (!fits || blocks != end) return ffi::Error::InvalidArgument("pack_tiles: the result's size does not match the tile blocks");
  }
  return ffi::Error::Success();
#endif
}

}  // namespace

XLA_FFI_DEFINE_HANDLER_SYMBOL(GuidedJaxPackTiles, PackTilesImpl,
                              ffi::Ffi::Bind()
                                  .Arg<ffi::AnyBuffer>()  // weights
                                  .Ret<ffi::AnyBuffer>()  // packed
                                  .Attr<int64_t>("data_dim")
                                  .Attr<int64_t>("dim")
                                  .Attr<int64_t>("heads")
                                  .Attr<int64_t>("layers")
                                  .Attr<int64_t>("hidden")
                                  .Attr<int64_t>("max_horizon")
                                  .Attr<int64_t>("velocity")
                                  .Attr<int64_t>("goal_offset")
                                  .Attr<int64_t>("pre_norm"));

XLA_FFI_DEFINE_HANDLER_SYMBOL(GuidedJaxBeamStep, BeamStepImpl,
                              ffi::Ffi::Bind()
                                  .Arg<ffi::AnyBuffer>()  // weights
                                  .Arg<ffi::AnyBuffer>()  // token
                                  .Arg<ffi::AnyBuffer>()  // previous
                                  .Arg<ffi::AnyBuffer>()  // parent
                                  .Arg<ffi::AnyBuffer>()  // ancestors
                                  .Arg<ffi::AnyBuffer>()  // goal
                                  .Arg<ffi::AnyBuffer>()  // step
                                  .Arg<ffi::AnyBuffer>()  // context_out
                                  .Arg<ffi::AnyBuffer>()  // context_keys
                                  .Arg<ffi::AnyBuffer>()  // context_values
                                  .Arg<ffi::AnyBuffer>()  // cache
                                  .Ret<ffi::AnyBuffer>()  // mean
                                  .Ret<ffi::AnyBuffer>()  // std
                                  .Ret<ffi::AnyBuffer>()  // ancestors_out
                                  .Ret<ffi::AnyBuffer>()  // cache_out (the cache, aliased)
                                  .Attr<int64_t>("dim")
                                  .Attr<int64_t>("heads")
                                  .Attr<int64_t>("layers")
                                  .Attr<int64_t>("hidden")
                                  .Attr<int64_t>("latents")
                                  .Attr<int64_t>("max_horizon")
                                  .Attr<int64_t>("velocity")
                                  .Attr<int64_t>("goal_offset")
                                  .Attr<int64_t>("pre_norm")
                                  .Attr<float>("eps")
                                  .Attr<float>("std_floor")
                                  .Attr<int64_t>("threads")
                                  .Ctx<ffi::ThreadPool>());

XLA_FFI_DEFINE_HANDLER_SYMBOL(GuidedJaxBeamPrefix, BeamPrefixImpl,
                              ffi::Ffi::Bind()
                                  .Arg<ffi::AnyBuffer>()  // weights
                                  .Arg<ffi::AnyBuffer>()  // goal
                                  .Arg<ffi::AnyBuffer>()  // start
                                  .Arg<ffi::AnyBuffer>()  // time
                                  .Arg<ffi::AnyBuffer>()  // context_out
                                  .Arg<ffi::AnyBuffer>()  // context_keys
                                  .Arg<ffi::AnyBuffer>()  // context_values
                                  .Ret<ffi::AnyBuffer>()  // mean
                                  .Ret<ffi::AnyBuffer>()  // std
                                  .Ret<ffi::AnyBuffer>()  // cache
                                  .Attr<int64_t>("dim")
                                  .Attr<int64_t>("heads")
                                  .Attr<int64_t>("layers")
                                  .Attr<int64_t>("hidden")
                                  .Attr<int64_t>("latents")
                                  .Attr<int64_t>("max_horizon")
                                  .Attr<int64_t>("velocity")
                                  .Attr<int64_t>("goal_offset")
                                  .Attr<int64_t>("pre_norm")
                                  .Attr<float>("eps")
                                  .Attr<float>("std_floor"));

// Whether the kernel multiplies on AMX tiles here (built for a CPU with them, and Linux lets
// this process use them): pack_decoder appends the tile blocks only then.
extern "C" int GuidedJaxTiles() { return guided_jax::amx_permitted() ? 1 : 0; }
