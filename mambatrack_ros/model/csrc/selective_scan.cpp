// Fast CPU selective scan (the S6 recurrence of Mamba), forward and backward, mamba_ssm semantics.
//
// Why this shape: u, delta, z and the output are (batch, dim, len), so every (batch, channel) pair is an
// independent sequential scan over one contiguous row. Those pairs are split across threads
// (at::parallel_for); inside a channel the d_state values (padded to a multiple of 8) live in 8-lane
// vectors, and B / C are transposed once per call to (..., len, npad) so a time step reads one contiguous
// row. dt bias + softplus, the D skip and the z gate are fused into per-block passes vectorised over time.
// Everything is fp32. The backward recomputes the states (nothing but the inputs is saved); for long
// sequences it keeps one state checkpoint per block so its scratch stays cache-sized.

#include <ATen/core/Tensor.h>
#include <ATen/ops/empty.h>
#include <ATen/ops/zeros.h>
#include <ATen/Parallel.h>
#include <torch/library.h>

#include <algorithm>
#include <cmath>
#include <cstring>
#include <optional>
#include <tuple>
#include <type_traits>
#include <vector>

#if defined(__AVX2__) && defined(__FMA__)
#include <immintrin.h>
#define MT_SCAN_AVX2 1
#endif

namespace {

constexpr int64_t kLanes = 8;
constexpr int64_t kMaxState = 256;          // same limit as mamba_ssm's CUDA kernel
constexpr int64_t kFwdBlock = 128;          // time steps per forward block (scratch stays in L1)
constexpr int64_t kBwdScratchFloats = 16384;  // per recorded buffer (h or exp(dt*A)) in the backward
constexpr int64_t kMinWorkPerThread = 65536;  // state updates (~50 us); below this a thread is not worth waking

#ifdef MT_SCAN_AVX2

struct V8 {
  __m256 v;
  static V8 load(const float* p) { return {_mm256_loadu_ps(p)}; }
  static V8 set1(float x) { return {_mm256_set1_ps(x)}; }
  static V8 zero() { return {_mm256_setzero_ps()}; }
  void store(float* p) const { _mm256_storeu_ps(p, v); }
};
inline V8 operator+(V8 a, V8 b) { return {_mm256_add_ps(a.v, b.v)}; }
inline V8 operator-(V8 a, V8 b) { return {_mm256_sub_ps(a.v, b.v)}; }
inline V8 operator*(V8 a, V8 b) { return {_mm256_mul_ps(a.v, b.v)}; }
inline V8 operator/(V8 a, V8 b) { return {_mm256_div_ps(a.v, b.v)}; }
inline V8 fma(V8 a, V8 b, V8 c) { return {_mm256_fmadd_ps(a.v, b.v, c.v)}; }
inline V8 vmax(V8 a, V8 b) { return {_mm256_max_ps(a.v, b.v)}; }
inline V8 vmin(V8 a, V8 b) { return {_mm256_min_ps(a.v, b.v)}; }

// 2^x for |x| <= 126: x = n + f with n = round(x) from the 1.5 * 2^23 shifter (whose low bits then hold
// n + 127, the exponent field), and a degree-5 near-minimax polynomial for 2^f on [-1/2, 1/2] (1.6e-7
// relative error). The scan feeds it dt * (A log2 e) directly: exp(dt A) in 10 vector operations.
inline V8 vexp2_inrange(V8 x) {
  const __m256 shifter = _mm256_set1_ps(12582912.f + 127.f);
  const __m256 t = _mm256_add_ps(x.v, shifter);
  const __m256 f = _mm256_sub_ps(x.v, _mm256_sub_ps(t, shifter));
  __m256 y = _mm256_set1_ps(1.326472731307149e-3f);
  y = _mm256_fmadd_ps(y, f, _mm256_set1_ps(9.671512991189957e-3f));
  y = _mm256_fmadd_ps(y, f, _mm256_set1_ps(5.550733581185341e-2f));
  y = _mm256_fmadd_ps(y, f, _mm256_set1_ps(2.4022242426872253e-1f));
  y = _mm256_fmadd_ps(y, f, _mm256_set1_ps(6.931470036506653e-1f));
  y = _mm256_fmadd_ps(y, f, _mm256_set1_ps(1.f));
  return {_mm256_mul_ps(y, _mm256_castsi256_ps(_mm256_slli_epi32(_mm256_castps_si256(t), 23)))};
}

// log(1 + x) for x in [0, 1] (all softplus needs): 2 atanh(s) with s = x / (2 + x) in [0, 1/3], a series
// in s^2 <= 1/9 whose truncation error is below 2e-8 relative; exact for tiny x, where log1p matters.
inline V8 vlog1p_unit(V8 x) {
  const __m256 s = _mm256_div_ps(x.v, _mm256_add_ps(x.v, _mm256_set1_ps(2.f)));
  const __m256 w = _mm256_mul_ps(s, s);
  __m256 y = _mm256_set1_ps(1.f / 13.f);
  y = _mm256_fmadd_ps(y, w, _mm256_set1_ps(1.f / 11.f));
  y = _mm256_fmadd_ps(y, w, _mm256_set1_ps(1.f / 9.f));
  y = _mm256_fmadd_ps(y, w, _mm256_set1_ps(1.f / 7.f));
  y = _mm256_fmadd_ps(y, w, _mm256_set1_ps(1.f / 5.f));
  y = _mm256_fmadd_ps(y, w, _mm256_set1_ps(1.f / 3.f));
  y = _mm256_fmadd_ps(y, w, _mm256_set1_ps(1.f));
  return {_mm256_mul_ps(_mm256_add_ps(s, s), y)};
}

// Lane i = the sum of the 8 floats rows[8i .. 8i+7]: eight horizontal sums for the price of about one.
inline V8 reduce8(const float* rows) {
  const __m256 s01 = _mm256_hadd_ps(_mm256_loadu_ps(rows), _mm256_loadu_ps(rows + 8));
  const __m256 s23 = _mm256_hadd_ps(_mm256_loadu_ps(rows + 16), _mm256_loadu_ps(rows + 24));
  const __m256 s45 = _mm256_hadd_ps(_mm256_loadu_ps(rows + 32), _mm256_loadu_ps(rows + 40));
  const __m256 s67 = _mm256_hadd_ps(_mm256_loadu_ps(rows + 48), _mm256_loadu_ps(rows + 56));
  const __m256 s0123 = _mm256_hadd_ps(s01, s23);
  const __m256 s4567 = _mm256_hadd_ps(s45, s67);
  return {_mm256_add_ps(_mm256_permute2f128_ps(s0123, s4567, 0x20), _mm256_permute2f128_ps(s0123, s4567, 0x31))};
}

#else  // portable 8-lane fallback: plain loops the compiler vectorises for the target it has

struct V8 {
  float v[kLanes];
  static V8 load(const float* p) { V8 r; std::memcpy(r.v, p, sizeof(r.v)); return r; }
  static V8 set1(float x) { V8 r; for (float& e : r.v) e = x; return r; }
  static V8 zero() { return set1(0.f); }
  void store(float* p) const { std::memcpy(p, v, sizeof(v)); }
};
template <class F>
inline V8 lanewise(V8 a, V8 b, F f) { V8 r; for (int i = 0; i < kLanes; ++i) r.v[i] = f(a.v[i], b.v[i]); return r; }
inline V8 operator+(V8 a, V8 b) { return lanewise(a, b, [](float x, float y) { return x + y; }); }
inline V8 operator-(V8 a, V8 b) { return lanewise(a, b, [](float x, float y) { return x - y; }); }
inline V8 operator*(V8 a, V8 b) { return lanewise(a, b, [](float x, float y) { return x * y; }); }
inline V8 operator/(V8 a, V8 b) { return lanewise(a, b, [](float x, float y) { return x / y; }); }
inline V8 fma(V8 a, V8 b, V8 c) { return a * b + c; }
inline V8 vmax(V8 a, V8 b) { return lanewise(a, b, [](float x, float y) { return std::max(x, y); }); }
inline V8 vmin(V8 a, V8 b) { return lanewise(a, b, [](float x, float y) { return std::min(x, y); }); }
inline V8 vexp2_inrange(V8 x) { V8 r; for (int i = 0; i < kLanes; ++i) r.v[i] = std::exp2(x.v[i]); return r; }
inline V8 vlog1p_unit(V8 x) { V8 r; for (int i = 0; i < kLanes; ++i) r.v[i] = std::log1p(x.v[i]); return r; }
inline V8 reduce8(const float* rows) {
  V8 r;
  for (int i = 0; i < kLanes; ++i) {
    float s = 0.f;
    for (int k = 0; k < kLanes; ++k) s += rows[i * kLanes + k];
    r.v[i] = s;
  }
  return r;
}

#endif

constexpr float kExp2Range = 126.f;
// Any x: clamped so that the result is never inf or denormal (2^-126 stands in for smaller values).
inline V8 vexp2(V8 x) { return vexp2_inrange(vmin(vmax(x, V8::set1(-kExp2Range)), V8::set1(kExp2Range))); }
constexpr float kLog2e = 1.44269504088896341f;
constexpr float kLn2 = 0.693147180559945309f;
inline V8 vexp(V8 x) { return vexp2(x * V8::set1(kLog2e)); }

inline float hsum(V8 x) {
  float tmp[kLanes];
  x.store(tmp);
  float s = 0.f;
  for (float e : tmp) s += e;
  return s;
}
inline float hmax(V8 x) {
  float tmp[kLanes];
  x.store(tmp);
  return *std::max_element(tmp, tmp + kLanes);
}
inline V8 softplus(V8 x) { return vmax(x, V8::zero()) + vlog1p_unit(vexp(vmin(x, V8::zero() - x))); }
inline V8 sigmoid(V8 x) { return V8::set1(1.f) / (V8::set1(1.f) + vexp(V8::zero() - x)); }
inline int64_t round8(int64_t n) { return (n + kLanes - 1) / kLanes * kLanes; }

// Copy n floats and zero the tail up to a multiple of 8, so vector passes never read past a row.
inline void copy_pad(const float* src, int64_t n, float* dst) {
  std::memcpy(dst, src, sizeof(float) * n);
  std::fill(dst + n, dst + round8(n), 0.f);
}

// Where B (or C) of one (batch, channel) starts in its padded, transposed buffer, and its time stride:
// (batch, groups, len, npad) when it varies over time, (dim, npad) with stride 0 when time-invariant.
// The gradient partials use the same layout, so accumulation needs no second index scheme.
struct BCLayout {
  bool variable = true;
  int64_t groups = 1, dim = 0, len = 0, npad = 0;
  int64_t offset(int64_t b, int64_t d) const {
    return variable ? (b * groups + d / (dim / groups)) * len * npad : d * npad;
  }
  int64_t t_stride() const { return variable ? npad : 0; }
};

struct PaddedBC {
  at::Tensor buf;  // fp32, padded state axis last
  BCLayout layout;
};

PaddedBC pad_bc(const at::Tensor& x, const char* name, int64_t batch, int64_t dim, int64_t len, int64_t nstate,
                int64_t npad) {
  PaddedBC r;
  r.layout.dim = dim;
  r.layout.len = len;
  r.layout.npad = npad;
  const auto xf = x.to(at::kFloat);
  if (x.dim() == 2) {
    TORCH_CHECK(x.size(0) == dim && x.size(1) == nstate, "selective_scan: ", name, " of shape ", x.sizes(),
                " must be (dim, d_state) = (", dim, ", ", nstate, ")");
    r.layout.variable = false;
    r.buf = at::zeros({dim, npad}, xf.options());
    r.buf.narrow(1, 0, nstate).copy_(xf);
    return r;
  }
  TORCH_CHECK(x.dim() == 3 || x.dim() == 4, "selective_scan: ", name, " must be (dim, N), (batch, N, L) or ",
              "(batch, groups, N, L), got shape ", x.sizes());
  const auto xg = x.dim() == 3 ? xf.unsqueeze(1) : xf;
  const int64_t groups = xg.size(1);
  TORCH_CHECK(xg.size(0) == batch && xg.size(2) == nstate && xg.size(3) == len && groups > 0 && dim % groups == 0,
              "selective_scan: ", name, " of shape ", x.sizes(), " does not match batch ", batch, ", d_state ",
              nstate, ", length ", len, " with a group count that divides dim ", dim);
  r.layout.groups = groups;
  r.buf = at::zeros({batch, groups, len, npad}, xf.options());
  r.buf.narrow(3, 0, nstate).copy_(xg.transpose(2, 3));
  return r;
}

// The padded gradient buffer (summed over threads) back in the caller's layout of B or C.
at::Tensor unpad_bc(const at::Tensor& grad, const at::Tensor& like, int64_t nstate) {
  if (like.dim() == 2) return grad.narrow(1, 0, nstate).contiguous();
  auto g = grad.narrow(3, 0, nstate).transpose(2, 3);
  if (like.dim() == 3) g = g.squeeze(1);
  return g.contiguous();
}

// One call's inputs as fp32 contiguous tensors (kept alive here) and the raw views the kernels read.
struct Problem {
  int64_t batch = 0, dim = 0, len = 0, nstate = 0, npad = 0;
  at::Tensor u, delta, A, D, z, dbias;
  PaddedBC B, C;
  bool softplus = false;
  // Raw views, set once so that the threads touch no tensor objects.
  const float *u_ptr = nullptr, *delta_ptr = nullptr, *A_ptr = nullptr, *B_ptr = nullptr, *C_ptr = nullptr;
  const float *D_ptr = nullptr, *z_ptr = nullptr, *dbias_ptr = nullptr;

