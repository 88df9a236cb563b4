// The float vector of one ISA copy of a kernel (cpu_capability.h): selected by the compile
// flags of the translation unit that includes it (__AVX512F__, __AVX2__ + __FMA__, else a
// portable 4-lane array that the compiler maps onto the baseline ISA). Only this project's
// ISA translation units include it; every function is static-inline-in-an-unnamed-namespace
// so no copy escapes its translation unit.
#pragma once

#include <cstdint>

#if defined(__AVX512F__) || defined(__AVX2__)
#include <immintrin.h>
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

}  // namespace
}  // namespace isa
}  // namespace raft_msf
