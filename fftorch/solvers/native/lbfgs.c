/* fftorch native CPU backend: per-seed L-BFGS on the frame-field energy, and three other
 * optimisers on it: Adam (adam_run), truncated Newton (newton_run) and the smoothing solver
 * (ff_smooth).
 *
 * The algorithm is the one of fftorch/solvers/lbfgs.py (torch.optim.LBFGS's): two-loop recursion,
 * pair acceptance y.s > 1e-10, gamma = s.y / y.y, first step min(1, 1/|g|_1) * lr, the strong
 * Wolfe line search with torch's cubic interpolation, bracketing and zoom (c1 = 1e-4, c2 = 0.9,
 * its own tolerance_change 1e-9, max_ls = max_eval - evaluations so far), or no line search, and
 * the same stopping tests in the same order with the status codes of fftorch.solvers.base.STATUS
 * (checked when the library is loaded: ff_status_codes). docs/lbfgs.md describes it all.
 * Line-search scalars (energies, g.d, steps) are double whatever the field type.
 *
 * Each seed is an independent run, written as plain sequential code over one seed's vectors; seeds
 * are spread over OpenMP threads (schedule(dynamic, 1)) and every thread keeps one seed's history
 * (2 (m + 1) n values) in its own cache. Nothing a seed computes reads another seed or depends on
 * the thread count, so a seed gives bitwise the same run alone, in any batch, on any thread count.
 *
 * The energy  E = sum over edges 4 sin^2(2 (theta_i - theta_j))  (= 2 (1 - cos 4 delta), as
 * fftorch.energy) and its gradient 8 sin(4 (theta_i - theta_j)) = 16 sin(2 delta) cos(2 delta) per
 * edge come from each node's sin and cos of 2 theta (one vectorised polynomial per free node and
 * evaluation, within 2 ulp of libm; the fixed nodes' once) by the difference formulas
 * sin(2 delta) = s_i c_j - c_i s_j, cos(2 delta) = c_i c_j + s_i s_j: a few multiplications per
 * edge instead of a polynomial. Each term then carries an absolute error of a few 1e-16 (not a
 * relative one for tiny delta), the size of what the torch path has anyway (its 1 - cos cancels,
 * and a node's gradient sums terms of size up to 8). Every edge with a free end is owned by one
 * free end; a pass over the owned edges (rows of neighbours, one gather of c and s per edge)
 * writes each edge's term and the owner's part of the gradient, a second pass subtracts the terms
 * of the edges owned by the other end (a gather per edge). Energy row sums are added with
 * compensation: the energy is as accurate as torch's pairwise sum.
 *
 * The Python side (fftorch/solvers/native/__init__.py) prepares the graph arrays: internal node ids put
 * the free nodes first (grouped by the number of edges they own; perm maps them to the columns of
 * x), then the fixed ones; the energy of fixed-fixed edges is a constant.
 *
 * Plain C99 + OpenMP (optional: without it one thread), no torch headers; the file includes
 * itself once per field type (double, float: vectors in float, energy sums in double). No sum's
 * order is left to the compiler (no fast-math, no contraction, no `omp simd reduction`), so every
 * flag set of fftorch/solvers/native/library.py (-march, vector width, OpenMP or not) gives
 * bitwise the same results.
 */

#ifndef FF_TEMPLATE

#include <float.h>
#include <math.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

#define FF_ABI_VERSION 4 /* 2: ff_status_codes; 3: a surface's transport (rot_c, rot_s); 4: ff_options.method and cg_iter, ff_smooth */

enum { ST_RUNNING = -1, ST_GRAD = 0, ST_CHANGE = 1, ST_MAX_ITER = 2, ST_MAX_EVAL = 3, ST_LS_FAILED = 4, ST_NON_FINITE = 5 };
enum { FF_OK = 0, FF_NO_MEMORY = 1, FF_CANCELLED = 2 };
enum { FF_LBFGS = 0, FF_ADAM = 1, FF_NEWTON = 2 }; /* ff_options.method */

#define C1 1e-4
#define C2 0.9
#define LS_TOLERANCE_CHANGE 1e-9 /* torch's line search uses its own default */
#define ACC 32                   /* independent accumulators of the reductions (vectorised) */
#define ALIGN 64

typedef struct {
  int32_t n_free, n_nodes, n_terms, n_classes, lanes;
  const double *theta_fixed;   /* [n_nodes - n_free] angles of the fixed nodes n_free.. */
  double e_fixed;              /* energy of the edges between two fixed nodes */
  /* Every listed edge (at least one free end) is owned by one free end. Free nodes are grouped in
   * classes of equal owned-edge counts; class c holds the len nodes class_start[c]..;
   * rows are padded to lp = len rounded up to a multiple of lanes, so that every row is whole
   * vectors (padding lanes compute junk that is masked out or overwritten). Its owned edges are
   * class_owned[c] rows of lp neighbours at nbr[class_nbr[c]..]: the edge of row s and node i has
   * its term at position class_nbr[c] + s lp + i (of n_terms; position n_terms holds a zero). The
   * edges it does not own (owned by the other, free, end) are class_other[c] rows (the largest
   * count in the class) of lp term positions at other[class_oth[c]..] (padding: n_terms). */
  const int32_t *class_start;  /* [n_classes + 1] */
  const int32_t *class_owned;  /* [n_classes] */
  const int32_t *class_other;  /* [n_classes] */
  const int32_t *class_nbr;    /* [n_classes] */
  const int32_t *class_oth;    /* [n_classes] */
  const int32_t *nbr;          /* [n_terms] internal id of the other end */
  const int32_t *other;        /* term positions of edges owned by the other end */
  /* A surface's transport (NULL on a planar graph): cos and sin of 2 rho of the edge at each term
   * position, rho oriented from the owner, so that delta = theta_own - theta_nbr - rho. */
  const double *rot_c;         /* [n_terms] */
  const double *rot_s;         /* [n_terms] */
} ff_graph;

/* FF_LBFGS reads every field but cg_iter. FF_ADAM reads max_iter (its steps), tolerance_grad and
 * lr (its step size) only, and runs with history 0's buffers. FF_NEWTON reads max_iter,
 * tolerance_grad, tolerance_change and cg_iter (CG steps per iteration). */
typedef struct {
  int32_t history, max_iter, max_eval, line_search; /* line_search: 1 strong Wolfe, 0 none */
  double tolerance_grad, tolerance_change, lr;
  int32_t method, cg_iter;
} ff_options;

/* The smoothing solver's graph (fftorch/solvers/smooth.py). Internal node ids put the free nodes
 * first, class after class (the colour classes of Gauss-Seidel, or one class for Jacobi), then the
 * fixed ones. Free node k's neighbours (fixed ones included) are col[row_start[k]..row_start[k+1])
 * in ascending order of their graph node index (index_add_'s order, as the torch path sums them);
 * on a surface rot_c, rot_s hold cos and sin of 4 rho per entry, rho oriented from the node to
 * the neighbour, so that the neighbour's cross carried over is exp(4i (theta_j + rho)). */
typedef struct {
  int32_t n_free, n_nodes, n_classes, max_class;
  const double *theta_fixed; /* [n_nodes - n_free] */
  const int32_t *class_start; /* [n_classes + 1] */
  const int32_t *row_start;   /* [n_free + 1] */
  const int32_t *col;         /* [row_start[n_free]] */
  const double *rot_c, *rot_s; /* NULL on a planar graph */
} ff_smooth_graph;

int ff_abi_version(void) { return FF_ABI_VERSION; }

/* The status codes, for the loader's check against fftorch.solvers.base.STATUS, in the order
 * running, converged_grad, converged_change, max_iter, max_eval, line_search_failed, non_finite:
 * writes the first n to out and returns how many there are. */
int ff_status_codes(int32_t *out, int n) {
  const int32_t codes[] = {ST_RUNNING, ST_GRAD, ST_CHANGE, ST_MAX_ITER, ST_MAX_EVAL, ST_LS_FAILED, ST_NON_FINITE};
  const int count = (int)(sizeof codes / sizeof codes[0]);
  for (int k = 0; k < n && k < count; k++) out[k] = codes[k];
  return count;
}

