/* Features of the network from the estimate, and the network selected at build time (NN_FIXED). */
#ifndef CONTROLLER_H
#define CONTROLLER_H

/* *u for the estimate x_hat[EKF_NX] and the input applied last; psi_hat wrapped into [-pi, pi) if configured.
 * Returns NN_OK (0), or NN_ERR_NOT_FINITE if the network met a non-finite value (*u is then unchanged). */
int controller_eval(const float *x_hat, float u_prev, float *u);
/* psi wrapped into [-pi, pi). */
float wrap_pi(float psi);

#endif
