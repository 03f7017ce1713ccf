/*
 * tree_ip.h: the interface of tree_ip, a primal-dual interior-point solver for the towing kite's scenario-tree OCP
 * (towkite.nmpc.tree_ip). This header is the library's ABI: the structs a caller fills and reads, the status codes,
 * and the four stage functions of the formulation the library calls, which are generated into a unit of their own.
 *
 * The problem, per scenario s = 0..3 (tree_ip.c gives the algorithm):
 *
 *   min  sum_s sum_{k<N} l(xi^s_k, v^s_k) + l_N(xi^s_N)
 *   s.t. xi^s_{k+1} = f_s(xi^s_k, v^s_k), c_s(xi^s_k, v^s_k) >= 0, simple bounds on xi (k >= 1) and v,
 *        xi^s_0 fixed, u^s_0 = u_0 shared by all s (robust horizon 1)
 *
 * with the chain state xi = (theta, phi, psi, u_prev) and the input v = (u, sigma).
 *
 * Use (HPIPM's pattern: one memory block, owned by the caller, that the library lays its workspace out in; no
 * allocation and nothing to free):
 *
 *   size_t bytes = tip_memsize(N, max_iter);        the workspace of horizon N, for solves of <= max_iter iterations
 *   void *mem = ...;                                 bytes bytes, aligned to TIP_MEM_ALIGN
 *   tip_workspace_t *ws;  tip_create(N, max_iter, mem, &ws);
 *   tip_options_t opt;    tip_default_options(&opt);  opt.tol = ...;
 *   tip_solve(ws, z, &data, &opt, &stats);          z: the guess in, the solution out
 *
 * The fields of tip_data_t, tip_options_t and tip_stats_t are each listed once (the TIP_*_FIELDS tables), which
 * define the structs and the layout table tip_fields returns, so that a foreign mirror of the structs (ctypes) can be
 * checked field by field: name, type, offset and size.
 */
#ifndef TREE_IP_H
#define TREE_IP_H

#include <stddef.h>

#define TIP_EXPORT __attribute__((visibility("default")))

/* Scenarios of the tree: the four chains. */
#define TIP_NS 4
/* Slots of a stage vector z = (xi, v): the chain state xi = (theta, phi, psi, u_prev), the input v = (u, sigma). */
enum { TIP_Z_THETA, TIP_Z_PHI, TIP_Z_PSI, TIP_Z_UPREV, TIP_Z_U, TIP_Z_SIGMA, TIP_NZ };
enum {
  TIP_NX = TIP_Z_UPREV,   /* kite states (theta, phi, psi), the slots 0 .. TIP_NX - 1 */
  TIP_NXI = TIP_Z_U,      /* chain-state slots; v starts here */
  TIP_NV = TIP_NZ - TIP_NXI /* input slots */
};
/* Alignment of the workspace block [bytes]. */
#define TIP_MEM_ALIGN 64
/* Largest horizon a workspace is laid out for. */
#define TIP_MAX_HORIZON 1000000

/* ---- status codes --------------------------------------------------------------------------------------------- */

/* The status codes and the names recorded for them: the one table of both (TIP_SOLVED first, 0). */
#define TIP_STATUS_TABLE(X)                       \
  X(TIP_SOLVED, "Solve_Succeeded")                \
  X(TIP_MAX_ITER, "Maximum_Iterations_Exceeded")  \
  X(TIP_LINE_SEARCH_FAILED, "Line_Search_Failed") \
  X(TIP_NON_FINITE, "Non_Finite_Or_Singular")     \
  X(TIP_INVALID_HORIZON, "Invalid_Horizon")       \
  X(TIP_INVALID_OPTIONS, "Invalid_Options")       \
  X(TIP_MISALIGNED_MEMORY, "Misaligned_Memory")
#define TIP_STATUS_ENUM(code, name) code,
typedef enum { TIP_STATUS_TABLE(TIP_STATUS_ENUM) TIP_STATUS_COUNT } tip_status_t;
#undef TIP_STATUS_ENUM

/* ---- the structs of a solve ----------------------------------------------------------------------------------- */

/* X(type, name, array dimensions or nothing): the fields of each struct in their order. */

