/* The approximate robust NMPC: a tanh MLP on [theta_hat, phi_hat, psi_hat (, u_prev)]. */
#ifndef NN_H
#define NN_H

#include <stdint.h>

#define NN_OK 0
#define NN_ERR_NOT_FINITE (-1) /* a feature or the result is NaN or infinite: *u is left unchanged */

/* Float32 network with a piecewise-cubic tanh; input: raw features; *u: output clipped to +-u_max.
 * Returns NN_OK or NN_ERR_NOT_FINITE. */
int nn_forward_f32(const float *features, float *u);
/* Q15 fixed-point network (int16 weights, int64 accumulation, tanh table); same interface. */
int nn_forward_q15(const float *features, float *u);
/* The tanh used by nn_forward_f32 (exposed for tests); NaN in, NaN out. */
float nn_tanhf(float x);

#endif