  int64_t row(int64_t b, int64_t d) const { return (b * dim + d) * len; }
};

at::Tensor as_f32(const at::Tensor& t) { return t.to(at::kFloat).contiguous(); }

Problem make_problem(const at::Tensor& u, const at::Tensor& delta, const at::Tensor& A, const at::Tensor& B,
                     const at::Tensor& C, const std::optional<at::Tensor>& D, const std::optional<at::Tensor>& z,
                     const std::optional<at::Tensor>& delta_bias, bool softplus) {
  TORCH_CHECK(u.device().is_cpu(), "selective_scan (CPU kernel): tensors must be on the CPU, u is on ", u.device());
  TORCH_CHECK(u.dim() == 3, "selective_scan: u must be (batch, dim, len), got shape ", u.sizes());
  TORCH_CHECK(delta.sizes() == u.sizes(), "selective_scan: delta shape ", delta.sizes(), " != u shape ", u.sizes());
  TORCH_CHECK(!A.is_complex(), "selective_scan (CPU kernel): complex A is not supported");
  Problem p;
  p.batch = u.size(0);
  p.dim = u.size(1);
  p.len = u.size(2);
  TORCH_CHECK(A.dim() == 2 && A.size(0) == p.dim, "selective_scan: A of shape ", A.sizes(), " must be (dim=", p.dim,
              ", d_state)");
  p.nstate = A.size(1);
  TORCH_CHECK(p.nstate >= 1 && p.nstate <= kMaxState, "selective_scan (CPU kernel): d_state ", p.nstate,
              " outside 1..", kMaxState);
  p.npad = round8(p.nstate);
  p.u = as_f32(u);
  p.delta = as_f32(delta);
  // A log2(e), padded: the scan computes exp(dt A) as 2^(dt A log2 e); padded states (A = 0, B = C = 0)
  // decay by 2^0 = 1 from a zero input and stay zero.
  p.A = at::zeros({p.dim, p.npad}, p.u.options());
  p.A.narrow(1, 0, p.nstate).copy_(A.to(at::kFloat).mul(kLog2e));
  p.B = pad_bc(B, "B", p.batch, p.dim, p.len, p.nstate, p.npad);
  p.C = pad_bc(C, "C", p.batch, p.dim, p.len, p.nstate, p.npad);
  if (D) {
    TORCH_CHECK(D->numel() == p.dim, "selective_scan: D of shape ", D->sizes(), " must be (dim=", p.dim, ",)");
    p.D = as_f32(*D);
  }
  if (z) {
    TORCH_CHECK(z->sizes() == u.sizes(), "selective_scan: z shape ", z->sizes(), " != u shape ", u.sizes());
    p.z = as_f32(*z);
  }
  if (delta_bias) {
    TORCH_CHECK(delta_bias->numel() == p.dim, "selective_scan: delta_bias of shape ", delta_bias->sizes(),
                " must be (dim=", p.dim, ",)");
    p.dbias = as_f32(*delta_bias);
  }
  p.softplus = softplus;
  p.u_ptr = p.u.data_ptr<float>();
  p.delta_ptr = p.delta.data_ptr<float>();
  p.A_ptr = p.A.data_ptr<float>();
  p.B_ptr = p.B.buf.data_ptr<float>();
  p.C_ptr = p.C.buf.data_ptr<float>();
  p.D_ptr = p.D.defined() ? p.D.data_ptr<float>() : nullptr;
  p.z_ptr = p.z.defined() ? p.z.data_ptr<float>() : nullptr;
  p.dbias_ptr = p.dbias.defined() ? p.dbias.data_ptr<float>() : nullptr;
  return p;
}

// How many thread parts a call is split into: at most one per thread, none smaller than kMinWorkPerThread.
int64_t plan_parts(const Problem& p) {
  const int64_t total = p.batch * p.dim;
  const int64_t work = total * std::max<int64_t>(p.len, 1) * p.npad;
  const int64_t parts = std::min<int64_t>(at::get_num_threads(), std::max<int64_t>(1, work / kMinWorkPerThread));
  return std::max<int64_t>(1, std::min(parts, total));
}

// Runs fn(channel_begin, channel_end, part) over all (batch, channel) pairs, one contiguous range per part,
// so each part may own private accumulators without locks.
template <class F>
void for_channel_parts(const Problem& p, int64_t parts, const F& fn) {
  const int64_t total = p.batch * p.dim;
  at::parallel_for(0, parts, 1, [&](int64_t begin, int64_t end) {
    for (int64_t part = begin; part < end; ++part) fn(total * part / parts, total * (part + 1) / parts, part);
  });
}

// Per-block time-major inputs of one channel: raw delta (+ bias), dt, dt*u, u, z, all padded to 8.
struct BlockInputs {
  std::vector<float> u, x, dt, dtu, z;
  float max_abs_dt = 0.f;  // with the channel's max |A log2 e|: may the scan skip exp2's clamp?
  explicit BlockInputs(int64_t cap) : u(cap), x(cap), dt(cap), dtu(cap), z(cap) {}

