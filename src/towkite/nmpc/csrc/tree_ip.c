/*
 * tree_ip.c: a primal-dual interior-point method for the kite's scenario-tree OCP (towkite.nmpc.tree_ip).
 *
 * The generated stage functions (ts_stage, ts_val, ts_term, ts_tval) are prepended to this file by
 * towkite.nmpc.tree_ip; their signatures and outputs are documented there. The problem, per scenario s = 0..3:
 *
 *   min  sum_s sum_{k<N} l(xi^s_k, v^s_k) + l_N(xi^s_N)
 *   s.t. xi^s_{k+1} = f_s(xi^s_k, v^s_k)                        (dynamics, multipliers pi^s_{k+1})
 *        c_s(xi^s_k, v^s_k) >= 0, written c - t = 0, t >= 0     (soft height row, multiplier y^s_k)
 *        simple bounds on xi (k >= 1) and v                      (bound multipliers zl, zu)
 *        xi^s_0 fixed; u^s_0 = u_0 shared by all s (robust horizon 1)
 *
 * xi = [theta, phi, psi, u_prev], v = [u, sigma]. The algorithm is the one of IPOPT (Waechter & Biegler 2006)
 * that fatrop also implements: monotone barrier updates, fraction to the boundary, a filter line search,
 * inertia correction by a diagonal shift. The Newton step is a tree Riccati recursion: each scenario's
 * chain is eliminated backwards to its stage 1 and the shared root (u_0, sigma^0..3_0) is a 5 x 5 solve.
 * A successful solve keeps the multipliers (y, zl, zu, pi) at which it left its first barrier problem; a solve with
 * options.warm_duals starts from them shifted by one stage instead of IPOPT's initial multipliers.
 *
 * Interface (its structs are mirrored by ctypes structures in towkite.nmpc.tree_ip; tip_struct_sizes lets the
 * caller check them): tip_create and tip_free own the workspace; tip_solve takes a tip_data_t and a tip_options_t
 * and fills a tip_stats_t. tip_create and tip_solve return a tip_status_t, whose recorded name tip_status_name gives.
 */
#include <math.h>
#include <stddef.h>
#include <stdlib.h>
#include <string.h>

#define NS 4 /* scenarios */

/* Slots of a stage vector z = (xi, v): the chain state xi = (theta, phi, psi, u_prev), the input v = (u, sigma). */
enum { Z_THETA, Z_PHI, Z_PSI, Z_UPREV, Z_U, Z_SIGMA, NZ };
enum {
  NX = Z_UPREV, /* kite states (theta, phi, psi), the slots 0 .. NX - 1 */
  NXI = Z_U,    /* chain-state slots; v starts here */
  NV = NZ - NXI /* input slots */
};
/* Slots of v = z + NXI. */
enum { V_U = Z_U - NXI, V_SIGMA = Z_SIGMA - NXI };
/* Slots of the root step r = (du_0, dsigma^0..3_0). */
#define ROOT_U 0
#define ROOT_SIGMA(s) (1 + (s))
#define NROOT (1 + NS)
#define FILTER_MAX 512

/* The structure of the dynamics' Jacobian J = d f / d z (NXI x NZ), f = (x_next(theta, phi, psi, u), u): the rows
   of x_next depend on the kite states and u only (columns Z_UPREV and Z_SIGMA are zero), and the row of u_prev is
   the unit row of Z_U (checked when the stage functions are generated, towkite.nmpc.tree_ip). The loops below skip
   the zero terms and add the unit ones in the order of the full products, so they give the same numbers. */
#define JAC_COLS 4
static const int jac_col[JAC_COLS] = {Z_THETA, Z_PHI, Z_PSI, Z_U};

/* The status codes and the names recorded for them: the one table of both (TIP_SOLVED first, 0). */
#define TIP_STATUS_TABLE(X)                       \
  X(TIP_SOLVED, "Solve_Succeeded")                \
  X(TIP_MAX_ITER, "Maximum_Iterations_Exceeded")  \
  X(TIP_LINE_SEARCH_FAILED, "Line_Search_Failed") \
  X(TIP_NON_FINITE, "Non_Finite_Or_Singular")     \
  X(TIP_OUT_OF_MEMORY, "Out_Of_Memory")           \
  X(TIP_INVALID_HORIZON, "Invalid_Horizon")
#define TIP_STATUS_ENUM(code, name) code,
#define TIP_STATUS_NAME(code, name) name,
typedef enum { TIP_STATUS_TABLE(TIP_STATUS_ENUM) TIP_STATUS_COUNT } tip_status_t;
static const char *const tip_status_names[] = {TIP_STATUS_TABLE(TIP_STATUS_NAME)};

/* Problem data of a solve. */
typedef struct {
  double scenario[NS][2];          /* (E0 [-], v0 [m/s]) per scenario */
  double x_lower[NX], x_upper[NX]; /* kite-state bounds on the stages k >= 1 [rad] */
  double u_max;                    /* |u| <= u_max */
  double eta;                      /* height backoff [m] */
} tip_data_t;

/* Options of a solve. */
typedef struct {
  double tol;        /* convergence tolerance of the scaled KKT error */
  double mu_init;    /* initial barrier parameter */
  double bound_push; /* IPOPT's bound_push (= bound_frac) of the initial point and slacks */
  int max_iter;      /* iteration limit */
  int warm_duals;    /* 1: start the multipliers from the stored ones (tip_solve), when they are stored */
  int trial_derivatives; /* 1: the first trial of a line search is evaluated with its derivatives, which the next
                            iteration reuses if it is accepted; 0: values only (the same iterates, to the bit) */
} tip_options_t;

/* Outcome of a solve. */
typedef struct {
  int status;              /* a tip_status_t */
  int iterations;          /* iterations taken */
  double objective;        /* cost at the solution */
  double mu_final;         /* barrier parameter at the end */
  double kkt_error;        /* scaled KKT error at the end */
  int inertia_corrections; /* Newton systems regularised for their inertia */
  int backtracks;          /* line-search step halvings */
  int warm_duals;          /* 1: this solve started from the stored multipliers */
  int mu_init_iterations;  /* iterations spent on the first barrier problem (at mu_init) */
  int derivative_passes;   /* evaluations of every stage's values and derivatives */
  int value_passes;        /* evaluations of every stage's values alone (the initial slacks, trial points) */
} tip_stats_t;

typedef struct {
  int N;
  tip_data_t data;
  tip_options_t opt;
  /* casadi work */
  const casadi_real *arg[16];
  casadi_real *res[16];
  casadi_int *iw;
  casadi_real *w;
  /* iterate: stage-major arrays of NS * (N + 1) stages */
  double *z;       /* [st][NZ] = (xi, v) */
  double *t;       /* [st] slack of the height row */
  double *y;       /* [st] its multiplier */
  double *zl, *zu; /* [st][NZ] bound multipliers */
  double *pi;      /* [st][NXI] costate of the dynamics into stage k */
  /* derivatives at the iterate */
  double *f, *J, *l, *gl, *c, *gc, *H;
  /* Newton system */
  double *Q, *q, *P, *p, *K, *kap;
  double root[NROOT * NROOT], rroot[NROOT];
  /* step */
  double *dz, *dt, *dy, *dzl, *dzu, *pin;
  /* trial: point, multipliers, values, and the derivatives of a trial evaluated with them (the first of a line
     search: accepted, they are the next iterate's) */
  double *z_t, *t_t, *f_t, *l_t, *c_t;
  double *pi_t, *y_t, *J_t, *gl_t, *gc_t, *H_t;
  /* filter */
  int nfilter;
  double filter[FILTER_MAX][2];
  double theta_min, theta_max;
  double delta_last;
  /* multipliers at which the last successful solve left its first barrier problem (valid if duals_ok) */
  int duals_ok;
  double *d_y, *d_zl, *d_zu, *d_pi;
} tip_t;

