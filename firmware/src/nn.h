/* The approximate robust NMPC: a tanh MLP on [theta_hat, phi_hat, psi_hat (, u_prev)]. */
#ifndef NN_H
#define NN_H

/* Float32 network with a rational tanh; input: raw features, output: u clipped to +-u_max. */
float nn_forward_f32(const float *features);
/* Q15 fixed-point network (int16 weights, int64 accumulation, tanh table); same interface. */
float nn_forward_q15(const float *features);
/* The rational tanh used by nn_forward_f32 (exposed for tests). */
float nn_tanhf(float x);

#endif