/* ---- sin and cos of a (|a| <= 2^20), vectorisable ----------------------------------------
 * a = k pi/2 + r, |r| <= pi/4 (Cody-Waite with fused multiply-adds), Taylor polynomials to r^17
 * (sin) and r^16 (cos): the truncation error is below 5e-17 on |r| <= pi/4; the quadrant k mod 4
 * picks and signs the pair. */
#define TWO_OVER_PI 0x1.45f306dc9c883p-1
#define PIO2_1 0x1.921fb54442d18p+0  /* pi/2 rounded to double */
#define PIO2_2 0x1.1a62633145c07p-54 /* pi/2 - PIO2_1 rounded */
#define REDUCE_MAX 0x1p20

static inline void sin_cos(double a, double *sn, double *cs) {
  double kd = rint(a * TWO_OVER_PI);
  if (!(fabs(kd) <= 0x1p30)) kd = 0.0; /* non-finite or huge: recomputed by the caller */
  double r = fma(-kd, PIO2_1, a);
  r = fma(-kd, PIO2_2, r);
  double z = r * r;
  double ps = 1.0 / 355687428096000.0;
  ps = fma(ps, z, -1.0 / 1307674368000.0);
  ps = fma(ps, z, 1.0 / 6227020800.0);
  ps = fma(ps, z, -1.0 / 39916800.0);
  ps = fma(ps, z, 1.0 / 362880.0);
  ps = fma(ps, z, -1.0 / 5040.0);
  ps = fma(ps, z, 1.0 / 120.0);
  ps = fma(ps, z, -1.0 / 6.0);
  double s = fma(r * z, ps, r);
  double pc = 1.0 / 20922789888000.0;
  pc = fma(pc, z, -1.0 / 87178291200.0);
  pc = fma(pc, z, 1.0 / 479001600.0);
  pc = fma(pc, z, -1.0 / 3628800.0);
  pc = fma(pc, z, 1.0 / 40320.0);
  pc = fma(pc, z, -1.0 / 720.0);
  pc = fma(pc, z, 1.0 / 24.0);
  pc = fma(pc, z, -0.5);
  double c = fma(z, pc, 1.0);
  int q = (int)((int64_t)kd & 3); /* sin(r + q pi/2), cos(r + q pi/2) */
  double s1 = (q & 1) ? c : s, c1 = (q & 1) ? s : c;
  *sn = (q & 2) ? -s1 : s1;
  *cs = ((q + 1) & 2) ? -c1 : c1;
}

/* cs[k], sn[k] = cos, sin of 2 theta[k] for the nodes lo..hi-1 (libm where |2 theta| is huge or
 * not finite). */
static void node_sin_cos(const double *restrict th, double *restrict cs, double *restrict sn, int lo, int hi) {
  int bad = 0;
#pragma omp simd reduction(| : bad)
  for (int k = lo; k < hi; k++) {
    double a = 2.0 * th[k], s, c;
    sin_cos(a, &s, &c);
    bad |= !(fabs(a) <= REDUCE_MAX);
    sn[k] = s;
    cs[k] = c;
  }
  if (bad)
    for (int k = lo; k < hi; k++)
      if (!(fabs(2.0 * th[k]) <= REDUCE_MAX)) {
        sn[k] = sin(2.0 * th[k]);
        cs[k] = cos(2.0 * th[k]);
      }
}

/* One row of owned edges (own: the class's first node, lanes i < lp; row: the other ends):
 * trow[i] = 8 sin(4 delta_i) = 16 sin(2 delta_i) cos(2 delta_i), out[i] (+)= it; returns the sum
 * of sin^2(2 delta_i) over the real lanes i < len (lp: len rounded up to whole vectors).
 * sin and cos of 2 delta = 2 (theta_own - theta_nbr) come from the nodes' by the difference
 * formulas. The sum is spelled out (RLANES partial sums, lane l taking i = l mod RLANES, added in a
 * fixed tree): an `omp simd reduction` would let the compiler pick the order by vector width, so
 * -march, -mprefer-vector-width and -fopenmp would change the results. */
#define RLANES 8
static inline void edge_lanes(const double *restrict co, const double *restrict so, const double *restrict cs, const double *restrict sn,
                              const int32_t *restrict row, double *restrict trow, double *restrict out, int first, int len, int i0, int m,
                              double *restrict part) {
#pragma omp simd
  for (int l = 0; l < m; l++) {
    const int i = i0 + l, j = row[i];
    const double s = so[i] * cs[j] - co[i] * sn[j], c = co[i] * cs[j] + so[i] * sn[j];
    part[l] += i < len ? s * s : 0.0;
    const double v = 16.0 * (s * c);
    trow[i] = v;
    out[i] = first ? v : out[i] + v;
  }
}

/* edge_lanes on a surface: sin and cos of 2 delta turned by the edge's -2 rho (rc, rs: its cos, sin). */
static inline void edge_lanes_turned(const double *restrict co, const double *restrict so, const double *restrict cs,
                                     const double *restrict sn, const int32_t *restrict row, const double *restrict rc,
                                     const double *restrict rs, double *restrict trow, double *restrict out, int first, int len,
                                     int i0, int m, double *restrict part) {
#pragma omp simd
  for (int l = 0; l < m; l++) {
    const int i = i0 + l, j = row[i];
    const double s0 = so[i] * cs[j] - co[i] * sn[j], c0 = co[i] * cs[j] + so[i] * sn[j];
    const double s = s0 * rc[i] - c0 * rs[i], c = c0 * rc[i] + s0 * rs[i];
    part[l] += i < len ? s * s : 0.0;
    const double v = 16.0 * (s * c);
    trow[i] = v;
    out[i] = first ? v : out[i] + v;
  }
}

static inline double edge_row(const double *restrict co, const double *restrict so, const double *restrict cs, const double *restrict sn,
                              const int32_t *restrict row, const double *restrict rc, const double *restrict rs, double *restrict trow,
                              double *restrict out, int first, int len, int lp) {
  double part[RLANES] = {0};
  int i0 = 0;
  if (rc) {
    for (; i0 + RLANES <= lp; i0 += RLANES) edge_lanes_turned(co, so, cs, sn, row, rc, rs, trow, out, first, len, i0, RLANES, part);
    if (i0 < lp) edge_lanes_turned(co, so, cs, sn, row, rc, rs, trow, out, first, len, i0, lp - i0, part);
  } else {
    for (; i0 + RLANES <= lp; i0 += RLANES) edge_lanes(co, so, cs, sn, row, trow, out, first, len, i0, RLANES, part);
    if (i0 < lp) edge_lanes(co, so, cs, sn, row, trow, out, first, len, i0, lp - i0, part);
  }
  return ((part[0] + part[4]) + (part[2] + part[6])) + ((part[1] + part[5]) + (part[3] + part[7]));
}

static inline void other_row(const double *restrict te, const int32_t *restrict row, double *restrict out, int lp) {
#pragma omp simd
  for (int i = 0; i < lp; i++) out[i] -= te[row[i]];
}

static inline void neumaier(double *s, double *c, double v) { /* compensated s + v */
  double t = *s + v;
  *c += (fabs(*s) >= fabs(v)) ? (*s - t) + v : (v - t) + *s;
  *s = t;
}

/* Owned edge terms: te[p] = 8 sin(4 (theta_own - theta_nbr)) for the edge at position p, sum[k] =
 * the owned part of free node k's gradient. Returns sum over the listed edges of sin^2(2 delta).
 * theta: [n_nodes] in internal order; cs, sn: [n_nodes + lanes], those of the fixed nodes
 * already set (they never change), the free ones are computed here. */