#define ST(m, s, k) ((s) * ((m)->N + 1) + (k))

/* ---- scalar helpers --------------------------------------------------------------------------- */

/* fmax / fmin of an accumulator `acc` (never NaN) and a value, inlined: a NaN `x` leaves `acc` as fmax and fmin do.
   (Without -ffinite-math-only the compiler calls libm's fmax and fmin, which were ~4 % of a solve.) */
static inline double acc_max(double acc, double x) { return x > acc ? x : acc; }
static inline double acc_min(double acc, double x) { return x < acc ? x : acc; }
/* fmax(fmin(v, hi), lo) for finite lo <= hi, inlined (a NaN v gives hi, as there) */
static inline double clamp_to(double v, double lo, double hi) {
  double a = v <= hi ? v : hi;
  return a >= lo ? a : lo;
}

/* ---- bounds of the stage variables ---------------------------------------------------------- */

/* lower / upper bound of stage variable i at (s, k); returns 0 if unbounded. */
/* u_0's bound is counted once per scenario: the barrier problems are then those of the stacked NLP, whose four
   copies u^s_0 (tied by non-anticipativity) each carry it, as fatrop and IPOPT solve it. */
static int has_lo(const tip_t *m, int s, int k, int i) {
  (void)s;
  if (k == 0) return i == Z_U || i == Z_SIGMA;
  if (k == m->N) return i < NX;
  return i < NX || i == Z_U || i == Z_SIGMA;
}
static int has_hi(const tip_t *m, int s, int k, int i) {
  (void)s;
  if (k == 0) return i == Z_U;
  if (k == m->N) return i < NX;
  return i < NX || i == Z_U;
}
static double lo_of(const tip_t *m, int i) { return i < NX ? m->data.x_lower[i] : (i == Z_U ? -m->data.u_max : 0.0); }
static double hi_of(const tip_t *m, int i) { return i < NX ? m->data.x_upper[i] : m->data.u_max; }
/* whether stage variable i at stage k is a decision variable (xi_0 is fixed, stage N has no v). */
static int is_var(const tip_t *m, int k, int i) {
  if (k == 0) return i >= NXI;
  if (k == m->N) return i < NXI;
  return 1;
}

/* ---- function evaluations --------------------------------------------------------------------- */

/* values and derivatives of every stage at (z, pi, y) into f, J, l, gl, c, gc, H: the iterate's (trial 0) or the
   trial's (trial 1: z_t, pi_t, y_t into f_t, J_t, l_t, gl_t, c_t, gc_t, H_t) */
static void eval_derivatives(tip_t *m, int trial) {
  const double *z = trial ? m->z_t : m->z, *pi = trial ? m->pi_t : m->pi, *y = trial ? m->y_t : m->y;
  double *f = trial ? m->f_t : m->f, *J = trial ? m->J_t : m->J, *l = trial ? m->l_t : m->l;
  double *gl = trial ? m->gl_t : m->gl, *c = trial ? m->c_t : m->c, *gc = trial ? m->gc_t : m->gc;
  double *H = trial ? m->H_t : m->H;
  for (int s = 0; s < NS; s++) {
    for (int k = 0; k < m->N; k++) {
      int st = ST(m, s, k);
      double par[2] = {m->data.eta, k >= 1 ? 1.0 : 0.0};
      m->arg[0] = z + NZ * st;
      m->arg[1] = z + NZ * st + NXI;
      m->arg[2] = m->data.scenario[s];
      m->arg[3] = par;
      m->arg[4] = pi + NXI * ST(m, s, k + 1);
      m->arg[5] = y + st;
      m->res[0] = f + NXI * st;
      m->res[1] = J + NXI * NZ * st;
      m->res[2] = l + st;
      m->res[3] = gl + NZ * st;
      m->res[4] = c + st;
      m->res[5] = gc + NZ * st;
      m->res[6] = H + NZ * NZ * st;
      ts_stage(m->arg, m->res, m->iw, m->w, 0);
    }
    int st = ST(m, s, m->N);
    m->arg[0] = z + NZ * st;
    m->arg[1] = m->data.scenario[s];
    m->res[0] = l + st;
    m->res[1] = gl + NZ * st;
    m->res[2] = H + NZ * NZ * st;
    ts_term(m->arg, m->res, m->iw, m->w, 0);
  }
}

static void swap_arrays(double **a, double **b) {
  double *tmp = *a;
  *a = *b;
  *b = tmp;
}

/* values (f, l, c) at the trial point z_t into f_t, l_t, c_t */
static void eval_values(tip_t *m) {
  for (int s = 0; s < NS; s++) {
    for (int k = 0; k < m->N; k++) {
      int st = ST(m, s, k);
      double par[2] = {m->data.eta, k >= 1 ? 1.0 : 0.0};
      m->arg[0] = m->z_t + NZ * st;
      m->arg[1] = m->z_t + NZ * st + NXI;
      m->arg[2] = m->data.scenario[s];
      m->arg[3] = par;
      m->res[0] = m->f_t + NXI * st;
      m->res[1] = m->l_t + st;
      m->res[2] = m->c_t + st;
      ts_val(m->arg, m->res, m->iw, m->w, 0);
    }
    int st = ST(m, s, m->N);
    m->arg[0] = m->z_t + NZ * st;
    m->arg[1] = m->data.scenario[s];
    m->res[0] = m->l_t + st;
    ts_tval(m->arg, m->res, m->iw, m->w, 0);
  }
}

/* ---- merit quantities -------------------------------------------------------------------------- */

/* barrier objective and l1 constraint violation of (z, t) with values (f, l, c).
   The barrier terms of a stage (up to ten slacks) take one log of their product; a stage whose product leaves
   [1e-250, 1e250], or has a slack that is not positive, takes one log per slack. */
