/* The compiled training step of a stacked ensemble (pimpcs.learn.compiled): forward, losses
   and backward of every member's batch in one call, LANES rows side by side.

   A template: kernel_source() replaces each placeholder (a name between two at signs): the
   sizes, the activation, the real type, and ROWS with the rows' loss values and gradients,
   generated from the plant by CasADi as lane-vector C; the result is built with the system
   compiler (pimpcs.util.ccompile). */
#include <math.h>
#include <stdlib.h>
#include <string.h>
#define DIM_S @DIM_S@
#define DIM_U @DIM_U@
#define H @H@
#define NL @NL@ /* linear layers: depth + 1 */
#define ACT @ACT@
#define LANES @LANES@
#define WMAX @WMAX@
typedef @REAL@ real;
typedef long long idx_t;
#if @FLOAT@
#define F_(name) name##f
#else
#define F_(name) name
#endif
#define SIN F_(sin)
#define COS F_(cos)
#define TAN F_(tan)
#define EXP F_(exp)
#define LOG F_(log)
#define SQRT F_(sqrt)
#define FABS F_(fabs)
#define TANH F_(tanh)
#define SINH F_(sinh)
#define COSH F_(cosh)
#define ASIN F_(asin)
#define ACOS F_(acos)
#define ATAN F_(atan)
#define ASINH F_(asinh)
#define ACOSH F_(acosh)
#define ATANH F_(atanh)
#define ERF F_(erf)
#define FLOOR F_(floor)
#define CEIL F_(ceil)
#define POW F_(pow)
#define ATAN2 F_(atan2)
#define COPYSIGN F_(copysign)
#define FMOD F_(fmod)
#define EXPM1 F_(expm1)
#define LOG1P F_(log1p)
#if defined(__x86_64__) && defined(__GLIBC__) && !defined(__FAST_MATH__)
/* glibc's vector math (libmvec): math.h declares it only under -ffast-math, which would also
   assume finite values (the divergence check needs NaN and inf). A variant this glibc lacks
   fails the library's load (the training then falls back to torch, logged). */
#define SIMD_ __attribute__((__simd__("notinbranch")))
SIMD_ real SIN(real); SIMD_ real COS(real); SIMD_ real TAN(real); SIMD_ real EXP(real);
SIMD_ real LOG(real); SIMD_ real TANH(real); SIMD_ real SINH(real); SIMD_ real COSH(real);
SIMD_ real ASIN(real); SIMD_ real ACOS(real); SIMD_ real ATAN(real); SIMD_ real ASINH(real);
SIMD_ real ACOSH(real); SIMD_ real ATANH(real); SIMD_ real ERF(real); SIMD_ real EXPM1(real);
SIMD_ real LOG1P(real); SIMD_ real POW(real, real); SIMD_ real ATAN2(real, real);
#endif

/* LANES rows side by side: GCC's vector extension (AVX-512 registers on this machine) */
typedef real vreal __attribute__((vector_size(LANES * sizeof(real))));

/* name(v): expr of each lane x (and y of a second vector w) as one vector; a loop GCC
   vectorizes, calling glibc's vector math where the expression has a function */
#define LANE_MAP(name, expr)                                     \
  static inline vreal name(vreal v) {                            \
    real x_[LANES], r_[LANES];                                   \
    memcpy(x_, &v, sizeof v);                                    \
    _Pragma("omp simd") for (int l = 0; l < LANES; l++) {        \
      const real x = x_[l];                                      \
      r_[l] = (expr);                                            \
    }                                                            \
    memcpy(&v, r_, sizeof v);                                    \
    return v;                                                    \
  }
#define LANE_MAP2(name, expr)                                    \
  static inline vreal name(vreal v, vreal w) {                   \
    real x_[LANES], y_[LANES], r_[LANES];                        \
    memcpy(x_, &v, sizeof v);                                    \
    memcpy(y_, &w, sizeof w);                                    \
    _Pragma("omp simd") for (int l = 0; l < LANES; l++) {        \
      const real x = x_[l], y = y_[l];                           \
      r_[l] = (expr);                                            \
    }                                                            \
    memcpy(&v, r_, sizeof v);                                    \
    return v;                                                    \
  }

@ROWS@

static inline real act(real x) {
#if ACT == 0
  return (real)1 / ((real)1 + EXP(-x));
#elif ACT == 1
  return TANH(x);
#elif ACT == 2
  return x > 0 ? x : (real)0;
#elif ACT == 3
  return x > 0 ? x : EXPM1(x);
#else
  return x > 20 ? x : LOG1P(EXP(x)); /* torch's softplus: beta 1, threshold 20 */
#endif
}