/* Problem data of a solve. */
#define TIP_DATA_FIELDS(X)                                                                     \
  X(double, scenario, [TIP_NS][2]) /* (E0 [-], v0 [m/s]) per scenario */                       \
  X(double, x_lower, [TIP_NX])     /* kite-state bounds on the stages k >= 1 [rad] */           \
  X(double, x_upper, [TIP_NX])                                                                 \
  X(double, u_max, )               /* input bound, |u| <= u_max [-] */                         \
  X(double, eta, )                 /* height backoff [m] */

/* Options of a solve: the caller's four (tol, mu_init, bound_push, max_iter), warm_duals, and the algorithmic
   constants of IPOPT's method (Waechter & Biegler 2006; IPOPT's option names where it has one), which
   tip_default_options sets to IPOPT's values, but for mu_min_divisor and alpha_min_floor (this solver's own) and
   max_hessian_perturbation (1e40 here, 1e20 in IPOPT). tip_solve refuses options outside their ranges
   (TIP_INVALID_OPTIONS): the factors in (0, 1) where they shrink and above 1 where they grow, the rest positive,
   bound_push below 1, eta_phi below 0.5, kappa_sigma above 4, max_iter in [0, the workspace's]. */
#define TIP_OPTIONS_FIELDS(X)                                                                                      \
  X(double, tol, )                           /* convergence tolerance of the scaled KKT error */                   \
  X(double, mu_init, )                       /* initial barrier parameter */                                       \
  X(double, bound_push, )                    /* IPOPT's bound_push (= bound_frac) of the initial point, slacks */  \
  X(double, mu_linear_decrease_factor, )     /* kappa_mu: mu <- max(mu_min, min(kappa_mu mu, mu^theta_mu)) */      \
  X(double, mu_superlinear_decrease_power, ) /* theta_mu */                                                        \
  X(double, barrier_tol_factor, )            /* kappa_eps: a barrier problem is left at error <= kappa_eps mu */   \
  X(double, mu_min_divisor, )                /* mu_min = tol / mu_min_divisor */                                   \
  X(double, tau_min, )                       /* fraction to the boundary: tau = max(tau_min, 1 - mu) */            \
  X(double, kappa_sigma, )                   /* multipliers stay within [mu / (kappa_sigma s), kappa_sigma mu / s] \
                                                (> 4, the safeguard's shortcut relies on it) */                    \
  X(double, s_max, )                         /* scaling threshold s_max of the dual and complementarity errors */  \
  X(double, gamma_theta, )                   /* filter margins gamma_theta, gamma_phi */                           \
  X(double, gamma_phi, )                                                                                           \
  X(double, delta, )                         /* switching condition: alpha (-D)^s_phi > delta theta^s_theta */     \
  X(double, s_phi, )                                                                                               \
  X(double, s_theta, )                                                                                             \
  X(double, eta_phi, )                       /* Armijo factor of the objective decrease */                         \
  X(double, alpha_min_frac, )                /* the smallest step is alpha_min_frac times IPOPT's estimate */      \
  X(double, alpha_min_floor, )               /* ... and at least this */                                           \
  X(double, theta_max_fact, )                /* theta_max = theta_max_fact max(1, theta_0) */                      \
  X(double, theta_min_fact, )                /* theta_min = theta_min_fact max(1, theta_0) */                      \
  X(double, first_hessian_perturbation, )    /* inertia correction: the first shift */                             \
  X(double, min_hessian_perturbation, )      /* smallest shift from the last one (delta_last / dec_divisor) */     \
  X(double, max_hessian_perturbation, )      /* beyond this shift: TIP_NON_FINITE */                               \
  X(double, perturb_inc_fact_first, )        /* the shift's growth while no shift has succeeded yet */             \
  X(double, perturb_inc_fact, )              /* the shift's growth after one has */                                \
  X(double, perturb_dec_divisor, )           /* the first shift tried is delta_last / perturb_dec_divisor */       \
  X(int, max_iter, )                         /* iteration limit, <= the workspace's (tip_create) */                \
  X(int, warm_duals, ) /* 1: start the multipliers from the stored ones, when they are stored */

