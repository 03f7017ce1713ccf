#include "ekf.h"

#include <string.h>

#include "ekf_model.h"
#include "ekf_params.h"

static float x_est[EKF_N_AUG];
static float p_tri[EKF_N_TRI];
static const float p0_tri[EKF_N_TRI] = EKF_P0_TRI;

/* Work arrays of the generated functions, sized by the generator (no dynamic allocation). */
#define MAX2(a, b) ((a) > (b) ? (a) : (b))
static casadi_real work_w[MAX2(EKF_PRED_SZ_W, EKF_UPD_SZ_W)];
static casadi_int work_iw[MAX2(EKF_PRED_SZ_IW, EKF_UPD_SZ_IW)];

static int all_finite(const float *v, int n)
{
    for (int i = 0; i < n; i++) {
        float d = v[i] - v[i];
        if (d != d) { /* NaN or infinity */
            return 0;
        }
    }
    return 1;
}

void ekf_reset(const float x0[EKF_NX])
{
    memcpy(x_est, x0, sizeof x_est);
    memcpy(p_tri, p0_tri, sizeof p_tri);
}

void ekf_predict(float u)
{
    float x_next[EKF_N_AUG];
    float p_next[EKF_N_TRI];
    const casadi_real *arg[EKF_PRED_SZ_ARG] = {x_est, p_tri, &u};
    casadi_real *res[EKF_PRED_SZ_RES] = {x_next, p_next};
    (void)ekf_pred(arg, res, work_iw, work_w, 0);
    memcpy(x_est, x_next, sizeof x_est);
    memcpy(p_tri, p_next, sizeof p_tri);
}

int ekf_update(const float y[2])
{
    float x_next[EKF_N_AUG];
    float p_next[EKF_N_TRI];
    const casadi_real *arg[EKF_UPD_SZ_ARG] = {x_est, p_tri, y};
    casadi_real *res[EKF_UPD_SZ_RES] = {x_next, p_next};
    (void)ekf_upd(arg, res, work_iw, work_w, 0);
    if (!all_finite(x_next, EKF_N_AUG) || !all_finite(p_next, EKF_N_TRI)) {
        return -1;
    }
    memcpy(x_est, x_next, sizeof x_est);
    memcpy(p_tri, p_next, sizeof p_tri);
    return 0;
}

const float *ekf_state(void)
{
    return x_est;
}

const float *ekf_covariance(void)
{
    return p_tri;
}