/* the derivative from the activation's output y */
static inline real dact(real y) {
#if ACT == 0
  return y * ((real)1 - y);
#elif ACT == 1
  return (real)1 - y * y;
#elif ACT == 2
  return y > 0 ? (real)1 : (real)0;
#elif ACT == 3
  return y > 0 ? (real)1 : y + (real)1;
#else
  return y > 20 ? (real)1 : -EXPM1(-y);
#endif
}

static int width_in(int j) { return j == 0 ? DIM_S : H; }
static int width_out(int j) { return j == NL - 1 ? DIM_U : H; }

LANE_MAP(vact, act(x))
LANE_MAP(vdact, dact(x))

static inline real hsum(vreal v) {
  real x[LANES], s = 0;
  memcpy(x, &v, sizeof v);
  for (int l = 0; l < LANES; l++) s += x[l];
  return s;
}

typedef struct {
  const real *W[NL], *B[NL];  /* member's weights (out, in) and biases (out) */
  vreal *gw[NL], *gb[NL];     /* their gradients, per lane (summed over lanes at the end) */
  const real *s_mean, *s_std, *u_mean, *u_scale;
  const real *P, *scale;
  real cd[4], ca[4];          /* per-row coefficients of D rows and auxiliary rows */
  double *sums;               /* l1..l4 over D rows, then l3, l4 over auxiliary rows */
} member_t;

/* One block of up to LANES rows (pointers rows[l], nl of them valid) through the member. */
static void block(const member_t *m, const real *const *rows, int nl, int aux) {
  vreal a[NL][WMAX]; /* a[j]: the input of layer j (a[0] the standardised state) */
  vreal g[WMAX], gp[WMAX], net[DIM_U], gu[DIM_U], uh[DIM_U], lv[4];
  vreal X[2 * DIM_S + DIM_U]; /* the rows' components: s (| u_c | s+ for rows of D) */
  const int nc = aux ? DIM_S : 2 * DIM_S + DIM_U;
  for (int c = 0; c < nc; c++) {
    real x[LANES];
    for (int l = 0; l < LANES; l++) x[l] = rows[l < nl ? l : 0][c];
    memcpy(&X[c], x, sizeof x);
  }
  for (int i = 0; i < DIM_S; i++) a[0][i] = (X[i] - m->s_mean[i]) / m->s_std[i];
  for (int j = 0; j < NL; j++) {
    const int ni = width_in(j), no = width_out(j);
    const real *W = m->W[j], *B = m->B[j];
    for (int o = 0; o < no; o++) {
      vreal z = (vreal){0} + B[o];
      for (int i = 0; i < ni; i++) z += W[o * ni + i] * a[j][i];
      if (j < NL - 1)
        a[j + 1][o] = vact(z);
      else
        net[o] = z;
    }
  }
  /* u_hat = u_mean + u_scale net; the rows' losses and their gradient (from CasADi) */
  for (int k = 0; k < DIM_U; k++) {
    vreal u = (vreal){0} + m->u_mean[k];
    for (int o = 0; o < DIM_U; o++) u += m->u_scale[k * DIM_U + o] * net[o];
    uh[k] = u;
  }
  if (aux)
    rows_a(X, uh, m->P, m->ca, lv, gu);
  else
    rows_d(X, uh, X + DIM_S, X + DIM_S + DIM_U, m->P, m->scale, m->cd, lv, gu);
  real lx[4][LANES];
  for (int k = 0; k < 4; k++) memcpy(lx[k], &lv[k], sizeof lv[k]);
  for (int l = 0; l < nl; l++) { /* the valid lanes, in order */
    if (aux) {
      m->sums[4] += lx[2][l];
      m->sums[5] += lx[3][l];
    } else {
      for (int k = 0; k < 4; k++) m->sums[k] += lx[k][l];
    }
  }
  if (nl < LANES) { /* padded lanes (copies of row 0): no gradient */
    for (int k = 0; k < DIM_U; k++) {
      real x[LANES];
      memcpy(x, &gu[k], sizeof x);
      for (int l = nl; l < LANES; l++) x[l] = 0;
      memcpy(&gu[k], x, sizeof x);
    }
  }
  /* backward */
  for (int o = 0; o < DIM_U; o++) {
    vreal s = (vreal){0};
    for (int k = 0; k < DIM_U; k++) s += m->u_scale[k * DIM_U + o] * gu[k];
    g[o] = s;
  }
  for (int j = NL - 1; j >= 0; j--) {
    const int ni = width_in(j), no = width_out(j);
    const real *W = m->W[j];
    vreal *gw = m->gw[j], *gb = m->gb[j];
    for (int o = 0; o < no; o++) {
      gb[o] += g[o];
      for (int i = 0; i < ni; i++) gw[o * ni + i] += g[o] * a[j][i];
    }
    if (j == 0) break;
    for (int i = 0; i < ni; i++) {
      vreal s = (vreal){0};
      for (int o = 0; o < no; o++) s += W[o * ni + i] * g[o];
      gp[i] = s * vdact(a[j][i]);
    }
    memcpy(g, gp, sizeof(vreal) * ni);
  }
}

