/*
 * tree_ip.c: a primal-dual interior-point method for the kite's scenario-tree OCP (tree_ip.h gives the problem and
 * the interface; towkite.nmpc.tree_ip builds the library from this unit and the generated stage functions).
 *
 * The algorithm is the one of IPOPT (Waechter & Biegler 2006) that fatrop also implements: monotone barrier updates,
 * fraction to the boundary, a filter line search, inertia correction by a diagonal shift; its constants are the
 * options of tip_options_t. Per scenario s = 0..3 the height row c_s >= 0 is written c - t = 0, t >= 0 (multiplier
 * y^s_k), the dynamics carry the multipliers pi^s_{k+1} and the simple bounds zl, zu. The Newton step is a tree
 * Riccati recursion: each scenario's chain is eliminated backwards to its stage 1, the four chains together with
 * chain s in SIMD lane s (riccati_lanes), and the shared root (u_0, sigma^0..3_0) is a 5 x 5 solve. Stage k of the four
 * chains is evaluated in one call of the generated lane functions (tree_ip.h), whose lanes do the operations of
 * CasADi's scalar code on each chain's numbers. A successful solve keeps the multipliers (y, zl, zu, pi) at which it
 * left its first barrier problem; a solve with options.warm_duals starts from them shifted by one stage instead of
 * IPOPT's initial multipliers.
 */
#include "tree_ip.h"

#include <math.h>
#include <stdint.h>
#include <string.h>

#include "tip_math.h"

/* The header's sizes and slots, under the short names of the algebra below. */
#define NS TIP_NS
enum { Z_THETA = TIP_Z_THETA, Z_PHI = TIP_Z_PHI, Z_PSI = TIP_Z_PSI, Z_UPREV = TIP_Z_UPREV, Z_U = TIP_Z_U };
enum { Z_SIGMA = TIP_Z_SIGMA, NZ = TIP_NZ, NX = TIP_NX, NXI = TIP_NXI, NV = TIP_NV };
/* Slots of v = z + NXI. */
enum { V_U = Z_U - NXI, V_SIGMA = Z_SIGMA - NXI };
/* Slots of the root step r = (du_0, dsigma^0..3_0). */
#define ROOT_U 0
#define ROOT_SIGMA(s) (1 + (s))
#define NROOT (1 + NS)
/* Pivots of the Cholesky factorisations at or below this are taken as a wrong inertia. */
#define PIVOT_MIN 1e-14
/* A stage's barrier terms take one log of their slacks' product while it lies in [PRODUCT_MIN, PRODUCT_MAX]. */
#define PRODUCT_MIN 1e-250
#define PRODUCT_MAX 1e250

/* The structure of the dynamics' Jacobian J = d f / d z (NXI x NZ), f = (x_next(theta, phi, psi, u), u): the rows
   of x_next depend on the kite states and u only (columns Z_UPREV and Z_SIGMA are zero), and the row of u_prev is
   the unit row of Z_U (checked when the stage functions are generated, towkite.nmpc.tree_ip). The loops below skip
   the zero terms and add the unit ones in the order of the full products, so they give the same numbers. */
#define JAC_COLS 4
static const int jac_col[JAC_COLS] = {Z_THETA, Z_PHI, Z_PSI, Z_U};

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
/* IPOPT's safeguard of a multiplier v of a slack s: clamp_to(v, mu / (kappa s), kappa mu / s), kappa = kappa_sigma
   (> 4). Where the product v s lies in [2 mu / kappa, kappa mu / 2] (computed, so within a few rounding errors of the
   exact one), v is strictly inside both computed bounds, so the result is v without the two divisions: a factor of
   two covers the rounding of the products and quotients many times over, and a NaN or an out-of-range product takes
   the divisions. */
static inline double multiplier_safeguard(double v, double mu, double s, double kappa) {
  double vs = v * s;
  if (s > 0.0 && vs >= 2.0 / kappa * mu && vs <= 0.5 * kappa * mu) return v;
  return clamp_to(v, mu / (kappa * s), kappa * mu / s);
}

/* ---- bounds of the stage variables ---------------------------------------------------------- */

/* lower / upper bound of stage variable i at (s, k); returns 0 if unbounded. */
/* u_0's bound is counted once per scenario: the barrier problems are then those of the stacked NLP, whose four
   copies u^s_0 (tied by non-anticipativity) each carry it, as fatrop and IPOPT solve it. */
static int has_lo(const tip_workspace_t *m, int s, int k, int i) {
  (void)s;
  if (k == 0) return i == Z_U || i == Z_SIGMA;
  if (k == m->N) return i < NX;
  return i < NX || i == Z_U || i == Z_SIGMA;
}
static int has_hi(const tip_workspace_t *m, int s, int k, int i) {
  (void)s;
  if (k == 0) return i == Z_U;
  if (k == m->N) return i < NX;
  return i < NX || i == Z_U;
}
static double lo_of(const tip_workspace_t *m, int i) {
  return i < NX ? m->data.x_lower[i] : (i == Z_U ? -m->data.u_max : 0.0);
}
static double hi_of(const tip_workspace_t *m, int i) { return i < NX ? m->data.x_upper[i] : m->data.u_max; }
/* whether stage variable i at stage k is a decision variable (xi_0 is fixed, stage N has no v). */
static int is_var(const tip_workspace_t *m, int k, int i) {
  if (k == 0) return i >= NXI;
  if (k == m->N) return i < NXI;
  return 1;
}

/* ---- function evaluations --------------------------------------------------------------------- */

/* the thrust term of stage N of the four chains at z: its value into l and, with gl and H, its derivatives */
static void eval_terminal(tip_workspace_t *m, const double *z, double *l, double *gl, double *H) {
  const double *arg[NS * 2];
  double *res[NS * 3];
  for (int s = 0; s < NS; s++) {
    int st = ST(m, s, m->N);
    arg[2 * s] = z + NZ * st;
    arg[2 * s + 1] = m->data.scenario[s];
    if (gl) {
      res[3 * s] = l + st;
      res[3 * s + 1] = gl + NZ * st;
      res[3 * s + 2] = H + NZ * NZ * st;
    } else {
      res[s] = l + st;
    }
  }
  if (gl)
    ts_term_lanes(arg, res);
  else
    ts_tval_lanes(arg, res);
}