static double edge_terms(const ff_graph *G, const double *restrict th, double *restrict cs, double *restrict sn, double *restrict te,
                         double *restrict sum) {
  double acc = 0.0, comp = 0.0; /* row sums (short, in vector lanes) are added with compensation */
  const int lanes = G->lanes;
  node_sin_cos(th, cs, sn, 0, G->n_free);
  for (int c = 0; c < G->n_classes; c++) {
    const int lo = G->class_start[c], len = G->class_start[c + 1] - lo, rows = G->class_owned[c];
    const int lp = (len + lanes - 1) / lanes * lanes;
    const int32_t *restrict nb = G->nbr + G->class_nbr[c];
    double *restrict out = sum + lo, *restrict tc = te + G->class_nbr[c];
    if (rows == 0) {
      for (int i = 0; i < len; i++) out[i] = 0.0;
      continue;
    }
    /* padding lanes i >= len write junk to out[] of the next class, which its own first row (or
     * zero fill) overwrites; their energy is masked */
    const double *rc = G->rot_c ? G->rot_c + G->class_nbr[c] : NULL, *rs = G->rot_s ? G->rot_s + G->class_nbr[c] : NULL;
    for (int r = 0; r < rows; r++)
      neumaier(&acc, &comp,
               edge_row(cs + lo, sn + lo, cs, sn, nb + (size_t)r * lp, rc ? rc + (size_t)r * lp : NULL, rs ? rs + (size_t)r * lp : NULL,
                        tc + (size_t)r * lp, out, r == 0, len, lp));
  }
  return acc + comp;
}

/* sum[k] -= the terms of the edges that free node k does not own (owned by their other free end). */
static void other_terms(const ff_graph *G, const double *restrict te, double *restrict sum) {
  const int lanes = G->lanes;
  for (int c = 0; c < G->n_classes; c++) {
    const int lo = G->class_start[c], len = G->class_start[c + 1] - lo, rows = G->class_other[c];
    const int lp = (len + lanes - 1) / lanes * lanes;
    const int32_t *restrict ot = G->other + G->class_oth[c];
    double *restrict out = sum + lo;
    for (int r = 0; r < rows; r++) /* padding lanes subtract the zero term te[n_terms] */
      other_row(te, ot + (size_t)r * lp, out, lp);
  }
}

/* Newton's Hessian: cu[p] = 32 cos(4 delta) = 32 (cos^2 2 delta - sin^2 2 delta) for the edge at
 * term position p (the sin and cos of 2 delta as edge_terms forms them, from the nodes' cs, sn at
 * the current point, turned on a surface); padding lanes get finite junk, never read for a sum. */
static void edge_curvatures(const ff_graph *G, const double *restrict cs, const double *restrict sn, double *restrict cu) {
  const int lanes = G->lanes;
  for (int c = 0; c < G->n_classes; c++) {
    const int lo = G->class_start[c], len = G->class_start[c + 1] - lo, rows = G->class_owned[c];
    const int lp = (len + lanes - 1) / lanes * lanes;
    const int32_t *restrict nb = G->nbr + G->class_nbr[c];
    const double *restrict co = cs + lo, *restrict so = sn + lo;
    for (int r = 0; r < rows; r++) {
      const size_t off = G->class_nbr[c] + (size_t)r * lp;
      const int32_t *restrict row = nb + (size_t)r * lp;
      double *restrict out = cu + off;
      const double *rc = G->rot_c ? G->rot_c + off : NULL, *rs = G->rot_s ? G->rot_s + off : NULL;
#pragma omp simd
      for (int i = 0; i < lp; i++) {
        const int j = row[i];
        double sd = so[i] * cs[j] - co[i] * sn[j], cd = co[i] * cs[j] + so[i] * sn[j];
        if (rc) {
          const double s0 = sd;
          sd = s0 * rc[i] - cd * rs[i];
          cd = cd * rc[i] + s0 * rs[i];
        }
        out[i] = 32.0 * (cd * cd - sd * sd);
      }
    }
  }
}

/* Newton's Hessian product on the free nodes: out[k] = sum over k's edges of cu (v_k - v_other),
 * v: [n_nodes + lanes] with the fixed nodes' entries 0; ht: the owned edges' terms (ht[n_terms]
 * stays 0), which the other end subtracts (other_terms). out: [n_free + lanes]. */
static void hessian_product(const ff_graph *G, const double *restrict cu, const double *restrict v, double *restrict ht, double *restrict out) {
  const int lanes = G->lanes;
  for (int c = 0; c < G->n_classes; c++) {
    const int lo = G->class_start[c], len = G->class_start[c + 1] - lo, rows = G->class_owned[c];
    const int lp = (len + lanes - 1) / lanes * lanes;
    const int32_t *restrict nb = G->nbr + G->class_nbr[c];
    double *restrict o = out + lo;
    const double *restrict vo = v + lo;
    if (rows == 0) {
      for (int i = 0; i < len; i++) o[i] = 0.0;
      continue;
    }
    for (int r = 0; r < rows; r++) {
      const size_t off = G->class_nbr[c] + (size_t)r * lp;
      const int32_t *restrict row = nb + (size_t)r * lp;
      const double *restrict cr = cu + off;
      double *restrict hr = ht + off;
#pragma omp simd
      for (int i = 0; i < lp; i++) {
        const double q = cr[i] * (vo[i] - v[row[i]]);
        hr[i] = q;
        o[i] = r == 0 ? q : o[i] + q;
      }
    }
  }
  other_terms(G, ht, out);
}

static void *aligned(size_t count, size_t size) {
  size_t bytes = count * size;
  bytes = (bytes + ALIGN - 1) / ALIGN * ALIGN;
  if (bytes == 0) bytes = ALIGN;
  void *p = NULL;
  if (posix_memalign(&p, ALIGN, bytes) != 0) return NULL;
  memset(p, 0, bytes);
  return p;
}

static double cubic_interpolate(double x1, double f1, double g1, double x2, double f2, double g2, double lo, double hi) {
  /* torch.optim.lbfgs._cubic_interpolate, with Python's min(max(min_pos, lo), hi) */
  double d1 = g1 + g2 - 3 * (f1 - f2) / (x1 - x2);
  double d2_square = d1 * d1 - g1 * g2;
  if (d2_square >= 0) {
    double d2 = sqrt(d2_square);
    double min_pos;
    if (x1 <= x2)
      min_pos = x2 - (x2 - x1) * ((g2 + d2 - d1) / (g2 - g1 + 2 * d2));
    else
      min_pos = x1 - (x1 - x2) * ((g1 + d2 - d1) / (g1 - g2 + 2 * d2));
    double c = (lo > min_pos) ? lo : min_pos;
    return (hi < c) ? hi : c;
  }
  return (lo + hi) / 2.0;
}

/* ---- the per-type part ------------------------------------------------------------------------ */
#define FF_TEMPLATE
#define REAL double
#define SFX(name) name##_f64
#define FMA fma
#define ABS fabs
#define SQRT sqrt
#include "lbfgs.c" /* this file again, for the next REAL */
#undef REAL
#undef SFX
#undef FMA
#undef ABS
#undef SQRT
#define REAL float
#define SFX(name) name##_f32
#define FMA fmaf
#define ABS fabsf
#define SQRT sqrtf
#include "lbfgs.c" /* this file again, for the next REAL */
#undef REAL
#undef SFX
#undef FMA
#undef ABS
#undef SQRT
#undef FF_TEMPLATE

#else /* FF_TEMPLATE: everything below is compiled once per field type REAL */

/* ---- reductions and fused vector passes (n free values; ACC accumulators, fixed order) -------- */

static inline REAL SFX(hsum)(REAL *acc) {
  for (int w = ACC / 2; w; w >>= 1)
    for (int l = 0; l < w; l++) acc[l] += acc[l + w];
  return acc[0];
}

/* max |v| with NaN propagation (like torch.amax): once NaN, stays NaN */
#define AMAX_STEP(m, v) m = (ABS(v) > m || (v) != (v)) ? ABS(v) : m

static inline REAL SFX(hmax)(REAL *mx) {
  for (int w = ACC / 2; w; w >>= 1)
    for (int l = 0; l < w; l++) { REAL v = mx[l + w]; AMAX_STEP(mx[l], v); }
  return mx[0];
}

static REAL SFX(k_amax)(const REAL *restrict a, int n) {
  REAL mx[ACC] = {0};
  int i = 0;
  for (; i + ACC <= n; i += ACC)
    for (int l = 0; l < ACC; l++) AMAX_STEP(mx[l], a[i + l]);
  for (int l = 0; i + l < n; l++) AMAX_STEP(mx[l], a[i + l]);
  return SFX(hmax)(mx);
}