/* One optimiser step's gradients of M members: member i's rows of D are
   D[perm[i * ps + r]] (r < nb; rows s | u_c | s+), its auxiliary rows A[aperm[i * as + r]]
   (r < kb). W[j], B[j]: layer j's stacked weights (M, out, in) and biases (M, out);
   GW, GB the same shapes (overwritten). s_mean (M, DIM_S), s_std (M, DIM_S), u_mean (M, DIM_U),
   u_scale (M, DIM_U, DIM_U); wd (M, 4): weights of L1, L2, L3, L4 (means over D) and wa (M, 2): of
   L3~, L4~ (means over D and the auxiliary rows), 0 where a member has no such term.
   sums (M, 6): the sums of the rows' l1..l4 over D, then of l3, l4 over the auxiliary rows.
   Returns 0, or -1 when out of memory. */
int pimpcs_step(int M, int nb, int kb, const real *D, const idx_t *perm, idx_t ps,
                const real *A, const idx_t *aperm, idx_t as,
                const real *const *W, const real *const *B, real *const *GW, real *const *GB,
                const real *s_mean, const real *s_std, const real *u_mean, const real *u_scale,
                const real *P, const real *scale, const real *wd, const real *wa,
                double *sums) {
  const int ld = 2 * DIM_S + DIM_U;
  int n_acc = 0;
  for (int j = 0; j < NL; j++) n_acc += width_in(j) * width_out(j) + width_out(j);
  vreal *acc = aligned_alloc(sizeof(vreal), sizeof(vreal) * n_acc);
  if (!acc) return -1;
  for (int i = 0; i < M; i++) {
    member_t m;
    memset(acc, 0, sizeof(vreal) * n_acc);
    vreal *next = acc;
    for (int j = 0; j < NL; j++) {
      const int sz = width_in(j) * width_out(j), no = width_out(j);
      m.W[j] = W[j] + (idx_t)i * sz;
      m.B[j] = B[j] + (idx_t)i * no;
      m.gw[j] = next;
      m.gb[j] = next + sz;
      next += sz + no;
    }
    m.s_mean = s_mean + i * DIM_S;
    m.s_std = s_std + i * DIM_S;
    m.u_mean = u_mean + i * DIM_U;
    m.u_scale = u_scale + i * DIM_U * DIM_U;
    m.P = P;
    m.scale = scale;
    const real nd = (real)nb, na = (real)(nb + kb);
    for (int k = 0; k < 4; k++) m.cd[k] = wd[i * 4 + k] / nd;
    m.cd[2] += wa[i * 2] / na;
    m.cd[3] += wa[i * 2 + 1] / na;
    m.ca[0] = m.ca[1] = 0;
    m.ca[2] = wa[i * 2] / na;
    m.ca[3] = wa[i * 2 + 1] / na;
    m.sums = sums + i * 6;
    for (int k = 0; k < 6; k++) m.sums[k] = 0;
    const real *rows[LANES];
    for (int r0 = 0; r0 < nb; r0 += LANES) {
      const int nl = nb - r0 < LANES ? nb - r0 : LANES;
      for (int l = 0; l < nl; l++) rows[l] = D + perm[(idx_t)i * ps + r0 + l] * ld;
      block(&m, rows, nl, 0);
    }
    for (int r0 = 0; r0 < kb; r0 += LANES) {
      const int nl = kb - r0 < LANES ? kb - r0 : LANES;
      for (int l = 0; l < nl; l++) rows[l] = A + aperm[(idx_t)i * as + r0 + l] * DIM_S;
      block(&m, rows, nl, 1);
    }
    for (int j = 0; j < NL; j++) {
      const int sz = width_in(j) * width_out(j), no = width_out(j);
      real *gw = GW[j] + (idx_t)i * sz, *gb = GB[j] + (idx_t)i * no;
      for (int k = 0; k < sz; k++) gw[k] = hsum(m.gw[j][k]);
      for (int k = 0; k < no; k++) gb[k] = hsum(m.gb[j][k]);
    }
  }
  free(acc);
  return 0;
}