/* values and derivatives of every stage at (z, pi, y) into f, J, l, gl, c, gc, H: the iterate's (trial 0) or the
   trial's (trial 1: z_t, pi_t, y_t into f_t, J_t, l_t, gl_t, c_t, gc_t, H_t); stage k of the four chains in one call */
static void eval_derivatives(tip_workspace_t *m, int trial) {
  const double *z = trial ? m->z_t : m->z, *pi = trial ? m->pi_t : m->pi, *y = trial ? m->y_t : m->y;
  double *f = trial ? m->f_t : m->f, *J = trial ? m->J_t : m->J, *l = trial ? m->l_t : m->l;
  double *gl = trial ? m->gl_t : m->gl, *c = trial ? m->c_t : m->c, *gc = trial ? m->gc_t : m->gc;
  double *H = trial ? m->H_t : m->H;
  const double *arg[NS * 6];
  double *res[NS * 7];
  for (int k = 0; k < m->N; k++) {
    double par[2] = {m->data.eta, k >= 1 ? 1.0 : 0.0};
    for (int s = 0; s < NS; s++) {
      int st = ST(m, s, k);
      const double **a = arg + 6 * s;
      double **r = res + 7 * s;
      a[0] = z + NZ * st;
      a[1] = z + NZ * st + NXI;
      a[2] = m->data.scenario[s];
      a[3] = par;
      a[4] = pi + NXI * ST(m, s, k + 1);
      a[5] = y + st;
      r[0] = f + NXI * st;
      r[1] = J + NXI * NZ * st;
      r[2] = l + st;
      r[3] = gl + NZ * st;
      r[4] = c + st;
      r[5] = gc + NZ * st;
      r[6] = H + NZ * NZ * st;
    }
    ts_stage_lanes(arg, res);
  }
  eval_terminal(m, z, l, gl, H);
}

static void swap_arrays(double **a, double **b) {
  double *tmp = *a;
  *a = *b;
  *b = tmp;
}

/* values (f, l, c) at the trial point z_t into f_t, l_t, c_t; stage k of the four chains in one call */
static void eval_values(tip_workspace_t *m) {
  const double *arg[NS * 4];
  double *res[NS * 3];
  for (int k = 0; k < m->N; k++) {
    double par[2] = {m->data.eta, k >= 1 ? 1.0 : 0.0};
    for (int s = 0; s < NS; s++) {
      int st = ST(m, s, k);
      arg[4 * s] = m->z_t + NZ * st;
      arg[4 * s + 1] = m->z_t + NZ * st + NXI;
      arg[4 * s + 2] = m->data.scenario[s];
      arg[4 * s + 3] = par;
      res[3 * s] = m->f_t + NXI * st;
      res[3 * s + 1] = m->l_t + st;
      res[3 * s + 2] = m->c_t + st;
    }
    ts_val_lanes(arg, res);
  }
  eval_terminal(m, m->z_t, m->l_t, NULL, NULL);
}

/* ---- merit quantities -------------------------------------------------------------------------- */

/* barrier objective and l1 constraint violation of (z, t) with values (f, l, c).
   The barrier terms of a stage (up to ten slacks) take one log of their product; a stage whose product leaves
   [PRODUCT_MIN, PRODUCT_MAX], or has a slack that is not positive, takes one log per slack. */
