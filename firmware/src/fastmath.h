/* Compact single-precision sin, cos and tan for the moderate arguments of the kite model (|x| < 8000).
 * The firmware compiles the generated EKF with `-include fastmath.h`, so its sinf/cosf/tanf calls land
 * here instead of newlib's (which carries a 2 kB large-argument reduction the model never needs). */
#ifndef FASTMATH_H
#define FASTMATH_H

#include <math.h> /* first, so that the macros below do not touch its declarations */

float fm_sinf(float x);
float fm_cosf(float x);
float fm_tanf(float x);

#define sinf fm_sinf
#define cosf fm_cosf
#define tanf fm_tanf

#endif
