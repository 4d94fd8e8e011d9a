/*
 * carmcheck.study._kernel: the compiled inner loops of the batched Monte Carlo engine.
 *
 * batched.py prepares the inputs and handles every rare case (reference-PnP fallbacks, failure
 * reasons); this file runs, for every trial, the per-trial arithmetic of one view's PnP
 * (Levenberg-Marquardt on the normalised reprojection error, started from the baseline pose
 * after a shared Gauss-Newton step) and the scoring (DLT triangulation, reprojection, rigid
 * alignment, RMSE). The algorithm and its constants are batched.py's module docstring.
 *
 * Layout: trials are processed LANES at a time as the lanes of one SIMD vector (GCC vector
 * types), every per-point array being [point] of vectors. Each lane is one trial and never
 * reads another lane: a trial's result is the same bits whatever group, chunk, thread or
 * process it runs in. No FMA contraction (-ffp-contract=off) and no fast-math, so the AVX2 and
 * the baseline builds of each function (target_clones) give the same bits: +, -, *, / and sqrt
 * are correctly rounded in both.
 *
 * Python-facing functions take C-contiguous float64 / int64 / uint8 buffers whose shapes
 * batched.py checks; this file checks their byte sizes and releases the GIL while it runs.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <math.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

#define LANES 4
#define LOOP for (int l = 0; l < LANES; l++)

typedef double vd __attribute__((vector_size(8 * LANES)));
typedef int64_t vm __attribute__((vector_size(8 * LANES))); /* lane masks: -1 true, 0 false */

#if defined(__GNUC__) && !defined(__clang__) && defined(__x86_64__) && defined(__linux__)
#define CLONES __attribute__((target_clones("avx2", "default")))
#else
#define CLONES
#endif
/* the lane code is inlined into each clone, so each is compiled for that clone's SIMD width */
#define INLINE static inline __attribute__((always_inline))
#pragma GCC diagnostic ignored "-Wpsabi" /* vector returns: always inlined, no ABI involved */

INLINE vd vsel(vm m, vd a, vd b) { return (vd)(((vm)a & m) | ((vm)b & ~m)); }
INLINE vd vset(double x)
{
    vd r;
    LOOP r[l] = x;
    return r;
}
INLINE vm vfinite(vd x) { return (x - x) == 0; }
INLINE int vany(vm m)
{
    int64_t r = 0;
    LOOP r |= m[l];
    return r != 0;
}
INLINE int vall(vm m)
{
    int64_t r = -1;
    LOOP r &= m[l];
    return r != 0;
}
INLINE vd vsqrt(vd x)
{
    vd r;
    LOOP r[l] = sqrt(x[l]);
    return r;
}
INLINE vd vabs(vd x) { return (vd)((vm)x & ((vm){0} + INT64_MAX)); }

/* Levenberg-Marquardt damping (relative to diag(J^T J)): start, floor, stall ceiling, and the
   largest damping at which a short step still counts as convergence */
#define MU0 1e-6
#define MU_MIN 1e-15
#define MU_MAX 1e8
#define MU_GN 1e-2
/* rounding allowance when comparing a trial's cost before and after a step */
#define COST_RTOL 1e-10
#define COST_ATOL 1e-28
/* triangulation fixed point: steps every point takes, the limit, and the settling test (mm) */
#define TRI_MIN_ITER 3
#define TRI_MAX_ITER 12
#define TRI_TOL_MM 1e-8
/* polar decomposition (rigid alignment): Newton steps and their settling test */
#define POLAR_MAX_ITER 30
#define POLAR_TOL 1e-14

/* packed upper triangle of a symmetric 6x6 matrix, row by row */
static const int PACK[6][6] = {
    {0, 1, 2, 3, 4, 5},     {1, 6, 7, 8, 9, 10},     {2, 7, 11, 12, 13, 14},
    {3, 8, 12, 15, 16, 17}, {4, 9, 13, 16, 18, 19}, {5, 10, 14, 17, 19, 20},
};

/* 64-byte aligned scratch of n vectors */
static vd *vec_alloc(size_t n)
{
    void *p = NULL;
    if (posix_memalign(&p, 64, n * sizeof(vd)) != 0) return NULL;
    return p;
}

/* ------------------------------------------------------------------------------------------ */
/* PnP of one view */

typedef struct {
    Py_ssize_t N;
    const double *X;   /* (N, 3) object points, mm */
    const double *obs; /* (N, 2) shared or (T, N, 2) per trial, px */
    int obs_per_trial;
    const double *f, *cx, *cy; /* (T,) */
    const double *R0, *t0;     /* (9,), (3,) shared or (T, 9), (T, 3): the start */
    int start_per_trial;
    const double *depth; /* (T,) mean depth at the start, mm */
    const double *G;     /* (2N, 6) or NULL: the shared Gauss-Newton step is -[eu | ev] @ G */
    int max_iter;
    double step_tol;
    double *R, *t, *rms, *mx; /* (T, 9), (T, 3), (T,), (T,) */
    int64_t *its, *behind;    /* (T,) */
    uint8_t *conv;            /* (T,) */
} pnp_args;

typedef struct {
    vd R[9], t[3], cost;
} pose_t;

/* per-point arrays of a group, one vector per point */
typedef struct {
    vd *a, *b, *w, *eu, *ev;
} points_t;

/* normalised coordinates a = x/z, b = y/z, w = depth/z, residuals and cost of a pose */
INLINE void evaluate(Py_ssize_t N, const double *X, pose_t *p, vd depth, const vd *mu,
                     const vd *mv, points_t q)
{
    vd cost = vset(0.0);
    for (Py_ssize_t i = 0; i < N; i++) {
        const double X0 = X[3 * i], X1 = X[3 * i + 1], X2 = X[3 * i + 2];
        vd px = X0 * p->R[0];
        px += X1 * p->R[1];
        px += X2 * p->R[2];
        px += p->t[0];
        vd py = X0 * p->R[3];
        py += X1 * p->R[4];
        py += X2 * p->R[5];
        py += p->t[1];
        vd pz = X0 * p->R[6];
        pz += X1 * p->R[7];
        pz += X2 * p->R[8];
        pz += p->t[2];
        const vd inv = 1.0 / pz;
        const vd a = px * inv, b = py * inv;
        const vd eu = a - mu[i], ev = b - mv[i];
        vd e2 = eu * eu;
        e2 += ev * ev;
        q.a[i] = a;
        q.b[i] = b;
        q.w[i] = inv * depth;
        q.eu[i] = eu;
        q.ev[i] = ev;
        cost += e2;
    }
    /* a step through z = 0 has a huge or NaN cost and is rejected */
    p->cost = vsel(vfinite(cost), cost, vset(INFINITY));
}