/* q = -g; returns s . q */
static REAL SFX(k_neg_dot)(REAL *restrict q, const REAL *restrict g, const REAL *restrict s, int n) {
  REAL acc[ACC] = {0};
  int i = 0;
  for (; i + ACC <= n; i += ACC)
    for (int l = 0; l < ACC; l++) {
      REAL v = -g[i + l];
      q[i + l] = v;
      acc[l] = FMA(s[i + l], v, acc[l]);
    }
  for (int l = 0; i + l < n; l++) {
    REAL v = -g[i + l];
    q[i + l] = v;
    acc[l] = FMA(s[i + l], v, acc[l]);
  }
  return SFX(hsum)(acc);
}

/* q += alpha y; returns s . q */
static REAL SFX(k_axpy_dot)(REAL *restrict q, REAL alpha, const REAL *restrict y, const REAL *restrict s, int n) {
  REAL acc[ACC] = {0};
  int i = 0;
  for (; i + ACC <= n; i += ACC)
    for (int l = 0; l < ACC; l++) {
      REAL v = FMA(alpha, y[i + l], q[i + l]);
      q[i + l] = v;
      acc[l] = FMA(s[i + l], v, acc[l]);
    }
  for (int l = 0; i + l < n; l++) {
    REAL v = FMA(alpha, y[i + l], q[i + l]);
    q[i + l] = v;
    acc[l] = FMA(s[i + l], v, acc[l]);
  }
  return SFX(hsum)(acc);
}

/* q = (q + alpha y) * gamma; returns y . q */
static REAL SFX(k_axpy_scale_dot)(REAL *restrict q, REAL alpha, const REAL *restrict y, REAL gamma, int n) {
  REAL acc[ACC] = {0};
  int i = 0;
  for (; i + ACC <= n; i += ACC)
    for (int l = 0; l < ACC; l++) {
      REAL yv = y[i + l];
      REAL v = FMA(alpha, yv, q[i + l]) * gamma;
      q[i + l] = v;
      acc[l] = FMA(yv, v, acc[l]);
    }
  for (int l = 0; i + l < n; l++) {
    REAL yv = y[i + l];
    REAL v = FMA(alpha, yv, q[i + l]) * gamma;
    q[i + l] = v;
    acc[l] = FMA(yv, v, acc[l]);
  }
  return SFX(hsum)(acc);
}

/* r += beta s (beta_is_scale = 0) or r = -g * beta (beta_is_scale = 1); then g . r, max |r|,
 * and (want_asum) sum |g| */
static void SFX(k_final)(REAL *restrict r, REAL beta, const REAL *restrict s, const REAL *restrict g, int n, int scale,
                         REAL *gtd, REAL *rmax, REAL *asum) {
  REAL acc[ACC] = {0}, mx[ACC] = {0}, as[ACC] = {0};
  int i = 0;
  if (scale) {
    for (; i + ACC <= n; i += ACC)
      for (int l = 0; l < ACC; l++) {
        REAL gv = g[i + l];
        REAL v = (-gv) * beta;
        r[i + l] = v;
        acc[l] = FMA(gv, v, acc[l]);
        AMAX_STEP(mx[l], v);
        as[l] += ABS(gv);
      }
    for (int l = 0; i + l < n; l++) {
      REAL gv = g[i + l];
      REAL v = (-gv) * beta;
      r[i + l] = v;
      acc[l] = FMA(gv, v, acc[l]);
      AMAX_STEP(mx[l], v);
      as[l] += ABS(gv);
    }
  } else {
    for (; i + ACC <= n; i += ACC)
      for (int l = 0; l < ACC; l++) {
        REAL v = FMA(beta, s[i + l], r[i + l]);
        r[i + l] = v;
        acc[l] = FMA(g[i + l], v, acc[l]);
        AMAX_STEP(mx[l], v);
      }
    for (int l = 0; i + l < n; l++) {
      REAL v = FMA(beta, s[i + l], r[i + l]);
      r[i + l] = v;
      acc[l] = FMA(g[i + l], v, acc[l]);
      AMAX_STEP(mx[l], v);
    }
  }
  *gtd = SFX(hsum)(acc);
  *rmax = SFX(hmax)(mx);
  *asum = SFX(hsum)(as);
}

/* y = g - gp, s = d t (into the spare history slot); returns y . s and y . y */
static void SFX(k_pair)(REAL *restrict y, REAL *restrict s, const REAL *restrict g, const REAL *restrict gp, const REAL *restrict d,
                        REAL t, int n, REAL *ys, REAL *yy) {
  REAL a1[ACC] = {0}, a2[ACC] = {0};
  int i = 0;
  for (; i + ACC <= n; i += ACC)
    for (int l = 0; l < ACC; l++) {
      REAL yv = g[i + l] - gp[i + l], sv = d[i + l] * t;
      y[i + l] = yv;
      s[i + l] = sv;
      a1[l] = FMA(yv, sv, a1[l]);
      a2[l] = FMA(yv, yv, a2[l]);
    }
  for (int l = 0; i + l < n; l++) {
    REAL yv = g[i + l] - gp[i + l], sv = d[i + l] * t;
    y[i + l] = yv;
    s[i + l] = sv;
    a1[l] = FMA(yv, sv, a1[l]);
    a2[l] = FMA(yv, yv, a2[l]);
  }
  *ys = SFX(hsum)(a1);
  *yy = SFX(hsum)(a2);
}

/* ---- one thread's buffers ---------------------------------------------------------------------- */
typedef struct {
  int m;
  REAL *x, *g, *gp, *d, *pool[3]; /* pool: line-search copies of gradients */
  REAL **S, **Y;                 /* m + 1 buffers each: ring[0..m) and one spare */
  int *ring, spare;
  REAL *rho;
  REAL *al;
  double *theta, *te, *sum, *cs, *sn;
  double *cu, *vf; /* Newton only: edge curvatures [n_terms + 1], a product's operand [n_nodes + lanes] */
} SFX(work);

static void SFX(work_free)(SFX(work) *w) {
  free(w->x); free(w->g); free(w->gp); free(w->d);
  for (int k = 0; k < 3; k++) free(w->pool[k]);
  if (w->S) for (int k = 0; k <= w->m; k++) free(w->S[k]);
  if (w->Y) for (int k = 0; k <= w->m; k++) free(w->Y[k]);
  free(w->S); free(w->Y); free(w->ring); free(w->rho); free(w->al);
  free(w->theta); free(w->te); free(w->sum); free(w->cs); free(w->sn);
  free(w->cu); free(w->vf);
  memset(w, 0, sizeof(*w));
}

static int SFX(work_alloc)(SFX(work) *w, const ff_graph *G, int m, int newton) {
  memset(w, 0, sizeof(*w));
  const int n = G->n_free;
  w->m = m;
  int ok = (w->x = aligned(n, sizeof(REAL))) && (w->g = aligned(n, sizeof(REAL))) && (w->gp = aligned(n, sizeof(REAL))) &&
           (w->d = aligned(n, sizeof(REAL)));
  for (int k = 0; k < 3; k++) ok = ok && (w->pool[k] = aligned(n, sizeof(REAL)));
  ok = ok && (w->S = calloc(m + 1, sizeof(REAL *))) && (w->Y = calloc(m + 1, sizeof(REAL *)));
  for (int k = 0; ok && k <= m; k++) ok = (w->S[k] = aligned(n, sizeof(REAL))) && (w->Y[k] = aligned(n, sizeof(REAL)));
  const int m1 = m > 0 ? m : 1;
  ok = ok && (w->ring = calloc(m1, sizeof(int))) && (w->rho = calloc(m1, sizeof(REAL))) && (w->al = calloc(m1, sizeof(REAL)));
  /* padding lanes read cs and sn up to lanes past a class (theta, cs, sn: n_nodes + lanes, zeroed)
   * and write sum as far */
  ok = ok && (w->theta = aligned((size_t)G->n_nodes + G->lanes, sizeof(double))) &&
       (w->te = aligned((size_t)G->n_terms + 1, sizeof(double))) && (w->sum = aligned((size_t)n + G->lanes, sizeof(double))) &&
       (w->cs = aligned((size_t)G->n_nodes + G->lanes, sizeof(double))) && (w->sn = aligned((size_t)G->n_nodes + G->lanes, sizeof(double)));
  if (newton)
    ok = ok && (w->cu = aligned((size_t)G->n_terms + 1, sizeof(double))) && (w->vf = aligned((size_t)G->n_nodes + G->lanes, sizeof(double)));
  if (!ok) {
    SFX(work_free)(w);
    return 0;
  }
  memcpy(w->theta + n, G->theta_fixed, (size_t)(G->n_nodes - n) * sizeof(double));
  node_sin_cos(w->theta, w->cs, w->sn, n, G->n_nodes + G->lanes); /* the fixed nodes', once */
  return 1;
}