static void merit(const tip_t *m, const double *z, const double *t, const double *f, const double *l, const double *c,
                  double mu, double *phi, double *theta) {
  double ph = 0.0, th = 0.0;
  for (int s = 0; s < NS; s++) {
    for (int k = 0; k <= m->N; k++) {
      int st = ST(m, s, k);
      double slack[2 * NZ + 1];
      int n = 0;
      ph += l[st];
      for (int i = 0; i < NZ; i++) {
        if (has_lo(m, s, k, i)) slack[n++] = z[NZ * st + i] - lo_of(m, i);
        if (has_hi(m, s, k, i)) slack[n++] = hi_of(m, i) - z[NZ * st + i];
      }
      if (k < m->N) slack[n++] = t[st];
      double prod = 1.0;
      int positive = 1;
      for (int j = 0; j < n; j++) {
        positive &= slack[j] > 0.0;
        prod *= slack[j];
      }
      if (positive && prod >= 1e-250 && prod <= 1e250) {
        ph -= mu * log(prod);
      } else {
        for (int j = 0; j < n; j++) ph -= mu * log(slack[j]);
      }
      if (k < m->N) {
        th += fabs(c[st] - t[st]);
        for (int r = 0; r < NXI; r++) th += fabs(f[NXI * st + r] - z[NZ * ST(m, s, k + 1) + r]);
      }
    }
  }
  *phi = ph;
  *theta = th;
}

/* ---- KKT error ------------------------------------------------------------------------------- */

typedef struct {
  double primal, dual, compl_mu, compl0, sd, sc;
} kkt_t;

static kkt_t kkt_error(const tip_t *m, double mu) {
  kkt_t e = {0, 0, 0, 0, 1, 1};
  double sum_mult = 0.0, sum_bound = 0.0;
  long n_mult = 0, n_bound = 0;
  double ru0 = 0.0; /* dual residual of the shared u_0 */
  for (int s = 0; s < NS; s++) {
    for (int k = 0; k <= m->N; k++) {
      int st = ST(m, s, k);
      const double *z = m->z + NZ * st;
      for (int i = 0; i < NZ; i++) {
        if (!is_var(m, k, i)) continue;
        double r = m->gl[NZ * st + i];
        if (has_lo(m, s, k, i)) r -= m->zl[NZ * st + i];
        if (has_hi(m, s, k, i)) r += m->zu[NZ * st + i];
        if (k < m->N) {
          if (i != Z_UPREV && i != Z_SIGMA) {
            const double *pn = m->pi + NXI * ST(m, s, k + 1);
            for (int rr = 0; rr < NX; rr++) r += m->J[NXI * NZ * st + NXI * i + rr] * pn[rr];
            if (i == Z_U) r += pn[Z_UPREV];
          }
          r -= m->gc[NZ * st + i] * m->y[st];
        }
        if (i < NXI) r -= m->pi[NXI * st + i];
        if (k == 0 && i == Z_U) {
          ru0 += r;
          continue;
        }
        if (fabs(r) > e.dual) e.dual = fabs(r);
      }
      for (int i = 0; i < NZ; i++) {
        if (has_lo(m, s, k, i)) {
          double pr = (z[i] - lo_of(m, i)) * m->zl[NZ * st + i];
          e.compl_mu = acc_max(e.compl_mu, fabs(pr - mu));
          e.compl0 = acc_max(e.compl0, fabs(pr));
          sum_bound += m->zl[NZ * st + i];
          n_bound++;
        }
        if (has_hi(m, s, k, i)) {
          double pr = (hi_of(m, i) - z[i]) * m->zu[NZ * st + i];
          e.compl_mu = acc_max(e.compl_mu, fabs(pr - mu));
          e.compl0 = acc_max(e.compl0, fabs(pr));
          sum_bound += m->zu[NZ * st + i];
          n_bound++;
        }
      }
      if (k < m->N) {
        double pr = m->t[st] * m->y[st];
        e.compl_mu = acc_max(e.compl_mu, fabs(pr - mu));
        e.compl0 = acc_max(e.compl0, fabs(pr));
        sum_bound += m->y[st];
        n_bound++;
        e.primal = acc_max(e.primal, fabs(m->c[st] - m->t[st]));
        for (int r = 0; r < NXI; r++) {
          e.primal = acc_max(e.primal, fabs(m->f[NXI * st + r] - m->z[NZ * ST(m, s, k + 1) + r]));
          sum_mult += fabs(m->pi[NXI * ST(m, s, k + 1) + r]);
          n_mult++;
        }
      }
    }
  }
  e.dual = acc_max(e.dual, fabs(ru0));
  const double smax = 100.0;
  e.sd = fmax(smax, (sum_mult + sum_bound) / (double)(n_mult + n_bound)) / smax;
  e.sc = fmax(smax, sum_bound / (double)n_bound) / smax;
  return e;
}

static double err_of(kkt_t e, int barrier) {
  return fmax(fmax(e.dual / e.sd, e.primal), (barrier ? e.compl_mu : e.compl0) / e.sc);
}

/* ---- Newton step: condensed stage QPs and the tree Riccati recursion -------------------------- */

/* stage QP (Q, q) at (s, k) with the barrier terms of bounds and the height row, regularised by delta */
static void build_stage_qp(tip_t *m, int s, int k, double mu, double delta) {
  int st = ST(m, s, k);
  double *Q = m->Q + NZ * NZ * st, *q = m->q + NZ * st;
  const double *z = m->z + NZ * st;
  memcpy(Q, m->H + NZ * NZ * st, sizeof(double) * NZ * NZ);
  memcpy(q, m->gl + NZ * st, sizeof(double) * NZ);
  for (int i = 0; i < NZ; i++) {
    if (!is_var(m, k, i)) continue;
    Q[i + NZ * i] += delta;
    if (has_lo(m, s, k, i)) {
      double sl = z[i] - lo_of(m, i);
      Q[i + NZ * i] += m->zl[NZ * st + i] / sl;
      q[i] -= mu / sl;
    }
    if (has_hi(m, s, k, i)) {
      double su = hi_of(m, i) - z[i];
      Q[i + NZ * i] += m->zu[NZ * st + i] / su;
      q[i] += mu / su;
    }
  }
  if (k < m->N) {
    const double *g = m->gc + NZ * st;
    double sig = m->y[st] / m->t[st], rp = m->c[st] - m->t[st];
    double w = mu / m->t[st] - sig * rp;
    for (int i = 0; i < NZ; i++) {
      q[i] -= g[i] * w;
      for (int j = 0; j < NZ; j++) Q[i + NZ * j] += sig * g[i] * g[j];
    }
  }
}

/* Cholesky factorisation of an n x n column-major SPD matrix in place (lower); 0 if not positive definite */
static int chol(double *A, int n) {
  for (int j = 0; j < n; j++) {
    double dj = A[j + n * j];
    for (int k = 0; k < j; k++) dj -= A[j + n * k] * A[j + n * k];
    if (!(dj > 1e-14)) return 0;
    dj = sqrt(dj);
    A[j + n * j] = dj;
    for (int i = j + 1; i < n; i++) {
      double a = A[i + n * j];
      for (int k = 0; k < j; k++) a -= A[i + n * k] * A[j + n * k];
      A[i + n * j] = a / dj;
    }
  }
  return 1;
}

/* solve L L^T x = b in place */
static void chol_solve(const double *L, int n, double *b) {
  for (int i = 0; i < n; i++) {
    for (int k = 0; k < i; k++) b[i] -= L[i + n * k] * b[k];
    b[i] /= L[i + n * i];
  }
  for (int i = n - 1; i >= 0; i--) {
    for (int k = i + 1; k < n; k++) b[i] -= L[k + n * i] * b[k];
    b[i] /= L[i + n * i];
  }
}

