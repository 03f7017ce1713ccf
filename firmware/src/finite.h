/* Finiteness of single-precision values, the one home of the test for the whole firmware (NaN and
 * infinity are "not finite"). Two spellings of the same predicate, kept because each compiles to the code
 * its callers have always had:
 *   f32_finite          by arithmetic: v - v is NaN exactly when v is NaN or infinite (soft-float calls);
 *   f32_bits_not_finite from the exponent bits, without a soft-float call (the network's hot path).
 * Using one spelling everywhere would change the firmware images. */
#ifndef FINITE_H
#define FINITE_H

#include <stdint.h>
#include <string.h>

/* 1 if v is neither NaN nor infinite. */
static inline int f32_finite(float v)
{
    const float d = v - v;
    return d == d;
}

/* 1 if all n values of v are finite (stops at the first that is not). */
static inline int f32_all_finite(const float *v, int n)
{
    for (int i = 0; i < n; i++) {
        if (!f32_finite(v[i])) {
            return 0;
        }
    }
    return 1;
}

/* 1 if x is NaN or infinite, from its bits (no soft-float call). */
static inline int f32_bits_not_finite(float x)
{
    uint32_t bits;
    memcpy(&bits, &x, 4);
    return (bits & 0x7FFFFFFFu) >= 0x7F800000u;
}

#endif
