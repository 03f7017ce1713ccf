#include "controller.h"

#include <math.h>

#include "nn.h"
#include "nn_config.h"

#ifndef NN_FIXED
#define NN_FIXED 0
#endif

#define PI_F 3.14159265358979323846f
#define TWO_PI_F 6.28318530717958647692f

float wrap_pi(float psi)
{
    if (psi >= -PI_F && psi < PI_F) {
        return psi;
    }
    float t = psi + PI_F;
    t = t - TWO_PI_F * floorf(t / TWO_PI_F);
    t = t - PI_F;
    return (t >= PI_F) ? -PI_F : t;
}

int controller_eval(const float *x_hat, float u_prev, float *u)
{
    float f[NN_N_IN];
    f[0] = x_hat[0];
    f[1] = x_hat[1];
    f[2] = NN_WRAP_PSI ? wrap_pi(x_hat[2]) : x_hat[2];
#if NN_USE_U_PREV
    f[3] = u_prev;
#else
    (void)u_prev;
#endif
#if NN_FIXED
    return nn_forward_q15(f, u);
#else
    return nn_forward_f32(f, u);
#endif
}