static void merit(const tip_workspace_t *m, const double *z, const double *t, const double *f, const double *l,
                  const double *c, double mu, double *phi, double *theta) {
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
      if (positive && prod >= PRODUCT_MIN && prod <= PRODUCT_MAX) {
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

static kkt_t kkt_error(tip_workspace_t *m, double mu) {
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
          m->products[n_bound] = pr;
          e.compl_mu = acc_max(e.compl_mu, fabs(pr - mu));
          e.compl0 = acc_max(e.compl0, fabs(pr));
          sum_bound += m->zl[NZ * st + i];
          n_bound++;
        }
        if (has_hi(m, s, k, i)) {
          double pr = (hi_of(m, i) - z[i]) * m->zu[NZ * st + i];
          m->products[n_bound] = pr;
          e.compl_mu = acc_max(e.compl_mu, fabs(pr - mu));
          e.compl0 = acc_max(e.compl0, fabs(pr));
          sum_bound += m->zu[NZ * st + i];
          n_bound++;
        }
      }
      if (k < m->N) {
        double pr = m->t[st] * m->y[st];
        m->products[n_bound] = pr;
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
  const double smax = m->opt.s_max;
  e.sd = fmax(smax, (sum_mult + sum_bound) / (double)(n_mult + n_bound)) / smax;
  e.sc = fmax(smax, sum_bound / (double)n_bound) / smax;
  m->n_products = n_bound;
  return e;
}

/* the KKT error e of kkt_error at the same iterate, with its barrier complementarity at mu instead (the products in
   the order kkt_error met them: the same maximum) */
static kkt_t kkt_error_at(const tip_workspace_t *m, kkt_t e, double mu) {
  e.compl_mu = 0.0;
  for (long j = 0; j < m->n_products; j++) e.compl_mu = acc_max(e.compl_mu, fabs(m->products[j] - mu));
  return e;
}

static double err_of(kkt_t e, int barrier) {
  return fmax(fmax(e.dual / e.sd, e.primal), (barrier ? e.compl_mu : e.compl0) / e.sc);
}

/* ---- Newton step: condensed stage QPs and the tree Riccati recursion -------------------------- */

/* the diagonal of the stage QP at (s, k) regularised by delta, from the barrier terms build_stage_qp kept: each
   entry is the Hessian's, plus delta, the bound terms and the height row's rank-one term, in the order of adding each
   term to a copy of H */
static void set_stage_qp_diagonal(tip_workspace_t *m, int s, int k, double delta) {
  int st = ST(m, s, k);
  double *Q = m->Q + NZ * NZ * st;
  for (int i = 0; i < NZ; i++) {
    double d = m->H[NZ * NZ * st + i + NZ * i];
    if (is_var(m, k, i)) {
      d += delta;
      if (has_lo(m, s, k, i)) d += m->sig_l[NZ * st + i];
      if (has_hi(m, s, k, i)) d += m->sig_u[NZ * st + i];
    }
    if (k < m->N) {
      double g = m->gc[NZ * st + i];
      d += m->sig_t[st] * g * g;
    }
    Q[i + NZ * i] = d;
  }
}

/* stage QP (Q, q) at (s, k) with the barrier terms of bounds and the height row, regularised by delta; keeps the
   barrier terms (sig_l, bar_l, sig_u, bar_u, sig_t, bar_t) */
static void build_stage_qp(tip_workspace_t *m, int s, int k, double mu, double delta) {
  int st = ST(m, s, k);
  double *Q = m->Q + NZ * NZ * st, *q = m->q + NZ * st;
  const double *H = m->H + NZ * NZ * st, *gl = m->gl + NZ * st, *z = m->z + NZ * st;
  for (int i = 0; i < NZ; i++) {
    q[i] = gl[i];
    if (!is_var(m, k, i)) continue;
    if (has_lo(m, s, k, i)) {
      double sl = z[i] - lo_of(m, i);
      m->sig_l[NZ * st + i] = m->zl[NZ * st + i] / sl;
      m->bar_l[NZ * st + i] = mu / sl;
      q[i] -= m->bar_l[NZ * st + i];
    }
    if (has_hi(m, s, k, i)) {
      double su = hi_of(m, i) - z[i];
      m->sig_u[NZ * st + i] = m->zu[NZ * st + i] / su;
      m->bar_u[NZ * st + i] = mu / su;
      q[i] += m->bar_u[NZ * st + i];
    }
  }
  if (k < m->N) {
    const double *g = m->gc + NZ * st;
    double sig = m->y[st] / m->t[st], bar = mu / m->t[st], rp = m->c[st] - m->t[st];
    m->sig_t[st] = sig;
    m->bar_t[st] = bar;
    double w = bar - sig * rp;
    for (int i = 0; i < NZ; i++) q[i] -= g[i] * w;
    for (int j = 0; j < NZ; j++)
      for (int i = 0; i < NZ; i++)
        if (i != j) Q[i + NZ * j] = H[i + NZ * j] + sig * g[i] * g[j];
  } else {
    for (int j = 0; j < NZ; j++)
      for (int i = 0; i < NZ; i++)
        if (i != j) Q[i + NZ * j] = H[i + NZ * j];
  }
  set_stage_qp_diagonal(m, s, k, delta);
}

/* Cholesky factorisation of an n x n column-major SPD matrix in place (lower); 0 if not positive definite */
static int chol(double *A, int n) {
  for (int j = 0; j < n; j++) {
    double dj = A[j + n * j];
    for (int k = 0; k < j; k++) dj -= A[j + n * k] * A[j + n * k];
    if (!(dj > PIVOT_MIN)) return 0;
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
/* The backward recursion of the four chains down to stage 1, chain s in lane s; returns 0 on wrong inertia of any.
   Leaves P_k, p_k (k = 1..N) and K_k, kap_k (k = 1..N-1) of each chain. Stage k condenses its QP with the cost-to-go
   of stage k + 1 (M = Q + J^T P J, mv = q + J^T (P b + p), b the dynamics' residual), eliminates v = (u, sigma) by
   the 2 x 2 Cholesky factor of M_vv (K = -M_vv^{-1} M_vx, kap = -M_vv^{-1} mv_v) and symmetrises the new P. */
_Static_assert(sizeof(tip_lanes) == NS * sizeof(double), "tip_lanes must hold one double per scenario chain");
#define LANE_LOAD(base, idx) ((tip_lanes){(base)[0][idx], (base)[1][idx], (base)[2][idx], (base)[3][idx]})
#define LANE_STORE(base, idx, v)                              \
  do {                                                        \
    tip_lanes v_ = (v);                                       \
    for (int l_ = 0; l_ < NS; l_++) (base)[l_][idx] = v_[l_]; \
  } while (0)
static int lanes_positive(tip_lanes v) {
  int ok = 1;
  for (int l = 0; l < NS; l++) ok &= v[l] > PIVOT_MIN;
  return ok;
}
TIP_LANES_CLONES static int riccati_lanes(tip_workspace_t *m) {
  int N = m->N;
  tip_lanes Pn[NXI * NXI], pn[NXI];
  for (int i = 0; i < NXI; i++) {
    const double *q[NS], *Q[NS];
    for (int s = 0; s < NS; s++) {
      int stN = ST(m, s, N);
      q[s] = m->q + NZ * stN;
      Q[s] = m->Q + NZ * NZ * stN;
    }
    pn[i] = LANE_LOAD(q, i);
    for (int j = 0; j < NXI; j++) Pn[i + NXI * j] = LANE_LOAD(Q, i + NZ * j);
  }
  for (int s = 0; s < NS; s++) { /* P_N, p_N: the terminal stage QP's xi block */
    int stN = ST(m, s, N);
    for (int i = 0; i < NXI; i++) {
      m->p[NXI * stN + i] = pn[i][s];
      for (int j = 0; j < NXI; j++) m->P[NXI * NXI * stN + i + NXI * j] = Pn[i + NXI * j][s];
    }
  }
  const tip_lanes half = {0.5, 0.5, 0.5, 0.5}, zero = {0.0, 0.0, 0.0, 0.0};
  for (int k = N - 1; k >= 1; k--) {
    const double *J[NS], *Q[NS], *q[NS], *f[NS], *zn[NS];
    double *K[NS], *kap[NS], *P[NS], *p[NS];
    for (int s = 0; s < NS; s++) {
      int st = ST(m, s, k), sn = ST(m, s, k + 1);
      J[s] = m->J + NXI * NZ * st;
      Q[s] = m->Q + NZ * NZ * st;
      q[s] = m->q + NZ * st;
      f[s] = m->f + NXI * st;
      zn[s] = m->z + NZ * sn;
      K[s] = m->K + NV * NXI * st;
      kap[s] = m->kap + NV * st;
      P[s] = m->P + NXI * NXI * st;
      p[s] = m->p + NXI * st;
    }
    tip_lanes b[NXI], Pbp[NXI], PJ[NXI * NZ], M[NZ * NZ], mv[NZ];
    for (int r = 0; r < NXI; r++) b[r] = LANE_LOAD(f, r) - LANE_LOAD(zn, r);
    for (int r = 0; r < NXI; r++) {
      tip_lanes a = pn[r];
      for (int c2 = 0; c2 < NXI; c2++) a += Pn[r + NXI * c2] * b[c2];
      Pbp[r] = a;
    }
    for (int c = 0; c < JAC_COLS; c++) {
      int j = jac_col[c];
      for (int r = 0; r < NXI; r++) {
        tip_lanes a = zero;
        for (int c2 = 0; c2 < NX; c2++) a += Pn[r + NXI * c2] * LANE_LOAD(J, c2 + NXI * j);
        if (j == Z_U) a += Pn[r + NXI * Z_UPREV];
        PJ[r + NXI * j] = a;
      }
    }
    for (int j = 0; j < NZ; j++)
      for (int i = j; i < NZ; i++) {
        tip_lanes a = LANE_LOAD(Q, i + NZ * j);
        M[i + NZ * j] = a;
        M[j + NZ * i] = a;
      }
    for (int c = 0; c < JAC_COLS; c++) {
      int j = jac_col[c];
      for (int ci = c; ci < JAC_COLS; ci++) {
        int i = jac_col[ci];
        tip_lanes a = LANE_LOAD(Q, i + NZ * j);
        for (int r = 0; r < NX; r++) a += LANE_LOAD(J, r + NXI * i) * PJ[r + NXI * j];
        if (i == Z_U) a += PJ[Z_UPREV + NXI * j];
        M[i + NZ * j] = a;
        M[j + NZ * i] = a;
      }
    }
    for (int j = 0; j < NZ; j++) {
      tip_lanes a = LANE_LOAD(q, j);
      if (j != Z_UPREV && j != Z_SIGMA) {
        for (int r = 0; r < NX; r++) a += LANE_LOAD(J, r + NXI * j) * Pbp[r];
        if (j == Z_U) a += Pbp[Z_UPREV];
      }
      mv[j] = a;
    }
    tip_lanes L00 = M[Z_U + NZ * Z_U], L10 = M[Z_SIGMA + NZ * Z_U], L11 = M[Z_SIGMA + NZ * Z_SIGMA];
    if (!lanes_positive(L00)) return 0;
    L00 = tip_lanes_sqrt(L00);
    L10 /= L00;
    L11 -= L10 * L10;
    if (!lanes_positive(L11)) return 0;
    L11 = tip_lanes_sqrt(L11);
    tip_lanes Kl[NV * NXI], kl[NV];
    for (int j = 0; j <= NXI; j++) {
      tip_lanes r0 = j < NXI ? M[Z_U + NZ * j] : mv[Z_U], r1 = j < NXI ? M[Z_SIGMA + NZ * j] : mv[Z_SIGMA];
      tip_lanes y0 = r0 / L00, y1 = (r1 - L10 * y0) / L11;
      tip_lanes x1 = y1 / L11, x0 = (y0 - L10 * x1) / L00;
      if (j < NXI) {
        Kl[V_U + NV * j] = -x0;
        Kl[V_SIGMA + NV * j] = -x1;
      } else {
        kl[V_U] = -x0;
        kl[V_SIGMA] = -x1;
      }
    }
    for (int i = 0; i < NV * NXI; i++) LANE_STORE(K, i, Kl[i]);
    for (int i = 0; i < NV; i++) LANE_STORE(kap, i, kl[i]);
    for (int j = 0; j < NXI; j++) {
      for (int i = 0; i < NXI; i++)
        Pn[i + NXI * j] =
            M[i + NZ * j] + M[i + NZ * Z_U] * Kl[V_U + NV * j] + M[i + NZ * Z_SIGMA] * Kl[V_SIGMA + NV * j];
      pn[j] = mv[j] + M[j + NZ * Z_U] * kl[V_U] + M[j + NZ * Z_SIGMA] * kl[V_SIGMA];
    }
    for (int j = 0; j < NXI; j++)
      for (int i = j + 1; i < NXI; i++) {
        tip_lanes a = half * (Pn[i + NXI * j] + Pn[j + NXI * i]);
        Pn[i + NXI * j] = a;
        Pn[j + NXI * i] = a;
      }
    for (int i = 0; i < NXI * NXI; i++) LANE_STORE(P, i, Pn[i]);
    for (int i = 0; i < NXI; i++) LANE_STORE(p, i, pn[i]);
  }
  return 1;
}
/* the full Newton step for the condensed system; returns 0 on wrong inertia. With `rebuild` the stage QPs are
   built at the iterate and mu; without, they are those of the previous call at the same iterate and mu (an inertia
   correction), and only their diagonals change to the new delta. */
static int newton_step(tip_workspace_t *m, double mu, double delta, int rebuild) {
  int N = m->N;
  for (int s = 0; s < NS; s++)
    for (int k = 0; k <= N; k++) {
      if (rebuild)
        build_stage_qp(m, s, k, mu, delta);
      else
        set_stage_qp_diagonal(m, s, k, delta);
    }
  if (!riccati_lanes(m)) return 0;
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
      const double *dz = m->dz + NZ * st;
      for (int i = 0; i < NZ; i++) {
        m->dzl[NZ * st + i] = 0.0;
        m->dzu[NZ * st + i] = 0.0;
        if (has_lo(m, s, k, i))
          m->dzl[NZ * st + i] = m->bar_l[NZ * st + i] - m->zl[NZ * st + i] - m->sig_l[NZ * st + i] * dz[i];
        if (has_hi(m, s, k, i))
          m->dzu[NZ * st + i] = m->bar_u[NZ * st + i] - m->zu[NZ * st + i] + m->sig_u[NZ * st + i] * dz[i];
      }
      if (k < N) {
        const double *g = m->gc + NZ * st;
        double gd = 0.0;
        for (int i = 0; i < NZ; i++) gd += g[i] * dz[i];
        double dtt = gd + (m->c[st] - m->t[st]);
        m->dt[st] = dtt;
        m->dy[st] = m->bar_t[st] - m->y[st] - m->sig_t[st] * dtt;
      }
    }
  return 1;
}

/* ---- line search helpers ----------------------------------------------------------------------- */

/* largest alpha in (0, 1] keeping primal slacks (bounds, t) >= (1 - tau) of their value */
static double max_primal_step(const tip_workspace_t *m, double tau) {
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

static double max_dual_step(const tip_workspace_t *m, double tau) {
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

/* directional derivative of the barrier objective along the step (at the Newton system's iterate and mu, whose
   barrier terms build_stage_qp kept) */
static double barrier_slope(const tip_workspace_t *m) {
  double D = 0.0;
  for (int s = 0; s < NS; s++)
    for (int k = 0; k <= m->N; k++) {
      int st = ST(m, s, k);
      const double *dz = m->dz + NZ * st;
      for (int i = 0; i < NZ; i++) {
        if (!is_var(m, k, i)) continue;
        double g = m->gl[NZ * st + i];
        if (has_lo(m, s, k, i)) g -= m->bar_l[NZ * st + i];
        if (has_hi(m, s, k, i)) g += m->bar_u[NZ * st + i];
        D += g * dz[i];
      }
      if (k < m->N) D -= m->bar_t[st] * m->dt[st];
    }
  return D;
}

static int in_filter(const tip_workspace_t *m, double theta, double phi) {
  for (int j = 0; j < m->nfilter; j++)
    if (theta >= m->filter[j][0] && phi >= m->filter[j][1]) return 1;
  return 0;
}

/* A line search adds at most one entry (the accepted trial's), one line search per iteration, and a solve takes at
   most opt.max_iter <= max_iter iterations (tip_solve checks): the filter's max_iter entries always suffice. */
static void add_filter(tip_workspace_t *m, double theta, double phi) {
  m->filter[m->nfilter][0] = theta;
  m->filter[m->nfilter][1] = phi;
  m->nfilter++;
}
/* ---- the workspace ------------------------------------------------------------------------------ */

/* The workspace's arrays and their doubles per stage, in their order in the block after the struct. */
#define WS_ARRAYS(X)                                                                                              \
  X(z, NZ) X(t, 1) X(y, 1) X(zl, NZ) X(zu, NZ) X(pi, NXI) X(f, NXI) X(J, NXI * NZ) X(l, 1) X(gl, NZ) X(c, 1)     \
  X(gc, NZ) X(H, NZ * NZ) X(Q, NZ * NZ) X(q, NZ) X(P, NXI * NXI) X(p, NXI) X(K, NV * NXI) X(kap, NV)             \
  X(sig_l, NZ) X(bar_l, NZ) X(sig_u, NZ) X(bar_u, NZ) X(sig_t, 1) X(bar_t, 1) X(products, 2 * NZ + 1)           \
  X(dz, NZ) X(dt, 1) X(dy, 1) X(dzl, NZ) X(dzu, NZ) X(pin, NXI) X(z_t, NZ) X(t_t, 1) X(f_t, NXI) X(l_t, 1)        \
  X(c_t, 1) X(pi_t, NXI) X(y_t, 1) X(J_t, NXI * NZ) X(gl_t, NZ) X(gc_t, NZ) X(H_t, NZ * NZ) X(d_y, 1) X(d_zl, NZ) \
  X(d_zu, NZ) X(d_pi, NXI)

static size_t aligned(size_t bytes) { return (bytes + TIP_MEM_ALIGN - 1) / TIP_MEM_ALIGN * TIP_MEM_ALIGN; }

/* Lay the workspace of horizon N and max_iter iterations out at base (NULL: only count); returns its bytes. */
static size_t lay_out(int N, int max_iter, char *base) {
  size_t nst = (size_t)NS * ((size_t)N + 1), offset = aligned(sizeof(tip_workspace_t));
  tip_workspace_t *m = (tip_workspace_t *)base;
#define PLACE(name, per_stage)                 \
  if (m) m->name = (double *)(base + offset); \
  offset += aligned(sizeof(double) * (size_t)(per_stage) * nst);
  WS_ARRAYS(PLACE)
#undef PLACE
  if (m) m->filter = (double(*)[2])(base + offset);
  offset += aligned(sizeof(double[2]) * (size_t)max_iter);
  return offset;
}

TIP_EXPORT size_t tip_memsize(int N, int max_iter) {
  if (N < 1 || N > TIP_MAX_HORIZON || max_iter < 0) return 0;
  return lay_out(N, max_iter, NULL);
}

TIP_EXPORT int tip_create(int N, int max_iter, void *mem, tip_workspace_t **ws) {
  *ws = NULL;
  if (N < 1 || N > TIP_MAX_HORIZON) return TIP_INVALID_HORIZON;
  if (max_iter < 0) return TIP_INVALID_OPTIONS;
  if (!mem || (uintptr_t)mem % TIP_MEM_ALIGN != 0) return TIP_MISALIGNED_MEMORY;
  memset(mem, 0, lay_out(N, max_iter, NULL));
  lay_out(N, max_iter, mem);
  tip_workspace_t *m = mem;
  m->N = N;
  m->max_iter = max_iter;
  *ws = m;
  return TIP_SOLVED;
}

TIP_EXPORT void tip_default_options(tip_options_t *opt) {
  *opt = (tip_options_t){
      .tol = 1e-8,
      .mu_init = 0.1,
      .bound_push = 1e-2,
      .mu_linear_decrease_factor = 0.2,
      .mu_superlinear_decrease_power = 1.5,
      .barrier_tol_factor = 10.0,
      .mu_min_divisor = 10.0,
      .tau_min = 0.99,
      .kappa_sigma = 1e10,
      .s_max = 100.0,
      .gamma_theta = 1e-5,
      .gamma_phi = 1e-8,
      .delta = 1.0,
      .s_phi = 2.3,
      .s_theta = 1.1,
      .eta_phi = 1e-8,
      .alpha_min_frac = 0.05,
      .alpha_min_floor = 1e-12,
      .theta_max_fact = 1e4,
      .theta_min_fact = 1e-4,
      .first_hessian_perturbation = 1e-4,
      .min_hessian_perturbation = 1e-20,
      .max_hessian_perturbation = 1e40,
      .perturb_inc_fact_first = 100.0,
      .perturb_inc_fact = 8.0,
      .perturb_dec_divisor = 3.0,
      .max_iter = 3000,
      .warm_duals = 0,
  };
}

/* ---- the stored multipliers ----------------------------------------------------------------------- */

TIP_EXPORT void tip_forget_duals(tip_workspace_t *m) { m->duals_ok = 0; }

TIP_EXPORT int tip_duals_size(const tip_workspace_t *m) { return (1 + 2 * NZ + NXI) * NS * (m->N + 1); }

TIP_EXPORT int tip_get_duals(const tip_workspace_t *m, double *out) {
  size_t nst = (size_t)NS * ((size_t)m->N + 1);
  memcpy(out, m->d_y, sizeof(double) * nst);
  memcpy(out + nst, m->d_zl, sizeof(double) * NZ * nst);
  memcpy(out + (1 + NZ) * nst, m->d_zu, sizeof(double) * NZ * nst);
  memcpy(out + (1 + 2 * NZ) * nst, m->d_pi, sizeof(double) * NXI * nst);
  return m->duals_ok;
}

TIP_EXPORT void tip_set_duals(tip_workspace_t *m, const double *in, int ok) {
  size_t nst = (size_t)NS * ((size_t)m->N + 1);
  memcpy(m->d_y, in, sizeof(double) * nst);
  memcpy(m->d_zl, in + nst, sizeof(double) * NZ * nst);
  memcpy(m->d_zu, in + (1 + NZ) * nst, sizeof(double) * NZ * nst);
  memcpy(m->d_pi, in + (1 + 2 * NZ) * nst, sizeof(double) * NXI * nst);
  m->duals_ok = ok;
}

/* The stored multipliers shifted by one stage into the iterate: stage k takes stage k + 1's bound multipliers,
   height-row multiplier and costate; the last stage keeps its own, and so do the inputs of stage N - 1 and its
   height row (stage N has none). */
static void shift_stored_duals(tip_workspace_t *m) {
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
static void store_duals(tip_workspace_t *m) {
  int nst = NS * (m->N + 1);
  memcpy(m->d_y, m->y, sizeof(double) * nst);
  memcpy(m->d_zl, m->zl, sizeof(double) * NZ * nst);
  memcpy(m->d_zu, m->zu, sizeof(double) * NZ * nst);
  memcpy(m->d_pi, m->pi, sizeof(double) * NXI * nst);
}

/* ---- the solve ------------------------------------------------------------------------------------ */

/* The state a solve carries from one iteration to the next. */
typedef struct {
  double mu, tau;                    /* barrier parameter, fraction to the boundary */
  double phi_acc, theta_acc, mu_acc; /* merit of the last accepted trial, at mu_acc (-1: none yet) */
  int left_first;                    /* iteration at which the first barrier problem was left, -1: not yet */
  int have_derivatives;              /* the iterate's derivatives are those of the accepted trial */
  int passes, value_passes;          /* evaluations of every stage with and without derivatives */
  int inertia_corrections, backtracks;
} solve_state_t;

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

/* The initial iterate from the primal guess z_io: the guess pushed inside its bounds (u_0 its mean over the chains),
   IPOPT's initial multipliers or, with warm_duals, the stored ones shifted, and the height rows' slacks at
   max(c, bound_push). Returns whether it started from the stored multipliers. */
static int initialise(tip_workspace_t *m, const double *z_io) {
  int N = m->N, nst = NS * (N + 1);
  const double kappa = m->opt.bound_push;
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
  memcpy(m->z_t, m->z, sizeof(double) * NZ * nst);
  eval_values(m);
  for (int s = 0; s < NS; s++)
    for (int k = 0; k < N; k++) {
      int st = ST(m, s, k);
      m->t[st] = fmax(m->c_t[st], kappa);
    }
  m->duals_ok = 0;
  m->delta_last = 0.0;
  m->nfilter = 0;
  return warm_duals;
}

/* IPOPT's monotone barrier update at the iterate of KKT error e (possibly several decreases at once); the first
   decrease of a solve stores the multipliers the next solve may start from. */
static void update_barrier(tip_workspace_t *m, solve_state_t *st, kkt_t e, int iter) {
  const tip_options_t *o = &m->opt;
  for (kkt_t eb = e; err_of(eb, 1) <= o->barrier_tol_factor * st->mu && st->mu > o->tol / o->mu_min_divisor;
       eb = kkt_error_at(m, e, st->mu)) {
    if (st->left_first < 0) {
      store_duals(m);
      st->left_first = iter;
    }
    st->mu = fmax(o->tol / o->mu_min_divisor,
                  fmin(o->mu_linear_decrease_factor * st->mu, pow(st->mu, o->mu_superlinear_decrease_power)));
    st->tau = fmax(o->tau_min, 1.0 - st->mu);
    m->nfilter = 0;
  }
}

/* The Newton step at mu, its system shifted by the smallest diagonal IPOPT's rule finds that gives it the right
   inertia (counted in *corrections); returns 0 if that shift exceeds max_hessian_perturbation. */
static int corrected_newton_step(tip_workspace_t *m, double mu, int *corrections) {
  const tip_options_t *o = &m->opt;
  if (newton_step(m, mu, 0.0, 1)) return 1;
  double delta = m->delta_last == 0.0 ? o->first_hessian_perturbation
                                      : fmax(o->min_hessian_perturbation, m->delta_last / o->perturb_dec_divisor);
  while (!newton_step(m, mu, delta, 0)) {
    delta *= m->delta_last == 0.0 ? o->perturb_inc_fact_first : o->perturb_inc_fact;
    (*corrections)++;
    if (delta > o->max_hessian_perturbation) return 0;
  }
  m->delta_last = delta;
  (*corrections)++;
  return 1;
}

/* The trial point of primal step alpha and multiplier step alpha_z: z_t, t_t, and the costates and height-row
   multipliers pi_t, y_t the step gives it. */
static void set_trial(tip_workspace_t *m, double alpha, double alpha_z, double mu) {
  int N = m->N, nst = NS * (N + 1);
  for (int i = 0; i < NZ * nst; i++) m->z_t[i] = m->z[i] + alpha * m->dz[i];
  /* keep the shared u_0 copies equal (their steps are equal; this removes rounding drift) before the trial is
     evaluated, so that its values and derivatives are those of the point the step takes */
  for (int s = 1; s < NS; s++) m->z_t[NZ * ST(m, s, 0) + Z_U] = m->z_t[NZ * ST(m, 0, 0) + Z_U];
  for (int i = 0; i < nst; i++) m->t_t[i] = m->t[i] + alpha * m->dt[i];
  for (int i = 0; i < NXI * nst; i++) m->pi_t[i] = m->pi[i] + alpha * (m->pin[i] - m->pi[i]);
  for (int s = 0; s < NS; s++) {
    for (int k = 0; k < N; k++) {
      int st = ST(m, s, k);
      double v = m->y[st] + alpha_z * m->dy[st];
      m->y_t[st] = multiplier_safeguard(v, mu, m->t_t[st], m->opt.kappa_sigma);
    }
    m->y_t[ST(m, s, N)] = m->y[ST(m, s, N)]; /* stage N has no height row */
  }
}

/* Whether the filter accepts the trial of merit (phi_t, theta_t) at step alpha from the iterate of merit
   (phi0, theta0) and barrier slope D; an accepted trial that is not an Armijo step on the objective enters the
   filter. */
static int acceptable(tip_workspace_t *m, double phi_t, double theta_t, double phi0, double theta0, double alpha,
                      double D) {
  const tip_options_t *o = &m->opt;
  if (!(isfinite(phi_t) && theta_t <= m->theta_max && !in_filter(m, theta_t, phi_t))) return 0;
  int switching = D < 0 && alpha * pow(-D, o->s_phi) > o->delta * pow(theta0, o->s_theta);
  if (theta0 <= m->theta_min && switching) return phi_t <= phi0 + o->eta_phi * alpha * D;
  int accepted = theta_t <= (1.0 - o->gamma_theta) * theta0 || phi_t <= phi0 - o->gamma_phi * theta0;
  if (accepted) add_filter(m, (1.0 - o->gamma_theta) * theta0, phi0 - o->gamma_phi * theta0);
  return accepted;
}

/* IPOPT's filter line search along the Newton step from the iterate of merit (phi0, theta0): returns 1 with the
   accepted trial in the trial arrays and its multiplier step in *alpha_z (*full_trial: the trial was evaluated with
   its derivatives, the first of a line search, accepted in most iterations), 0 if the step fell below the smallest. */
static int line_search(tip_workspace_t *m, solve_state_t *st, double phi0, double theta0, double *alpha_z,
                       int *full_trial) {
  const tip_options_t *o = &m->opt;
  double alpha = max_primal_step(m, st->tau);
  *alpha_z = max_dual_step(m, st->tau);
  double D = barrier_slope(m);
  double alpha_min = o->alpha_min_frac * o->gamma_theta;
  if (D < 0) {
    alpha_min = fmin(o->gamma_theta, o->gamma_phi * theta0 / (-D));
    if (theta0 <= m->theta_min)
      alpha_min = fmin(alpha_min, o->delta * pow(theta0, o->s_theta) / pow(-D, o->s_phi));
    alpha_min *= o->alpha_min_frac;
  }
  alpha_min = fmax(alpha_min, o->alpha_min_floor);
  for (*full_trial = 1;; *full_trial = 0) {
    set_trial(m, alpha, *alpha_z, st->mu);
    if (*full_trial) {
      eval_derivatives(m, 1);
      st->passes++;
    } else {
      eval_values(m);
      st->value_passes++;
    }
    double phi_t, theta_t;
    merit(m, m->z_t, m->t_t, m->f_t, m->l_t, m->c_t, st->mu, &phi_t, &theta_t);
    st->phi_acc = phi_t;
    st->theta_acc = theta_t;
    st->mu_acc = st->mu;
    if (acceptable(m, phi_t, theta_t, phi0, theta0, alpha, D)) return 1;
    alpha *= 0.5;
    st->backtracks++;
    if (alpha < alpha_min) return 0;
  }
}

/* Take the accepted trial as the iterate (with its derivatives if it was evaluated with them), and the bound
   multipliers' step alpha_z, safeguarded. */
static void take_step(tip_workspace_t *m, double alpha_z, double mu, int with_derivatives) {
  swap_arrays(&m->z, &m->z_t);
  swap_arrays(&m->t, &m->t_t);
  swap_arrays(&m->pi, &m->pi_t);
  swap_arrays(&m->y, &m->y_t);
  if (with_derivatives) {
    double **now[] = {&m->f, &m->J, &m->l, &m->gl, &m->c, &m->gc, &m->H};
    double **trial[] = {&m->f_t, &m->J_t, &m->l_t, &m->gl_t, &m->c_t, &m->gc_t, &m->H_t};
    for (int i = 0; i < 7; i++) swap_arrays(now[i], trial[i]);
  }
  for (int s = 0; s < NS; s++)
    for (int k = 0; k <= m->N; k++) {
      int st = ST(m, s, k);
      const double *z = m->z + NZ * st;
      for (int i = 0; i < NZ; i++) {
        if (has_lo(m, s, k, i)) {
          double v = m->zl[NZ * st + i] + alpha_z * m->dzl[NZ * st + i], sl = z[i] - lo_of(m, i);
          m->zl[NZ * st + i] = multiplier_safeguard(v, mu, sl, m->opt.kappa_sigma);
        }
        if (has_hi(m, s, k, i)) {
          double v = m->zu[NZ * st + i] + alpha_z * m->dzu[NZ * st + i], su = hi_of(m, i) - z[i];
          m->zu[NZ * st + i] = multiplier_safeguard(v, mu, su, m->opt.kappa_sigma);
        }
      }
    }
}

/* Whether the options are in the ranges the algorithm needs (tree_ip.h); each comparison is false for a NaN. The
   growth factors above 1, a positive first shift and a positive floor of the step make the inertia correction and the
   line search end; kappa_sigma > 4 is the multiplier safeguard's shortcut's premise. */
static int options_valid(const tip_options_t *o, int max_iter_capacity) {
  int in_unit = o->mu_linear_decrease_factor > 0.0 && o->mu_linear_decrease_factor < 1.0 && o->tau_min > 0.0 &&
                o->tau_min < 1.0 && o->gamma_theta > 0.0 && o->gamma_theta < 1.0 && o->gamma_phi > 0.0 &&
                o->gamma_phi < 1.0 && o->eta_phi > 0.0 && o->eta_phi < 0.5 && o->alpha_min_frac > 0.0 &&
                o->alpha_min_frac <= 1.0 && o->bound_push > 0.0 && o->bound_push < 1.0;
  int positive = o->tol > 0.0 && o->mu_init > 0.0 && o->barrier_tol_factor > 0.0 && o->mu_min_divisor > 0.0 &&
                 o->s_max >= 1.0 && o->delta > 0.0 && o->alpha_min_floor > 0.0 && o->theta_max_fact > 0.0 &&
                 o->theta_min_fact > 0.0 && o->min_hessian_perturbation > 0.0 &&
                 o->first_hessian_perturbation > 0.0 && isfinite(o->max_hessian_perturbation) &&
                 o->max_hessian_perturbation >= o->first_hessian_perturbation;
  int growing = o->mu_superlinear_decrease_power > 1.0 && o->mu_superlinear_decrease_power < 2.0 &&
                o->s_phi > 1.0 && o->s_theta > 1.0 && o->perturb_inc_fact_first > 1.0 && o->perturb_inc_fact > 1.0 &&
                o->perturb_dec_divisor > 1.0 && o->kappa_sigma > 4.0;
  return in_unit && positive && growing && isfinite(o->tol + o->mu_init + o->s_max + o->theta_max_fact) &&
         o->max_iter >= 0 && o->max_iter <= max_iter_capacity;
}

TIP_EXPORT int tip_solve(tip_workspace_t *m, double *z_io, const tip_data_t *data, const tip_options_t *opt,
                         tip_stats_t *stats) {
  if (!options_valid(opt, m->max_iter)) {
    memset(stats, 0, sizeof *stats);
    stats->status = TIP_INVALID_OPTIONS;
    return TIP_INVALID_OPTIONS;
  }
  m->data = *data;
  m->opt = *opt;
  int warm_duals = initialise(m, z_io);
  solve_state_t st = {.mu = opt->mu_init, .mu_acc = -1.0, .left_first = -1, .value_passes = 1};
  st.tau = fmax(opt->tau_min, 1.0 - st.mu);
  tip_status_t status = TIP_MAX_ITER;
  kkt_t e = {0};
  int iter = 0;
  for (;; iter++) {
    if (!st.have_derivatives) {
      eval_derivatives(m, 0);
      st.passes++;
    }
    st.have_derivatives = 0;
    e = kkt_error(m, st.mu);
    if (!isfinite(e.dual) || !isfinite(e.primal)) {
      status = TIP_NON_FINITE;
      break;
    }
    if (err_of(e, 0) <= opt->tol) {
      status = TIP_SOLVED;
      break;
    }
    if (iter >= opt->max_iter) {
      status = TIP_MAX_ITER;
      break;
    }
    update_barrier(m, &st, e, iter);
    /* the merit of the point the last line search accepted, unless mu changed since (ts_stage_lanes' f, l, c are
       ts_val_lanes' to the bit: one expression graph) */
    double phi0 = st.phi_acc, theta0 = st.theta_acc;
    if (st.mu != st.mu_acc) merit(m, m->z, m->t, m->f, m->l, m->c, st.mu, &phi0, &theta0);
    if (iter == 0) {
      m->theta_max = opt->theta_max_fact * fmax(1.0, theta0);
      m->theta_min = opt->theta_min_fact * fmax(1.0, theta0);
    }
    if (!corrected_newton_step(m, st.mu, &st.inertia_corrections)) {
      status = TIP_NON_FINITE;
      break;
    }
    double alpha_z;
    int full_trial;
    if (!line_search(m, &st, phi0, theta0, &alpha_z, &full_trial)) {
      status = TIP_LINE_SEARCH_FAILED;
      break;
    }
    take_step(m, alpha_z, st.mu, full_trial);
    st.have_derivatives = full_trial;
  }
  int nst = NS * (m->N + 1);
  double obj = 0.0;
  for (int i = 0; i < nst; i++) obj += m->l[i];
  memcpy(z_io, m->z, sizeof(double) * NZ * nst);
  *stats = (tip_stats_t){
      .status = status,
      .iterations = iter,
      .objective = obj,
      .mu_final = st.mu,
      .kkt_error = err_of(e, 0),
      .inertia_corrections = st.inertia_corrections,
      .backtracks = st.backtracks,
      .warm_duals = warm_duals,
      .mu_init_iterations = st.left_first < 0 ? iter : st.left_first,
      .derivative_passes = st.passes,
      .value_passes = st.value_passes,
  };
  m->duals_ok = status == TIP_SOLVED && st.left_first >= 0;
  return status;
}

/* ---- status names, struct layouts, test entry points ------------------------------------------------------ */

#define STATUS_NAME(code, name) name,
static const char *const status_names[] = {TIP_STATUS_TABLE(STATUS_NAME)};
#undef STATUS_NAME

TIP_EXPORT int tip_status_count(void) { return TIP_STATUS_COUNT; }

TIP_EXPORT const char *tip_status_name(int code) {
  return code >= 0 && code < TIP_STATUS_COUNT ? status_names[code] : NULL;
}

#define DATA_FIELD(type, name, dims) {#name, #type, offsetof(tip_data_t, name), sizeof(((tip_data_t *)0)->name)},
#define OPTIONS_FIELD(type, name, dims) \
  {#name, #type, offsetof(tip_options_t, name), sizeof(((tip_options_t *)0)->name)},
#define STATS_FIELD(type, name, dims) {#name, #type, offsetof(tip_stats_t, name), sizeof(((tip_stats_t *)0)->name)},
static const tip_field_t data_fields[] = {TIP_DATA_FIELDS(DATA_FIELD)};
static const tip_field_t options_fields[] = {TIP_OPTIONS_FIELDS(OPTIONS_FIELD)};
static const tip_field_t stats_fields[] = {TIP_STATS_FIELDS(STATS_FIELD)};

TIP_EXPORT int tip_fields(int which, const tip_field_t **fields, size_t *size) {
  switch (which) {
    case TIP_STRUCT_DATA:
      *fields = data_fields, *size = sizeof(tip_data_t);
      return (int)(sizeof data_fields / sizeof data_fields[0]);
    case TIP_STRUCT_OPTIONS:
      *fields = options_fields, *size = sizeof(tip_options_t);
      return (int)(sizeof options_fields / sizeof options_fields[0]);
    case TIP_STRUCT_STATS:
      *fields = stats_fields, *size = sizeof(tip_stats_t);
      return (int)(sizeof stats_fields / sizeof stats_fields[0]);
    default:
      return -1;
  }
}

TIP_EXPORT double tip_multiplier_safeguard(double v, double mu, double s, double kappa_sigma) {
  return multiplier_safeguard(v, mu, s, kappa_sigma);
}

TIP_EXPORT void tip_test_sincos(double x, double *s, double *c) { tip_sincos(x, s, c); }

TIP_EXPORT void tip_test_lanes_sincos(const double *x, double *s, double *c) {
  tip_lanes xv, sv, cv;
  memcpy(&xv, x, sizeof xv);
  tip_lanes_sincos(xv, &sv, &cv);
  memcpy(s, &sv, sizeof sv);
  memcpy(c, &cv, sizeof cv);
}