/* backward recursion of chain s down to stage 1; returns 0 on wrong inertia.
   Leaves P_k, p_k (k = 1..N) and K_k, kap_k (k = 1..N-1). */
static int riccati_chain(tip_t *m, int s) {
  int N = m->N;
  int stN = ST(m, s, N);
  double *PN = m->P + NXI * NXI * stN, *pN = m->p + NXI * stN;
  for (int i = 0; i < NXI; i++) {
    pN[i] = m->q[NZ * stN + i];
    for (int j = 0; j < NXI; j++) PN[i + NXI * j] = m->Q[NZ * NZ * stN + i + NZ * j];
  }
  for (int k = N - 1; k >= 1; k--) {
    int st = ST(m, s, k), sn = ST(m, s, k + 1);
    const double *J = m->J + NXI * NZ * st, *Pn = m->P + NXI * NXI * sn, *pn = m->p + NXI * sn;
    const double *Q = m->Q + NZ * NZ * st, *q = m->q + NZ * st;
    double b[NXI], Pbp[NXI], PJ[NXI * NZ], M[NZ * NZ], mv[NZ];
    for (int r = 0; r < NXI; r++) b[r] = m->f[NXI * st + r] - m->z[NZ * sn + r];
    for (int r = 0; r < NXI; r++) {
      double a = pn[r];
      for (int c2 = 0; c2 < NXI; c2++) a += Pn[r + NXI * c2] * b[c2];
      Pbp[r] = a;
    }
    /* PJ = Pn J on the non-zero columns of J */
    for (int c = 0; c < JAC_COLS; c++) {
      int j = jac_col[c];
      for (int r = 0; r < NXI; r++) {
        double a = 0.0;
        for (int c2 = 0; c2 < NX; c2++) a += Pn[r + NXI * c2] * J[c2 + NXI * j];
        if (j == Z_U) a += Pn[r + NXI * Z_UPREV];
        PJ[r + NXI * j] = a;
      }
    }
    /* M = Q + J^T Pn J from Q's lower triangle (Q where a zero column of J is involved), mv = q + J^T Pbp */
    for (int j = 0; j < NZ; j++)
      for (int i = j; i < NZ; i++) {
        M[i + NZ * j] = Q[i + NZ * j];
        M[j + NZ * i] = Q[i + NZ * j];
      }
    for (int c = 0; c < JAC_COLS; c++) {
      int j = jac_col[c];
      for (int ci = c; ci < JAC_COLS; ci++) {
        int i = jac_col[ci];
        double a = Q[i + NZ * j];
        for (int r = 0; r < NX; r++) a += J[r + NXI * i] * PJ[r + NXI * j];
        if (i == Z_U) a += PJ[Z_UPREV + NXI * j];
        M[i + NZ * j] = a;
        M[j + NZ * i] = a;
      }
    }
    for (int j = 0; j < NZ; j++) {
      double a = q[j];
      if (j != Z_UPREV && j != Z_SIGMA) {
        for (int r = 0; r < NX; r++) a += J[r + NXI * j] * Pbp[r];
        if (j == Z_U) a += Pbp[Z_UPREV];
      }
      mv[j] = a;
    }
    /* eliminate v = (u, sigma): Mvv = M[NXI:NZ, NXI:NZ] */
    double L00 = M[Z_U + NZ * Z_U], L10 = M[Z_SIGMA + NZ * Z_U], L11 = M[Z_SIGMA + NZ * Z_SIGMA];
    if (!(L00 > 1e-14)) return 0;
    L00 = sqrt(L00);
    L10 /= L00;
    L11 -= L10 * L10;
    if (!(L11 > 1e-14)) return 0;
    L11 = sqrt(L11);
    double *K = m->K + NV * NXI * st, *kap = m->kap + NV * st;
    /* K = -Mvv^{-1} Mvx (columns j = 0..3), kap = -Mvv^{-1} mv_v */
    for (int j = 0; j <= NXI; j++) {
      double r0 = j < NXI ? M[Z_U + NZ * j] : mv[Z_U], r1 = j < NXI ? M[Z_SIGMA + NZ * j] : mv[Z_SIGMA];
      double y0 = r0 / L00, y1 = (r1 - L10 * y0) / L11;
      double x1 = y1 / L11, x0 = (y0 - L10 * x1) / L00;
      if (j < NXI) {
        K[V_U + NV * j] = -x0;
        K[V_SIGMA + NV * j] = -x1;
      } else {
        kap[V_U] = -x0;
        kap[V_SIGMA] = -x1;
      }
    }
    double *P = m->P + NXI * NXI * st, *p = m->p + NXI * st;
    for (int j = 0; j < NXI; j++) {
      for (int i = 0; i < NXI; i++)
        P[i + NXI * j] = M[i + NZ * j] + M[i + NZ * Z_U] * K[V_U + NV * j] + M[i + NZ * Z_SIGMA] * K[V_SIGMA + NV * j];
      p[j] = mv[j] + M[j + NZ * Z_U] * kap[V_U] + M[j + NZ * Z_SIGMA] * kap[V_SIGMA];
    }
    for (int j = 0; j < NXI; j++)
      for (int i = j + 1; i < NXI; i++) {
        double a = 0.5 * (P[i + NXI * j] + P[j + NXI * i]);
        P[i + NXI * j] = a;
        P[j + NXI * i] = a;
      }
  }
  return 1;
}