/* Energy and gradient at x + t d (d != NULL) or at x; writes g; *gtd = g . d when gtd != NULL (needs d). */
static double SFX(evaluate)(const ff_graph *G, SFX(work) *w, const REAL *restrict x, const REAL *restrict d, REAL t,
                            REAL *restrict g, double *gtd) {
  const int n = G->n_free;
  double *restrict th = w->theta;
  if (d) {
#pragma omp simd
    for (int i = 0; i < n; i++) th[i] = (double)(x[i] + t * d[i]);
  } else {
#pragma omp simd
    for (int i = 0; i < n; i++) th[i] = (double)x[i];
  }
  double acc = edge_terms(G, th, w->cs, w->sn, w->te, w->sum);
  other_terms(G, w->te, w->sum);
  const double *restrict sum = w->sum;
  if (gtd) {
    REAL a[ACC] = {0};
    int i = 0;
    for (; i + ACC <= n; i += ACC)
      for (int l = 0; l < ACC; l++) {
        REAL v = (REAL)sum[i + l];
        g[i + l] = v;
        a[l] = FMA(v, d[i + l], a[l]);
      }
    for (int l = 0; i + l < n; l++) {
      REAL v = (REAL)sum[i + l];
      g[i + l] = v;
      a[l] = FMA(v, d[i + l], a[l]);
    }
    *gtd = (double)SFX(hsum)(a);
  } else {
    for (int i = 0; i < n; i++) g[i] = (REAL)sum[i];
  }
  return G->e_fixed + 4.0 * acc;
}

/* a pool buffer that neither bracket slot refers to */
static REAL *SFX(take)(SFX(work) *w, const REAL *a, const REAL *b) {
  for (int k = 0; k < 3; k++)
    if (w->pool[k] != a && w->pool[k] != b) return w->pool[k];
  return NULL; /* unreachable: three buffers, two slots */
}

/* torch.optim.lbfgs._strong_wolfe for one seed. g: gradient at x (read only); the gradient of the
 * returned step goes to gout. Returns the step; *f_out, *evals, *failed (the step is 0). */
static double SFX(strong_wolfe)(const ff_graph *G, SFX(work) *w, const REAL *x, double t, const REAL *d, double f, const REAL *g,
                                double gtd, int64_t max_ls, double d_norm, double *f_out, REAL *gout, int64_t *evals_out,
                                int *failed) {
  const int n = G->n_free;
  const size_t bytes = (size_t)n * sizeof(REAL);
  REAL *gn = gout; /* every trial is evaluated into gout; bracket slots keep copies */
  double gtd_new;
  double f_new = SFX(evaluate)(G, w, x, d, (REAL)t, gn, &gtd_new);
  int64_t evals = 1, ls_iter = 0;
  double t_prev = 0, f_prev = f, gtd_prev = gtd;
  const REAL *g_prev = g;
  double bt[2] = {0, 0}, bf[2] = {0, 0}, bgtd[2] = {0, 0};
  const REAL *bg[2] = {NULL, NULL};
  int done = 0, two = 0;
  while (ls_iter < max_ls) {
    if (f_new > (f + C1 * t * gtd) || (ls_iter > 1 && f_new >= f_prev)) {
      two = 1;
      break;
    }
    if (fabs(gtd_new) <= -C2 * gtd) {
      bt[0] = bt[1] = t;
      bf[0] = bf[1] = f_new;
      bg[0] = bg[1] = gn;
      done = 1;
      break;
    }
    if (gtd_new >= 0) {
      two = 1;
      break;
    }
    double min_step = t + 0.01 * (t - t_prev);
    double max_step = t * 10;
    double tmp = t;
    t = cubic_interpolate(t_prev, f_prev, gtd_prev, t, f_new, gtd_new, min_step, max_step);
    t_prev = tmp;
    f_prev = f_new;
    memcpy(w->pool[0], gn, bytes); /* g_prev lives in pool[0] during bracketing */
    g_prev = w->pool[0];
    gtd_prev = gtd_new;
    f_new = SFX(evaluate)(G, w, x, d, (REAL)t, gn, &gtd_new);
    evals++;
    ls_iter++;
  }
  if (two) { /* bracket [t_prev, t] */
    REAL *b1 = SFX(take)(w, g_prev, NULL);
    memcpy(b1, gn, bytes);
    bt[0] = t_prev; bt[1] = t;
    bf[0] = f_prev; bf[1] = f_new;
    bg[0] = g_prev; bg[1] = b1;
    bgtd[0] = gtd_prev; bgtd[1] = gtd_new;
  }
  if (ls_iter == max_ls) { /* reached max number of iterations: bracket [0, t] */
    bt[0] = 0; bt[1] = t;
    bf[0] = f; bf[1] = f_new;
    bg[0] = g; bg[1] = gn;
  }
  int insuf = 0;
  int low = (bf[0] <= bf[1]) ? 0 : 1, high = 1 - low;
  while (!done && ls_iter < max_ls) {
    if (fabs(bt[1] - bt[0]) * d_norm < LS_TOLERANCE_CHANGE) break;
    double lo = (bt[0] <= bt[1]) ? bt[0] : bt[1], hi = (bt[0] <= bt[1]) ? bt[1] : bt[0];
    t = cubic_interpolate(bt[0], bf[0], bgtd[0], bt[1], bf[1], bgtd[1], lo, hi);
    double bmax = (bt[1] > bt[0]) ? bt[1] : bt[0]; /* Python max([a, b]) and min([a, b]) */
    double bmin = (bt[1] < bt[0]) ? bt[1] : bt[0];
    double eps = 0.1 * (bmax - bmin);
    double u = bmax - t, v = t - bmin;
    if (((v < u) ? v : u) < eps) {
      if (insuf || t >= bmax || t <= bmin) {
        t = (fabs(t - bmax) < fabs(t - bmin)) ? bmax - eps : bmin + eps;
        insuf = 0;
      } else {
        insuf = 1;
      }
    } else {
      insuf = 0;
    }
    f_new = SFX(evaluate)(G, w, x, d, (REAL)t, gn, &gtd_new);
    evals++;
    ls_iter++;
    if (f_new > (f + C1 * t * gtd) || f_new >= bf[low]) {
      REAL *b = SFX(take)(w, bg[low], NULL);
      memcpy(b, gn, bytes);
      bt[high] = t;
      bf[high] = f_new;
      bg[high] = b;
      bgtd[high] = gtd_new;
      low = (bf[0] <= bf[1]) ? 0 : 1;
      high = 1 - low;
    } else {
      if (fabs(gtd_new) <= -C2 * gtd) {
        done = 1;
      } else if (gtd_new * (bt[high] - bt[low]) >= 0) {
        bt[high] = bt[low];
        bf[high] = bf[low];
        bg[high] = bg[low];
        bgtd[high] = bgtd[low];
      }
      bt[low] = t;
      bf[low] = f_new;
      bgtd[low] = gtd_new;
      if (done) {
        bg[low] = gn; /* the last evaluation: no copy needed */
      } else {
        REAL *b = SFX(take)(w, bg[high], NULL);
        memcpy(b, gn, bytes);
        bg[low] = b;
      }
    }
  }
  t = bt[low];
  *f_out = bf[low];
  if (bg[low] != gout) memcpy(gout, bg[low], bytes);
  *evals_out = evals;
  *failed = (t == 0);
  return t;
}

