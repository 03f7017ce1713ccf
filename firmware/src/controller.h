/* Features of the network from the estimate, and the network selected at build time (NN_FIXED). */
#ifndef CONTROLLER_H
#define CONTROLLER_H

/* u for the estimate x_hat[5] and the input applied last; psi_hat wrapped into [-pi, pi) if configured. */
float controller_eval(const float *x_hat, float u_prev);
/* psi wrapped into [-pi, pi). */
float wrap_pi(float psi);

#endif
