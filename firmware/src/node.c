#include "node.h"

#include <string.h>

#include "controller.h"
#include "ekf.h"
#include "systick.h"

static float u_applied;
static float u_before_call;

void node_reset(const float x0[EKF_NX])
{
    ekf_reset(x0);
    u_applied = 0.0f;
    u_before_call = 0.0f;
}

int node_step(uint32_t k, int control_now, const float y[2], node_out *out)
{
    const uint32_t t0 = systick_now();
    if (k > 0u) {
        ekf_predict(u_applied);
    }
    int rc = ekf_update(y);
    const uint32_t t1 = systick_now();
    uint32_t t2 = t1;
    if (rc == 0 && control_now) {
        float u = u_applied;
        rc = controller_eval(ekf_state(), u_applied, &u);
        if (rc == 0) {
            u_before_call = u_applied;
            u_applied = u;
        }
        t2 = systick_now();
    }
    out->u = u_applied;
    out->u_prev = u_before_call;
    memcpy(out->x_hat, ekf_state(), sizeof out->x_hat);
    out->ticks_ekf = systick_elapsed(t0, t1);
    out->ticks_nn = control_now ? systick_elapsed(t1, t2) : 0u;
    return rc;
}
