/* Float32 EKF on [theta, phi, psi, E0, v0] around the CasADi-generated ekf_pred / ekf_upd. The estimate is
 * kept as a two-float sum hi + lo (compensated accumulation of the increments, see ekf.c), so the rounding of
 * large angles does not accumulate into v0; ekf_state() returns hi, the estimate rounded to float. */
#ifndef EKF_H
#define EKF_H

#include <stdint.h>

#define EKF_NX 5

/* Starts the filter at x0 with P = P0 (generated). */
void ekf_reset(const float x0[EKF_NX]);
/* Time update over t_e with input u held: x = f(x, u), P = F P F' + Q. */
void ekf_predict(float u);
/* Measurement update with y = [theta, phi] (Joseph form). Returns 0, or -1 if the result is not finite
 * (the state is then left unchanged). */
int ekf_update(const float y[2]);
/* Current estimate and packed lower triangle of P (15 floats, column by column). */
const float *ekf_state(void);
const float *ekf_covariance(void);

#endif
