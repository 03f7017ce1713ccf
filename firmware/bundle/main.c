/* Example: the certified estimator and controller on a stream of measurements (stdin -> stdout).
 * Input: the initial estimate "theta phi psi E0 v0" [rad, rad, rad, -, m/s], then one line per step t_e:
 * "ctrl y_theta y_phi", ctrl = 1 on the steps where the controller is due (every t_c), y [rad].
 * Output per step: "k ok u u_prev x_hat[0..4]" (hexadecimal floats, exact) or "k nack <reason>". */
#include <math.h>
#include <stdio.h>

#include "finite.h"
#include "node.h"
#include "protocol.h"

int main(void)
{
    float x0[EKF_NX];
    for (int i = 0; i < EKF_NX; i++) {
        if (scanf("%f", &x0[i]) != 1 || !f32_finite(x0[i])) {
            return 2; /* the firmware answers a RESET like this with NACK_BAD_VALUE */
        }
    }
    node_reset(x0);
    uint32_t k = 0u;
    int ctrl;
    float y[2];
    while (scanf("%d %f %f", &ctrl, &y[0], &y[1]) == 3) {
        node_out out;
        unsigned reason = 0u;
        if (!f32_finite(y[0]) || !f32_finite(y[1])) {
            reason = NACK_BAD_VALUE;
        } else if (fabsf(y[0]) > STEP_Y_ABS_MAX || fabsf(y[1]) > STEP_Y_ABS_MAX) {
            reason = NACK_OUT_OF_RANGE;
        } else if (node_step(k, ctrl != 0, y, &out) != 0) {
            reason = NACK_BAD_VALUE;
        }
        if (reason != 0u) { /* the firmware NACKs such a STEP and waits for step k again */
            printf("%lu nack %u\n", (unsigned long)k, reason);
            continue;
        }
        printf("%lu ok %a %a", (unsigned long)k, (double)out.u, (double)out.u_prev);
        for (int i = 0; i < EKF_NX; i++) {
            printf(" %a", (double)out.x_hat[i]);
        }
        printf("\n");
        k++;
    }
    return 0;
}