  void load(const Problem& p, int64_t b, int64_t d, int64_t t0, int64_t n) {
    copy_pad(p.u_ptr + p.row(b, d) + t0, n, u.data());
    copy_pad(p.delta_ptr + p.row(b, d) + t0, n, x.data());
    if (p.z_ptr) copy_pad(p.z_ptr + p.row(b, d) + t0, n, z.data());
    const V8 bias = V8::set1(p.dbias_ptr ? p.dbias_ptr[d] : 0.f);
    V8 amax = V8::zero();
    for (int64_t i = 0; i < n; i += kLanes) {
      const V8 xi = V8::load(&x[i]) + bias;
      xi.store(&x[i]);
      const V8 dti = p.softplus ? softplus(xi) : xi;
      dti.store(&dt[i]);
      (dti * V8::load(&u[i])).store(&dtu[i]);
      amax = vmax(amax, vmax(dti, V8::zero() - dti));
    }
    max_abs_dt = hmax(amax);
  }
  bool exp2_in_range(float max_abs_a) const { return max_abs_dt * max_abs_a <= kExp2Range; }
};

// The recurrence over one block of n steps, carrying the state h. Template flags choose what is recorded:
// kLanesOut: the 8-lane partial sums of C_t . h_t (reduced to y afterwards, 8 steps at a time);
// kRecord: h_t at hist[(i + 1) * npad] and exp(dt_t A) at decay[i * npad], for the backward.
// NV > 0 fixes the state's vector count at compile time so the state stays in registers; kClamp = false
// is for blocks whose dt A log2 e is known to lie within exp2's range (the usual case; 12% faster).
template <int NV, bool kLanesOut, bool kRecord, bool kClamp = true>
void scan_block(int64_t npad, const V8* A, V8* h, const BlockInputs& in, int64_t n, const float* Bp, int64_t bst,
                const float* Cp, int64_t cst, float* lanes, float* hist, float* decay) {
  constexpr int kMaxV = NV > 0 ? NV : kMaxState / kLanes;
  const int nv = NV > 0 ? NV : static_cast<int>(npad / kLanes);
  V8 Al[kMaxV], hl[kMaxV];
  for (int v = 0; v < nv; ++v) {
    Al[v] = A[v];
    hl[v] = h[v];
  }
  for (int64_t i = 0; i < n; ++i, Bp += bst, Cp += cst) {
    const V8 vdt = V8::set1(in.dt[i]);
    const V8 vdtu = V8::set1(in.dtu[i]);
    V8 acc = V8::zero();
    for (int v = 0; v < nv; ++v) {
      const V8 a = kClamp ? vexp2(vdt * Al[v]) : vexp2_inrange(vdt * Al[v]);
      hl[v] = fma(a, hl[v], vdtu * V8::load(Bp + kLanes * v));
      if (kLanesOut) acc = fma(hl[v], V8::load(Cp + kLanes * v), acc);
      if (kRecord) {
        a.store(decay + i * npad + kLanes * v);
        hl[v].store(hist + (i + 1) * npad + kLanes * v);
      }
    }
    if (kLanesOut) acc.store(lanes + kLanes * i);
  }
  for (int v = 0; v < nv; ++v) h[v] = hl[v];
}

// fn(std::false_type) for a block whose exp2 arguments are in range, else fn(std::true_type) (clamped).
template <class F>
void with_clamp(bool in_range, const F& fn) {
  if (in_range) {
    fn(std::false_type{});
  } else {
    fn(std::true_type{});
  }
}

inline float max_abs(const float* x, int64_t n) {
  float m = 0.f;
  for (int64_t i = 0; i < n; ++i) m = std::max(m, std::fabs(x[i]));
  return m;
}

template <int NV>
void forward_channels(const Problem& p, int64_t c0, int64_t c1, float* out) {
  constexpr int kMaxV = NV > 0 ? NV : kMaxState / kLanes;
  const int nv = NV > 0 ? NV : static_cast<int>(p.npad / kLanes);
  BlockInputs in(kFwdBlock);
  std::vector<float> lanes(kFwdBlock * kLanes, 0.f), y(kFwdBlock);
  V8 A[kMaxV], h[kMaxV];
  const int64_t bst = p.B.layout.t_stride(), cst = p.C.layout.t_stride();
  for (int64_t c = c0; c < c1; ++c) {
    const int64_t b = c / p.dim, d = c % p.dim;
    for (int v = 0; v < nv; ++v) {
      A[v] = V8::load(p.A_ptr + d * p.npad + kLanes * v);
      h[v] = V8::zero();
    }
    const float a_max = max_abs(p.A_ptr + d * p.npad, p.npad);
    const float* Bbase = p.B_ptr + p.B.layout.offset(b, d);
    const float* Cbase = p.C_ptr + p.C.layout.offset(b, d);
    const V8 vD = V8::set1(p.D_ptr ? p.D_ptr[d] : 0.f);
    float* orow = out + p.row(b, d);
    for (int64_t t0 = 0; t0 < p.len; t0 += kFwdBlock) {
      const int64_t n = std::min(kFwdBlock, p.len - t0);
      in.load(p, b, d, t0, n);
      with_clamp(in.exp2_in_range(a_max), [&](auto clamp) {
        scan_block<NV, true, false, decltype(clamp)::value>(p.npad, A, h, in, n, Bbase + t0 * bst, bst,
                                                            Cbase + t0 * cst, cst, lanes.data(), nullptr, nullptr);
      });
      for (int64_t i = 0; i < n; i += kLanes) {
        const V8 ui = V8::load(&in.u[i]);
        V8 yi = fma(vD, ui, reduce8(&lanes[kLanes * i]));
        if (p.z_ptr) {
          const V8 zi = V8::load(&in.z[i]);
          yi = yi * zi * sigmoid(zi);
        }
        yi.store(&y[i]);
      }
      std::memcpy(orow + t0, y.data(), sizeof(float) * n);
    }
  }
}

// Gradient outputs: per-row ones written directly, shared-parameter ones as thread-private partials
// (leading axis: part) that each part zeroes itself and that are summed after the parallel region.
// Nothing here runs an ATen kernel: on a busy machine each ATen parallel region can wait milliseconds
// for the thread pool.
struct Grads {
  at::Tensor du, ddelta, dz, dA, dD, dbias, dB, dC;
  float *du_ptr, *ddelta_ptr, *dz_ptr, *dA_ptr, *dD_ptr, *dbias_ptr, *dB_ptr, *dC_ptr;
  int64_t dA_part, dB_part, dC_part;  // floats per part