/* One seed from x (internal order, in w->x); returns the status, or ST_RUNNING when cancelled. */
static int SFX(run)(const ff_graph *G, const ff_options *O, SFX(work) *w, const volatile int32_t *cancel, double *f_out,
                    double *gnorm_out, int64_t *nit_out, int64_t *nfev_out) {
  const int n = G->n_free, m = O->history;
  const int64_t limit = O->max_eval;
  REAL *x = w->x, *g = w->g, *gp = w->gp, *d = w->d;
  double f = SFX(evaluate)(G, w, x, NULL, 0, g, NULL);
  int64_t nfev = 1, nit = 0;
  double gmax = (double)SFX(k_amax)(g, n);
  int status = (gmax <= O->tolerance_grad) ? ST_GRAD : ST_RUNNING;
  if (!(isfinite(f) && isfinite(gmax))) status = ST_NON_FINITE;
  int count = 0, head = 0, first = 1;
  REAL gamma = 1;
  double t = 0;
  for (int k = 0; k < m; k++) w->ring[k] = k;
  w->spare = m;
  while (status == ST_RUNNING) {
    if (cancel && *cancel) break;
    nit++;
    /* ---- pair update and direction */
    if (!first) {
      REAL *ynew = w->Y[w->spare], *snew = w->S[w->spare];
      REAL ys, yy;
      SFX(k_pair)(ynew, snew, g, gp, d, (REAL)t, n, &ys, &yy);
      if (ys > (REAL)1e-10) {
        if (m > 0) { /* m = 0 keeps no pair: gradient descent scaled by gamma */
          int old = w->ring[head];
          w->ring[head] = w->spare;
          w->spare = old;
          w->rho[head] = (REAL)1 / ys;
          head = (head + 1) % m;
          count = count + 1 < m ? count + 1 : m;
        }
        gamma = ys / yy;
      }
    }
    REAL gtd_r, dmax_r, asum_r;
    if (count == 0) {
      SFX(k_final)(d, gamma, NULL, g, n, 1, &gtd_r, &dmax_r, &asum_r);
    } else {
      /* newest pair first: position k is ring slot (head - 1 - k) mod m */
      int p0 = w->ring[(head - 1 + m) % m];
      REAL *al = w->al;
      al[0] = SFX(k_neg_dot)(d, g, w->S[p0], n) * w->rho[(head - 1 + m) % m];
      for (int k = 1; k < count; k++) {
        int hk = (head - 1 - k + 2 * m) % m, hp = (head - k + 2 * m) % m;
        al[k] = SFX(k_axpy_dot)(d, -al[k - 1], w->Y[w->ring[hp]], w->S[w->ring[hk]], n) * w->rho[hk];
      }
      int hl = (head - count + 2 * m) % m; /* the oldest pair */
      REAL be = SFX(k_axpy_scale_dot)(d, -al[count - 1], w->Y[w->ring[hl]], gamma, n) * w->rho[hl];
      for (int k = count - 1; k >= 1; k--) {
        int hk = (head - 1 - k + 2 * m) % m, hn = (head - k + 2 * m) % m; /* pair k, then the newer k - 1 */
        be = SFX(k_axpy_dot)(d, al[k] - be, w->S[w->ring[hk]], w->Y[w->ring[hn]], n) * w->rho[hn];
      }
      SFX(k_final)(d, al[0] - be, w->S[p0], g, n, 0, &gtd_r, &dmax_r, &asum_r);
    }
    /* ---- step */
    { REAL *tmp = gp; gp = g; g = tmp; } /* prev_g = g: gp now holds the gradient at x */
    double prev_f = f;
    if (first) {
      double inv = 1.0 / (double)asum_r;
      t = (inv < 1.0 ? inv : 1.0) * O->lr;
    } else {
      t = O->lr;
    }
    first = 0;
    double gtd = (double)gtd_r, dmax = (double)dmax_r;
    int live = !(gtd > -O->tolerance_change);
    int ls_failed = 0;
    if (!live) {
      status = ST_CHANGE;
      memcpy(g, gp, (size_t)n * sizeof(REAL)); /* the gradient stays the one at x */
    } else {
      double f_new;
      if (O->line_search) {
        int64_t evals;
        t = SFX(strong_wolfe)(G, w, x, t, d, f, gp, gtd, limit - nfev, dmax, &f_new, g, &evals, &ls_failed);
        nfev += evals;
      } else {
        f_new = SFX(evaluate)(G, w, x, d, (REAL)t, g, NULL);
        nfev += (nit != O->max_iter); /* torch does not evaluate on the last iteration */
      }
      const REAL tr = (REAL)t;
#pragma omp simd
      for (int i = 0; i < n; i++) x[i] = x[i] + tr * d[i];
      f = f_new;
    }
    gmax = (double)SFX(k_amax)(g, n);
    if (live) {
      double step = (double)((REAL)dmax * ABS((REAL)t));
      if (nit >= O->max_iter) status = ST_MAX_ITER;
      else if (nfev >= limit) status = ST_MAX_EVAL;
      else if (gmax <= O->tolerance_grad) status = ST_GRAD;
      else if (step <= O->tolerance_change) status = ST_CHANGE;
      else if (fabs(f - prev_f) < O->tolerance_change) status = ST_CHANGE;
      if (ls_failed && status == ST_CHANGE) status = ST_LS_FAILED;
    }
    if (!(isfinite(f) && isfinite(gmax))) status = ST_NON_FINITE;
  }
  w->g = g; /* keep the buffers owned by the workspace after the swaps */
  w->gp = gp;
  *f_out = f;
  *gnorm_out = gmax;
  *nit_out = nit;
  *nfev_out = nfev;
  return status;
}

/* torch.optim.Adam (betas (0.9, 0.999), eps 1e-8) for one seed, as fftorch/solvers/adam.py runs
 * it: at step k = 0, 1, ..., max_iter the gradient at x; the seed stops there with converged_grad
 * when max |g| <= tolerance_grad, with non_finite when the energy or max |g| is not finite, or
 * with max_iter at k = max_iter; else one Adam step, in torch's order of operations (exp_avg.lerp_
 * as a fused multiply-add, as torch's vectorised loop does it, then exp_avg_sq * beta2 +
 * (1 - beta2) g g, denominator sqrt(exp_avg_sq) / (1 - beta2^t)^0.5 + eps, x + (-lr / (1 -
 * beta1^t)) exp_avg / denominator; the scalars in double, rounded to REAL as torch rounds a
 * Python number). torch's own vectorised and scalar loops round some of these differently, so the
 * steps agree to rounding, not bit for bit. The energy comes with each gradient, so the one at the stop is kept:
 * nfev = nit + 1. The moments use the buffers gp and d. */
#define ADAM_BETA1 0.9
#define ADAM_BETA2 0.999
#define ADAM_EPS 1e-8
static int SFX(adam_run)(const ff_graph *G, const ff_options *O, SFX(work) *w, const volatile int32_t *cancel, double *f_out,
                         double *gnorm_out, int64_t *nit_out, int64_t *nfev_out) {
  const int n = G->n_free;
  REAL *restrict x = w->x, *restrict g = w->g, *restrict m1 = w->gp, *restrict m2 = w->d;
  memset(m1, 0, (size_t)n * sizeof(REAL));
  memset(m2, 0, (size_t)n * sizeof(REAL));
  const REAL w1 = (REAL)(1.0 - ADAM_BETA1), b2 = (REAL)ADAM_BETA2, w2 = (REAL)(1.0 - ADAM_BETA2), eps = (REAL)ADAM_EPS;
  int status = ST_RUNNING;
  int64_t k = 0;
  double f, gmax;
  for (;; k++) {
    f = SFX(evaluate)(G, w, x, NULL, 0, g, NULL);
    gmax = (double)SFX(k_amax)(g, n);
    if (!(isfinite(f) && isfinite(gmax))) status = ST_NON_FINITE;
    else if (gmax <= O->tolerance_grad) status = ST_GRAD;
    else if (k >= O->max_iter) status = ST_MAX_ITER;
    if (status != ST_RUNNING || (cancel && *cancel)) break;
    const double t = (double)(k + 1);
    const REAL bias2_sqrt = (REAL)pow(1.0 - pow(ADAM_BETA2, t), 0.5), value = (REAL)(-(O->lr / (1.0 - pow(ADAM_BETA1, t))));
#pragma omp simd
    for (int i = 0; i < n; i++) {
      const REAL gi = g[i];
      m1[i] = FMA(w1, gi - m1[i], m1[i]);
      m2[i] = m2[i] * b2 + w2 * gi * gi;
      x[i] = x[i] + value * m1[i] / (SQRT(m2[i]) / bias2_sqrt + eps);
    }
  }
  *f_out = f;
  *gnorm_out = gmax;
  *nit_out = k;
  *nfev_out = k + 1;
  return status;
}

