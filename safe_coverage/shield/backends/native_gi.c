/* Batched dual active set (Goldfarb-Idnani) for projections, one problem at a time.
 *
 * The same method and the same steps as ``dual_active_set`` / ``das_step`` in
 * ``torch_backend.py`` (read that docstring first): argmin_y |y - y0|^2 s.t. a_r . y <= b_r
 * on unit-norm rows, started at y0; each step takes the most violated row p and raises
 * its multiplier along z = a_p - S' r with (S S' + I_free) r = S a_p (M is that inverse,
 * kept by rank-one updates), adding p or dropping the active row whose multiplier hits
 * zero first. Here every problem runs to its own end (no lock-step over the batch), which
 * is why this kernel exists: the torch step runs every problem for the slowest one's steps.
 *
 * Two row layouts:
 *   dense    rows a [L, m, n];
 *   compact  a_r = g_r (x) (e_ia[r] + sb[r] e_ib[r]) over n = 2 N inputs, g [L, m, 2], with
 *            ia, ib [m] (agent indices) and sb [m] (0: an agent row, -1: a pair row) shared
 *            by the batch: the joint CBF shield's rows (two or four non-zeros out of 2 N).
 *
 * Status codes follow QPStatus: 0 solved, 1 infeasible, 2 step cap, 3 error (NaN data).
 * Built and loaded by ``native.py`` (ctypes); C99, no dependencies.
 */
#include <math.h>
#include <stdint.h>
#include <string.h>

#define GI_NMAX 32
#define GI_SOLVED 0
#define GI_INFEASIBLE 1
#define GI_MAX_ITER 2
#define GI_ERROR 3

typedef struct {
    int n, m, compact;
    const double *A;   /* dense: [m, n] of this problem */
    const double *g;   /* compact: [m, 2] of this problem */
    const int64_t *ia, *ib;
    const double *sb;
} rows_t;

static inline double row_value(const rows_t *R, int r, const double *y) {
    if (R->compact) {
        const double *gr = R->g + 2 * r;
        const int64_t i = R->ia[r], k = R->ib[r];
        const double s = R->sb[r];
        return gr[0] * (y[2 * i] + s * y[2 * k]) + gr[1] * (y[2 * i + 1] + s * y[2 * k + 1]);
    }
    const double *ar = R->A + (int64_t)r * R->n;
    double v = 0.0;
    for (int j = 0; j < R->n; ++j) v += ar[j] * y[j];
    return v;
}

static inline void row_dense(const rows_t *R, int r, double *a) {
    if (R->compact) {
        memset(a, 0, sizeof(double) * R->n);
        const double *gr = R->g + 2 * r;
        const int64_t i = R->ia[r], k = R->ib[r];
        const double s = R->sb[r];
        a[2 * i] += gr[0];
        a[2 * i + 1] += gr[1];
        a[2 * k] += s * gr[0];
        a[2 * k + 1] += s * gr[1];
        return;
    }
    memcpy(a, R->A + (int64_t)r * R->n, sizeof(double) * R->n);
}

/* One problem. active [m]: on entry the rows never to pick (1), scratch after.
 * mu [m] (may be NULL): multipliers. Returns the status; *steps_out the steps taken. */
