// The float vector of one ISA copy of a kernel (cpu_capability.h): selected by the compile
// flags of the translation unit that includes it (__AVX512F__, __AVX2__ + __FMA__, __SSE2__ for
// the x86-64 baseline, else a portable 4-lane array). The SSE2 and array vectors do the same
// IEEE operations in the same order (no fused multiply-add), so they give the same bits. Only this project's
// ISA translation units include it; every function is static-inline-in-an-unnamed-namespace
// so no copy escapes its translation unit.
#pragma once

#include <cstdint>

#if defined(__AVX512F__) || defined(__AVX2__)
#include <immintrin.h>
#elif defined(__SSE2__)
#include <emmintrin.h>
#endif

namespace raft_msf {
namespace isa {
namespace {

#if defined(__AVX512F__)

struct Vec {
  static constexpr int kLanes = 16;
  __m512 v;
  static inline __mmask16 mask(int n) { return static_cast<__mmask16>((1u << n) - 1u); }
  static inline Vec zero() { return {_mm512_setzero_ps()}; }
  static inline Vec set1(float x) { return {_mm512_set1_ps(x)}; }
  // Lanes [0, n) from p, the others 0; never touches memory past p[n - 1] (n <= kLanes).
  static inline Vec load(const float* p, int n) { return {_mm512_maskz_loadu_ps(mask(n), p)}; }
  inline void store(float* p, int n) const { _mm512_mask_storeu_ps(p, mask(n), v); }
  // Lanes [lo, hi) from p[lo..hi), the others 0; memory outside p[lo..hi) is never touched.
  static inline Vec load_range(const float* p, int lo, int hi) {
    return {_mm512_maskz_loadu_ps(static_cast<__mmask16>(mask(hi) & ~mask(lo)), p)};
  }
  inline void store_range(float* p, int lo, int hi) const {
    _mm512_mask_storeu_ps(p, static_cast<__mmask16>(mask(hi) & ~mask(lo)), v);
  }
  friend inline Vec operator+(Vec a, Vec b) { return {_mm512_add_ps(a.v, b.v)}; }
  friend inline Vec operator-(Vec a, Vec b) { return {_mm512_sub_ps(a.v, b.v)}; }
  friend inline Vec operator*(Vec a, Vec b) { return {_mm512_mul_ps(a.v, b.v)}; }
  // a * b + c
  friend inline Vec fmadd(Vec a, Vec b, Vec c) { return {_mm512_fmadd_ps(a.v, b.v, c.v)}; }
  friend inline Vec operator/(Vec a, Vec b) { return {_mm512_div_ps(a.v, b.v)}; }
  // Lane-wise max / min; where a lane of either is NaN the lane of b comes out (x86's rule).
  friend inline Vec vmax(Vec a, Vec b) { return {_mm512_max_ps(a.v, b.v)}; }
  friend inline Vec vmin(Vec a, Vec b) { return {_mm512_min_ps(a.v, b.v)}; }
  // v with 0 in the lanes where x < lo (an ordered compare: NaN lanes of x keep v).
  friend inline Vec zero_below(Vec x, float lo, Vec v) {
    return {_mm512_maskz_mov_ps(static_cast<__mmask16>(~_mm512_cmp_ps_mask(x.v, _mm512_set1_ps(lo), _CMP_LT_OQ)), v.v)};
  }
  // Round to the nearest integer (ties to even).
  inline Vec round() const { return {_mm512_roundscale_ps(v, _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC)}; }
  // 2^n for lanes holding integers n in [-126, 127].
  inline Vec pow2i() const {
    const __m512i e = _mm512_add_epi32(_mm512_cvtps_epi32(v), _mm512_set1_epi32(127));
    return {_mm512_castsi512_ps(_mm512_slli_epi32(e, 23))};
  }
  // Lane sum in a fixed order (pairwise halves), so it is deterministic.
  // Full-width load and store.
  static inline Vec loadu(const float* p) { return {_mm512_loadu_ps(p)}; }
  inline void storeu(float* p) const { _mm512_storeu_ps(p, v); }
  // In-register transpose of the kLanes x kLanes matrix whose rows are r[0..kLanes).
  static inline void transpose(Vec* r) {
    __m512 t[16], u[16];
    for (int i = 0; i < 16; i += 2) {
      t[i] = _mm512_unpacklo_ps(r[i].v, r[i + 1].v);  // per 128-bit lane k: r_i[4k], r_i+1[4k], r_i[4k+1], r_i+1[4k+1]
      t[i + 1] = _mm512_unpackhi_ps(r[i].v, r[i + 1].v);
    }
    for (int i = 0; i < 16; i += 4) {  // u[i + m], lane k: column 4k + m of rows i..i+3
      u[i] = _mm512_castpd_ps(_mm512_unpacklo_pd(_mm512_castps_pd(t[i]), _mm512_castps_pd(t[i + 2])));
      u[i + 1] = _mm512_castpd_ps(_mm512_unpackhi_pd(_mm512_castps_pd(t[i]), _mm512_castps_pd(t[i + 2])));
      u[i + 2] = _mm512_castpd_ps(_mm512_unpacklo_pd(_mm512_castps_pd(t[i + 1]), _mm512_castps_pd(t[i + 3])));
      u[i + 3] = _mm512_castpd_ps(_mm512_unpackhi_pd(_mm512_castps_pd(t[i + 1]), _mm512_castps_pd(t[i + 3])));
    }
    for (int m = 0; m < 4; ++m) {  // lanes 0, 2 (0x88) or 1, 3 (0xdd) of each operand
      t[m] = _mm512_shuffle_f32x4(u[m], u[4 + m], 0x88);
      t[4 + m] = _mm512_shuffle_f32x4(u[m], u[4 + m], 0xdd);
      t[8 + m] = _mm512_shuffle_f32x4(u[8 + m], u[12 + m], 0x88);
      t[12 + m] = _mm512_shuffle_f32x4(u[8 + m], u[12 + m], 0xdd);
    }
    for (int m = 0; m < 4; ++m) {
      r[m].v = _mm512_shuffle_f32x4(t[m], t[8 + m], 0x88);
      r[8 + m].v = _mm512_shuffle_f32x4(t[m], t[8 + m], 0xdd);
      r[4 + m].v = _mm512_shuffle_f32x4(t[4 + m], t[12 + m], 0x88);
      r[12 + m].v = _mm512_shuffle_f32x4(t[4 + m], t[12 + m], 0xdd);
    }
  }
  inline float sum() const {
    const __m256 lo = _mm512_castps512_ps256(v);
    const __m256 hi = _mm256_castpd_ps(_mm512_extractf64x4_pd(_mm512_castps_pd(v), 1));
    const __m256 s8 = _mm256_add_ps(lo, hi);
    const __m128 s4 = _mm_add_ps(_mm256_castps256_ps128(s8), _mm256_extractf128_ps(s8, 1));
    const __m128 s2 = _mm_add_ps(s4, _mm_movehl_ps(s4, s4));
    return _mm_cvtss_f32(_mm_add_ss(s2, _mm_shuffle_ps(s2, s2, 1)));
  }
};

#elif defined(__AVX2__) && defined(__FMA__)

struct Vec {
  static constexpr int kLanes = 8;
  __m256 v;
  static inline __m256i mask(int n) {
    return _mm256_cmpgt_epi32(_mm256_set1_epi32(n), _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7));
  }
  static inline Vec zero() { return {_mm256_setzero_ps()}; }
  static inline Vec set1(float x) { return {_mm256_set1_ps(x)}; }
  // vmaskmovps: masked-off lanes read as 0 and never fault.
  static inline Vec load(const float* p, int n) { return {_mm256_maskload_ps(p, mask(n))}; }
  inline void store(float* p, int n) const { _mm256_maskstore_ps(p, mask(n), v); }
  static inline __m256i range_mask(int lo, int hi) { return _mm256_andnot_si256(mask(lo), mask(hi)); }
  static inline Vec load_range(const float* p, int lo, int hi) { return {_mm256_maskload_ps(p, range_mask(lo, hi))}; }
  inline void store_range(float* p, int lo, int hi) const { _mm256_maskstore_ps(p, range_mask(lo, hi), v); }
  friend inline Vec operator+(Vec a, Vec b) { return {_mm256_add_ps(a.v, b.v)}; }
  friend inline Vec operator-(Vec a, Vec b) { return {_mm256_sub_ps(a.v, b.v)}; }
  friend inline Vec operator*(Vec a, Vec b) { return {_mm256_mul_ps(a.v, b.v)}; }
  friend inline Vec fmadd(Vec a, Vec b, Vec c) { return {_mm256_fmadd_ps(a.v, b.v, c.v)}; }
  friend inline Vec operator/(Vec a, Vec b) { return {_mm256_div_ps(a.v, b.v)}; }
  friend inline Vec vmax(Vec a, Vec b) { return {_mm256_max_ps(a.v, b.v)}; }
  friend inline Vec vmin(Vec a, Vec b) { return {_mm256_min_ps(a.v, b.v)}; }
  friend inline Vec zero_below(Vec x, float lo, Vec v) {
    return {_mm256_andnot_ps(_mm256_cmp_ps(x.v, _mm256_set1_ps(lo), _CMP_LT_OQ), v.v)};
  }
  inline Vec round() const { return {_mm256_round_ps(v, _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC)}; }
  inline Vec pow2i() const {
    const __m256i e = _mm256_add_epi32(_mm256_cvtps_epi32(v), _mm256_set1_epi32(127));
    return {_mm256_castsi256_ps(_mm256_slli_epi32(e, 23))};
  }
  static inline Vec loadu(const float* p) { return {_mm256_loadu_ps(p)}; }
  inline void storeu(float* p) const { _mm256_storeu_ps(p, v); }
  static inline void transpose(Vec* r) {
    __m256 t[8], u[8];
    for (int i = 0; i < 8; i += 2) {
      t[i] = _mm256_unpacklo_ps(r[i].v, r[i + 1].v);
      t[i + 1] = _mm256_unpackhi_ps(r[i].v, r[i + 1].v);
    }
    for (int i = 0; i < 8; i += 4) {  // u[i + m], 128-bit lane k: column 4k + m of rows i..i+3
      u[i] = _mm256_castpd_ps(_mm256_unpacklo_pd(_mm256_castps_pd(t[i]), _mm256_castps_pd(t[i + 2])));
      u[i + 1] = _mm256_castpd_ps(_mm256_unpackhi_pd(_mm256_castps_pd(t[i]), _mm256_castps_pd(t[i + 2])));
      u[i + 2] = _mm256_castpd_ps(_mm256_unpacklo_pd(_mm256_castps_pd(t[i + 1]), _mm256_castps_pd(t[i + 3])));
      u[i + 3] = _mm256_castpd_ps(_mm256_unpackhi_pd(_mm256_castps_pd(t[i + 1]), _mm256_castps_pd(t[i + 3])));
    }
    for (int m = 0; m < 4; ++m) {
      r[m].v = _mm256_permute2f128_ps(u[m], u[4 + m], 0x20);
      r[4 + m].v = _mm256_permute2f128_ps(u[m], u[4 + m], 0x31);
    }
  }
  inline float sum() const {
    const __m128 s4 = _mm_add_ps(_mm256_castps256_ps128(v), _mm256_extractf128_ps(v, 1));
    const __m128 s2 = _mm_add_ps(s4, _mm_movehl_ps(s4, s4));
    return _mm_cvtss_f32(_mm_add_ss(s2, _mm_shuffle_ps(s2, s2, 1)));
  }
};

#elif defined(__SSE2__)

struct Vec {
  static constexpr int kLanes = 4;
  __m128 v;
  static inline Vec zero() { return {_mm_setzero_ps()}; }
  static inline Vec set1(float x) { return {_mm_set1_ps(x)}; }
  // No masked loads before AVX: partial vectors go through a lane array (never past p[n - 1]).
  static inline Vec load(const float* p, int n) {
    if (n >= kLanes) return {_mm_loadu_ps(p)};
    alignas(16) float t[kLanes] = {0.f, 0.f, 0.f, 0.f};
    for (int k = 0; k < n; ++k) t[k] = p[k];
    return {_mm_load_ps(t)};
  }
  inline void store(float* p, int n) const {
    if (n >= kLanes) return _mm_storeu_ps(p, v);
    alignas(16) float t[kLanes];
    _mm_store_ps(t, v);
    for (int k = 0; k < n; ++k) p[k] = t[k];
  }
  static inline Vec load_range(const float* p, int lo, int hi) {
    alignas(16) float t[kLanes] = {0.f, 0.f, 0.f, 0.f};
    for (int k = lo; k < hi; ++k) t[k] = p[k];
    return {_mm_load_ps(t)};
  }
  inline void store_range(float* p, int lo, int hi) const {
    alignas(16) float t[kLanes];
    _mm_store_ps(t, v);
    for (int k = lo; k < hi; ++k) p[k] = t[k];
  }
  friend inline Vec operator+(Vec a, Vec b) { return {_mm_add_ps(a.v, b.v)}; }
  friend inline Vec operator-(Vec a, Vec b) { return {_mm_sub_ps(a.v, b.v)}; }
  friend inline Vec operator*(Vec a, Vec b) { return {_mm_mul_ps(a.v, b.v)}; }
  // a * b + c, rounded twice (no FMA in SSE2), as the array version.
  friend inline Vec fmadd(Vec a, Vec b, Vec c) { return {_mm_add_ps(_mm_mul_ps(a.v, b.v), c.v)}; }
  friend inline Vec operator/(Vec a, Vec b) { return {_mm_div_ps(a.v, b.v)}; }
  friend inline Vec vmax(Vec a, Vec b) { return {_mm_max_ps(a.v, b.v)}; }
  friend inline Vec vmin(Vec a, Vec b) { return {_mm_min_ps(a.v, b.v)}; }
  friend inline Vec zero_below(Vec x, float lo, Vec v) { return {_mm_andnot_ps(_mm_cmplt_ps(x.v, _mm_set1_ps(lo)), v.v)}; }
  // For |v| < 2^22 (what vexp needs), as the array version: +- 1.5 * 2^23 rounds to nearest even.
  inline Vec round() const {
    const __m128 magic = _mm_set1_ps(12582912.f);
    return {_mm_sub_ps(_mm_add_ps(v, magic), magic)};
  }
  inline Vec pow2i() const {
    const __m128i e = _mm_add_epi32(_mm_cvtps_epi32(v), _mm_set1_epi32(127));
    return {_mm_castsi128_ps(_mm_slli_epi32(e, 23))};
  }
  static inline Vec loadu(const float* p) { return {_mm_loadu_ps(p)}; }
  inline void storeu(float* p) const { _mm_storeu_ps(p, v); }
  static inline void transpose(Vec* r) {
    const __m128 t0 = _mm_unpacklo_ps(r[0].v, r[1].v), t1 = _mm_unpackhi_ps(r[0].v, r[1].v);
    const __m128 t2 = _mm_unpacklo_ps(r[2].v, r[3].v), t3 = _mm_unpackhi_ps(r[2].v, r[3].v);
    r[0].v = _mm_movelh_ps(t0, t2);
    r[1].v = _mm_movehl_ps(t2, t0);
    r[2].v = _mm_movelh_ps(t1, t3);
    r[3].v = _mm_movehl_ps(t3, t1);
  }
  // (v0 + v2) + (v1 + v3), the array version's order.
  inline float sum() const {
    const __m128 s2 = _mm_add_ps(v, _mm_movehl_ps(v, v));
    return _mm_cvtss_f32(_mm_add_ss(s2, _mm_shuffle_ps(s2, s2, 1)));
  }
};

#else

struct Vec {
  static constexpr int kLanes = 4;
  float v[kLanes];
  static inline Vec zero() { return {{0.f, 0.f, 0.f, 0.f}}; }
  static inline Vec set1(float x) { return {{x, x, x, x}}; }
  static inline Vec load(const float* p, int n) {
    Vec r = zero();
    for (int k = 0; k < n; ++k) r.v[k] = p[k];
    return r;
  }
  inline void store(float* p, int n) const {
    for (int k = 0; k < n; ++k) p[k] = v[k];
  }
  static inline Vec load_range(const float* p, int lo, int hi) {
    Vec r = zero();
    for (int k = lo; k < hi; ++k) r.v[k] = p[k];
    return r;
  }
  inline void store_range(float* p, int lo, int hi) const {
    for (int k = lo; k < hi; ++k) p[k] = v[k];
  }
  friend inline Vec operator+(Vec a, Vec b) {
    for (int k = 0; k < kLanes; ++k) a.v[k] += b.v[k];
    return a;
  }
  friend inline Vec operator-(Vec a, Vec b) {
    for (int k = 0; k < kLanes; ++k) a.v[k] -= b.v[k];
    return a;
  }
  friend inline Vec operator*(Vec a, Vec b) {
    for (int k = 0; k < kLanes; ++k) a.v[k] *= b.v[k];
    return a;
  }
  friend inline Vec fmadd(Vec a, Vec b, Vec c) {
    for (int k = 0; k < kLanes; ++k) c.v[k] += a.v[k] * b.v[k];
    return c;
  }
  friend inline Vec operator/(Vec a, Vec b) {
    for (int k = 0; k < kLanes; ++k) a.v[k] /= b.v[k];
    return a;
  }
  // The SSE rule (as the vector copies): b's lane unless a's is strictly greater / smaller.
  friend inline Vec vmax(Vec a, Vec b) {
    for (int k = 0; k < kLanes; ++k) a.v[k] = a.v[k] > b.v[k] ? a.v[k] : b.v[k];
    return a;
  }
  friend inline Vec vmin(Vec a, Vec b) {
    for (int k = 0; k < kLanes; ++k) a.v[k] = a.v[k] < b.v[k] ? a.v[k] : b.v[k];
    return a;
  }
  friend inline Vec zero_below(Vec x, float lo, Vec v) {
    for (int k = 0; k < kLanes; ++k) v.v[k] = x.v[k] < lo ? 0.f : v.v[k];
    return v;
  }
  // For |v| < 2^22 (what vexp needs): adding and subtracting 1.5 * 2^23 rounds to the nearest
  // integer (ties to even) in the default rounding mode, without the libm call that nearbyintf
  // is on SSE2 (the compiler keeps the two operations: no -ffast-math).
  inline Vec round() const {
    Vec r;
    for (int k = 0; k < kLanes; ++k) r.v[k] = (v[k] + 12582912.f) - 12582912.f;
    return r;
  }
  inline Vec pow2i() const {
    Vec r;
    for (int k = 0; k < kLanes; ++k) {
      // NaN lanes (any n outside int range) give some finite power; exp() multiplies it by NaN.
      const int32_t n = v[k] == v[k] ? static_cast<int32_t>(v[k]) : 0;
      const uint32_t bits = static_cast<uint32_t>(n + 127) << 23;
      __builtin_memcpy(&r.v[k], &bits, sizeof bits);
    }
    return r;
  }
  static inline Vec loadu(const float* p) { return load(p, kLanes); }
  inline void storeu(float* p) const { store(p, kLanes); }
  static inline void transpose(Vec* r) {
    for (int i = 0; i < kLanes; ++i)
      for (int k = i + 1; k < kLanes; ++k) {
        const float x = r[i].v[k];
        r[i].v[k] = r[k].v[i];
        r[k].v[i] = x;
      }
  }
  inline float sum() const { return (v[0] + v[2]) + (v[1] + v[3]); }
};

#endif

// Lanes [0, n) of p, the others 0 (n <= kLanes); n == kLanes is a plain full-width load (AVX2's
// masked moves are microcoded on AMD Zen, many times a plain one).
inline Vec load_lanes(const float* p, int n) { return n == Vec::kLanes ? Vec::loadu(p) : Vec::load(p, n); }

// Writes lanes [0, n) of v to p (n == kLanes: a plain store).
inline void store_lanes(float* p, int n, Vec v) {
  if (n == Vec::kLanes) {
    v.storeu(p);
  } else {
    v.store(p, n);
  }
}

// e^x lane-wise (Cephes' expf scheme: x = n ln2 + r with |r| <= ln2 / 2, a degree-7 polynomial
// for e^r, then 2^n from the exponent bits); within 2 ulp of e^x where it is a normal float.
// Like libm's expf it underflows gradually (2^n applied as two factors, so results below
// 2^-126 come out as the rounded denormal) and gives exactly 0 below ln(2^-150), so a weight
// e^x * Inf is NaN there as in torch. x above 88.38 is clamped (no overflow); NaN lanes stay NaN
// (the clamps pass a NaN x through: vmin / vmax return their second operand; compares are ordered).
inline Vec vexp(Vec x) {
  constexpr float kLn2Pow150 = -103.972077083991796f;  // ln(2^-150): e^x rounds to 0 below
  const Vec xc = vmax(Vec::set1(-104.f), vmin(Vec::set1(88.3762626647949f), x));
  const Vec n = (xc * Vec::set1(1.44269504088896341f)).round();  // log2(e); n in [-150, 127]
  // r = x - n ln2 with ln2 split in two (0.693359375 is exact in 9 bits) to keep r accurate
  Vec r = fmadd(n, Vec::set1(-0.693359375f), xc);
  r = fmadd(n, Vec::set1(2.12194440e-4f), r);
  Vec p = Vec::set1(1.9875691500e-4f);
  p = fmadd(p, r, Vec::set1(1.3981999507e-3f));
  p = fmadd(p, r, Vec::set1(8.3334519073e-3f));
  p = fmadd(p, r, Vec::set1(4.1665795894e-2f));
  p = fmadd(p, r, Vec::set1(1.6666665459e-1f));
  p = fmadd(p, r, Vec::set1(5.0000001201e-1f));
  const Vec er = fmadd(p, r * r, r + Vec::set1(1.f));
  const Vec n_normal = vmax(n, Vec::set1(-126.f));  // 2^n = 2^n_normal * 2^(n - n_normal), both normal
  const Vec result = er * n_normal.pow2i() * (n - n_normal).pow2i();
  return zero_below(x, kLn2Pow150, result);
}

}  // namespace
}  // namespace isa
}  // namespace raft_msf