/* R <- exp([dw]x) R, t <- exp([dw]x) t + depth * dtau (Rodrigues, series below 1e-4 rad) */
INLINE void apply_step(const pose_t *p, const vd step[6], vd depth, pose_t *out)
{
    const vd x = step[0], y = step[1], z = step[2];
    const vd th2 = (x * x + y * y) + z * z;
    const vd th = vsqrt(th2);
    vd A, B, c;
    LOOP {
        if (th[l] < 1e-4) {
            A[l] = 1.0 - th2[l] / 6.0;
            B[l] = 0.5 - th2[l] / 24.0;
            c[l] = 1.0 - th2[l] / 2.0 + th2[l] * th2[l] / 24.0;
        } else {
            const double s = sin(th[l]), co = cos(th[l]);
            A[l] = s / th[l];
            B[l] = (1.0 - co) / th2[l];
            c[l] = co;
        }
    }
    const vd Bx = B * x, By = B * y;
    vd E[9];
    E[0] = c + Bx * x;
    E[4] = c + By * y;
    E[8] = c + B * z * z;
    const vd Bxy = Bx * y, Bxz = Bx * z, Byz = By * z;
    const vd Ax = A * x, Ay = A * y, Az = A * z;
    E[1] = Bxy - Az;
    E[3] = Bxy + Az;
    E[2] = Bxz + Ay;
    E[6] = Bxz - Ay;
    E[5] = Byz - Ax;
    E[7] = Byz + Ax;
    for (int i = 0; i < 3; i++) {
        for (int j = 0; j < 3; j++) {
            vd r = E[3 * i] * p->R[j];
            r += E[3 * i + 1] * p->R[3 + j];
            r += E[3 * i + 2] * p->R[6 + j];
            out->R[3 * i + j] = r;
        }
        vd tt = E[3 * i] * p->t[0];
        tt += E[3 * i + 1] * p->t[1];
        tt += E[3 * i + 2] * p->t[2];
        out->t[i] = tt + depth * step[3 + i];
    }
}

/* J^T J packed (21) and J^T e (6). Columns of J: rotation (3, radians), translation over depth
   (3); per point, with c1 = 1 + a^2, c2 = 1 + b^2, w = d / z:
   J_u = [-ab, c1, -b, w, 0, -aw], J_v = [-c2, ab, a, 0, w, -bw]: 17 distinct sums for J^T J */
INLINE void normal_equations(Py_ssize_t N, points_t q, vd Hp[21], vd g[6])
{
    vd S[17], Gs[6];
    for (int k = 0; k < 17; k++) S[k] = vset(0.0);
    for (int k = 0; k < 6; k++) Gs[k] = vset(0.0);
    for (Py_ssize_t i = 0; i < N; i++) {
        const vd a = q.a[i], b = q.b[i], w = q.w[i], eu = q.eu[i], ev = q.ev[i];
        const vd ab = a * b;
        vd c1 = a * a, c2 = b * b;
        vd s = c1 + c2;
        S[5] += s;
        c1 += 1.0;
        c2 += 1.0;
        const vd abab = ab * ab;
        S[0] += c2 * c2 + abab;
        S[1] += c1 * c1 + abab;
        S[2] += (c1 + c2) * ab;
        S[3] += a;
        S[4] += b;
        S[6] += ab * w;
        S[7] += c2 * w;
        S[8] += c1 * w;
        const vd bw = b * w, aw = a * w;
        S[11] += bw;
        S[12] += aw;
        s += 1.0;
        S[9] += bw * s;
        S[10] += aw * s;
        S[13] += w * w;
        S[14] += aw * w;
        S[15] += bw * w;
        S[16] += aw * aw + bw * bw;
        Gs[0] += ab * eu + c2 * ev;
        Gs[1] += c1 * eu + ab * ev;
        Gs[2] += a * ev - b * eu;
        Gs[3] += w * eu;
        Gs[4] += w * ev;
        Gs[5] += aw * eu + bw * ev;
    }
    Hp[PACK[0][0]] = S[0];
    Hp[PACK[1][1]] = S[1];
    Hp[PACK[0][1]] = -S[2];
    Hp[PACK[0][2]] = -S[3];
    Hp[PACK[1][2]] = -S[4];
    Hp[PACK[2][2]] = S[5];
    Hp[PACK[0][3]] = -S[6];
    Hp[PACK[1][4]] = S[6];
    Hp[PACK[0][4]] = -S[7];
    Hp[PACK[1][3]] = S[8];
    Hp[PACK[0][5]] = S[9];
    Hp[PACK[1][5]] = -S[10];
    Hp[PACK[2][3]] = -S[11];
    Hp[PACK[2][4]] = S[12];
    Hp[PACK[3][3]] = S[13];
    Hp[PACK[4][4]] = S[13];
    Hp[PACK[3][5]] = -S[14];
    Hp[PACK[4][5]] = -S[15];
    Hp[PACK[5][5]] = S[16];
    Hp[PACK[2][5]] = vset(0.0);
    Hp[PACK[3][4]] = vset(0.0);
    g[0] = -Gs[0];
    g[1] = Gs[1];
    g[2] = Gs[2];
    g[3] = Gs[3];
    g[4] = Gs[4];
    g[5] = -Gs[5];
}

/* -(H + damp diag(H))^-1 g by LDL^T (H is a Gauss-Newton matrix: no pivoting needed); a
   non-finite system or a non-positive pivot gives a NaN step, which the caller rejects */
INLINE void solve_damped(const vd Hp[21], const vd g[6], vd damp, vd step[6])
{
    const vd scale = 1.0 + damp;
    vd d[6], inv_d[6], Lm[6][6], v[6], z[6], out[6];
    vm pos = (vm){0} - 1;
    for (int j = 0; j < 6; j++) {
        for (int k = 0; k < j; k++) v[k] = Lm[j][k] * d[k];
        vd dj = Hp[PACK[j][j]] * scale;
        for (int k = 0; k < j; k++) dj = dj - Lm[j][k] * v[k];
        d[j] = dj;
        inv_d[j] = 1.0 / dj;
        pos &= dj > 0;
        for (int i = j + 1; i < 6; i++) {
            vd x = Hp[PACK[i][j]];
            for (int k = 0; k < j; k++) x = x - Lm[i][k] * v[k];
            Lm[i][j] = x * inv_d[j];
        }
    }
    for (int i = 0; i < 6; i++) {
        vd x = g[i];
        for (int k = 0; k < i; k++) x = x - Lm[i][k] * z[k];
        z[i] = x;
    }
    vm ok = pos;
    for (int i = 5; i >= 0; i--) {
        vd x = z[i] * inv_d[i];
        for (int k = i + 1; k < 6; k++) x = x - Lm[k][i] * out[k];
        out[i] = x;
        ok &= vfinite(x);
    }
    for (int i = 0; i < 6; i++) step[i] = vsel(ok, -out[i], vset(NAN));
}