/* the full Newton step for the condensed system; returns 0 on wrong inertia */
static int newton_step(tip_t *m, double mu, double delta) {
  int N = m->N;
  for (int s = 0; s < NS; s++) { /* chain by chain: a wrong inertia stops before the next chain is built */
    for (int k = 0; k <= N; k++) build_stage_qp(m, s, k, mu, delta);
    if (!riccati_chain(m, s)) return 0;
  }
  /* root: r = (du0, dsigma^0..3_0) */
  memset(m->root, 0, sizeof(m->root));
  memset(m->rroot, 0, sizeof(m->rroot));
  for (int s = 0; s < NS; s++) {
    int st = ST(m, s, 0), s1 = ST(m, s, 1);
    const double *J = m->J + NXI * NZ * st, *P1 = m->P + NXI * NXI * s1, *p1 = m->p + NXI * s1;
    const double *Q = m->Q + NZ * NZ * st, *q = m->q + NZ * st;
    double b[NXI], Pbp[NXI], M[NV * NV], mv[NV];
    for (int r = 0; r < NXI; r++) b[r] = m->f[NXI * st + r] - m->z[NZ * s1 + r];
    for (int r = 0; r < NXI; r++) {
      double a = p1[r];
      for (int c2 = 0; c2 < NXI; c2++) a += P1[r + NXI * c2] * b[c2];
      Pbp[r] = a;
    }
    for (int a = 0; a < NV; a++) {
      for (int bb = 0; bb < NV; bb++) {
        double acc = Q[(NXI + a) + NZ * (NXI + bb)];
        for (int r = 0; r < NXI; r++)
          for (int c2 = 0; c2 < NXI; c2++) acc += J[r + NXI * (NXI + a)] * P1[r + NXI * c2] * J[c2 + NXI * (NXI + bb)];
        M[a + NV * bb] = acc;
      }
      double acc = q[NXI + a];
      for (int r = 0; r < NXI; r++) acc += J[r + NXI * (NXI + a)] * Pbp[r];
      mv[a] = acc;
    }
    m->root[ROOT_U + NROOT * ROOT_U] += M[V_U + NV * V_U];
    m->root[ROOT_SIGMA(s) + NROOT * ROOT_U] += M[V_SIGMA + NV * V_U];
    m->root[ROOT_U + NROOT * ROOT_SIGMA(s)] += M[V_U + NV * V_SIGMA];
    m->root[ROOT_SIGMA(s) + NROOT * ROOT_SIGMA(s)] += M[V_SIGMA + NV * V_SIGMA];
    m->rroot[ROOT_U] += mv[V_U];
    m->rroot[ROOT_SIGMA(s)] += mv[V_SIGMA];
  }
  double R[NROOT * NROOT], r[NROOT];
  memcpy(R, m->root, sizeof(R));
  if (!chol(R, NROOT)) return 0;
  for (int i = 0; i < NROOT; i++) r[i] = -m->rroot[i];
  chol_solve(R, NROOT, r);
  /* forward */
  for (int s = 0; s < NS; s++) {
    int st = ST(m, s, 0);
    double *dz0 = m->dz + NZ * st;
    memset(dz0, 0, sizeof(double) * NXI);
    dz0[Z_U] = r[ROOT_U];
    dz0[Z_SIGMA] = r[ROOT_SIGMA(s)];
    for (int k = 0; k < N; k++) {
      int sk = ST(m, s, k), sn = ST(m, s, k + 1);
      const double *J = m->J + NXI * NZ * sk;
      double *dzk = m->dz + NZ * sk, *dzn = m->dz + NZ * sn;
      if (k >= 1) {
        const double *K = m->K + NV * NXI * sk, *kap = m->kap + NV * sk;
        for (int a = 0; a < NV; a++) {
          double acc = kap[a];
          for (int j = 0; j < NXI; j++) acc += K[a + NV * j] * dzk[j];
          dzk[NXI + a] = acc;
        }
      }
      for (int rr = 0; rr < NXI; rr++) {
        double acc = m->f[NXI * sk + rr] - m->z[NZ * sn + rr];
        if (rr < NX)
          for (int c = 0; c < JAC_COLS; c++) acc += J[rr + NXI * jac_col[c]] * dzk[jac_col[c]];
        else
          acc += dzk[Z_U];
        dzn[rr] = acc;
      }
      if (k + 1 == N) {
        dzn[Z_U] = 0.0;
        dzn[Z_SIGMA] = 0.0;
      }
    }
    for (int k = 1; k <= N; k++) {
      int sk = ST(m, s, k);
      const double *P = m->P + NXI * NXI * sk, *p = m->p + NXI * sk, *dzk = m->dz + NZ * sk;
      for (int i = 0; i < NXI; i++) {
        double acc = p[i];
        for (int j = 0; j < NXI; j++) acc += P[i + NXI * j] * dzk[j];
        m->pin[NXI * sk + i] = acc;
      }
    }
  }
  /* slack, multiplier and bound-multiplier steps */
  for (int s = 0; s < NS; s++)
    for (int k = 0; k <= N; k++) {
      int st = ST(m, s, k);
      const double *z = m->z + NZ * st, *dz = m->dz + NZ * st;
      for (int i = 0; i < NZ; i++) {
        m->dzl[NZ * st + i] = 0.0;
        m->dzu[NZ * st + i] = 0.0;
        if (has_lo(m, s, k, i)) {
          double sl = z[i] - lo_of(m, i), zl = m->zl[NZ * st + i];
          m->dzl[NZ * st + i] = mu / sl - zl - zl / sl * dz[i];
        }
        if (has_hi(m, s, k, i)) {
          double su = hi_of(m, i) - z[i], zu = m->zu[NZ * st + i];
          m->dzu[NZ * st + i] = mu / su - zu + zu / su * dz[i];
        }
      }
      if (k < N) {
        const double *g = m->gc + NZ * st;
        double gd = 0.0;
        for (int i = 0; i < NZ; i++) gd += g[i] * dz[i];
        double dtt = gd + (m->c[st] - m->t[st]);
        m->dt[st] = dtt;
        m->dy[st] = mu / m->t[st] - m->y[st] - m->y[st] / m->t[st] * dtt;
      }
    }
  return 1;
}

/* ---- line search helpers ----------------------------------------------------------------------- */

/* largest alpha in (0, 1] keeping primal slacks (bounds, t) >= (1 - tau) of their value */
static double max_primal_step(const tip_t *m, double tau) {
  double a = 1.0;
  for (int s = 0; s < NS; s++)
    for (int k = 0; k <= m->N; k++) {
      int st = ST(m, s, k);
      const double *z = m->z + NZ * st, *dz = m->dz + NZ * st;
      for (int i = 0; i < NZ; i++) {
        if (has_lo(m, s, k, i) && dz[i] < 0) a = acc_min(a, -tau * (z[i] - lo_of(m, i)) / dz[i]);
        if (has_hi(m, s, k, i) && dz[i] > 0) a = acc_min(a, tau * (hi_of(m, i) - z[i]) / dz[i]);
      }
      if (k < m->N && m->dt[st] < 0) a = acc_min(a, -tau * m->t[st] / m->dt[st]);
    }
  return a;
}

static double max_dual_step(const tip_t *m, double tau) {
  double a = 1.0;
  for (int s = 0; s < NS; s++)
    for (int k = 0; k <= m->N; k++) {
      int st = ST(m, s, k);
      for (int i = 0; i < NZ; i++) {
        if (has_lo(m, s, k, i) && m->dzl[NZ * st + i] < 0)
          a = acc_min(a, -tau * m->zl[NZ * st + i] / m->dzl[NZ * st + i]);
        if (has_hi(m, s, k, i) && m->dzu[NZ * st + i] < 0)
          a = acc_min(a, -tau * m->zu[NZ * st + i] / m->dzu[NZ * st + i]);
      }
      if (k < m->N && m->dy[st] < 0) a = acc_min(a, -tau * m->y[st] / m->dy[st]);
    }
  return a;
}

/* directional derivative of the barrier objective along the step */
static double barrier_slope(const tip_t *m, double mu) {
  double D = 0.0;
  for (int s = 0; s < NS; s++)
    for (int k = 0; k <= m->N; k++) {
      int st = ST(m, s, k);
      const double *z = m->z + NZ * st, *dz = m->dz + NZ * st;
      for (int i = 0; i < NZ; i++) {
        if (!is_var(m, k, i)) continue;
        double g = m->gl[NZ * st + i];
        if (has_lo(m, s, k, i)) g -= mu / (z[i] - lo_of(m, i));
        if (has_hi(m, s, k, i)) g += mu / (hi_of(m, i) - z[i]);
        D += g * dz[i];
      }
      if (k < m->N) D -= mu / m->t[st] * m->dt[st];
    }
  return D;
}