/* Outcome of a solve. */
#define TIP_STATS_FIELDS(X)                                                                         \
  X(int, status, )              /* a tip_status_t */                                                \
  X(int, iterations, )          /* iterations taken */                                              \
  X(double, objective, )        /* cost at the solution */                                          \
  X(double, mu_final, )         /* barrier parameter at the end */                                  \
  X(double, kkt_error, )        /* scaled KKT error at the end */                                   \
  X(int, inertia_corrections, ) /* Newton systems regularised for their inertia */                  \
  X(int, backtracks, )          /* line-search step halvings */                                     \
  X(int, warm_duals, )          /* 1: this solve started from the stored multipliers */             \
  X(int, mu_init_iterations, )  /* iterations spent on the first barrier problem (at mu_init) */     \
  X(int, derivative_passes, )   /* evaluations of every stage's values and derivatives */           \
  X(int, value_passes, )        /* evaluations of every stage's values alone (initial slacks, trials) */

#define TIP_FIELD(type, name, dims) type name dims;
typedef struct {
  TIP_DATA_FIELDS(TIP_FIELD)
} tip_data_t;
typedef struct {
  TIP_OPTIONS_FIELDS(TIP_FIELD)
} tip_options_t;
typedef struct {
  TIP_STATS_FIELDS(TIP_FIELD)
} tip_stats_t;
#undef TIP_FIELD

/* The structs of tip_fields. */
typedef enum { TIP_STRUCT_DATA, TIP_STRUCT_OPTIONS, TIP_STRUCT_STATS, TIP_STRUCT_COUNT } tip_struct_t;

/* A field of one of them: its name, element type ("double" or "int"), offset and size [bytes]. */
typedef struct {
  const char *name;
  const char *type;
  size_t offset;
  size_t size;
} tip_field_t;

/* ---- the workspace -------------------------------------------------------------------------------------------- */

/* The solver's state, laid out by tip_create at the start of the caller's block, its arrays after it. The arrays are
   stage-major over TIP_NS * (N + 1) stages (stage k of chain s at s (N + 1) + k), [st][n] entries of n per stage. */
typedef struct {
  int N;
  int max_iter;            /* the filter's capacity: iterations of one solve */
  tip_data_t data;         /* of the solve in progress */
  tip_options_t opt;
  /* iterate */
  double *z;       /* [st][NZ] = (xi, v) */
  double *t;       /* [st] slack of the height row */
  double *y;       /* [st] its multiplier */
  double *zl, *zu; /* [st][NZ] bound multipliers */
  double *pi;      /* [st][NXI] costate of the dynamics into stage k */
  /* values and derivatives at the iterate (tip_stages.c's outputs) */
  double *f, *J, *l, *gl, *c, *gc, *H;
  /* Newton system: condensed stage QPs, cost-to-go, feedback */
  double *Q, *q, *P, *p, *K, *kap;
  /* the barrier terms of the Newton system's iterate and mu: sig_l = zl / s_l, bar_l = mu / s_l of each lower bound
     with slack s_l (the same for upper bounds), sig_t = y / t, bar_t = mu / t of each height row */
  double *sig_l, *bar_l, *sig_u, *bar_u, *sig_t, *bar_t;
  /* the complementarity products the KKT error found at the iterate, n_products of them */
  double *products;
  long n_products;
  double root[(1 + TIP_NS) * (1 + TIP_NS)], rroot[1 + TIP_NS];
  /* step */
  double *dz, *dt, *dy, *dzl, *dzu, *pin;
  /* trial point, its multipliers, values and derivatives (accepted, they are the next iterate's) */
  double *z_t, *t_t, *f_t, *l_t, *c_t;
  double *pi_t, *y_t, *J_t, *gl_t, *gc_t, *H_t;
  /* filter: nfilter of max_iter entries (theta, phi) */
  int nfilter;
  double (*filter)[2];
  double theta_min, theta_max;
  double delta_last;
  /* multipliers at which the last successful solve left its first barrier problem (valid if duals_ok) */
  int duals_ok;
  double *d_y, *d_zl, *d_zu, *d_pi;
} tip_workspace_t;

/* ---- functions ------------------------------------------------------------------------------------------------ */

/* Bytes of the workspace of horizon N for solves of at most max_iter iterations; 0 if N is not in
   [1, TIP_MAX_HORIZON] or max_iter is negative. */