typedef struct {
    pose_t pose;
    points_t q, cq; /* current and candidate per-point arrays */
    vd damp, prev;
    vm its, conv;
} lm_t;

/* take `step` where it does not raise the cost; update damping and convergence. Lanes not
   `active` ride along in the arithmetic but keep their state. */
INLINE void try_step(Py_ssize_t N, const double *X, vd depth, const vd *mu, const vd *mv,
                     double step_tol, lm_t *st, vd step[6], vm active)
{
    vm finite = vfinite(step[0]);
    for (int k = 1; k < 6; k++) finite &= vfinite(step[k]);
    for (int k = 0; k < 6; k++) step[k] = vsel(finite, step[k], vset(0.0));
    pose_t cand;
    apply_step(&st->pose, step, depth, &cand);
    evaluate(N, X, &cand, depth, mu, mv, st->cq);
    const vm better = finite & active & (cand.cost <= st->pose.cost * (1.0 + COST_RTOL) + COST_ATOL);
    if (vall(better)) {
        const points_t tmp = st->q;
        st->q = st->cq;
        st->cq = tmp;
        st->pose = cand;
    } else if (vany(better)) {
        for (Py_ssize_t i = 0; i < N; i++) {
            st->q.a[i] = vsel(better, st->cq.a[i], st->q.a[i]);
            st->q.b[i] = vsel(better, st->cq.b[i], st->q.b[i]);
            st->q.w[i] = vsel(better, st->cq.w[i], st->q.w[i]);
            st->q.eu[i] = vsel(better, st->cq.eu[i], st->q.eu[i]);
            st->q.ev[i] = vsel(better, st->cq.ev[i], st->q.ev[i]);
        }
        for (int k = 0; k < 9; k++) st->pose.R[k] = vsel(better, cand.R[k], st->pose.R[k]);
        for (int k = 0; k < 3; k++) st->pose.t[k] = vsel(better, cand.t[k], st->pose.t[k]);
        st->pose.cost = vsel(better, cand.cost, st->pose.cost);
    }
    vd s2 = step[0] * step[0];
    for (int k = 1; k < 6; k++) s2 += step[k] * step[k];
    const vd size = vsqrt(s2);
    const vm gn = finite & (st->damp <= MU_GN); /* Gauss-Newton-like, not a damped crawl */
    /* converged: the step is below the tolerance, or it was accepted and the linear rate seen
       over the last two steps says what is left (size * rate / (1 - rate)) is */
    const vd rate = size / st->prev;
    const vd left = size * rate / (1.0 - rate);
    const vm done = (gn & (size <= step_tol)) |
                    (gn & better & vfinite(st->prev) & (rate < 0.5) & (left <= step_tol));
    st->conv |= done & active;
    st->its -= active; /* -1 where active */
    const vd lower = st->damp * 0.1;
    const vd damp = vsel(better, vsel(lower > MU_MIN, lower, vset(MU_MIN)), st->damp * 10.0);
    st->damp = vsel(active, damp, st->damp);
    st->prev = vsel(better, size, st->prev);
}

CLONES static void pnp_group(const pnp_args *A, Py_ssize_t first, int n, vd *work)
{
    const Py_ssize_t N = A->N;
    vd *mu = work, *mv = work + N;
    lm_t st;
    st.q = (points_t){work + 2 * N, work + 3 * N, work + 4 * N, work + 5 * N, work + 6 * N};
    st.cq = (points_t){work + 7 * N, work + 8 * N, work + 9 * N, work + 10 * N, work + 11 * N};
    vd f, cx, cy, depth;
    LOOP {
        const Py_ssize_t k = first + (l < n ? l : 0); /* spare lanes repeat the first trial */
        f[l] = A->f[k];
        cx[l] = A->cx[k];
        cy[l] = A->cy[k];
        depth[l] = A->depth[k];
        const double *R0 = A->R0 + (A->start_per_trial ? 9 * k : 0);
        const double *t0 = A->t0 + (A->start_per_trial ? 3 * k : 0);
        for (int j = 0; j < 9; j++) st.pose.R[j][l] = R0[j];
        for (int j = 0; j < 3; j++) st.pose.t[j][l] = t0[j];
    }
    const vd inv_f = 1.0 / f;
    if (A->obs_per_trial) {
        LOOP {
            const double *o = A->obs + (first + (l < n ? l : 0)) * N * 2;
            for (Py_ssize_t i = 0; i < N; i++) {
                mu[i][l] = o[2 * i];
                mv[i][l] = o[2 * i + 1];
            }
        }
        for (Py_ssize_t i = 0; i < N; i++) {
            mu[i] = (mu[i] - cx) * inv_f;
            mv[i] = (mv[i] - cy) * inv_f;
        }
    } else {
        for (Py_ssize_t i = 0; i < N; i++) {
            mu[i] = (A->obs[2 * i] - cx) * inv_f;
            mv[i] = (A->obs[2 * i + 1] - cy) * inv_f;
        }
    }
    st.damp = vset(MU0);
    st.prev = vset(INFINITY);
    st.its = (vm){0};
    st.conv = (vm){0};
    evaluate(N, A->X, &st.pose, depth, mu, mv, st.q);

    const vm all = (vm){0} - 1;
    vd step[6];
    if (A->G != NULL) {
        /* the same start for every trial: one Jacobian, the trials differ in their residuals */
        for (int k = 0; k < 6; k++) step[k] = vset(0.0);
        for (Py_ssize_t i = 0; i < N; i++) {
            const double *Gu = A->G + 6 * i, *Gv = A->G + 6 * (N + i);
            const vd eu = st.q.eu[i], ev = st.q.ev[i];
            for (int k = 0; k < 6; k++) step[k] += Gu[k] * eu + Gv[k] * ev;
        }
        /* the linear model moves image points by -a dtau_z where the projection gives
           a / (1 + dtau_z) - a: scaling the translation step by 1 / (1 - dtau_z) makes a point
           at the mean depth land where the linear model put it */
        for (int k = 0; k < 6; k++) step[k] = -step[k];
        const vd qz = 1.0 / (1.0 - step[5]);
        for (int k = 3; k < 6; k++) step[k] *= qz;
        const vd damp = st.damp;
        try_step(N, A->X, depth, mu, mv, A->step_tol, &st, step, all);
        st.damp = damp; /* the shared step is undamped: it says nothing of the damping */
    }

    for (int it = 0; it < A->max_iter; it++) {
        const vm active = ~st.conv & (st.damp <= MU_MAX);
        if (!vany(active)) break;
        vd Hp[21], g[6];
        normal_equations(N, st.q, Hp, g);
        solve_damped(Hp, g, st.damp, step);
        try_step(N, A->X, depth, mu, mv, A->step_tol, &st, step, active);
    }

    vd e2sum = vset(0.0), e2max = vset(0.0);
    vm behind = (vm){0};
    for (Py_ssize_t i = 0; i < N; i++) {
        const vd eu = st.q.eu[i], ev = st.q.ev[i];
        const vd e2 = eu * eu + ev * ev;
        e2sum += e2;
        /* NaN propagates into the maximum, as numpy's max does */
        e2max = vsel(((e2 > e2max) | (e2 != e2)) & (e2max == e2max), e2, e2max);
        behind -= ~(st.q.w[i] > 0); /* w = depth / z, depth > 0 */
    }
    const vd rms = f * vsqrt(e2sum / (double)N), mx = f * vsqrt(e2max);
    for (int l = 0; l < n; l++) {
        const Py_ssize_t k = first + l;
        for (int j = 0; j < 9; j++) A->R[9 * k + j] = st.pose.R[j][l];
        for (int j = 0; j < 3; j++) A->t[3 * k + j] = st.pose.t[j][l];
        A->rms[k] = rms[l];
        A->mx[k] = mx[l];
        A->its[k] = st.its[l];
        A->conv[k] = st.conv[l] != 0;
        A->behind[k] = behind[l];
    }
}