static int in_filter(const tip_t *m, double theta, double phi) {
  for (int j = 0; j < m->nfilter; j++)
    if (theta >= m->filter[j][0] && phi >= m->filter[j][1]) return 1;
  return 0;
}

static void add_filter(tip_t *m, double theta, double phi) {
  if (m->nfilter < FILTER_MAX) {
    m->filter[m->nfilter][0] = theta;
    m->filter[m->nfilter][1] = phi;
    m->nfilter++;
  }
}

/* ---- public interface -------------------------------------------------------------------------- */

CASADI_SYMBOL_EXPORT int tip_status_count(void) { return TIP_STATUS_COUNT; }

/* The recorded name of status code `code`, NULL if there is no such code. */
CASADI_SYMBOL_EXPORT const char *tip_status_name(int code) {
  return code >= 0 && code < TIP_STATUS_COUNT ? tip_status_names[code] : NULL;
}

/* Forget the stored multipliers: the next solve starts from IPOPT's initial multipliers. */
CASADI_SYMBOL_EXPORT void tip_forget_duals(tip_t *m) { m->duals_ok = 0; }

/* Number of doubles of the stored multipliers: y, zl, zu, pi (stage-major, as in tip_t). */
CASADI_SYMBOL_EXPORT int tip_duals_size(const tip_t *m) { return (1 + 2 * NZ + NXI) * NS * (m->N + 1); }

/* Copy the stored multipliers out (tip_duals_size doubles); returns whether they are valid (duals_ok). */
CASADI_SYMBOL_EXPORT int tip_get_duals(const tip_t *m, double *out) {
  size_t nst = (size_t)NS * ((size_t)m->N + 1);
  memcpy(out, m->d_y, sizeof(double) * nst);
  memcpy(out + nst, m->d_zl, sizeof(double) * NZ * nst);
  memcpy(out + (1 + NZ) * nst, m->d_zu, sizeof(double) * NZ * nst);
  memcpy(out + (1 + 2 * NZ) * nst, m->d_pi, sizeof(double) * NXI * nst);
  return m->duals_ok;
}

/* Replace the stored multipliers by in (tip_duals_size doubles, as tip_get_duals writes them), valid if ok. */
CASADI_SYMBOL_EXPORT void tip_set_duals(tip_t *m, const double *in, int ok) {
  size_t nst = (size_t)NS * ((size_t)m->N + 1);
  memcpy(m->d_y, in, sizeof(double) * nst);
  memcpy(m->d_zl, in + nst, sizeof(double) * NZ * nst);
  memcpy(m->d_zu, in + (1 + NZ) * nst, sizeof(double) * NZ * nst);
  memcpy(m->d_pi, in + (1 + 2 * NZ) * nst, sizeof(double) * NXI * nst);
  m->duals_ok = ok;
}

/* Sizes of the interface structs [bytes], for the caller to check its mirror of them. */
CASADI_SYMBOL_EXPORT void tip_struct_sizes(size_t *data, size_t *options, size_t *stats) {
  *data = sizeof(tip_data_t);
  *options = sizeof(tip_options_t);
  *stats = sizeof(tip_stats_t);
}

CASADI_SYMBOL_EXPORT void tip_free(tip_t *m) {
  if (!m) return;
  double *arrays[] = {m->z,   m->t,   m->y,   m->zl,  m->zu,  m->pi,  m->f,   m->J,   m->l,    m->gl,   m->c,   m->gc,
                      m->H,   m->Q,   m->q,   m->P,   m->p,   m->K,   m->kap, m->dz,  m->dt,   m->dy,   m->dzl, m->dzu,
                      m->pin, m->z_t, m->t_t, m->f_t, m->l_t, m->c_t, m->w,   m->d_y, m->d_zl, m->d_zu, m->d_pi,
                      m->pi_t, m->y_t, m->J_t, m->gl_t, m->gc_t, m->H_t};
  for (size_t i = 0; i < sizeof(arrays) / sizeof(arrays[0]); i++) free(arrays[i]);
  free(m->iw);
  free(m);
}

/* Allocate n zeroed entries into ptr; on failure jump to the label fail. */
#define ALLOC(ptr, n)                            \
  do {                                           \
    (ptr) = calloc((size_t)(n), sizeof(*(ptr))); \
    if (!(ptr)) goto fail;                       \
  } while (0)

static void max_work(int (*work)(casadi_int *, casadi_int *, casadi_int *, casadi_int *), casadi_int *max_iw,
                     casadi_int *max_w) {
  casadi_int sz_arg, sz_res, sz_iw, sz_w;
  work(&sz_arg, &sz_res, &sz_iw, &sz_w);
  if (sz_iw > *max_iw) *max_iw = sz_iw;
  if (sz_w > *max_w) *max_w = sz_w;
}

/* The workspace of horizon N into *out (NULL on failure; nothing stays allocated then). */
CASADI_SYMBOL_EXPORT int tip_create(int N, tip_t **out) {
  *out = NULL;
  if (N < 1) return TIP_INVALID_HORIZON;
  tip_t *m = calloc(1, sizeof(tip_t));
  if (!m) return TIP_OUT_OF_MEMORY;
  m->N = N;
  size_t nst = (size_t)NS * ((size_t)N + 1); /* the array sizes below are computed in size_t */
  casadi_int max_iw = 0, max_w = 0;
  max_work(ts_stage_work, &max_iw, &max_w);
  max_work(ts_val_work, &max_iw, &max_w);
  max_work(ts_term_work, &max_iw, &max_w);
  max_work(ts_tval_work, &max_iw, &max_w);
  ALLOC(m->iw, max_iw + 1);
  ALLOC(m->w, max_w + 1);
  ALLOC(m->z, NZ * nst);
  ALLOC(m->t, nst);
  ALLOC(m->y, nst);
  ALLOC(m->zl, NZ * nst);
  ALLOC(m->zu, NZ * nst);
  ALLOC(m->pi, NXI * nst);
  ALLOC(m->f, NXI * nst);
  ALLOC(m->J, NXI * NZ * nst);
  ALLOC(m->l, nst);
  ALLOC(m->gl, NZ * nst);
  ALLOC(m->c, nst);
  ALLOC(m->gc, NZ * nst);
  ALLOC(m->H, NZ * NZ * nst);
  ALLOC(m->Q, NZ * NZ * nst);
  ALLOC(m->q, NZ * nst);
  ALLOC(m->P, NXI * NXI * nst);
  ALLOC(m->p, NXI * nst);
  ALLOC(m->K, NV * NXI * nst);
  ALLOC(m->kap, NV * nst);
  ALLOC(m->dz, NZ * nst);
  ALLOC(m->dt, nst);
  ALLOC(m->dy, nst);
  ALLOC(m->dzl, NZ * nst);
  ALLOC(m->dzu, NZ * nst);
  ALLOC(m->pin, NXI * nst);
  ALLOC(m->z_t, NZ * nst);
  ALLOC(m->t_t, nst);
  ALLOC(m->f_t, NXI * nst);
  ALLOC(m->l_t, nst);
  ALLOC(m->c_t, nst);
  ALLOC(m->pi_t, NXI * nst);
  ALLOC(m->y_t, nst);
  ALLOC(m->J_t, NXI * NZ * nst);
  ALLOC(m->gl_t, NZ * nst);
  ALLOC(m->gc_t, NZ * nst);
  ALLOC(m->H_t, NZ * NZ * nst);
  ALLOC(m->d_y, nst);
  ALLOC(m->d_zl, NZ * nst);
  ALLOC(m->d_zu, NZ * nst);
  ALLOC(m->d_pi, NXI * nst);
  *out = m;
  return TIP_SOLVED;
fail:
  tip_free(m);
  return TIP_OUT_OF_MEMORY;
}