  Grads(const Problem& p, int64_t parts) {
    const auto o = p.u.options();
    du = at::empty({p.batch, p.dim, p.len}, o);
    ddelta = at::empty({p.batch, p.dim, p.len}, o);
    dz = at::empty({p.z_ptr ? p.batch : 0, p.dim, p.len}, o);
    dA = at::empty({parts, p.dim, p.npad}, o);
    dD = at::empty({parts, p.dim}, o);
    dbias = at::empty({parts, p.dim}, o);
    dB = at::empty(with_parts(parts, p.B.buf), o);
    dC = at::empty(with_parts(parts, p.C.buf), o);
    du_ptr = du.data_ptr<float>();
    ddelta_ptr = ddelta.data_ptr<float>();
    dz_ptr = dz.data_ptr<float>();
    dA_ptr = dA.data_ptr<float>();
    dD_ptr = dD.data_ptr<float>();
    dbias_ptr = dbias.data_ptr<float>();
    dB_ptr = dB.data_ptr<float>();
    dC_ptr = dC.data_ptr<float>();
    dA_part = p.dim * p.npad;
    dB_part = p.B.buf.numel();
    dC_part = p.C.buf.numel();
  }
  void zero_part(const Problem& p, int64_t part) {
    std::fill_n(dA_ptr + part * dA_part, dA_part, 0.f);
    std::fill_n(dD_ptr + part * p.dim, p.dim, 0.f);
    std::fill_n(dbias_ptr + part * p.dim, p.dim, 0.f);
    std::fill_n(dB_ptr + part * dB_part, dB_part, 0.f);
    std::fill_n(dC_ptr + part * dC_part, dC_part, 0.f);
  }
  static std::vector<int64_t> with_parts(int64_t parts, const at::Tensor& t) {
    std::vector<int64_t> s{parts};
    for (auto e : t.sizes()) s.push_back(e);
    return s;
  }
};

template <int NV>
void backward_channels(const Problem& p, const float* dout, int64_t c0, int64_t c1, int64_t part, Grads& g) {
  constexpr int kMaxV = NV > 0 ? NV : kMaxState / kLanes;
  const int nv = NV > 0 ? NV : static_cast<int>(p.npad / kLanes);
  const int64_t tb = std::max<int64_t>(kLanes, std::min(p.len, kBwdScratchFloats / p.npad - 1));
  const int64_t nblocks = (p.len + tb - 1) / tb;
  const int64_t cap = round8(tb);
  BlockInputs in(cap);
  std::vector<float> go(cap), gate(cap), gz(cap), gu(cap), gdelta(cap);
  std::vector<float> lanes(cap * kLanes, 0.f), lanes2(cap * kLanes, 0.f);
  std::vector<float> hist((tb + 1) * p.npad), decay(tb * p.npad), ckpt(std::max<int64_t>(nblocks, 1) * p.npad);
  V8 A[kMaxV], h[kMaxV], dh[kMaxV], dA[kMaxV];
  const int64_t bst = p.B.layout.t_stride(), cst = p.C.layout.t_stride();
  g.zero_part(p, part);
  float* dA_row_base = g.dA_ptr + part * g.dA_part;
  for (int64_t c = c0; c < c1; ++c) {
    const int64_t b = c / p.dim, d = c % p.dim;
    for (int v = 0; v < nv; ++v) {
      A[v] = V8::load(p.A_ptr + d * p.npad + kLanes * v);
      h[v] = dh[v] = dA[v] = V8::zero();
    }
    const float a_max = max_abs(p.A_ptr + d * p.npad, p.npad);
    const int64_t boff = p.B.layout.offset(b, d), coff = p.C.layout.offset(b, d);
    const float* Bbase = p.B_ptr + boff;
    const float* Cbase = p.C_ptr + coff;
    float* dBbase = g.dB_ptr + part * g.dB_part + boff;
    float* dCbase = g.dC_ptr + part * g.dC_part + coff;
    // Pass 1 (long sequences only): the state entering each block.
    std::fill(ckpt.begin(), ckpt.begin() + p.npad, 0.f);
    for (int64_t k = 0; k + 1 < nblocks; ++k) {
      const int64_t t0 = k * tb;
      in.load(p, b, d, t0, tb);
      scan_block<NV, false, false>(p.npad, A, h, in, tb, Bbase + t0 * bst, bst, Cbase, 0, nullptr, nullptr,
                                   nullptr);
      for (int v = 0; v < nv; ++v) h[v].store(&ckpt[(k + 1) * p.npad + kLanes * v]);
    }
    const V8 vD = V8::set1(p.D_ptr ? p.D_ptr[d] : 0.f);
    V8 dD = V8::zero(), dbias = V8::zero();
    const int64_t row = p.row(b, d);
    // Pass 2, blocks last to first: recompute the block's states, then run the adjoint recurrence
    // dL/dh_t = C_t g_t + exp(dt_{t+1} A) dL/dh_{t+1} backwards in time.
    for (int64_t k = nblocks - 1; k >= 0; --k) {
      const int64_t t0 = k * tb, n = std::min(tb, p.len - t0);
      in.load(p, b, d, t0, n);
      copy_pad(dout + row + t0, n, go.data());
      std::copy(ckpt.begin() + k * p.npad, ckpt.begin() + (k + 1) * p.npad, hist.begin());
      for (int v = 0; v < nv; ++v) h[v] = V8::load(&hist[kLanes * v]);
      with_clamp(in.exp2_in_range(a_max), [&](auto clamp) {
        scan_block<NV, true, true, decltype(clamp)::value>(p.npad, A, h, in, n, Bbase + t0 * bst, bst,
                                                           Cbase + t0 * cst, cst, lanes.data(), hist.data(),
                                                           decay.data());
      });
      for (int64_t i = 0; i < n; i += kLanes) {  // y, then the gate's gradient and dL/dy
        const V8 ui = V8::load(&in.u[i]);
        const V8 yi = fma(vD, ui, reduce8(&lanes[kLanes * i]));
        V8 gi = V8::load(&go[i]);
        if (p.z_ptr) {
          const V8 zi = V8::load(&in.z[i]);
          const V8 s = sigmoid(zi);
          (gi * yi * s * (V8::set1(1.f) + zi * (V8::set1(1.f) - s))).store(&gz[i]);
          gi = gi * zi * s;
        }
        gi.store(&gate[i]);
        dD = fma(gi, ui, dD);  // padded tail: gi = 0
      }
      const float* Bp = Bbase + (t0 + n - 1) * bst;
      const float* Cp = Cbase + (t0 + n - 1) * cst;
      float* dBp = dBbase + (t0 + n - 1) * bst;
      float* dCp = dCbase + (t0 + n - 1) * cst;
      for (int64_t i = n - 1; i >= 0; --i, Bp -= bst, Cp -= cst, dBp -= bst, dCp -= cst) {
        const V8 vg = V8::set1(gate[i]);
        const V8 vdt = V8::set1(in.dt[i]);
        const V8 vdtu = V8::set1(in.dtu[i]);
        V8 q1 = V8::zero(), q2 = V8::zero();
        for (int v = 0; v < nv; ++v) {
          const int64_t o = kLanes * v;
          dh[v] = fma(V8::load(Cp + o), vg, dh[v]);  // now dL/dh_t
          q1 = fma(dh[v], V8::load(Bp + o), q1);
          fma(dh[v], vdtu, V8::load(dBp + o)).store(dBp + o);
          fma(V8::load(&hist[(i + 1) * p.npad + o]), vg, V8::load(dCp + o)).store(dCp + o);
          const V8 a = V8::load(&decay[i * p.npad + o]);
          const V8 qa = dh[v] * V8::load(&hist[i * p.npad + o]) * a;  // dL/d(dt_t A) per state
          q2 = fma(qa, A[v], q2);  // A[v] holds A log2 e; s2 takes the ln 2 back
          dA[v] = fma(qa, vdt, dA[v]);
          dh[v] = dh[v] * a;
        }
        q1.store(&lanes[kLanes * i]);
        q2.store(&lanes2[kLanes * i]);
      }
      std::fill(lanes.begin() + kLanes * n, lanes.begin() + kLanes * round8(n), 0.f);
      std::fill(lanes2.begin() + kLanes * n, lanes2.begin() + kLanes * round8(n), 0.f);
      for (int64_t i = 0; i < n; i += kLanes) {
        const V8 s1 = reduce8(&lanes[kLanes * i]);   // sum_n dL/dh B
        const V8 s2 = reduce8(&lanes2[kLanes * i]) * V8::set1(kLn2);  // sum_n dL/dh h_{t-1} exp(dt A) A
        fma(V8::load(&in.dt[i]), s1, vD * V8::load(&gate[i])).store(&gu[i]);
        V8 gx = fma(V8::load(&in.u[i]), s1, s2);
        if (p.softplus) gx = gx * sigmoid(V8::load(&in.x[i]));
        gx.store(&gdelta[i]);
        dbias = dbias + gx;  // padded tail: u = 0 and s1 = s2 = 0
      }
      std::memcpy(g.du_ptr + row + t0, gu.data(), sizeof(float) * n);
      std::memcpy(g.ddelta_ptr + row + t0, gdelta.data(), sizeof(float) * n);
      if (p.z_ptr) std::memcpy(g.dz_ptr + row + t0, gz.data(), sizeof(float) * n);
    }
    float* dArow = dA_row_base + d * p.npad;
    for (int v = 0; v < nv; ++v) (V8::load(dArow + kLanes * v) + dA[v]).store(dArow + kLanes * v);
    g.dD_ptr[part * p.dim + d] += hsum(dD);
    g.dbias_ptr[part * p.dim + d] += hsum(dbias);
  }
}

// Sum over the leading (thread part) axis in a plain loop: the partials are small, and an ATen reduction
// would open another parallel region (costly when the thread pool has gone to sleep).
at::Tensor sum_parts(const at::Tensor& t) {
  std::vector<int64_t> shape(t.sizes().begin() + 1, t.sizes().end());
  auto out = at::empty(shape, t.options());
  const int64_t n = out.numel(), parts = t.size(0);
  const float* src = t.data_ptr<float>();
  float* dst = out.data_ptr<float>();
  std::memcpy(dst, src, sizeof(float) * n);
  for (int64_t part = 1; part < parts; ++part)
    for (int64_t i = 0; i < n; ++i) dst[i] += src[part * n + i];
  return out;
}

// Calls fn(std::integral_constant<int, NV>) with NV = the state's vector count when it has a
// specialisation (d_state up to 8, 16, 32, 64), else NV = 0 (any size, loop bounds at run time).
template <class F>
void dispatch_nv(int64_t npad, const F& fn) {
  switch (npad / kLanes) {
    case 1: fn(std::integral_constant<int, 1>{}); break;
    case 2: fn(std::integral_constant<int, 2>{}); break;
    case 4: fn(std::integral_constant<int, 4>{}); break;
    case 8: fn(std::integral_constant<int, 8>{}); break;
    default: fn(std::integral_constant<int, 0>{}); break;
  }
}

at::Tensor selective_scan_fwd(const at::Tensor& u, const at::Tensor& delta, const at::Tensor& A, const at::Tensor& B,
                              const at::Tensor& C, const std::optional<at::Tensor>& D,
                              const std::optional<at::Tensor>& z, const std::optional<at::Tensor>& delta_bias,
                              bool delta_softplus) {
  const Problem p = make_problem(u, delta, A, B, C, D, z, delta_bias, delta_softplus);
  auto out = at::empty({p.batch, p.dim, p.len}, p.u.options());
  if (out.numel() == 0) return out;
  float* optr = out.data_ptr<float>();
  dispatch_nv(p.npad, [&](auto nv_tag) {
    constexpr int NV = decltype(nv_tag)::value;
    for_channel_parts(p, plan_parts(p), [&](int64_t c0, int64_t c1, int64_t) { forward_channels<NV>(p, c0, c1, optr); });
  });
  return out;
}

std::tuple<at::Tensor, at::Tensor, at::Tensor, at::Tensor, at::Tensor, at::Tensor, at::Tensor, at::Tensor>
selective_scan_bwd(const at::Tensor& dout, const at::Tensor& u, const at::Tensor& delta, const at::Tensor& A,
                   const at::Tensor& B, const at::Tensor& C, const std::optional<at::Tensor>& D,
                   const std::optional<at::Tensor>& z, const std::optional<at::Tensor>& delta_bias,
                   bool delta_softplus) {
  const Problem p = make_problem(u, delta, A, B, C, D, z, delta_bias, delta_softplus);
  TORCH_CHECK(dout.sizes() == u.sizes(), "selective_scan: dout shape ", dout.sizes(), " != u shape ", u.sizes());
  const auto dout32 = as_f32(dout);
  const float* dptr = dout32.data_ptr<float>();
  const int64_t parts = plan_parts(p);
  Grads g(p, parts);
  if (p.batch * p.dim > 0) {
    dispatch_nv(p.npad, [&](auto nv_tag) {
      constexpr int NV = decltype(nv_tag)::value;
      for_channel_parts(p, parts, [&](int64_t c0, int64_t c1, int64_t part) {
        backward_channels<NV>(p, dptr, c0, c1, part, g);
      });
    });
  } else {
    g.zero_part(p, 0);
  }
  const auto none = at::empty({0}, p.u.options());
  return {g.du,
          g.ddelta,
          sum_parts(g.dA).narrow(1, 0, p.nstate).contiguous(),
          unpad_bc(sum_parts(g.dB), B, p.nstate),
          unpad_bc(sum_parts(g.dC), C, p.nstate),
          D ? sum_parts(g.dD) : none,
          z ? g.dz : none,
          delta_bias ? sum_parts(g.dbias) : none};
}

// Mamba's causal depth-wise conv1d + bias + SiLU before the scan, forward only (the inference path; training
// keeps torch's conv for its backward). At batch 1 torch's oneDNN depth-wise conv1d and its SiLU take about
// 220 us on a (384, 320) map; this is one pass vectorised over time. Each row is copied behind width - 1
// zeros, so every output is a plain dot product of the row with the kernel.
at::Tensor causal_conv1d_silu_fwd(const at::Tensor& x, const at::Tensor& weight, const at::Tensor& bias) {
  TORCH_CHECK(x.dim() == 3, "causal_conv1d_silu: x must be (batch, dim, len), got shape ", x.sizes());
  const int64_t batch = x.size(0), dim = x.size(1), len = x.size(2);
  TORCH_CHECK(weight.dim() == 2 && weight.size(0) == dim && weight.size(1) >= 1,
              "causal_conv1d_silu: weight of shape ", weight.sizes(), " must be (dim, width) with dim ", dim);
  TORCH_CHECK(bias.dim() == 1 && bias.size(0) == dim, "causal_conv1d_silu: bias of shape ", bias.sizes(),
              " must be (", dim, ")");
  const int64_t width = weight.size(1);
  const auto x32 = as_f32(x), w32 = as_f32(weight), b32 = as_f32(bias);
  auto out = at::empty({batch, dim, len}, x32.options());
  const float* xp = x32.data_ptr<float>();
  const float* wp = w32.data_ptr<float>();
  const float* bp = b32.data_ptr<float>();
  float* op = out.data_ptr<float>();
  const int64_t padded = width - 1 + round8(len) + kLanes;
  const int64_t grain = std::max<int64_t>(1, kMinWorkPerThread / std::max<int64_t>(1, 2 * len));
  at::parallel_for(0, batch * dim, grain, [&](int64_t begin, int64_t end) {
    std::vector<float> row(padded, 0.f);
    for (int64_t r = begin; r < end; ++r) {
      const int64_t c = r % dim;
      std::memcpy(row.data() + width - 1, xp + r * len, sizeof(float) * len);
      const float* w = wp + c * width;
      const V8 b = V8::set1(bp[c]);
      float* o = op + r * len;
      for (int64_t t = 0; t < len; t += kLanes) {
        V8 acc = b;
        for (int64_t k = 0; k < width; ++k) acc = fma(V8::set1(w[k]), V8::load(row.data() + t + k), acc);
        const V8 y = acc * sigmoid(acc);
        if (t + kLanes <= len) {
          y.store(o + t);
        } else {
          float tail[kLanes];
          y.store(tail);
          std::memcpy(o + t, tail, sizeof(float) * (len - t));
        }
      }
    }
  });
  return out;
}

}  // namespace

TORCH_LIBRARY(mambatrack_scan, m) {
  m.def("selective_scan_fwd", &selective_scan_fwd);
  m.def("selective_scan_bwd", &selective_scan_bwd);
  m.def("causal_conv1d_silu_fwd", &causal_conv1d_silu_fwd);
}