/* ------------------------------------------------------------------------------------------ */
/* symmetric 4x4 eigenvectors (cyclic Jacobi): the rare fallbacks of triangulation and alignment */

/* eigenvalues w and eigenvectors (columns of V) of the symmetric 4x4 A (destroyed) */
static void jacobi4(double A[4][4], double w[4], double V[4][4])
{
    for (int i = 0; i < 4; i++)
        for (int j = 0; j < 4; j++) V[i][j] = i == j;
    for (int sweep = 0; sweep < 60; sweep++) {
        double off = 0.0, diag = 0.0;
        for (int i = 0; i < 4; i++) {
            diag += fabs(A[i][i]);
            for (int j = i + 1; j < 4; j++) off += fabs(A[i][j]);
        }
        if (!(off > 1e-300) || off <= 1e-18 * diag) break;
        for (int p = 0; p < 3; p++) {
            for (int q = p + 1; q < 4; q++) {
                if (A[p][q] == 0.0) continue;
                const double theta = (A[q][q] - A[p][p]) / (2.0 * A[p][q]);
                const double t = (theta >= 0 ? 1.0 : -1.0) / (fabs(theta) + sqrt(theta * theta + 1.0));
                const double c = 1.0 / sqrt(t * t + 1.0), s = t * c;
                for (int k = 0; k < 4; k++) {
                    const double akp = A[k][p], akq = A[k][q];
                    A[k][p] = c * akp - s * akq;
                    A[k][q] = s * akp + c * akq;
                }
                for (int k = 0; k < 4; k++) {
                    const double apk = A[p][k], aqk = A[q][k];
                    A[p][k] = c * apk - s * aqk;
                    A[q][k] = s * apk + c * aqk;
                }
                for (int k = 0; k < 4; k++) {
                    const double vkp = V[k][p], vkq = V[k][q];
                    V[k][p] = c * vkp - s * vkq;
                    V[k][q] = s * vkp + c * vkq;
                }
            }
        }
    }
    for (int i = 0; i < 4; i++) w[i] = A[i][i];
}

/* index of the smallest (largest when `largest`) eigenvalue */
static int extreme(const double w[4], int largest)
{
    int best = 0;
    for (int i = 1; i < 4; i++)
        if (largest ? w[i] > w[best] : w[i] < w[best]) best = i;
    return best;
}

/* ------------------------------------------------------------------------------------------ */
/* triangulation */

/* DLT of M points in two views for one group: rows x P3 - P1 and y P3 - P2 of each view at unit
   norm; the homogeneous point (x, 1) is the smallest eigenvector of A^T A = [[C, c], [c^T, beta]],
   found as the fixed point of x = x0 + lam C^-1 x (lam the Rayleigh quotient, x0 = -C^-1 c the
   inhomogeneous least-squares point); points that do not settle take the eigenvector itself.
   P: [view][12] row-major 3x4; ox, oy: [view * M + point]; out: x0..x2 [point] */