/* Push a value inside its bounds as IPOPT's initialisation does (bound_push = bound_frac = kappa). */
static double push_inside(double x, int lo_on, double lo, int hi_on, double hi, double kappa) {
  double plo = kappa * fmax(1.0, fabs(lo)), phi = kappa * fmax(1.0, fabs(hi));
  if (lo_on && hi_on) {
    plo = fmin(plo, kappa * (hi - lo));
    phi = fmin(phi, kappa * (hi - lo));
  }
  if (lo_on && x < lo + plo) x = lo + plo;
  if (hi_on && x > hi - phi) x = hi - phi;
  return x;
}

/* The stored multipliers shifted by one stage into the iterate: stage k takes stage k + 1's bound multipliers,
   height-row multiplier and costate; the last stage keeps its own, and so do the inputs of stage N - 1 and its
   height row (stage N has none). */
static void shift_stored_duals(tip_t *m) {
  int N = m->N;
  for (int s = 0; s < NS; s++) {
    int s0 = ST(m, s, 0), last = ST(m, s, N - 1), term = ST(m, s, N);
    memcpy(m->zl + NZ * s0, m->d_zl + NZ * (s0 + 1), sizeof(double) * NZ * N);
    memcpy(m->zu + NZ * s0, m->d_zu + NZ * (s0 + 1), sizeof(double) * NZ * N);
    memcpy(m->pi + NXI * s0, m->d_pi + NXI * (s0 + 1), sizeof(double) * NXI * N);
    memcpy(m->y + s0, m->d_y + s0 + 1, sizeof(double) * (N - 1));
    for (int i = NXI; i < NZ; i++) {
      m->zl[NZ * last + i] = m->d_zl[NZ * last + i];
      m->zu[NZ * last + i] = m->d_zu[NZ * last + i];
    }
    m->y[last] = m->d_y[last];
    memcpy(m->zl + NZ * term, m->d_zl + NZ * term, sizeof(double) * NZ);
    memcpy(m->zu + NZ * term, m->d_zu + NZ * term, sizeof(double) * NZ);
    memcpy(m->pi + NXI * term, m->d_pi + NXI * term, sizeof(double) * NXI);
  }
}

/* Store the multipliers of the iterate for the next solve (warm_duals). */
static void store_duals(tip_t *m) {
  int nst = NS * (m->N + 1);
  memcpy(m->d_y, m->y, sizeof(double) * nst);
  memcpy(m->d_zl, m->zl, sizeof(double) * NZ * nst);
  memcpy(m->d_zu, m->zu, sizeof(double) * NZ * nst);
  memcpy(m->d_pi, m->pi, sizeof(double) * NXI * nst);
}

/*
 * Solve from the primal guess z_io (NS x (N+1) x NZ, stage-major; z[s][0][0:NXI] = xi_0 fixed, z[s][0][Z_U] the
 * guess of u_0, replaced by its mean over s) and write the solution back into z_io; the outcome goes to *stats,
 * its status (TIP_SOLVED, TIP_MAX_ITER, TIP_LINE_SEARCH_FAILED or TIP_NON_FINITE) is also returned.
 */