static int gi_one(const rows_t *R, const double *b, const double *y0, double tol, double lin_tol,
                  int cap, char *active, double *y, double *mu, int64_t *steps_out) {
    const int n = R->n, m = R->m;
    double S[GI_NMAX][GI_NMAX], M[GI_NMAX][GI_NMAX];
    double u[GI_NMAX], a[GI_NMAX], Sa[GI_NMAX], rs[GI_NMAX], z[GI_NMAX], w[GI_NMAX];
    int used[GI_NMAX], slot_row[GI_NMAX];
    int p = -1, status = GI_MAX_ITER, it = 0;
    double up = 0.0;
    for (int l = 0; l < n; ++l) {
        for (int j = 0; j < n; ++j) {
            S[l][j] = 0.0;
            M[l][j] = (l == j) ? 1.0 : 0.0;
        }
        u[l] = 0.0;
        used[l] = 0;
        slot_row[l] = 0;
        y[l] = y0[l];
    }
    for (; it < cap; ++it) {
        if (p < 0) { /* the most violated row */
            double vmax = -INFINITY;
            int arg = -1;
            for (int r = 0; r < m; ++r) {
                if (active[r]) continue;
                const double v = row_value(R, r, y) - b[r];
                if (v > vmax) {
                    vmax = v;
                    arg = r;
                }
            }
            if (arg < 0 || vmax <= tol) {
                status = GI_SOLVED;
                break;
            }
            p = arg;
            up = 0.0;
        }
        row_dense(R, p, a);
        for (int l = 0; l < n; ++l) {
            double v = 0.0;
            if (used[l])
                for (int j = 0; j < n; ++j) v += S[l][j] * a[j];
            Sa[l] = v;
        }
        for (int k = 0; k < n; ++k) {
            double v = 0.0;
            if (used[k])
                for (int l = 0; l < n; ++l) v += M[k][l] * Sa[l];
            rs[k] = v;
        }
        double zz = 0.0, viol = -b[p];
        for (int j = 0; j < n; ++j) {
            double v = a[j];
            for (int l = 0; l < n; ++l) v -= rs[l] * S[l][j];
            z[j] = v;
            zz += v * a[j];
            viol += a[j] * y[j];
        }
        const int indep = zz > lin_tol;
        const double t1 = indep ? (viol > 0.0 ? viol : 0.0) / zz : INFINITY;
        double t2 = INFINITY;
        int kdrop = 0, free_slot = -1;
        for (int l = 0; l < n; ++l) {
            if (used[l] && rs[l] > lin_tol) {
                const double ratio = u[l] / rs[l];
                if (ratio < t2) {
                    t2 = ratio;
                    kdrop = l;
                }
            }
            if (!used[l] && free_slot < 0) free_slot = l;
        }
        const int add = indep && t1 <= t2 && free_slot >= 0;
        const double t = add ? t1 : t2;
        if (!add && isinf(t2)) { /* a_p: a non-positive combination of the active rows */
            status = GI_INFEASIBLE;
            break;
        }
        if (isnan(t)) {
            status = GI_ERROR;
            break;
        }
        for (int j = 0; j < n; ++j) y[j] -= t * z[j];
        for (int l = 0; l < n; ++l)
            if (used[l]) u[l] -= t * rs[l];
        up += t;
        if (add) { /* bordering: M += w w' / |z|^2 - e_f e_f', w = r - e_f */
            const int f = free_slot;
            const double c = 1.0 / zz;
            for (int l = 0; l < n; ++l) w[l] = rs[l] - (l == f ? 1.0 : 0.0);
            for (int i = 0; i < n; ++i)
                for (int j = 0; j < n; ++j) M[i][j] += c * w[i] * w[j];
            M[f][f] -= 1.0;
            for (int j = 0; j < n; ++j) S[f][j] = a[j];
            u[f] = up;
            used[f] = 1;
            slot_row[f] = p;
            active[p] = 1;
            p = -1;
            up = 0.0;
        } else { /* drop slot k: Schur complement, M += -col col' / M_kk + e_k e_k' */
            const int k = kdrop;
            const double c = -1.0 / M[k][k];
            for (int l = 0; l < n; ++l) w[l] = M[l][k];
            for (int i = 0; i < n; ++i)
                for (int j = 0; j < n; ++j) M[i][j] += c * w[i] * w[j];
            M[k][k] += 1.0;
            for (int j = 0; j < n; ++j) S[k][j] = 0.0;
            u[k] = 0.0;
            used[k] = 0;
            active[slot_row[k]] = 0;
        }
    }
    if (mu) {
        for (int r = 0; r < m; ++r) mu[r] = 0.0;
        for (int l = 0; l < n; ++l)
            if (used[l]) mu[slot_row[l]] += u[l];
        if (p >= 0 && status == GI_MAX_ITER) mu[p] += up; /* a row on its way in */
    }
    *steps_out = it;
    return status;
}

/* Problems [lo, hi) of a batch. Returns 0, or -1 if n > GI_NMAX. */
int gi_batch(int64_t lo, int64_t hi, int n, int m, int compact, const double *A, const double *g,
             const int64_t *ia, const int64_t *ib, const double *sb, const double *b,
             const double *y0, const double *tol, const char *blocked, double lin_tol, int cap,
             char *scratch, double *y, double *mu, int64_t *status, int64_t *steps) {
    if (n > GI_NMAX || n < 1) return -1;
    rows_t R = {n, m, compact, 0, 0, ia, ib, sb};
    for (int64_t q = lo; q < hi; ++q) {
        if (compact)
            R.g = g + q * (int64_t)m * 2;
        else
            R.A = A + q * (int64_t)m * n;
        char *act = scratch + q * (int64_t)m;
        if (blocked)
            memcpy(act, blocked + q * (int64_t)m, (size_t)m);
        else
            memset(act, 0, (size_t)m);
        status[q] = gi_one(&R, b + q * (int64_t)m, y0 + q * (int64_t)n, tol[q], lin_tol, cap, act,
                           y + q * (int64_t)n, mu ? mu + q * (int64_t)m : 0, steps + q);
    }
    return 0;
}
