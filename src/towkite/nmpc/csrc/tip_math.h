/*
 * tip_math.h: the lane type of the tree_ip solver library (towkite.nmpc.tree_ip), and its sin and cos, scalar and on
 * the four lanes; included by tree_ip.c and by the generated stage functions (tip_stages.c), whose lane code calls
 * tip_lanes_sin and tip_lanes_cos (towkite.nmpc.lanes). Why its own sin and cos: glibc's were about a sixth of a
 * solve, half of it spent saving and restoring the floating-point control register, and called once per lane; here the
 * four lanes take one pass of vector operations, and sin and cos of the same argument share the reduction and both
 * kernels (the compiler merges them when both are inlined).
 *
 * The method is fdlibm's (as in musl): x = n pi/2 + (y0 + y1) by Cody-Waite reduction with pi/2 in three parts
 * (151 bits), then the minimax polynomials of __kernel_sin and __kernel_cos on [-pi/4, pi/4] and the quadrant n mod 4.
 * The error is below 1.5 units in the last place (tested against a 50-digit reference; about 10 % of the results are
 * not the nearest double, where glibc's nearly always are). The reduction is exact for
 * |x| <= TIP_TRIG_REDUCE_MAX (fn pio2_1 is a product without rounding while |fn| < 2^20); larger, NaN or infinite
 * arguments go to libm. Only IEEE additions, subtractions and multiplications, none fused (-ffp-contract=off), and
 * exact sign flips and selections: every lane gives the scalar function's bits, on every x86-64.
 */
#ifndef TIP_MATH_H
#define TIP_MATH_H

#include <math.h>
#include <stdint.h>
#include <string.h>

#include "tree_ip.h"

/* Four doubles, one per scenario chain: the vector type of the lane code (towkite.nmpc.lanes.LANE_TYPE). */
typedef double tip_lanes __attribute__((vector_size(TIP_NS * sizeof(double))));
/* Lane code is compiled for AVX (four doubles per instruction) and for the x86-64 baseline (SSE2, two), and the loader
   picks the one the processor runs (GCC's target_clones, an ifunc): the same IEEE operations, none fused, so the same
   numbers to the bit (towkite.nmpc.lanes.CLONES, which the generated functions carry, is the same attribute). */
#define TIP_LANES_CLONES __attribute__((target_clones("avx", "default")))

#define TIP_TRIG_REDUCE_MAX 1.0e6

static const double tip_toint = 6755399441055744.0;           /* 1.5 * 2^52: adding it rounds to an integer */
static const double tip_invpio2 = 6.36619772367581382433e-01; /* 2 / pi */
static const double tip_pio2_1 = 1.57079632673412561417e+00;  /* the first 33 bits of pi/2 */
static const double tip_pio2_2 = 6.07710050630396597660e-11;  /* the second 33 bits */
static const double tip_pio2_2t = 2.02226624879595063154e-21; /* pi/2 - (pio2_1 + pio2_2) */
static const double tip_pio2_3 = 2.02226624871116645580e-21;  /* the third 33 bits */
static const double tip_pio2_3t = 8.47842766036889956997e-32; /* pi/2 - (pio2_1 + pio2_2 + pio2_3) */
static const double tip_S1 = -1.66666666666666324348e-01, tip_S2 = 8.33333333332248946124e-03,
                    tip_S3 = -1.98412698298579493134e-04, tip_S4 = 2.75573137070700676789e-06,
                    tip_S5 = -2.50507602534068634195e-08, tip_S6 = 1.58969099521155010221e-10;
static const double tip_C1 = 4.16666666666666019037e-02, tip_C2 = -1.38888888888741095749e-03,
                    tip_C3 = 2.48015872894767294178e-05, tip_C4 = -2.75573143513906633035e-07,
                    tip_C5 = 2.08757232129817482790e-09, tip_C6 = -1.13596475577881948265e-11;

/* The reduction, the kernels and the quadrant selection are written once, over a type T that is double or tip_lanes
   (arithmetic on constants broadcasts to every lane). */
#define TIP_REDUCE(T, x, n_real, y0, y1)                     \
  do {                                                       \
    T fn_ = (x) * tip_invpio2 + tip_toint;                   \
    n_real = fn_; /* n in the low bits of the significand */ \
    fn_ = fn_ - tip_toint;                                   \
    T r_ = (x) - fn_ * tip_pio2_1, t_ = r_, w_;              \
    /* fdlibm's second and third rounds, always taken */     \
    w_ = fn_ * tip_pio2_2;                                   \
    r_ = t_ - w_;                                            \
    w_ = fn_ * tip_pio2_2t - ((t_ - r_) - w_);               \
    t_ = r_;                                                 \
    w_ = fn_ * tip_pio2_3;                                   \
    r_ = t_ - w_;                                            \
    w_ = fn_ * tip_pio2_3t - ((t_ - r_) - w_);               \
    y0 = r_ - w_;                                            \
    y1 = (r_ - y0) - w_;                                     \
  } while (0)

