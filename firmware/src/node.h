/* One step of the estimator and controller, exactly as the host's output feedback orders it:
 * step k > 0 predicts with the input applied on the previous step, every step updates with y_k,
 * and if the controller is due it runs on the updated estimate with u_prev = the input applied last;
 * the new input is held until the next controller call. */
#ifndef NODE_H
#define NODE_H

#include <stdint.h>

#include "ekf.h"

typedef struct {
    float u;             /* input applied on [t_k, t_k + t_e) */
    float u_prev;        /* input applied before the latest controller call */
    float x_hat[EKF_NX]; /* estimate after the update with y_k */
    uint32_t ticks_ekf;
    uint32_t ticks_nn;   /* 0 where the controller was not due */
} node_out;

/* Starts a run: the filter at x0, u = u_prev = 0. */
void node_reset(const float x0[EKF_NX]);
/* Processes step k (k = 0 right after node_reset). Returns 0, or -1 if the EKF produced a non-finite
 * result (the update is then not applied) or the network met a non-finite value (u and u_prev are then
 * left as they were); the caller answers -1 with NACK_BAD_VALUE. */
int node_step(uint32_t k, int control_now, const float y[2], node_out *out);

#endif