/* ---- truncated Newton (fftorch/solvers/newton.py's algorithm, for one seed) ----------------------
 * Each iteration: the edge curvatures at x; Steihaug CG on H p = -g from p = 0 (forcing term
 * min(0.5, sqrt|g|) |g|, at most cg_iter steps, negative curvature takes the last iterate, or -g at
 * the first step); no descent (g.p > -tolerance_change) stops with converged_change; else a
 * backtracking Armijo search from t = 1 (c1 1e-4, halving, at most 40 trials, a slack of
 * 16 eps |f|), then the stopping tests of newton.py's _stopping in its order. nfev counts energy
 * evaluations, not Hessian products. */
#define NEWTON_C1 1e-4
#define NEWTON_BACKTRACK 0.5
#define NEWTON_TRIALS 40

static REAL SFX(k_dot)(const REAL *restrict a, const REAL *restrict b, int n) {
  REAL acc[ACC] = {0};
  int i = 0;
  for (; i + ACC <= n; i += ACC)
    for (int l = 0; l < ACC; l++) acc[l] = FMA(a[i + l], b[i + l], acc[l]);
  for (int l = 0; i + l < n; l++) acc[l] = FMA(a[i + l], b[i + l], acc[l]);
  return SFX(hsum)(acc);
}

/* hd = H v (v, hd: [n_free] REAL), with the curvatures w->cu */
static void SFX(hvp)(const ff_graph *G, SFX(work) *w, const REAL *restrict v, REAL *restrict hd) {
  const int n = G->n_free;
  for (int i = 0; i < n; i++) w->vf[i] = (double)v[i]; /* the fixed nodes' entries stay 0 */
  hessian_product(G, w->cu, w->vf, w->te, w->sum);
  for (int i = 0; i < n; i++) hd[i] = (REAL)w->sum[i];
}

static int SFX(newton_run)(const ff_graph *G, const ff_options *O, SFX(work) *w, const volatile int32_t *cancel, double *f_out,
                           double *gnorm_out, int64_t *nit_out, int64_t *nfev_out) {
  const int n = G->n_free;
  REAL *x = w->x, *g = w->g, *gt = w->gp, *dir = w->d;
  REAL *z = w->S[0], *r = w->S[1], *cd = w->Y[0], *p = w->Y[1], *hd = w->pool[0];
  const double slack = 16.0 * (sizeof(REAL) == sizeof(double) ? DBL_EPSILON : FLT_EPSILON);
  double f = SFX(evaluate)(G, w, x, NULL, 0, g, NULL);
  int64_t nfev = 1, nit = 0;
  double gmax = (double)SFX(k_amax)(g, n);
  int status = (gmax <= O->tolerance_grad) ? ST_GRAD : ST_RUNNING;
  if (!(isfinite(f) && isfinite(gmax))) status = ST_NON_FINITE;
  while (status == ST_RUNNING) {
    if (cancel && *cancel) break;
    nit++;
    /* ---- the curvatures at x (cs, sn of 2 theta at x) */
    for (int i = 0; i < n; i++) w->theta[i] = (double)x[i];
    node_sin_cos(w->theta, w->cs, w->sn, 0, n);
    edge_curvatures(G, w->cs, w->sn, w->cu);
    /* ---- Steihaug CG */
    const REAL gg = SFX(k_dot)(g, g, n), gnorm = SQRT(gg), sq = SQRT(gnorm);
    const REAL tol = (sq < (REAL)0.5 ? sq : (REAL)0.5) * gnorm;
    REAL rr = gg;
    for (int i = 0; i < n; i++) {
      z[i] = 0;
      r[i] = g[i];
      cd[i] = -g[i];
      p[i] = -g[i];
    }
    const REAL *answer = z; /* every CG step used: the last iterate */
    for (int j = 0; j < O->cg_iter; j++) {
      SFX(hvp)(G, w, cd, hd);
      const REAL dhd = SFX(k_dot)(cd, hd, n);
      if (dhd <= 0) { /* negative curvature: the iterate, or -g at the first step */
        answer = j > 0 ? z : p;
        break;
      }
      const REAL alpha = rr / dhd;
      for (int i = 0; i < n; i++) {
        z[i] = z[i] + alpha * cd[i];
        r[i] = r[i] + alpha * hd[i];
      }
      const REAL rr_new = SFX(k_dot)(r, r, n);
      if (SQRT(rr_new) < tol) break; /* the forcing term: z */
      const REAL beta = rr_new / rr;
      for (int i = 0; i < n; i++) cd[i] = -r[i] + beta * cd[i];
      rr = rr_new;
    }
    memcpy(dir, answer, (size_t)n * sizeof(REAL));
    /* ---- the step */
    const double gtd = (double)SFX(k_dot)(g, dir, n);
    const int no_descent = gtd > -O->tolerance_change;
    int accepted = 0, failed = 0;
    double t = 1.0, f_new = f;
    if (!no_descent) {
      failed = 1;
      for (int k = 0; k < NEWTON_TRIALS; k++) {
        const double ft = SFX(evaluate)(G, w, x, dir, (REAL)t, gt, NULL);
        nfev++;
        if (ft <= f + NEWTON_C1 * t * gtd + slack * fabs(f)) { /* false for NaN */
          f_new = ft;
          accepted = 1;
          failed = 0;
          break;
        }
        t *= NEWTON_BACKTRACK;
      }
    }
    const double f_prev = f;
    if (accepted) {
      const REAL tr = (REAL)t;
      for (int i = 0; i < n; i++) x[i] = x[i] + tr * dir[i];
      f = f_new;
      REAL *tmp = g; g = gt; gt = tmp;
    }
    gmax = (double)SFX(k_amax)(g, n);
    const double step = (double)SFX(k_amax)(dir, n) * t;
    if (no_descent) status = ST_CHANGE;
    else if (failed) status = ST_LS_FAILED;
    else if (nit >= O->max_iter) status = ST_MAX_ITER;
    else if (gmax <= O->tolerance_grad) status = ST_GRAD;
    else if (step <= O->tolerance_change) status = ST_CHANGE;
    else if (fabs(f - f_prev) < O->tolerance_change) status = ST_CHANGE;
    if (!(isfinite(f) && isfinite(gmax))) status = ST_NON_FINITE;
  }
  w->g = g; /* keep the buffers owned by the workspace after the swaps */
  w->gp = gt;
  *f_out = f;
  *gnorm_out = gmax;
  *nit_out = nit;
  *nfev_out = nfev;
  return status;
}

/* B seeds x0 [B, n_free] (columns in the order of the caller's free_index; internal free node k is
 * column perm[k]); outputs per seed. progress counts finished seeds; a non-zero *cancel stops. */