TIP_EXPORT size_t tip_memsize(int N, int max_iter);
/* Lay the workspace out in mem (tip_memsize(N, max_iter) bytes, aligned to TIP_MEM_ALIGN, zeroed here) and point *ws
   at it: TIP_SOLVED, or TIP_INVALID_HORIZON, TIP_INVALID_OPTIONS (max_iter < 0), TIP_MISALIGNED_MEMORY (*ws NULL). */
TIP_EXPORT int tip_create(int N, int max_iter, void *mem, tip_workspace_t **ws);
/* The default of every option (IPOPT's where it has the option: tol 1e-8, mu_init 0.1, bound_push 0.01, max_iter 3000
   as there), warm_duals 0. */
TIP_EXPORT void tip_default_options(tip_options_t *opt);
/* Solve from the primal guess z_io (TIP_NS x (N + 1) x TIP_NZ, stage-major; z[s][0][0:TIP_NXI] = xi_0 fixed,
   z[s][0][TIP_Z_U] the guess of u_0, replaced by its mean over s) and write the solution back into z_io; the outcome
   goes to *stats, its status (TIP_SOLVED, TIP_MAX_ITER, TIP_LINE_SEARCH_FAILED, TIP_NON_FINITE, or
   TIP_INVALID_OPTIONS, options out of their ranges, with z_io untouched) is also returned. */
TIP_EXPORT int tip_solve(tip_workspace_t *ws, double *z_io, const tip_data_t *data, const tip_options_t *opt,
                         tip_stats_t *stats);
/* The stored multipliers: forget them (the next solve starts from IPOPT's), their number of doubles (y, zl, zu, pi,
   stage-major), a copy out (returns whether they are valid), a copy in (valid if ok). */
TIP_EXPORT void tip_forget_duals(tip_workspace_t *ws);
TIP_EXPORT int tip_duals_size(const tip_workspace_t *ws);
TIP_EXPORT int tip_get_duals(const tip_workspace_t *ws, double *out);
TIP_EXPORT void tip_set_duals(tip_workspace_t *ws, const double *in, int ok);
/* The number of status codes, and the recorded name of one (NULL if there is no such code). */
TIP_EXPORT int tip_status_count(void);
TIP_EXPORT const char *tip_status_name(int code);
/* The fields of struct `which` into *fields and its size into *size; returns their number, -1 for no such struct. */
TIP_EXPORT int tip_fields(int which, const tip_field_t **fields, size_t *size);

/* For the tests: the multiplier safeguard, and the library's sin and cos, scalar and on four lanes. */
TIP_EXPORT double tip_multiplier_safeguard(double v, double mu, double s, double kappa_sigma);
TIP_EXPORT void tip_test_sincos(double x, double *s, double *c);
TIP_EXPORT void tip_test_lanes_sincos(const double *x, double *s, double *c);

/* ---- the stage functions (tip_stages.c, generated) ------------------------------------------------------------- */

/* Generated per formulation by towkite.nmpc.tree_ip with towkite.nmpc.lanes, in a unit of their own. Each evaluates
   stage k of the four chains in one call, chain s in SIMD lane s, with the same operations on each lane's numbers as
   CasADi's scalar code of the function: arg[s * n_in + i] is input i of chain s, res[s * n_out + j] its output j.

     ts_stage_lanes (xi, v, d, par, lam, y) -> (f, J, l, gl, c, gc, H)    dynamics, cost, height row, Hessian
     ts_val_lanes   (xi, v, d, par)         -> (f, l, c)                  the same values without derivatives
     ts_term_lanes  (z, d)                  -> (l, gl, H)                 the thrust term at stage N
     ts_tval_lanes  (z, d)                  -> (l)                        its value

   d = (E0, v0) is the scenario, par = (eta [m], 1 if the stage's thrust term counts else 0); towkite.nmpc.tree_ip's
   stage_functions documents the outputs. */
TIP_EXPORT void ts_stage_lanes(const double *const *arg, double *const *res);
TIP_EXPORT void ts_val_lanes(const double *const *arg, double *const *res);
TIP_EXPORT void ts_term_lanes(const double *const *arg, double *const *res);
TIP_EXPORT void ts_tval_lanes(const double *const *arg, double *const *res);

#endif /* TREE_IP_H */