#define TIP_KERNELS(T, y0, y1, s, c)                                                                        \
  do {                                                                                                      \
    T z_ = (y0) * (y0), w_ = z_ * z_;                                                                       \
    T rs_ = tip_S2 + z_ * (tip_S3 + z_ * tip_S4) + z_ * w_ * (tip_S5 + z_ * tip_S6);                        \
    T v_ = z_ * (y0);                                                                                       \
    s = (y0) - ((z_ * (0.5 * (y1) - v_ * rs_) - (y1)) - v_ * tip_S1);                                       \
    T rc_ = z_ * (tip_C1 + z_ * (tip_C2 + z_ * tip_C3)) + w_ * w_ * (tip_C4 + z_ * (tip_C5 + z_ * tip_C6)); \
    T hz_ = 0.5 * z_, one_ = 1.0 - hz_;                                                                     \
    c = one_ + (((1.0 - one_) - hz_) + (z_ * rc_ - (y0) * (y1)));                                           \
  } while (0)

/* the bits of a double, and the double of bits (the sign flips and selections below are on them) */
static inline uint64_t tip_bits(double x) {
  uint64_t b;
  memcpy(&b, &x, sizeof b);
  return b;
}
static inline double tip_from_bits(uint64_t b) {
  double x;
  memcpy(&x, &b, sizeof x);
  return x;
}

/* sin x and cos x of a scalar, *s and *c */
static inline void tip_sincos(double x, double *s, double *c) {
  double n_real, y0, y1, ks, kc;
  TIP_REDUCE(double, x, n_real, y0, y1);
  TIP_KERNELS(double, y0, y1, ks, kc);
  uint64_t n = tip_bits(n_real); /* n mod 4 in its two lowest bits */
  /* sin: quadrant 0 ks, 1 kc, 2 -ks, 3 -kc; cos: 0 kc, 1 -ks, 2 -kc, 3 ks */
  double sin_mag = (n & 1) ? kc : ks, cos_mag = (n & 1) ? ks : kc;
  *s = tip_from_bits(tip_bits(sin_mag) ^ ((n & 2) << 62));
  *c = tip_from_bits(tip_bits(cos_mag) ^ (((n + 1) & 2) << 62));
  if (!(fabs(x) <= TIP_TRIG_REDUCE_MAX)) { /* large, NaN or infinite: libm's */
    *s = sin(x);
    *c = cos(x);
  }
}
static inline double tip_sin(double x) {
  double s, c;
  tip_sincos(x, &s, &c);
  return s;
}
static inline double tip_cos(double x) {
  double s, c;
  tip_sincos(x, &s, &c);
  return c;
}

/* The same on the four lanes, in one pass of vector operations; a lane out of the reduction's range then takes
   libm's values, as the scalar function does. Sin and cos of one argument are the same straight-line code up to their
   last selection, so the compiler computes it once for both. Always inlined: a lane function is compiled for AVX and
   for SSE2 (TIP_LANES_CLONES), and a call with a vector argument between code of the two would not agree on how the
   vector is passed. */
typedef uint64_t tip_lanes_bits __attribute__((vector_size(sizeof(tip_lanes))));
#define TIP_LANES_INLINE static inline __attribute__((always_inline))

TIP_LANES_INLINE void tip_lanes_sincos(tip_lanes x, tip_lanes *s, tip_lanes *c) {
  tip_lanes n_real, y0, y1, ks, kc;
  TIP_REDUCE(tip_lanes, x, n_real, y0, y1);
  TIP_KERNELS(tip_lanes, y0, y1, ks, kc);
  tip_lanes_bits n = (tip_lanes_bits)n_real, ks_bits = (tip_lanes_bits)ks, kc_bits = (tip_lanes_bits)kc;
  tip_lanes_bits odd = -(n & 1); /* all ones where n is odd */
  tip_lanes_bits sin_mag = (kc_bits & odd) | (ks_bits & ~odd), cos_mag = (ks_bits & odd) | (kc_bits & ~odd);
  *s = (tip_lanes)(sin_mag ^ ((n & 2) << 62));
  *c = (tip_lanes)(cos_mag ^ (((n + 1) & 2) << 62));
  for (int l = 0; l < (int)(sizeof(tip_lanes) / sizeof(double)); l++)
    if (!(fabs(x[l]) <= TIP_TRIG_REDUCE_MAX)) {
      (*s)[l] = sin(x[l]);
      (*c)[l] = cos(x[l]);
    }
}
TIP_LANES_INLINE tip_lanes tip_lanes_sin(tip_lanes x) {
  tip_lanes s, c;
  tip_lanes_sincos(x, &s, &c);
  return s;
}
TIP_LANES_INLINE tip_lanes tip_lanes_cos(tip_lanes x) {
  tip_lanes s, c;
  tip_lanes_sincos(x, &s, &c);
  return c;
}

/* sqrt and tan on the lanes: one correctly rounded (sqrt) or libm (tan) call per lane. */
static inline tip_lanes tip_lanes_sqrt(tip_lanes x) {
  return (tip_lanes){sqrt(x[0]), sqrt(x[1]), sqrt(x[2]), sqrt(x[3])};
}
static inline tip_lanes tip_lanes_tan(tip_lanes x) { return (tip_lanes){tan(x[0]), tan(x[1]), tan(x[2]), tan(x[3])}; }

#endif /* TIP_MATH_H */