int SFX(ff_solve)(const ff_graph *G, const ff_options *O, int64_t B, const REAL *x0, const int32_t *perm, REAL *out_x, double *out_f,
                  double *out_gnorm, int64_t *out_nit, int64_t *out_nfev, int64_t *out_status, int threads, int64_t *progress,
                  const int32_t *cancel) {
  const int n = G->n_free;
  int error = FF_OK;
  if (threads < 1) threads = 1;
  if ((int64_t)threads > B) threads = (int)B;
#pragma omp parallel num_threads(threads)
  {
    SFX(work) w;
    /* Adam: history 0's buffers; Newton: history 1's (its CG vectors) and the Hessian's */
    int have = SFX(work_alloc)(&w, G, O->method == FF_ADAM ? 0 : O->method == FF_NEWTON ? 1 : O->history, O->method == FF_NEWTON);
    if (!have) {
#pragma omp atomic write
      error = FF_NO_MEMORY;
    }
#pragma omp for schedule(dynamic, 1)
    for (int64_t b = 0; b < B; b++) {
      int err;
#pragma omp atomic read
      err = error;
      if (!have || err != FF_OK || (cancel && *(const volatile int32_t *)cancel)) continue;
      const REAL *src = x0 + b * (int64_t)n;
      for (int k = 0; k < n; k++) w.x[k] = src[perm[k]];
      double f, gnorm;
      int64_t nit, nfev;
      int status = (O->method == FF_ADAM ? SFX(adam_run) : O->method == FF_NEWTON ? SFX(newton_run) : SFX(run))(G, O, &w, (const volatile int32_t *)cancel, &f, &gnorm, &nit, &nfev);
      REAL *dst = out_x + b * (int64_t)n;
      for (int k = 0; k < n; k++) dst[perm[k]] = w.x[k];
      out_f[b] = f;
      out_gnorm[b] = gnorm;
      out_nit[b] = nit;
      out_nfev[b] = nfev;
      out_status[b] = status;
      if (progress) {
#pragma omp atomic update
        *progress += 1;
      }
    }
    if (have) SFX(work_free)(&w);
  }
  if (error == FF_OK && cancel && *(const volatile int32_t *)cancel) error = FF_CANCELLED;
  return error;
}

/* ---- smoothing (fftorch/solvers/smooth.py's algorithm, for one seed) ----------------------------
 * A sweep takes the classes in order; every node of a class gets, from the values before the
 * class, z = sum_j exp(4i theta_j) over its neighbours (carried over on a surface) and the step
 * arg(z exp(-4i theta_i)) / 4 in (-pi/4, pi/4], or 0 where |z|^2 <= (64 eps deg)^2 (the average is
 * undefined); then the class's angles and their cos and sin of 4 theta are updated. The seed stops
 * after the sweep whose largest |step| is <= tol (converged_change; a NaN step propagates into the
 * largest, so a field with a NaN node runs to the limit, as on the torch path) or after iters
 * sweeps (max_iter). Sums are in double, in each row's order;
 * atan2 is libm's (never vectorised: no fast-math), so a seed's run depends on nothing else. */
static void SFX(sin_cos4)(const REAL *restrict th, double *restrict c4, double *restrict s4, int lo, int hi) {
  for (int k = lo; k < hi; k++) {
    const double a = 4.0 * (double)th[k];
    if (fabs(a) <= REDUCE_MAX) sin_cos(a, &s4[k], &c4[k]);
    else { s4[k] = sin(a); c4[k] = cos(a); }
  }
}

static int SFX(smooth_run)(const ff_smooth_graph *S, int32_t iters, double tol, REAL *restrict th, double *restrict c4, double *restrict s4,
                           REAL *restrict step, const volatile int32_t *cancel, int64_t *nit_out) {
  const REAL eps = (REAL)(sizeof(REAL) == sizeof(double) ? DBL_EPSILON : FLT_EPSILON);
  SFX(sin_cos4)(th, c4, s4, 0, S->n_free);
  int64_t nit = 0;
  int status = S->n_free == 0 ? ST_GRAD : ST_RUNNING; /* nothing to smooth: no sweep, as the torch path */
  while (status == ST_RUNNING) {
    if (cancel && *cancel) break;
    nit++;
    REAL change = 0;
    for (int c = 0; c < S->n_classes; c++) {
      const int lo = S->class_start[c], hi = S->class_start[c + 1];
      for (int k = lo; k < hi; k++) {
        double zc = 0.0, zs = 0.0;
        const int a = S->row_start[k], b = S->row_start[k + 1];
        if (S->rot_c) {
          for (int e = a; e < b; e++) {
            const int j = S->col[e];
            zc += c4[j] * S->rot_c[e] - s4[j] * S->rot_s[e];
            zs += s4[j] * S->rot_c[e] + c4[j] * S->rot_s[e];
          }
        } else {
          for (int e = a; e < b; e++) {
            zc += c4[S->col[e]];
            zs += s4[S->col[e]];
          }
        }
        const double re = zc * c4[k] + zs * s4[k], im = zs * c4[k] - zc * s4[k];
        const REAL guard = (REAL)64 * eps * (REAL)(b - a);
        /* im + 0.0: -0 -> +0, so that the half-turn case takes +pi, as the torch path's _atan2 */
        const REAL v = (REAL)(zc * zc + zs * zs) > guard * guard ? (REAL)(atan2(im + 0.0, re) / 4.0) : (REAL)0;
        step[k - lo] = v;
        AMAX_STEP(change, v);
      }
      for (int k = lo; k < hi; k++) th[k] = th[k] + step[k - lo];
      SFX(sin_cos4)(th, c4, s4, lo, hi);
    }
    if (change <= (REAL)tol) status = ST_CHANGE;
    else if (nit >= iters) status = ST_MAX_ITER;
  }
  *nit_out = nit;
  return status;
}

/* B seeds x0 [B, n_free] (caller's columns; internal free node k is column perm[k]): the smoothed
 * angles, the sweeps and the statuses (running where cancelled; converged_grad with no sweep on a
 * graph with no free node). */
int SFX(ff_smooth)(const ff_smooth_graph *S, int32_t iters, double tol, int64_t B, const REAL *x0, const int32_t *perm, REAL *out_x,
                   int64_t *out_nit, int64_t *out_status, int threads, int64_t *progress, const int32_t *cancel) {
  const int n = S->n_free, N = S->n_nodes;
  int error = FF_OK;
  if (threads < 1) threads = 1;
  if ((int64_t)threads > B) threads = (int)B;
#pragma omp parallel num_threads(threads)
  {
    REAL *th = aligned((size_t)N, sizeof(REAL)), *step = aligned((size_t)S->max_class, sizeof(REAL));
    double *c4 = aligned((size_t)N, sizeof(double)), *s4 = aligned((size_t)N, sizeof(double));
    const int have = th && step && c4 && s4;
    if (!have) {
#pragma omp atomic write
      error = FF_NO_MEMORY;
    } else {
      for (int k = n; k < N; k++) th[k] = (REAL)S->theta_fixed[k - n];
      SFX(sin_cos4)(th, c4, s4, n, N); /* the fixed nodes', once */
    }
#pragma omp for schedule(dynamic, 1)
    for (int64_t b = 0; b < B; b++) {
      int err;
#pragma omp atomic read
      err = error;
      if (!have || err != FF_OK || (cancel && *(const volatile int32_t *)cancel)) continue;
      const REAL *src = x0 + b * (int64_t)n;
      for (int k = 0; k < n; k++) th[k] = src[perm[k]];
      int64_t nit;
      const int status = SFX(smooth_run)(S, iters, tol, th, c4, s4, step, (const volatile int32_t *)cancel, &nit);
      REAL *dst = out_x + b * (int64_t)n;
      for (int k = 0; k < n; k++) dst[perm[k]] = th[k];
      out_nit[b] = nit;
      out_status[b] = status;
      if (progress) {
#pragma omp atomic update
        *progress += 1;
      }
    }
    free(th); free(step); free(c4); free(s4);
  }
  if (error == FF_OK && cancel && *(const volatile int32_t *)cancel) error = FF_CANCELLED;
  return error;
}

/* Energy [B] and gradient [B, n_free] of the free values x [B, n_free] (caller's column order). */
int SFX(ff_energy)(const ff_graph *G, int64_t B, const REAL *x, const int32_t *perm, double *out_f, REAL *out_g) {
  const int n = G->n_free;
  SFX(work) w;
  if (!SFX(work_alloc)(&w, G, 1, 0)) return FF_NO_MEMORY;
  for (int64_t b = 0; b < B; b++) {
    for (int k = 0; k < n; k++) w.x[k] = x[b * (int64_t)n + perm[k]];
    out_f[b] = SFX(evaluate)(G, &w, w.x, NULL, 0, w.g, NULL);
    for (int k = 0; k < n; k++) out_g[b * (int64_t)n + perm[k]] = w.g[k];
  }
  SFX(work_free)(&w);
  return FF_OK;
}

#endif /* FF_TEMPLATE */
