/*
 * native_loop.c: the closed loop of a HIL campaign's runs with the firmware's computation on the host
 * (towkite.embedded.native.NativeLoop). Compiled into the firmware's host library (build_host_library with the loop):
 * the firmware's node_reset and node_step where the image under QEMU would run them, and the plant's RK4 step of
 * towkite.sim.plant (CasADi's C of plant_step, compiled apart with the flags that give CasADi's virtual machine's
 * numbers, towkite.compiled) through a function pointer. Per run r and step k, as towkite.sim.closed_loop.simulate_run
 * does it: y = x[0:2] + noise (double), the STEP handler's checks of y as floats, node_step(k, control_now, y), the
 * true thrust and height at (x, u) (CasADi's C of true_thrust_height, compiled alike, through a pointer) and
 * x = plant_step(x, u, E0, k t_e, wind).
 */
#include <math.h>
#include <stdint.h>
#include <string.h>

#include "node.h"

/* CasADi's calling convention of a generated function (casadi_int is long long there). */
typedef int (*casadi_fn)(const double **arg, double **res, long long *iw, double *w, int mem);

/* Failures, in *fail = {code, run, step}. */
enum { NATIVE_OK = 0, NATIVE_Y_NOT_FINITE = 1, NATIVE_Y_OUT_OF_RANGE = 2, NATIVE_NODE_FAILED = 3,
       NATIVE_PLANT_NOT_FINITE = 4, NATIVE_BAD_ARGUMENT = 5 };

#define NATIVE_Y_ABS_MAX 1000.0f /* STEP_Y_ABS_MAX of the firmware's STEP handler [rad] */

/*
 * Fly `runs` runs of n_steps plant steps each, the controller every control_every steps.
 *   plant, iw, w    plant_step and its integer and real work arrays (sizes from plant_step_work)
 *   thrust_height, iw_th, w_th  true_thrust_height (x, u, E0, v0 -> T_F [N], h [m]) and its work arrays
 *   x0   [runs][3]  true initial states [rad];  x0_hat [runs][5] initial estimates (float, as the RESET frame)
 *   E0   [runs]     true glide ratios;          wind [runs][4] (v_m, v_A, v_f, v_off)
 *   noise [runs][n_steps][2]  measurement noise, noise_std included [rad]
 *   v0   [runs][n_steps]      true wind speed at each step [m/s] (the thrust's)
 * Out, per run and step: state [3] (before the step), y [2], u, u_prev, x_hat [5] (the firmware's floats, as
 * doubles), thrust [N] and height [m] at the state and u.
 * Returns NATIVE_OK, or the failure code with fail = {code, run, step} (the arrays are then filled up to there).
 */
__attribute__((visibility("default"))) int native_fly_runs(
    int runs, int n_steps, int control_every, double t_e, void *plant, long long *iw, double *w, void *thrust_height,
    long long *iw_th, double *w_th, const double *x0, const float *x0_hat, const double *E0, const double *wind,
    const double *noise, const double *v0, double *state, double *y, double *u, double *u_prev, double *x_hat,
    double *thrust, double *height, int *fail) {
  casadi_fn step = (casadi_fn)plant, true_thrust_height = (casadi_fn)thrust_height;
  fail[0] = NATIVE_OK, fail[1] = -1, fail[2] = -1;
  if (runs < 0 || n_steps < 1 || control_every < 1 || !step || !true_thrust_height) {
    fail[0] = NATIVE_BAD_ARGUMENT;
    return NATIVE_BAD_ARGUMENT;
  }
  for (int r = 0; r < runs; r++) {
    double x[3] = {x0[3 * r], x0[3 * r + 1], x0[3 * r + 2]};
    node_reset(x0_hat + 5 * r);
    for (int k = 0; k < n_steps; k++) {
      const long i = (long)r * n_steps + k;
      const double y0 = x[0] + noise[2 * i], y1 = x[1] + noise[2 * i + 1];
      memcpy(state + 3 * i, x, sizeof x);
      y[2 * i] = y0;
      y[2 * i + 1] = y1;
      const float yf[2] = {(float)y0, (float)y1};
      int code = NATIVE_OK;
      if (!isfinite(yf[0]) || !isfinite(yf[1]))
        code = NATIVE_Y_NOT_FINITE;
      else if (fabsf(yf[0]) > NATIVE_Y_ABS_MAX || fabsf(yf[1]) > NATIVE_Y_ABS_MAX)
        code = NATIVE_Y_OUT_OF_RANGE;
      node_out out;
      if (code == NATIVE_OK && node_step((uint32_t)k, k % control_every == 0, yf, &out) != 0) code = NATIVE_NODE_FAILED;
      if (code == NATIVE_OK) {
        const double u_applied = (double)out.u, t0 = (double)k * t_e;
        u[i] = u_applied;
        u_prev[i] = (double)out.u_prev;
        for (int j = 0; j < 5; j++) x_hat[5 * i + j] = (double)out.x_hat[j];
        const double *arg_th[4] = {x, &u_applied, E0 + r, v0 + i};
        double *res_th[2] = {thrust + i, height + i};
        true_thrust_height(arg_th, res_th, iw_th, w_th, 0);
        double x_next[3];
        const double *arg[5] = {x, &u_applied, E0 + r, &t0, wind + 4 * r};
        double *res[1] = {x_next};
        step(arg, res, iw, w, 0);
        if (!isfinite(x_next[0]) || !isfinite(x_next[1]) || !isfinite(x_next[2]))
          code = NATIVE_PLANT_NOT_FINITE;
        memcpy(x, x_next, sizeof x);
      }
      if (code != NATIVE_OK) {
        fail[0] = code, fail[1] = r, fail[2] = k;
        return code;
      }
    }
  }
  return NATIVE_OK;
}