INLINE void triangulate_group(Py_ssize_t M, const vd P[2][12], const vd *ox, const vd *oy,
                              vd *x0o, vd *x1o, vd *x2o)
{
    for (Py_ssize_t i = 0; i < M; i++) {
        vd B[10]; /* 00 01 02 03 11 12 13 22 23 33 */
        for (int k = 0; k < 10; k++) B[k] = vset(0.0);
        for (int v = 0; v < 2; v++) {
            for (int base = 0; base < 2; base++) {
                const vd x = (base == 0 ? ox : oy)[v * M + i];
                vd r[4];
                for (int j = 0; j < 4; j++) r[j] = x * P[v][8 + j] - P[v][4 * base + j];
                vd n2 = r[0] * r[0];
                n2 += r[1] * r[1];
                n2 += r[2] * r[2];
                n2 += r[3] * r[3];
                const vd s = 1.0 / vsqrt(n2);
                for (int j = 0; j < 4; j++) r[j] *= s;
                B[0] += r[0] * r[0];
                B[1] += r[0] * r[1];
                B[2] += r[0] * r[2];
                B[3] += r[0] * r[3];
                B[4] += r[1] * r[1];
                B[5] += r[1] * r[2];
                B[6] += r[1] * r[3];
                B[7] += r[2] * r[2];
                B[8] += r[2] * r[3];
                B[9] += r[3] * r[3];
            }
        }
        const vd c00 = B[0], c01 = B[1], c02 = B[2], c03 = B[3], c11 = B[4], c12 = B[5];
        const vd c13 = B[6], c22 = B[7], c23 = B[8], c33 = B[9];
        /* K = C^-1 (symmetric: six entries) */
        const vd a00 = c11 * c22 - c12 * c12, a01 = c02 * c12 - c01 * c22;
        const vd a02 = c01 * c12 - c02 * c11, a11 = c00 * c22 - c02 * c02;
        const vd a12 = c01 * c02 - c00 * c12, a22 = c00 * c11 - c01 * c01;
        const vd inv = 1.0 / (c00 * a00 + c01 * a01 + c02 * a02);
        const vd k00 = a00 * inv, k01 = a01 * inv, k02 = a02 * inv;
        const vd k11 = a11 * inv, k12 = a12 * inv, k22 = a22 * inv;
        const vd b0 = -(k00 * c03 + k01 * c13 + k02 * c23);
        const vd b1 = -(k01 * c03 + k11 * c13 + k12 * c23);
        const vd b2 = -(k02 * c03 + k12 * c13 + k22 * c23);
        vd x0 = b0, x1 = b1, x2 = b2;
        vd lam = (c03 * b0 + c13 * b1 + c23 * b2 + c33) / (b0 * b0 + b1 * b1 + b2 * b2 + 1.0);
        vm done = (vm){0};
        for (int it = 0; it < TRI_MAX_ITER; it++) {
            const vd l0 = lam * x0, l1 = lam * x1, l2 = lam * x2;
            const vd y0 = k00 * l0 + k01 * l1 + k02 * l2 + b0;
            const vd y1 = k01 * l0 + k11 * l1 + k12 * l2 + b1;
            const vd y2 = k02 * l0 + k12 * l1 + k22 * l2 + b2;
            /* Rayleigh quotient of (y, 1): C y = -c + lam x, so y^T C y = lam x.y - c.y */
            const vd num = l0 * y0 + l1 * y1 + l2 * y2 + c03 * y0 + c13 * y1 + c23 * y2 + c33;
            const vd lam_new = num / (y0 * y0 + y1 * y1 + y2 * y2 + 1.0);
            const vd change = vabs(y0 - x0) + vabs(y1 - x1) + vabs(y2 - x2);
            x0 = vsel(done, x0, y0);
            x1 = vsel(done, x1, y1);
            x2 = vsel(done, x2, y2);
            lam = vsel(done, lam, lam_new);
            /* NaN counts as settled; no test before the minimum number of steps */
            if (it + 1 >= TRI_MIN_ITER) {
                done |= ~(change > TRI_TOL_MM);
                if (vall(done)) break;
            }
        }
        if (!vall(done)) {
            LOOP {
                if (done[l]) continue;
                /* rays far from meeting: the smallest eigenvector of A^T A itself */
                double A4[4][4] = {{B[0][l], B[1][l], B[2][l], B[3][l]},
                                   {B[1][l], B[4][l], B[5][l], B[6][l]},
                                   {B[2][l], B[5][l], B[7][l], B[8][l]},
                                   {B[3][l], B[6][l], B[8][l], B[9][l]}};
                int fin = 1;
                for (int r = 0; r < 4; r++)
                    for (int c = 0; c < 4; c++) fin &= isfinite(A4[r][c]);
                if (fin) {
                    double w[4], V[4][4];
                    jacobi4(A4, w, V);
                    const int k = extreme(w, 0);
                    x0[l] = V[0][k] / V[3][k];
                    x1[l] = V[1][k] / V[3][k];
                    x2[l] = V[2][k] / V[3][k];
                } else {
                    x0[l] = x1[l] = x2[l] = NAN;
                }
            }
        }
        x0o[i] = x0;
        x1o[i] = x1;
        x2o[i] = x2;
    }
}

/* ------------------------------------------------------------------------------------------ */
/* rigid alignment (Kabsch without scaling or reflection) */

static void cofactors9(const double y[9], double c[9])
{
    const double a = y[0], b = y[1], cc = y[2], d = y[3], e = y[4], f = y[5], g = y[6], h = y[7],
                 i = y[8];
    c[0] = e * i - f * h;
    c[1] = f * g - d * i;
    c[2] = d * h - e * g;
    c[3] = cc * h - b * i;
    c[4] = a * i - cc * g;
    c[5] = b * g - a * h;
    c[6] = b * f - cc * e;
    c[7] = cc * d - a * f;
    c[8] = a * e - b * d;
}

/* the rotation R (row-major 9) that best maps the centred source onto the centred target, from
   H = sum source_c target_c^T (row-major): the polar factor of H^T by Newton's iteration with
   determinant scaling (Higham); when det H <= 0 or it does not settle, Horn's quaternion (the
   best proper rotation). NaN when H is not finite. */
static void kabsch_rotation(const double H[9], double R[9])
{
    double y[9], cof[9];
    for (int i = 0; i < 3; i++)
        for (int j = 0; j < 3; j++) y[3 * i + j] = H[3 * j + i];
    int finite = 1;
    for (int k = 0; k < 9; k++) finite &= isfinite(H[k]);
    if (!finite) {
        for (int k = 0; k < 9; k++) R[k] = NAN;
        return;
    }
    cofactors9(y, cof);
    const double det0 = y[0] * cof[0] + y[1] * cof[1] + y[2] * cof[2];
    int done = 0;
    if (det0 > 0) {
        for (int k = 0; k <= POLAR_MAX_ITER; k++) {
            cofactors9(y, cof);
            const double det = y[0] * cof[0] + y[1] * cof[1] + y[2] * cof[2];
            if (k == POLAR_MAX_ITER || done) {
                /* one unscaled step polishes the orthogonality to rounding */
                const double inv = 0.5 / det;
                for (int m = 0; m < 9; m++) y[m] = 0.5 * y[m] + cof[m] * inv;
                break;
            }
            const double zeta = pow(fabs(det), -1.0 / 3.0);
            const double half_z = 0.5 * zeta, inv = 0.5 / (det * zeta);
            double change = 0.0;
            for (int m = 0; m < 9; m++) {
                const double nm = half_z * y[m] + cof[m] * inv;
                change = fmax(change, fabs(nm - y[m]));
                y[m] = nm;
            }
            done = !(change >= POLAR_TOL);
        }
    }
    int ok = done;
    for (int k = 0; k < 9; k++) ok &= isfinite(y[k]);
    if (ok) {
        memcpy(R, y, sizeof y);
        return;
    }
    /* Horn: the unit quaternion of the largest eigenvalue of the symmetric 4x4 N(H) */
    const double Sxx = H[0], Sxy = H[1], Sxz = H[2], Syx = H[3], Syy = H[4], Syz = H[5],
                 Szx = H[6], Szy = H[7], Szz = H[8];
    double N4[4][4] = {
        {Sxx + Syy + Szz, Syz - Szy, Szx - Sxz, Sxy - Syx},
        {Syz - Szy, Sxx - Syy - Szz, Sxy + Syx, Szx + Sxz},
        {Szx - Sxz, Sxy + Syx, -Sxx + Syy - Szz, Syz + Szy},
        {Sxy - Syx, Szx + Sxz, Syz + Szy, -Sxx - Syy + Szz},
    };
    double w[4], V[4][4];
    jacobi4(N4, w, V);
    const int k = extreme(w, 1);
    const double q0 = V[0][k], qx = V[1][k], qy = V[2][k], qz = V[3][k];
    const double s = 2.0 / (q0 * q0 + qx * qx + qy * qy + qz * qz);
    R[0] = 1.0 - s * (qy * qy + qz * qz);
    R[1] = s * (qx * qy - q0 * qz);
    R[2] = s * (qx * qz + q0 * qy);
    R[3] = s * (qx * qy + q0 * qz);
    R[4] = 1.0 - s * (qx * qx + qz * qz);
    R[5] = s * (qy * qz - q0 * qx);
    R[6] = s * (qx * qz - q0 * qy);
    R[7] = s * (qy * qz + q0 * qx);
    R[8] = 1.0 - s * (qx * qx + qy * qy);
}

