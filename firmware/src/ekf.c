#include "ekf.h"

#include <string.h>

#include "ekf_model.h"
#include "ekf_params.h"
#include "finite.h"

/* The estimate as an unevaluated sum x_hi + x_lo of two floats (|x_lo| <= ulp(x_hi) / 2): the generated
 * functions return increments, which are added with an error-free two-sum, so the stored state keeps about
 * 48 bits instead of 24. x_hi is the estimate rounded to float, what ekf_state() hands out. */
static float x_hi[EKF_N_AUG];
static float x_lo[EKF_N_AUG];
static float p_tri[EKF_N_TRI];
static const float p0_tri[EKF_N_TRI] = EKF_P0_TRI;

/* Work arrays of the generated functions, sized by the generator (no dynamic allocation). */
#define MAX2(a, b) ((a) > (b) ? (a) : (b))
static casadi_real work_w[MAX2(EKF_PRED_SZ_W, EKF_UPD_SZ_W)];
static casadi_int work_iw[MAX2(EKF_PRED_SZ_IW, EKF_UPD_SZ_IW)];

/* (hi, lo) += d for n components: Knuth's two-sum of hi + d (exact, any magnitudes), the old lo added to its
 * error, then a fast two-sum renormalises so that hi = fl(hi + lo). Needs round-to-nearest and no
 * reassociation (no -ffast-math), which both the soft-float target and the host build keep. */
static void add_compensated(float *hi, float *lo, const float *d, int n)
{
    for (int i = 0; i < n; i++) {
        const float s = hi[i] + d[i];
        const float bp = s - hi[i];
        const float err = (hi[i] - (s - bp)) + (d[i] - bp) + lo[i];
        const float h = s + err;
        lo[i] = err - (h - s);
        hi[i] = h;
    }
}

void ekf_reset(const float x0[EKF_NX])
{
    memcpy(x_hi, x0, sizeof x_hi);
    memset(x_lo, 0, sizeof x_lo);
    memcpy(p_tri, p0_tri, sizeof p_tri);
}

void ekf_predict(float u)
{
    float dx[3];
    float p_next[EKF_N_TRI];
    const casadi_real *arg[EKF_PRED_SZ_ARG] = {x_hi, p_tri, &u};
    casadi_real *res[EKF_PRED_SZ_RES] = {dx, p_next};
    (void)ekf_pred(arg, res, work_iw, work_w, 0);
    add_compensated(x_hi, x_lo, dx, 3);
    memcpy(p_tri, p_next, sizeof p_tri);
}

int ekf_update(const float y[2])
{
    /* Innovation from the two-float state: y - x_hi is exact for y within a factor 2 of x_hi (Sterbenz). */
    const float e[2] = {(y[0] - x_hi[0]) - x_lo[0], (y[1] - x_hi[1]) - x_lo[1]};
    float dx[EKF_N_AUG];
    float p_next[EKF_N_TRI];
    const casadi_real *arg[EKF_UPD_SZ_ARG] = {p_tri, e};
    casadi_real *res[EKF_UPD_SZ_RES] = {dx, p_next};
    (void)ekf_upd(arg, res, work_iw, work_w, 0);
    float hi[EKF_N_AUG];
    float lo[EKF_N_AUG];
    memcpy(hi, x_hi, sizeof hi);
    memcpy(lo, x_lo, sizeof lo);
    add_compensated(hi, lo, dx, EKF_N_AUG);
    if (!f32_all_finite(hi, EKF_N_AUG) || !f32_all_finite(lo, EKF_N_AUG) || !f32_all_finite(p_next, EKF_N_TRI)) {
        return -1;
    }
    memcpy(x_hi, hi, sizeof x_hi);
    memcpy(x_lo, lo, sizeof x_lo);
    memcpy(p_tri, p_next, sizeof p_tri);
    return 0;
}

const float *ekf_state(void)
{
    return x_hi;
}

const float *ekf_covariance(void)
{
    return p_tri;
}