CASADI_SYMBOL_EXPORT int tip_solve(tip_t *m, double *z_io, const tip_data_t *data, const tip_options_t *opt,
                                   tip_stats_t *stats) {
  int N = m->N, nst = NS * (N + 1);
  m->data = *data;
  m->opt = *opt;
  const double kappa = m->opt.bound_push;

  /* primal initialisation */
  memcpy(m->z, z_io, sizeof(double) * NZ * nst);
  double u0 = 0.0;
  for (int s = 0; s < NS; s++) u0 += m->z[NZ * ST(m, s, 0) + Z_U];
  u0 /= NS;
  for (int s = 0; s < NS; s++) {
    m->z[NZ * ST(m, s, 0) + Z_U] = u0;
    for (int k = 0; k <= N; k++) {
      double *z = m->z + NZ * ST(m, s, k);
      for (int i = 0; i < NZ; i++) {
        int lo = has_lo(m, s, k, i), hi = has_hi(m, s, k, i);
        if (lo || hi) z[i] = push_inside(z[i], lo, lo_of(m, i), hi, hi_of(m, i), kappa);
      }
      if (k == N) {
        z[Z_U] = 0.0;
        z[Z_SIGMA] = 0.0;
      }
    }
  }
  for (int i = 0; i < NZ * nst; i++) {
    m->zl[i] = 1.0;
    m->zu[i] = 1.0;
  }
  for (int i = 0; i < NXI * nst; i++) m->pi[i] = 0.0;
  for (int i = 0; i < nst; i++) m->y[i] = 1.0;
  int warm_duals = m->opt.warm_duals && m->duals_ok;
  if (warm_duals) shift_stored_duals(m);
  /* slacks of the height rows at max(c, push) */
  memcpy(m->z_t, m->z, sizeof(double) * NZ * nst);
  eval_values(m);
  for (int s = 0; s < NS; s++)
    for (int k = 0; k < N; k++) {
      int st = ST(m, s, k);
      m->t[st] = fmax(m->c_t[st], kappa);
    }

  double mu = m->opt.mu_init;
  double tau = fmax(0.99, 1.0 - mu);
  tip_status_t status = TIP_MAX_ITER;
  int iter = 0, inertia_count = 0, backtracks = 0;
  double delta = 0.0;
  m->delta_last = 0.0;
  m->nfilter = 0;
  kkt_t e = {0};
  int left_first = -1; /* iteration at which the first barrier problem was left, -1: not yet */
  m->duals_ok = 0;
  double phi_acc = 0.0, theta_acc = 0.0, mu_acc = -1.0; /* merit of the last accepted trial, at mu_acc */
  int have_derivatives = 0; /* the iterate's derivatives are those of the accepted trial */
  int passes = 0, value_passes = 1; /* the initial slacks' */
  for (;; iter++) {
    if (!have_derivatives) {
      eval_derivatives(m, 0);
      passes++;
    }
    have_derivatives = 0;
    e = kkt_error(m, mu);
    if (!isfinite(e.dual) || !isfinite(e.primal)) {
      status = TIP_NON_FINITE;
      break;
    }
    if (err_of(e, 0) <= m->opt.tol) {
      status = TIP_SOLVED;
      break;
    }
    if (iter >= m->opt.max_iter) {
      status = TIP_MAX_ITER;
      break;
    }
    /* monotone barrier update (possibly several in one iteration) */
    for (kkt_t eb = e; err_of(eb, 1) <= 10.0 * mu && mu > m->opt.tol / 10.0; eb = kkt_error(m, mu)) {
      if (left_first < 0) { /* leaving the first barrier problem: its multipliers warm-start the next solve */
        store_duals(m);
        left_first = iter;
      }
      mu = fmax(m->opt.tol / 10.0, fmin(0.2 * mu, pow(mu, 1.5)));
      tau = fmax(0.99, 1.0 - mu);
      m->nfilter = 0;
    }
    double phi0 = phi_acc, theta0 = theta_acc;
    /* the merit of the point the last line search accepted, unless mu changed since (ts_stage's f, l, c are
       ts_val's to the bit: one expression graph) */
    if (mu != mu_acc) merit(m, m->z, m->t, m->f, m->l, m->c, mu, &phi0, &theta0);
    if (iter == 0) {
      m->theta_max = 1e4 * fmax(1.0, theta0);
      m->theta_min = 1e-4 * fmax(1.0, theta0);
    }
    /* Newton step with inertia correction */
    delta = 0.0;
    if (!newton_step(m, mu, 0.0)) {
      delta = m->delta_last == 0.0 ? 1e-4 : fmax(1e-20, m->delta_last / 3.0);
      while (!newton_step(m, mu, delta)) {
        delta *= m->delta_last == 0.0 ? 100.0 : 8.0;
        inertia_count++;
        if (delta > 1e40) {
          status = TIP_NON_FINITE;
          goto done;
        }
      }
      m->delta_last = delta;
      inertia_count++;
    }
    double alpha = max_primal_step(m, tau), alpha_z = max_dual_step(m, tau);
    double D = barrier_slope(m, mu);
    const double gtheta = 1e-5, gphi = 1e-8, s_phi = 2.3, s_theta = 1.1, eta_phi = 1e-8;
    double alpha_min = 0.05 * gtheta;
    if (D < 0) {
      alpha_min = fmin(gtheta, gphi * theta0 / (-D));
      if (theta0 <= m->theta_min) alpha_min = fmin(alpha_min, pow(theta0, s_theta) / pow(-D, s_phi));
      alpha_min *= 0.05;
    }
    alpha_min = fmax(alpha_min, 1e-12);
    int accepted = 0, full_trial = m->opt.trial_derivatives;
    while (!accepted) {
      for (int i = 0; i < NZ * nst; i++) m->z_t[i] = m->z[i] + alpha * m->dz[i];
      /* keep the shared u_0 copies equal (their steps are equal; this removes rounding drift) before the trial is
         evaluated, so that its values and derivatives are those of the point the step takes */
      for (int s = 1; s < NS; s++) m->z_t[NZ * ST(m, s, 0) + Z_U] = m->z_t[NZ * ST(m, 0, 0) + Z_U];
      for (int i = 0; i < nst; i++) m->t_t[i] = m->t[i] + alpha * m->dt[i];
      /* the trial's costates and height-row multipliers, as the step below takes them */
      for (int i = 0; i < NXI * nst; i++) m->pi_t[i] = m->pi[i] + alpha * (m->pin[i] - m->pi[i]);
      for (int s = 0; s < NS; s++) {
        for (int k = 0; k < N; k++) {
          int st = ST(m, s, k);
          double v = m->y[st] + alpha_z * m->dy[st];
          m->y_t[st] = clamp_to(v, mu / (1e10 * m->t_t[st]), 1e10 * mu / m->t_t[st]);
        }
        m->y_t[ST(m, s, N)] = m->y[ST(m, s, N)]; /* stage N has no height row */
      }
      /* the first trial of a line search is usually accepted: evaluate its derivatives with its values (ts_stage's
         f, l, c are ts_val's to the bit), and the next iteration need not */
      if (full_trial) {
        eval_derivatives(m, 1);
        passes++;
      } else {
        eval_values(m);
        value_passes++;
      }
      double phi_t, theta_t;
      merit(m, m->z_t, m->t_t, m->f_t, m->l_t, m->c_t, mu, &phi_t, &theta_t);
      phi_acc = phi_t;
      theta_acc = theta_t;
      mu_acc = mu;
      if (isfinite(phi_t) && theta_t <= m->theta_max && !in_filter(m, theta_t, phi_t)) {
        int switching = D < 0 && alpha * pow(-D, s_phi) > pow(theta0, s_theta);
        if (theta0 <= m->theta_min && switching) {
          accepted = phi_t <= phi0 + eta_phi * alpha * D;
        } else {
          accepted = theta_t <= (1.0 - gtheta) * theta0 || phi_t <= phi0 - gphi * theta0;
          if (accepted) add_filter(m, (1.0 - gtheta) * theta0, phi0 - gphi * theta0);
        }
      }
      if (!accepted) {
        full_trial = 0;
        alpha *= 0.5;
        backtracks++;
        if (alpha < alpha_min) {
          status = TIP_LINE_SEARCH_FAILED;
          goto done;
        }
      }
    }
    /* take the step */
    swap_arrays(&m->z, &m->z_t);
    swap_arrays(&m->t, &m->t_t);
    swap_arrays(&m->pi, &m->pi_t);
    swap_arrays(&m->y, &m->y_t);
    if (full_trial) {
      double **now[] = {&m->f, &m->J, &m->l, &m->gl, &m->c, &m->gc, &m->H};
      double **trial[] = {&m->f_t, &m->J_t, &m->l_t, &m->gl_t, &m->c_t, &m->gc_t, &m->H_t};
      for (int i = 0; i < 7; i++) swap_arrays(now[i], trial[i]);
      have_derivatives = 1;
    }
    for (int s = 0; s < NS; s++)
      for (int k = 0; k <= N; k++) {
        int st = ST(m, s, k);
        const double *z = m->z + NZ * st;
        for (int i = 0; i < NZ; i++) {
          if (has_lo(m, s, k, i)) {
            double v = m->zl[NZ * st + i] + alpha_z * m->dzl[NZ * st + i], sl = z[i] - lo_of(m, i);
            m->zl[NZ * st + i] = clamp_to(v, mu / (1e10 * sl), 1e10 * mu / sl);
          }
          if (has_hi(m, s, k, i)) {
            double v = m->zu[NZ * st + i] + alpha_z * m->dzu[NZ * st + i], su = hi_of(m, i) - z[i];
            m->zu[NZ * st + i] = clamp_to(v, mu / (1e10 * su), 1e10 * mu / su);
          }
        }
      }
  }
done:;
  double obj = 0.0;
  for (int i = 0; i < nst; i++) obj += m->l[i];
  memcpy(z_io, m->z, sizeof(double) * NZ * nst);
  stats->status = status;
  stats->iterations = iter;
  stats->objective = obj;
  stats->mu_final = mu;
  stats->kkt_error = err_of(e, 0);
  stats->inertia_corrections = inertia_count;
  stats->backtracks = backtracks;
  stats->warm_duals = warm_duals;
  stats->mu_init_iterations = left_first < 0 ? iter : left_first;
  stats->derivative_passes = passes;
  stats->value_passes = value_passes;
  m->duals_ok = status == TIP_SOLVED && left_first >= 0;
  return status;
}