/* ------------------------------------------------------------------------------------------ */
/* scoring */

typedef struct {
    Py_ssize_t M_all, M, k0, nk;
    const double *obs[2]; /* (M_all, 2) shared or (T, M_all, 2) per trial, per view */
    int per_trial[2];
    const double *f[2], *cx[2], *cy[2], *R[2], *t[2]; /* (T,), (T, 9), (T, 3) per view */
    const double *X_true;                             /* (M, 3) */
    const double *Qc;                                 /* (nk, 3) centred registration target */
    const double *q0;                                 /* (3,) its centroid */
    double *rmse, *reproj[2];                         /* (T,) */
    int64_t *why;                                     /* (T,) 0 scored, 1 non-finite, 2 behind */
} score_args;

/* R x + t */
INLINE void rigid(const vd R[9], const vd t[3], vd x0, vd x1, vd x2, vd out[3])
{
    for (int i = 0; i < 3; i++) {
        vd y = x0 * R[3 * i];
        y += x1 * R[3 * i + 1];
        y += x2 * R[3 * i + 2];
        out[i] = y + t[i];
    }
}

/* one group's observations of one view as vectors, [point] */
INLINE void gather_obs(const double *obs, int per_trial, Py_ssize_t M, Py_ssize_t first, int n,
                       vd *ox, vd *oy)
{
    if (!per_trial) {
        for (Py_ssize_t i = 0; i < M; i++) {
            ox[i] = vset(obs[2 * i]);
            oy[i] = vset(obs[2 * i + 1]);
        }
        return;
    }
    LOOP {
        const double *o = obs + (first + (l < n ? l : 0)) * M * 2;
        for (Py_ssize_t i = 0; i < M; i++) {
            ox[i][l] = o[2 * i];
            oy[i][l] = o[2 * i + 1];
        }
    }
}

CLONES static void score_group(const score_args *A, Py_ssize_t first, int n, vd *work)
{
    const Py_ssize_t Ma = A->M_all, M = A->M;
    vd *ox = work, *oy = work + 2 * Ma; /* [view * Ma + point] */
    vd *x0 = work + 4 * Ma, *x1 = work + 5 * Ma, *x2 = work + 6 * Ma;
    vd P[2][12], Rv[2][9], tv[2][3], fv[2], cxv[2], cyv[2];
    for (int v = 0; v < 2; v++) {
        LOOP {
            const Py_ssize_t k = first + (l < n ? l : 0);
            fv[v][l] = A->f[v][k];
            cxv[v][l] = A->cx[v][k];
            cyv[v][l] = A->cy[v][k];
            for (int j = 0; j < 9; j++) Rv[v][j][l] = A->R[v][9 * k + j];
            for (int j = 0; j < 3; j++) tv[v][j][l] = A->t[v][3 * k + j];
        }
        /* K [R | t] with K = [[f, 0, cx], [0, f, cy], [0, 0, 1]] */
        for (int j = 0; j < 4; j++) {
            const vd r0 = j < 3 ? Rv[v][j] : tv[v][0], r1 = j < 3 ? Rv[v][3 + j] : tv[v][1];
            const vd r2 = j < 3 ? Rv[v][6 + j] : tv[v][2];
            P[v][j] = fv[v] * r0 + cxv[v] * r2;
            P[v][4 + j] = fv[v] * r1 + cyv[v] * r2;
            P[v][8 + j] = r2;
        }
        gather_obs(A->obs[v], A->per_trial[v], Ma, first, n, ox + v * Ma, oy + v * Ma);
    }
    triangulate_group(Ma, (const vd(*)[12])P, ox, oy, x0, x1, x2);

    vm finite = (vm){0} - 1, in_front = (vm){0} - 1;
    vd reproj[2] = {vset(0.0), vset(0.0)};
    for (int v = 0; v < 2; v++) {
        for (Py_ssize_t i = 0; i < Ma; i++) {
            vd p[3];
            rigid(Rv[v], tv[v], x0[i], x1[i], x2[i], p);
            in_front &= p[2] > 0;
            if (i < M) { /* reprojection of the evaluation points only */
                const vd inv = fv[v] / p[2];
                const vd du = p[0] * inv + cxv[v] - ox[v * Ma + i];
                const vd dv = p[1] * inv + cyv[v] - oy[v * Ma + i];
                reproj[v] += vsqrt(du * du + dv * dv);
            }
        }
    }
    for (Py_ssize_t i = 0; i < Ma; i++) finite &= vfinite(x0[i]) & vfinite(x1[i]) & vfinite(x2[i]);

    /* the rigid fit from the registration points [k0, k0 + nk) onto their true positions */
    vd p0[3] = {vset(0.0), vset(0.0), vset(0.0)}, H[9];
    for (int c = 0; c < 9; c++) H[c] = vset(0.0);
    for (Py_ssize_t i = A->k0; i < A->k0 + A->nk; i++) {
        p0[0] += x0[i];
        p0[1] += x1[i];
        p0[2] += x2[i];
    }
    for (int c = 0; c < 3; c++) p0[c] /= (double)A->nk;
    for (Py_ssize_t i = A->k0; i < A->k0 + A->nk; i++) {
        const double *q = A->Qc + 3 * (i - A->k0);
        const vd c0 = x0[i] - p0[0], c1 = x1[i] - p0[1], c2 = x2[i] - p0[2];
        for (int j = 0; j < 3; j++) {
            H[j] += c0 * q[j];
            H[3 + j] += c1 * q[j];
            H[6 + j] += c2 * q[j];
        }
    }
    vd Ra[9], ta[3];
    LOOP {
        double h[9], r[9];
        for (int c = 0; c < 9; c++) h[c] = H[c][l];
        kabsch_rotation(h, r);
        for (int c = 0; c < 9; c++) Ra[c][l] = r[c];
    }
    for (int i = 0; i < 3; i++) {
        vd y = Ra[3 * i] * p0[0];
        y += Ra[3 * i + 1] * p0[1];
        y += Ra[3 * i + 2] * p0[2];
        ta[i] = A->q0[i] - y;
    }
    vd d2 = vset(0.0);
    for (Py_ssize_t i = 0; i < M; i++) {
        const double *X = A->X_true + 3 * i;
        vd p[3];
        rigid(Ra, ta, x0[i], x1[i], x2[i], p);
        const vd e0 = p[0] - X[0], e1 = p[1] - X[1], e2 = p[2] - X[2];
        d2 += e0 * e0 + e1 * e1 + e2 * e2;
    }
    const vd rmse = vsqrt(d2 / (double)M);
    for (int l = 0; l < n; l++) {
        const Py_ssize_t k = first + l;
        const int64_t why = !finite[l] ? 1 : (!in_front[l] ? 2 : 0);
        A->why[k] = why;
        A->rmse[k] = why ? NAN : rmse[l];
        for (int v = 0; v < 2; v++) A->reproj[v][k] = why ? NAN : reproj[v][l] / (double)M;
    }
}

/* ------------------------------------------------------------------------------------------ */
/* Python interface */

/* `o` as a C-contiguous buffer of exactly `count` items of `size` bytes (a ValueError naming
   it otherwise); the caller releases it */
static int get(PyObject *o, Py_buffer *b, int writable, Py_ssize_t count, Py_ssize_t size,
               const char *name)
{
    if (PyObject_GetBuffer(o, b, (writable ? PyBUF_WRITABLE : 0) | PyBUF_C_CONTIGUOUS) < 0) {
        b->obj = NULL;
        return 0;
    }
    if (b->len != count * size) {
        PyErr_Format(PyExc_ValueError, "%s: expected %zd bytes, got %zd", name, count * size,
                     b->len);
        PyBuffer_Release(b);
        b->obj = NULL;
        return 0;
    }
    return 1;
}

static void release(Py_buffer *b, int n)
{
    for (int i = 0; i < n; i++)
        if (b[i].obj != NULL) PyBuffer_Release(&b[i]);
}

#define D sizeof(double)
#define I sizeof(int64_t)

static PyObject *py_pnp(PyObject *self, PyObject *args)
{
    (void)self;
    Py_ssize_t T, N;
    int per_trial, start_per_trial, use_G;
    pnp_args A;
    PyObject *o[16];
    if (!PyArg_ParseTuple(args, "nnpppid" "OOOOOOOOO" "OOOOOOO", &T, &N, &per_trial,
                          &start_per_trial, &use_G, &A.max_iter, &A.step_tol, &o[0], &o[1], &o[2],
                          &o[3], &o[4], &o[5], &o[6], &o[7], &o[8], &o[9], &o[10], &o[11], &o[12],
                          &o[13], &o[14], &o[15]))
        return NULL;
    if (T < 1 || N < 1) {
        PyErr_SetString(PyExc_ValueError, "pnp needs T >= 1 trials and N >= 1 points");
        return NULL;
    }
    Py_buffer b[16];
    memset(b, 0, sizeof b);
    const Py_ssize_t nobs = per_trial ? T * N * 2 : N * 2, ns = start_per_trial ? T : 1;
    const struct { Py_ssize_t count, size; int w; const char *name; } spec[16] = {
        {N * 3, D, 0, "X"},     {nobs, D, 0, "obs"},   {T, D, 0, "f"},        {T, D, 0, "cx"},
        {T, D, 0, "cy"},        {ns * 9, D, 0, "R0"},  {ns * 3, D, 0, "t0"},  {T, D, 0, "depth"},
        {use_G ? 2 * N * 6 : 0, D, 0, "G"},            {T * 9, D, 1, "R"},    {T * 3, D, 1, "t"},
        {T, D, 1, "rms"},       {T, D, 1, "max"},      {T, I, 1, "its"},      {T, 1, 1, "conv"},
        {T, I, 1, "behind"},
    };
    for (int i = 0; i < 16; i++) {
        if (!get(o[i], &b[i], spec[i].w, spec[i].count, spec[i].size, spec[i].name)) {
            release(b, 16);
            return NULL;
        }
    }
    A.N = N;
    A.obs_per_trial = per_trial;
    A.start_per_trial = start_per_trial;
    A.X = b[0].buf;
    A.obs = b[1].buf;
    A.f = b[2].buf;
    A.cx = b[3].buf;
    A.cy = b[4].buf;
    A.R0 = b[5].buf;
    A.t0 = b[6].buf;
    A.depth = b[7].buf;
    A.G = use_G ? b[8].buf : NULL;
    A.R = b[9].buf;
    A.t = b[10].buf;
    A.rms = b[11].buf;
    A.mx = b[12].buf;
    A.its = b[13].buf;
    A.conv = b[14].buf;
    A.behind = b[15].buf;
    vd *work = vec_alloc(12 * (size_t)N);
    if (work == NULL) {
        release(b, 16);
        return PyErr_NoMemory();
    }
    Py_BEGIN_ALLOW_THREADS
    for (Py_ssize_t first = 0; first < T; first += LANES)
        pnp_group(&A, first, (int)(T - first < LANES ? T - first : LANES), work);
    Py_END_ALLOW_THREADS
    free(work);
    release(b, 16);
    Py_RETURN_NONE;
}

static PyObject *py_score(PyObject *self, PyObject *args)
{
    (void)self;
    Py_ssize_t T;
    score_args A;
    int per[2];
    PyObject *o[19];
    if (!PyArg_ParseTuple(args, "nnnnnpp" "OOOOOOOOOO" "OOOOOOOOO", &T, &A.M_all, &A.M, &A.k0,
                          &A.nk, &per[0], &per[1], &o[0], &o[1], &o[2], &o[3], &o[4], &o[5], &o[6],
                          &o[7], &o[8], &o[9], &o[10], &o[11], &o[12], &o[13], &o[14], &o[15],
                          &o[16], &o[17], &o[18]))
        return NULL;
    if (T < 1 || A.M < 1 || A.nk < 1 || A.M > A.M_all || A.k0 < 0 || A.k0 + A.nk > A.M_all) {
        PyErr_SetString(PyExc_ValueError, "score: inconsistent trial or point counts");
        return NULL;
    }
    Py_buffer b[19];
    memset(b, 0, sizeof b);
    const Py_ssize_t Ma = A.M_all;
    const struct { Py_ssize_t count, size; int w; const char *name; } spec[19] = {
        {per[0] ? T * Ma * 2 : Ma * 2, D, 0, "obs_ap"}, {per[1] ? T * Ma * 2 : Ma * 2, D, 0, "obs_lat"},
        {T, D, 0, "f_ap"},  {T, D, 0, "cx_ap"},  {T, D, 0, "cy_ap"},  {T * 9, D, 0, "R_ap"},
        {T * 3, D, 0, "t_ap"},  {T, D, 0, "f_lat"},  {T, D, 0, "cx_lat"},  {T, D, 0, "cy_lat"},
        {T * 9, D, 0, "R_lat"},  {T * 3, D, 0, "t_lat"},  {A.M * 3, D, 0, "X_true"},
        {A.nk * 3, D, 0, "Qc"},  {3, D, 0, "q0"},  {T, D, 1, "rmse"},  {T, D, 1, "reproj_ap"},
        {T, D, 1, "reproj_lat"},  {T, I, 1, "why"},
    };
    for (int i = 0; i < 19; i++) {
        if (!get(o[i], &b[i], spec[i].w, spec[i].count, spec[i].size, spec[i].name)) {
            release(b, 19);
            return NULL;
        }
    }
    for (int v = 0; v < 2; v++) {
        A.obs[v] = b[v].buf;
        A.per_trial[v] = per[v];
        A.f[v] = b[2 + 5 * v].buf;
        A.cx[v] = b[3 + 5 * v].buf;
        A.cy[v] = b[4 + 5 * v].buf;
        A.R[v] = b[5 + 5 * v].buf;
        A.t[v] = b[6 + 5 * v].buf;
    }
    A.X_true = b[12].buf;
    A.Qc = b[13].buf;
    A.q0 = b[14].buf;
    A.rmse = b[15].buf;
    A.reproj[0] = b[16].buf;
    A.reproj[1] = b[17].buf;
    A.why = b[18].buf;
    vd *work = vec_alloc(7 * (size_t)Ma);
    if (work == NULL) {
        release(b, 19);
        return PyErr_NoMemory();
    }
    Py_BEGIN_ALLOW_THREADS
    for (Py_ssize_t first = 0; first < T; first += LANES)
        score_group(&A, first, (int)(T - first < LANES ? T - first : LANES), work);
    Py_END_ALLOW_THREADS
    free(work);
    release(b, 19);
    Py_RETURN_NONE;
}

/* triangulation alone (for the tests): P (T, 12) per view, observations shared or per trial */
static PyObject *py_triangulate(PyObject *self, PyObject *args)
{
    (void)self;
    Py_ssize_t T, M;
    int per[2];
    PyObject *o[5];
    if (!PyArg_ParseTuple(args, "nnppOOOOO", &T, &M, &per[0], &per[1], &o[0], &o[1], &o[2], &o[3],
                          &o[4]))
        return NULL;
    if (T < 1 || M < 1) {
        PyErr_SetString(PyExc_ValueError, "triangulate needs T >= 1 and M >= 1");
        return NULL;
    }
    Py_buffer b[5];
    memset(b, 0, sizeof b);
    const struct { Py_ssize_t count; int w; const char *name; } spec[5] = {
        {T * 12, 0, "P_ap"}, {T * 12, 0, "P_lat"}, {per[0] ? T * M * 2 : M * 2, 0, "obs_ap"},
        {per[1] ? T * M * 2 : M * 2, 0, "obs_lat"}, {T * M * 3, 1, "out"},
    };
    for (int i = 0; i < 5; i++) {
        if (!get(o[i], &b[i], spec[i].w, spec[i].count, D, spec[i].name)) {
            release(b, 5);
            return NULL;
        }
    }
    const double *Pv[2] = {b[0].buf, b[1].buf}, *obs[2] = {b[2].buf, b[3].buf};
    double *out = b[4].buf;
    vd *work = vec_alloc(7 * (size_t)M);
    if (work == NULL) {
        release(b, 5);
        return PyErr_NoMemory();
    }
    Py_BEGIN_ALLOW_THREADS
    for (Py_ssize_t first = 0; first < T; first += LANES) {
        const int n = (int)(T - first < LANES ? T - first : LANES);
        vd P[2][12];
        for (int v = 0; v < 2; v++) {
            LOOP {
                const Py_ssize_t k = first + (l < n ? l : 0);
                for (int j = 0; j < 12; j++) P[v][j][l] = Pv[v][12 * k + j];
            }
            gather_obs(obs[v], per[v], M, first, n, work + v * M, work + 2 * M + v * M);
        }
        triangulate_group(M, (const vd(*)[12])P, work, work + 2 * M, work + 4 * M, work + 5 * M,
                          work + 6 * M);
        for (int l = 0; l < n; l++)
            for (Py_ssize_t i = 0; i < M; i++)
                for (int c = 0; c < 3; c++) out[((first + l) * M + i) * 3 + c] = work[(4 + c) * M + i][l];
    }
    Py_END_ALLOW_THREADS
    free(work);
    release(b, 5);
    Py_RETURN_NONE;
}

/* the alignment rotation alone (for the tests): H (T, 9) row-major -> R (T, 9) */
static PyObject *py_kabsch_rotation(PyObject *self, PyObject *args)
{
    (void)self;
    Py_ssize_t T;
    PyObject *o[2];
    if (!PyArg_ParseTuple(args, "nOO", &T, &o[0], &o[1])) return NULL;
    Py_buffer b[2];
    memset(b, 0, sizeof b);
    if (!get(o[0], &b[0], 0, T * 9, D, "H") || !get(o[1], &b[1], 1, T * 9, D, "R")) {
        release(b, 2);
        return NULL;
    }
    const double *H = b[0].buf;
    double *R = b[1].buf;
    for (Py_ssize_t k = 0; k < T; k++) kabsch_rotation(H + 9 * k, R + 9 * k);
    release(b, 2);
    Py_RETURN_NONE;
}

static PyMethodDef methods[] = {
    {"pnp", py_pnp, METH_VARARGS, "Levenberg-Marquardt PnP of one view for T trials."},
    {"score", py_score, METH_VARARGS, "Triangulate, reproject, align and score T trials."},
    {"triangulate", py_triangulate, METH_VARARGS, "Two-view DLT triangulation for T trials."},
    {"kabsch_rotation", py_kabsch_rotation, METH_VARARGS, "Rigid-alignment rotations from H."},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {
    PyModuleDef_HEAD_INIT,
    .m_name = "_kernel",
    .m_doc = "The compiled inner loops of the batched Monte Carlo engine.",
    .m_size = -1,
    .m_methods = methods,
};

PyMODINIT_FUNC PyInit__kernel(void)
{
    PyObject *m = PyModule_Create(&module);
    if (m != NULL && PyModule_AddIntConstant(m, "LANES", LANES) < 0) {
        Py_DECREF(m);
        return NULL;
    }
    return m;
}
