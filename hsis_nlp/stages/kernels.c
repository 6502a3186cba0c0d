/* The compiled kernels of the closest flat, the K-sparse and the rigid stages
 * (hsis_nlp.stages.kernels builds and loads this file; hsis_nlp.bilinear,
 * hsis_nlp.stages.support_qp and rigid_handles document the methods).
 *
 * Array layouts (all C order, float64 unless int64 is said):
 *   QT (H, H, N)  Q_i batch-last: Q_i[a, b] = QT[(a H + b) N + i]
 *   qT (H, N)     q_i[h] = qT[h N + i]
 *   S  (N, M, k) int64, U (N, M, k), E (N, M)
 *   S4 (4, H, 4, H), A3 (4, H, R3), G3 (R3, 4, H), R3 = 3P
 *   Ap (n(n+1)/2, N) column-packed lower triangles, one matrix per column
 * Each vertex copies its Q_i and q_i into work arrays first (the QPs read them many
 * times); the vertex loops run on OpenMP threads when the library was built with it.
 */
#include <math.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>
#ifdef _OPENMP
#include <omp.h>
#endif

typedef int64_t i64;

#define RIDGE 1e-13 /* relative ridge on the free block */
#define TOL 1e-12   /* relative tolerance on the KKT multipliers */
#define JACOBI_SWEEPS 30
#define CHUNK 16 /* vertices per OpenMP work item */

/* the number of OpenMP threads the kernels use (1 without OpenMP) */
int hsis_threads(void) {
#ifdef _OPENMP
    return omp_get_max_threads();
#else
    return 1;
#endif
}

/* the OpenMP threads of the kernels called from the calling thread from now on (no effect
 * without OpenMP): flat_data's worker threads each run one part of the vertices on one */
void hsis_set_threads(int n) {
#ifdef _OPENMP
    omp_set_num_threads(n < 1 ? 1 : n);
#else
    (void)n;
#endif
}

/* ---------------------------------------------------------------------------------------
 * one vertex
 * ------------------------------------------------------------------------------------- */

typedef struct {
    int H, K;           /* handles; largest support (+ 1) the work arrays hold */
    double *Q, *q;      /* (H, H), (H,): this vertex */
    double *score, *Qw; /* (H,) */
    char *member;       /* (H,) */
    i64 *order;         /* (H,) */
    i64 *Sk, *S1, *S2;  /* (K + 1,) */
    double *uk, *ub, *u1, *u2, *srt; /* (K + 1,) */
    double *A, *B;      /* (K + 1)^2, 2 (K + 1) */
    char *free;         /* (K + 1,) */
} Work;

static Work *work_new(int H, int K) {
    Work *w = calloc(1, sizeof(Work));
    size_t k1 = (size_t)K + 1;
    if (!w) return NULL;
    w->H = H;
    w->K = K;
    w->Q = malloc(sizeof(double) * ((size_t)H * H + 3 * (size_t)H + 5 * k1 + k1 * k1 + 2 * k1));
    w->member = malloc((size_t)H + k1);
    w->order = malloc(sizeof(i64) * ((size_t)H + 3 * k1));
    if (!w->Q || !w->member || !w->order) {
        free(w->Q);
        free(w->member);
        free(w->order);
        free(w);
        return NULL;
    }
    w->q = w->Q + (size_t)H * H;
    w->score = w->q + H;
    w->Qw = w->score + H;
    w->uk = w->Qw + H;
    w->ub = w->uk + k1;
    w->u1 = w->ub + k1;
    w->u2 = w->u1 + k1;
    w->srt = w->u2 + k1;
    w->A = w->srt + k1;
    w->B = w->A + k1 * k1;
    w->free = w->member + H;
    w->Sk = w->order + H;
    w->S1 = w->Sk + k1;
    w->S2 = w->S1 + k1;
    return w;
}

static void work_free(Work *w) {
    if (!w) return;
    free(w->Q);
    free(w->member);
    free(w->order);
    free(w);
}

/* Q_i and q_i of vertex i into the work arrays */
static void load_vertex(Work *w, const double *QT, const double *qT, i64 N, i64 i) {
    int H = w->H;
    for (int a = 0; a < H * H; a++) w->Q[a] = QT[(i64)a * N + i];
    for (int h = 0; h < H; h++) w->q[h] = qT[(i64)h * N + i];
}

/* u[:k] onto the probability simplex, in place (skipped when already on it) */
static void project(double *u, int k, double *srt) {
    double s = 0.0;
    int ok = 1;
    for (int j = 0; j < k; j++) {
        if (u[j] < 0.0) ok = 0;
        s += u[j];
    }
    if (ok && fabs(s - 1.0) <= 1e-12) return;
    memcpy(srt, u, sizeof(double) * k);
    for (int a = 1; a < k; a++) { /* insertion sort, descending (k is small) */
        double v = srt[a];
        int b = a - 1;
        while (b >= 0 && srt[b] < v) {
            srt[b + 1] = srt[b];
            b--;
        }
        srt[b + 1] = v;
    }
    double css = 0.0, theta = 0.0;
    for (int j = 0; j < k; j++) {
        css += srt[j];
        double t = (css - 1.0) / (j + 1);
        if (srt[j] - t > 0.0) theta = t;
    }
    for (int j = 0; j < k; j++) u[j] = fmax(u[j] - theta, 0.0);
}

/* the active-set QP of the vertex in w on S[:k] from u[:k] (overwritten); its error */
static double qp(Work *w, double c, const i64 *S, int k, double *u) {
    const int H = w->H;
    const double *Q = w->Q, *q = w->q;
    double *A = w->A, *B0 = w->B, *B1 = w->B + k;
    char *fr = w->free;
#define QS(r, s) Q[S[r] * H + S[s]]
    double scale = 0.0;
    for (int r = 0; r < k; r++) scale += QS(r, r);
    scale = fmax(scale / k, 1e-300);
    if (k == 1) {
        u[0] = 1.0;
    } else {
        project(u, k, w->srt);
        for (int r = 0; r < k; r++) fr[r] = u[r] > 0.0;
        for (int it = 0; it < 4 * k + 10; it++) {
            for (int r = 0; r < k; r++) {
                for (int s = 0; s <= r; s++) A[r * k + s] = (fr[r] && fr[s]) ? QS(r, s) : 0.0;
                A[r * k + r] += fr[r] ? RIDGE * scale : 1.0;
                B0[r] = fr[r] ? q[S[r]] : 0.0;
                B1[r] = fr[r] ? 1.0 : 0.0;
            }
            for (int j = 0; j < k; j++) { /* Cholesky, lower triangle */
                double d = A[j * k + j];
                for (int m = 0; m < j; m++) d -= A[j * k + m] * A[j * k + m];
                d = sqrt(fmax(d, 1e-300));
                A[j * k + j] = d;
                for (int r = j + 1; r < k; r++) {
                    double v = A[r * k + j];
                    for (int m = 0; m < j; m++) v -= A[r * k + m] * A[j * k + m];
                    A[r * k + j] = v / d;
                }
            }
            for (int t = 0; t < 2; t++) {
                double *b = t ? B1 : B0;
                for (int j = 0; j < k; j++) { /* L y = b */
                    double v = b[j];
                    for (int m = 0; m < j; m++) v -= A[j * k + m] * b[m];
                    b[j] = v / A[j * k + j];
                }
                for (int j = k - 1; j >= 0; j--) { /* L^T x = y */
                    double v = b[j];
                    for (int m = j + 1; m < k; m++) v -= A[m * k + j] * b[m];
                    b[j] = v / A[j * k + j];
                }
            }
            double sa = 0.0, sb = 0.0;
            for (int r = 0; r < k; r++) {
                sa += B0[r];
                sb += B1[r];
            }
            double nu = (sa - 1.0) / sb;
            int jb = -1;
            double ratio = INFINITY;
            for (int r = 0; r < k; r++) {
                B0[r] = fr[r] ? B0[r] - nu * B1[r] : 0.0; /* the candidate */
                if (fr[r] && B0[r] < 0.0) {
                    double rr = u[r] / (u[r] - B0[r]);
                    if (rr < ratio) {
                        ratio = rr;
                        jb = r;
                    }
                }
            }
            if (jb >= 0) { /* infeasible: step to the boundary, fix the blocking index */
                double alpha = fmin(fmax(ratio, 0.0), 1.0), tot = 0.0;
                for (int r = 0; r < k; r++) {
                    double v = u[r] + alpha * (B0[r] - u[r]);
                    v = (r == jb) ? 0.0 : fmax(v, 0.0);
                    u[r] = v;
                    fr[r] = fr[r] && v > 0.0;
                    tot += v;
                }
                for (int r = 0; r < k; r++) u[r] /= tot;
                continue;
            }
            int nf = 0;
            double gf = 0.0;
            for (int r = 0; r < k; r++) {
                u[r] = B0[r];
                if (fr[r]) {
                    double g = -q[S[r]];
                    for (int s = 0; s < k; s++) g += QS(r, s) * B0[s];
                    gf += g;
                    nf++;
                }
            }
            gf /= nf;
            int jr = -1;
            double lam_min = -TOL * scale;
            for (int r = 0; r < k; r++) {
                if (!fr[r]) {
                    double g = -q[S[r]];
                    for (int s = 0; s < k; s++) g += QS(r, s) * u[s];
                    if (g - gf < lam_min) {
                        lam_min = g - gf;
                        jr = r;
                    }
                }
            }
            if (jr < 0) break;
            fr[jr] = 1;
        }
        for (int r = 0; r < k; r++) u[r] = fmax(u[r], 0.0);
    }
    double e = c;
    for (int r = 0; r < k; r++) {
        double qu = 0.0;
        for (int s = 0; s < k; s++) qu += QS(r, s) * u[s];
        e += u[r] * (qu - 2.0 * q[S[r]]);
    }
    return e;
#undef QS
}

/* the error a line search from u (on S[:k]) towards each handle removes, into out (H,) */
static void scores(Work *w, const i64 *S, const double *u, int k, double *out) {
    const int H = w->H;
    const double *Q = w->Q, *q = w->q;
    double *Qw = w->Qw, wQw = 0.0, gw = 0.0;
    for (int h = 0; h < H; h++) {
        double v = 0.0;
        for (int r = 0; r < k; r++) v += Q[h * H + S[r]] * u[r];
        Qw[h] = v;
    }
    for (int r = 0; r < k; r++) wQw += u[r] * Qw[S[r]];
    for (int r = 0; r < k; r++) gw += (Qw[S[r]] - q[S[r]]) * u[r];
    for (int h = 0; h < H; h++) {
        double b = Qw[h] - q[h] - gw;
        double a = fmax(Q[h * H + h] - 2.0 * Qw[h] + wQw, 1e-300);
        double t = fmin(fmax(-b / a, 0.0), 1.0);
        out[h] = fmax(-(2.0 * t * b + t * t * a), 0.0);
    }
}

/* add to S[:k] the best of its n_exact (>= 1) best-scored non-members (never `exclude`,
 * when >= 0); S[:k+1], u[:k+1] the best support and its weights on return; its error.
 * The first candidate is kept unless a later one is lower, so that a vertex whose errors
 * are all NaN (non-finite Q_i, q_i or c_i) still gets a valid handle, never -1. */
static double add_best(Work *w, double c, i64 *S, double *u, int k, int n_exact, i64 exclude) {
    const int H = w->H;
    double *score = w->score;
    char *member = w->member;
    i64 *order = w->order;
    scores(w, S, u, k, score);
    memset(member, 0, (size_t)H);
    for (int r = 0; r < k; r++) member[S[r]] = 1;
    if (exclude >= 0) member[exclude] = 1;
    int n = 0;
    for (int h = 0; h < H; h++)
        if (!member[h]) order[n++] = h;
    if (n_exact < 1) n_exact = 1; /* the wrappers refuse it; never an empty candidate list */
    if (n_exact < n) {
        /* the n_exact best scores first (insertion sort, stable: ties keep handle order) */
        for (int a = 1; a < n; a++) {
            i64 h = order[a];
            int b = a - 1;
            while (b >= 0 && score[order[b]] < score[h]) {
                order[b + 1] = order[b];
                b--;
            }
            order[b + 1] = h;
        }
        n = n_exact;
    }
    double best = INFINITY;
    i64 jb = -1;
    for (int a = 0; a < n; a++) {
        for (int r = 0; r < k; r++) {
            w->Sk[r] = S[r];
            w->uk[r] = u[r];
        }
        w->Sk[k] = order[a];
        w->uk[k] = 0.0;
        double e = qp(w, c, w->Sk, k + 1, w->uk);
        if (a == 0 || e < best) {
            best = e;
            jb = order[a];
            memcpy(w->ub, w->uk, sizeof(double) * (k + 1));
        }
    }
    S[k] = jb;
    memcpy(u, w->ub, sizeof(double) * (k + 1));
    return best;
}

/* S[:k], u[:k] without their entry `drop` into So, uo (k - 1 each); weights that sum to no
 * more than 0 are replaced by uniform ones */
static void without(const i64 *S, const double *u, int k, int drop, i64 *So, double *uo) {
    int m = 0;
    double tot = 0.0;
    for (int r = 0; r < k; r++) {
        if (r != drop) {
            So[m] = S[r];
            uo[m] = u[r];
            tot += u[r];
            m++;
        }
    }
    if (!(tot > 0.0))
        for (int r = 0; r < k - 1; r++) uo[r] = 1.0 / (k - 1);
}

/* ---------------------------------------------------------------------------------------
 * the vertex loops (0 on success, -1 when work memory could not be had)
 * ------------------------------------------------------------------------------------- */

int hsis_solve_supports(const double *QT, const double *qT, const double *c, i64 H, i64 N,
                        const i64 *S, double *U, i64 M, i64 k, double *E) {
    int failed = 0;
#pragma omp parallel reduction(| : failed)
    {
        Work *w = work_new((int)H, (int)k);
        if (!w) failed = 1;
#pragma omp for schedule(dynamic, CHUNK)
        for (i64 i = 0; i < N; i++) {
            if (!w) continue;
            load_vertex(w, QT, qT, N, i);
            for (i64 m = 0; m < M; m++)
                E[i * M + m] = qp(w, c[i], S + (i * M + m) * k, (int)k, U + (i * M + m) * k);
        }
        work_free(w);
    }
    return failed ? -1 : 0;
}

int hsis_screening_scores(const double *QT, const double *qT, i64 H, i64 N, const i64 *S,
                          const double *U, i64 k, double *out) {
    int failed = 0;
#pragma omp parallel reduction(| : failed)
    {
        Work *w = work_new((int)H, (int)k);
        if (!w) failed = 1;
#pragma omp for schedule(dynamic, CHUNK)
        for (i64 i = 0; i < N; i++) {
            if (!w) continue;
            load_vertex(w, QT, qT, N, i);
            scores(w, S + i * k, U + i * k, (int)k, out + i * H);
        }
        work_free(w);
    }
    return failed ? -1 : 0;
}

int hsis_greedy(const double *QT, const double *qT, const double *c, i64 H, i64 N, i64 K,
                i64 n_exact, i64 *S, double *U, double *E) {
    int failed = 0;
#pragma omp parallel reduction(| : failed)
    {
        Work *w = work_new((int)H, (int)K);
        if (!w) failed = 1;
#pragma omp for schedule(dynamic, CHUNK)
        for (i64 i = 0; i < N; i++) {
            if (!w) continue;
            load_vertex(w, QT, qT, N, i);
            i64 *Si = S + i * K;
            double *Ui = U + i * K;
            i64 jb = 0;
            double eb = INFINITY;
            for (int h = 0; h < H; h++) {
                double e1 = w->Q[h * H + h] - 2.0 * w->q[h] + c[i];
                if (e1 < eb) {
                    eb = e1;
                    jb = h;
                }
            }
            for (i64 r = 0; r < K; r++) Ui[r] = 0.0;
            Si[0] = jb;
            Ui[0] = 1.0;
            for (int k = 1; k < K; k++) eb = add_best(w, c[i], Si, Ui, k, (int)n_exact, -1);
            E[i] = eb;
        }
        work_free(w);
    }
    return failed ? -1 : 0;
}

/* one add-drop move per vertex, kept where it lowers the error; the vertices changed */
i64 hsis_swap(const double *QT, const double *qT, const double *c, i64 H, i64 N, i64 K,
              i64 n_exact, i64 *S, double *U, double *E) {
    i64 changed = 0;
    int failed = 0;
    if (K >= H) return 0;
#pragma omp parallel reduction(+ : changed) reduction(| : failed)
    {
        Work *w = work_new((int)H, (int)K);
        if (!w) failed = 1;
#pragma omp for schedule(dynamic, CHUNK)
        for (i64 i = 0; i < N; i++) {
            if (!w) continue;
            load_vertex(w, QT, qT, N, i);
            i64 *S1 = w->S1, *S2 = w->S2;
            double *u1 = w->u1, *u2 = w->u2;
            for (i64 r = 0; r < K; r++) {
                S1[r] = S[i * K + r];
                u1[r] = U[i * K + r];
            }
            add_best(w, c[i], S1, u1, (int)K, (int)n_exact, -1);
            int drop = 0;
            for (int r = 1; r < K + 1; r++)
                if (u1[r] < u1[drop]) drop = r;
            without(S1, u1, (int)K + 1, drop, S2, u2);
            double e2 = qp(w, c[i], S2, (int)K, u2);
            if (e2 < E[i]) {
                memcpy(S + i * K, S2, sizeof(i64) * K);
                memcpy(U + i * K, u2, sizeof(double) * K);
                E[i] = e2;
                changed++;
            }
        }
        work_free(w);
    }
    return failed ? -1 : changed;
}

/* the best one-for-one exchange per vertex, kept where it lowers the error; the vertices
 * changed */
i64 hsis_exchange(const double *QT, const double *qT, const double *c, i64 H, i64 N, i64 K,
                  i64 n_exact, i64 *S, double *U, double *E) {
    i64 changed = 0;
    int failed = 0;
    if (K >= H || K < 2) return 0;
#pragma omp parallel reduction(+ : changed) reduction(| : failed)
    {
        Work *w = work_new((int)H, (int)K);
        if (!w) failed = 1;
#pragma omp for schedule(dynamic, CHUNK)
        for (i64 i = 0; i < N; i++) {
            if (!w) continue;
            load_vertex(w, QT, qT, N, i);
            i64 *S1 = w->S1, *Sb = w->S2;
            double *u1 = w->u1, *wb = w->u2;
            double eb = E[i];
            int found = 0;
            for (i64 r = 0; r < K; r++) {
                without(S + i * K, U + i * K, (int)K, (int)r, S1, u1);
                qp(w, c[i], S1, (int)K - 1, u1);
                /* the member that left is not added back (that would be the current support) */
                double e = add_best(w, c[i], S1, u1, (int)K - 1, (int)n_exact, S[i * K + r]);
                if (e < eb) {
                    eb = e;
                    found = 1;
                    memcpy(Sb, S1, sizeof(i64) * K);
                    memcpy(wb, u1, sizeof(double) * K);
                }
            }
            if (found) {
                memcpy(S + i * K, Sb, sizeof(i64) * K);
                memcpy(U + i * K, wb, sizeof(double) * K);
                E[i] = eb;
                changed++;
            }
        }
        work_free(w);
    }
    return failed ? -1 : changed;
}

/* ---------------------------------------------------------------------------------------
 * rigid handles
 * ------------------------------------------------------------------------------------- */

/* the rotation maximising tr(R C) into R (3, 3): Horn's quaternion form, cyclic Jacobi */
static void max_trace_rotation(const double *C, double *R) {
#define CC(a, b) C[3 * (a) + (b)]
    double N[4][4], V[4][4] = {{1, 0, 0, 0}, {0, 1, 0, 0}, {0, 0, 1, 0}, {0, 0, 0, 1}};
    N[0][0] = CC(0, 0) + CC(1, 1) + CC(2, 2);
    N[1][1] = CC(0, 0) - CC(1, 1) - CC(2, 2);
    N[2][2] = -CC(0, 0) + CC(1, 1) - CC(2, 2);
    N[3][3] = -CC(0, 0) - CC(1, 1) + CC(2, 2);
    N[0][1] = N[1][0] = CC(1, 2) - CC(2, 1);
    N[0][2] = N[2][0] = CC(2, 0) - CC(0, 2);
    N[0][3] = N[3][0] = CC(0, 1) - CC(1, 0);
    N[1][2] = N[2][1] = CC(0, 1) + CC(1, 0);
    N[1][3] = N[3][1] = CC(2, 0) + CC(0, 2);
    N[2][3] = N[3][2] = CC(1, 2) + CC(2, 1);
#undef CC
    for (int sweep = 0; sweep < JACOBI_SWEEPS; sweep++) {
        double off = 0.0, diag = 0.0;
        for (int a = 0; a < 4; a++) {
            diag += N[a][a] * N[a][a];
            for (int b = a + 1; b < 4; b++) off += N[a][b] * N[a][b];
        }
        if (!(off > 1e-30 * diag)) break;
        for (int a = 0; a < 3; a++) {
            for (int b = a + 1; b < 4; b++) {
                double nab = N[a][b];
                if (nab == 0.0) continue;
                double theta = (N[b][b] - N[a][a]) / (2.0 * nab);
                double t = (theta >= 0.0 ? 1.0 : -1.0) / (fabs(theta) + sqrt(theta * theta + 1.0));
                double cs = 1.0 / sqrt(t * t + 1.0), sn = t * cs;
                for (int k = 0; k < 4; k++) {
                    double x = N[k][a], y = N[k][b];
                    N[k][a] = cs * x - sn * y;
                    N[k][b] = sn * x + cs * y;
                }
                for (int k = 0; k < 4; k++) {
                    double x = N[a][k], y = N[b][k];
                    N[a][k] = cs * x - sn * y;
                    N[b][k] = sn * x + cs * y;
                }
                for (int k = 0; k < 4; k++) {
                    double x = V[k][a], y = V[k][b];
                    V[k][a] = cs * x - sn * y;
                    V[k][b] = sn * x + cs * y;
                }
            }
        }
    }
    int j = 0;
    for (int a = 1; a < 4; a++)
        if (N[a][a] > N[j][j]) j = a;
    double nrm = sqrt(V[0][j] * V[0][j] + V[1][j] * V[1][j] + V[2][j] * V[2][j] + V[3][j] * V[3][j]);
    double qw = V[0][j] / nrm, x = V[1][j] / nrm, y = V[2][j] / nrm, z = V[3][j] / nrm;
    R[0] = 1.0 - 2.0 * (y * y + z * z);
    R[1] = 2.0 * (x * y - qw * z);
    R[2] = 2.0 * (x * z + qw * y);
    R[3] = 2.0 * (x * y + qw * z);
    R[4] = 1.0 - 2.0 * (x * x + z * z);
    R[5] = 2.0 * (y * z - qw * x);
    R[6] = 2.0 * (x * z - qw * y);
    R[7] = 2.0 * (y * z + qw * x);
    R[8] = 1.0 - 2.0 * (x * x + y * y);
}

void hsis_max_trace_rotations(const double *C, double *R, i64 M) {
    for (i64 m = 0; m < M; m++) max_trace_rotation(C + 9 * m, R + 9 * m);
}

/* the weighted Procrustes passes over the handles, in place on G3 (rigid_handles.py) */
int hsis_procrustes_sweeps(const double *S4, const double *A3, double *G3, i64 H, i64 R3,
                           const i64 *order, i64 n_order, i64 sweeps) {
    const i64 P = R3 / 3;
    double *U = malloc(sizeof(double) * 4 * (size_t)R3);
    double C[9], Rp[9], vc[3];
    if (!U) return -1;
#define S4_(c, h, d, k) S4[(((c) * H + (h)) * 4 + (d)) * H + (k)]
#define G3_(r, d, k) G3[((r) * 4 + (d)) * H + (k)]
    for (i64 sw = 0; sw < sweeps; sw++) {
        for (i64 o = 0; o < n_order; o++) {
            const i64 h = order[o];
            const double sa = S4_(3, h, 3, h); /* sum_i w_ih^2 */
            if (!(sa > 0)) continue;
            for (int c = 0; c < 4; c++) {
                for (i64 r = 0; r < R3; r++) {
                    double v = A3[(c * H + h) * R3 + r];
                    for (int d = 0; d < 4; d++)
                        for (i64 k = 0; k < H; k++)
                            if (k != h) v -= S4_(c, h, d, k) * G3_(r, d, k);
                    U[c * R3 + r] = v;
                }
            }
            for (int a = 0; a < 3; a++) vc[a] = S4_(a, h, 3, h) / sa;
            for (i64 p = 0; p < P; p++) {
                for (int a = 0; a < 3; a++)
                    for (int b = 0; b < 3; b++)
                        C[3 * a + b] = U[a * R3 + 3 * p + b] - vc[a] * U[3 * R3 + 3 * p + b];
                max_trace_rotation(C, Rp);
                for (int a = 0; a < 3; a++) {
                    double t = U[3 * R3 + 3 * p + a] / sa;
                    for (int b = 0; b < 3; b++) {
                        G3_(3 * p + a, b, h) = Rp[3 * a + b];
                        t -= Rp[3 * a + b] * vc[b];
                    }
                    G3_(3 * p + a, 3, h) = t;
                }
            }
        }
    }
#undef S4_
#undef G3_
    free(U);
    return 0;
}

/* ---------------------------------------------------------------------------------------
 * the closest flat: batched Cholesky elimination of packed augmented Gram matrices
 * ------------------------------------------------------------------------------------- */

/* bilinear._packed_schur_solve: per vertex (column of Ap), the first n - 1 pivots of
 * [[A, b], [b^T, c]] + delta e e^T (A's diagonal) eliminated in place (pivots floored at
 * delta / 2), then out (n + 1, N) = [1, x, 1] with x = -(A + delta I)^{-1} b; the Schur
 * complement is left in Ap's last entry. VB consecutive vertices at a time: their
 * matrices interleaved in a work array (entry t of vertex b at t VB + b), so that the
 * reads of Ap's rows are contiguous and the innermost loops run over the vertices. */
#define VB 8
/* y[b] -= f[b] g[b] over a block of vertices (y, f, g in different packed columns) */
static inline void block_fnmadd(double *restrict y, const double *restrict f,
                                const double *restrict g) {
    for (int b = 0; b < VB; b++) y[b] -= f[b] * g[b];
}

/* y[b] *= r[b] over a block of vertices */
static inline void block_scale(double *restrict y, const double *restrict r) {
    for (int b = 0; b < VB; b++) y[b] *= r[b];
}

/* v[b] += f[b] g[b] over a block of vertices */
static inline void block_fmadd(double *restrict v, const double *restrict f,
                               const double *restrict g) {
    for (int b = 0; b < VB; b++) v[b] += f[b] * g[b];
}

/* the elimination and back substitution of one block of VB interleaved matrices L (dl the
 * ridges, fl their halves: the pivot floors; r scratch of VB); xs (n VB) gets [x, 1] */
static void schur_block(double *L, const i64 *off, i64 n, const double *dl, const double *fl,
                        double *r, double *xs) {
    for (i64 j = 0; j < n - 1; j++) {
        double *col = L + off[j] * VB;
        for (i64 b = 0; b < VB; b++) {
            double d = col[b] + dl[b];
            d = sqrt(d < fl[b] ? fl[b] : d); /* a NaN stays NaN, as np.maximum */
            col[b] = d;
            r[b] = 1.0 / d;
        }
        for (i64 a = 1; a < n - j; a++) block_scale(col + a * VB, r);
        for (i64 m = j + 1; m < n; m++) {
            double *cm = L + off[m] * VB;
            const double *f = col + (m - j) * VB;
            for (i64 a = 0; a < n - m; a++) block_fnmadd(cm + a * VB, f, col + (m - j + a) * VB);
        }
    }
    for (i64 b = 0; b < VB; b++) xs[(n - 1) * VB + b] = 1.0;
    for (i64 j = n - 2; j >= 0; j--) {
        const double *col = L + off[j] * VB;
        double v[VB] = {0.0};
        for (i64 a = 1; a < n - j; a++) block_fmadd(v, col + a * VB, xs + (j + a) * VB);
        for (i64 b = 0; b < VB; b++) xs[j * VB + b] = -(v[b] / col[b]);
    }
}

/* padding lanes b >= nb of a block: identity matrices, unit ridge */
static void pad_block(double *L, const i64 *off, i64 n, i64 T, i64 nb, double *dl, double *fl) {
    for (i64 b = nb; b < VB; b++) {
        for (i64 t = 0; t < T; t++) L[t * VB + b] = 0.0;
        for (i64 j = 0; j < n; j++) L[off[j] * VB + b] = 1.0;
        dl[b] = 1.0;
        fl[b] = 0.5;
    }
}

/* the packed columns' offsets of an n x n lower triangle: off (n + 1), malloc'd (NULL when
 * that failed); each Schur kernel keeps its own malloc'd work array beside it (TUNING.md) */
static i64 *packed_offsets(i64 n) {
    i64 *off = malloc(sizeof(i64) * (size_t)(n + 1));
    if (off) {
        off[0] = 0;
        for (i64 j = 0; j < n; j++) off[j + 1] = off[j] + (n - j);
    }
    return off;
}

int hsis_packed_schur_solve(double *Ap, i64 N, i64 n, const double *delta, double *out) {
    const i64 T = n * (n + 1) / 2;
    if (n < 1) return 0; /* no matrices to eliminate (callers pass n >= 1) */
    int failed = 0;
#pragma omp parallel reduction(| : failed)
    {
        double *L = malloc(sizeof(double) * (size_t)((T + n + 3) * VB));
        i64 *off = packed_offsets(n);
        if (!L || !off) failed = 1;
        double *xs = L ? L + T * VB : NULL, *dl = xs ? xs + n * VB : NULL;
        double *r = dl ? dl + VB : NULL, *fl = r ? r + VB : NULL;
#pragma omp for schedule(dynamic, 4)
        for (i64 i0 = 0; i0 < N; i0 += VB) {
            if (!L || !off) continue;
            const i64 nb = N - i0 < VB ? N - i0 : VB;
            for (i64 t = 0; t < T; t++)
                for (i64 b = 0; b < nb; b++) L[t * VB + b] = Ap[t * N + i0 + b];
            for (i64 b = 0; b < nb; b++) {
                dl[b] = delta[i0 + b];
                fl[b] = 0.5 * dl[b];
            }
            pad_block(L, off, n, T, nb, dl, fl);
            schur_block(L, off, n, dl, fl, r, xs);
            for (i64 b = 0; b < nb; b++) out[i0 + b] = 1.0;
            for (i64 j = 0; j < n; j++)
                for (i64 b = 0; b < nb; b++) out[(j + 1) * N + i0 + b] = xs[j * VB + b];
            for (i64 t = 0; t < T; t++)
                for (i64 b = 0; b < nb; b++) Ap[t * N + i0 + b] = L[t * VB + b];
        }
        free(L);
        free(off);
    }
    return failed ? -1 : 0;
}

/* bilinear._gram_schur_solve: hsis_packed_schur_solve of augmented Gram matrices that are
 * built a block at a time and never stored: entry t of vertex i is
 * sum_q coef[t, q] vvT[q, i] (coef (T + 1, 10), its row T the trace of A), less lin[j, i]
 * in the last entry of column j (lin (n, N)), plus yy[i] in the last entry; the ridge is
 * ridge * trace + 1e-300. out (n + 1, N) as there; e (N) the Schur complements. */
int hsis_gram_schur_solve(const double *coef, const double *vvT, const double *lin,
                          const double *yy, i64 N, i64 n, double ridge, double *out,
                          double *e) {
    const i64 T = n * (n + 1) / 2;
    if (n < 1) return 0;
    int failed = 0;
#pragma omp parallel reduction(| : failed)
    {
        /* its own malloc'd work array, as hsis_packed_schur_solve's: one helper handing both
         * kernels their arrays in a struct made this one 2.2x slower (TUNING.md) */
        double *L = malloc(sizeof(double) * (size_t)((T + n + 4) * VB));
        i64 *off = packed_offsets(n);
        if (!L || !off) failed = 1;
        double *xs = L ? L + T * VB : NULL, *dl = xs ? xs + n * VB : NULL;
        double *r = dl ? dl + VB : NULL, *fl = r ? r + VB : NULL;
        double *vv = fl ? fl + VB : NULL;
#pragma omp for schedule(dynamic, 4)
        for (i64 i0 = 0; i0 < N; i0 += VB) {
            if (!L || !off) continue;
            const i64 nb = N - i0 < VB ? N - i0 : VB;
            double V[10][VB];
            for (int q = 0; q < 10; q++)
                for (i64 b = 0; b < VB; b++) V[q][b] = b < nb ? vvT[q * N + i0 + b] : 0.0;
            for (i64 t = 0; t <= T; t++) {
                const double *c = coef + t * 10;
                double *y = t < T ? L + t * VB : vv;
                for (i64 b = 0; b < VB; b++) y[b] = c[0] * V[0][b];
                for (int q = 1; q < 10; q++)
                    for (i64 b = 0; b < VB; b++) y[b] += c[q] * V[q][b];
            }
            for (i64 j = 0; j < n; j++) {
                double *y = L + (off[j + 1] - 1) * VB;
                for (i64 b = 0; b < nb; b++) y[b] -= lin[j * N + i0 + b];
            }
            for (i64 b = 0; b < nb; b++) {
                L[(T - 1) * VB + b] += yy[i0 + b];
                dl[b] = ridge * vv[b] + 1e-300;
                fl[b] = 0.5 * dl[b];
            }
            pad_block(L, off, n, T, nb, dl, fl);
            schur_block(L, off, n, dl, fl, r, xs);
            for (i64 b = 0; b < nb; b++) {
                out[i0 + b] = 1.0;
                e[i0 + b] = L[(T - 1) * VB + b];
            }
            for (i64 j = 0; j < n; j++)
                for (i64 b = 0; b < nb; b++) out[(j + 1) * N + i0 + b] = xs[j * VB + b];
        }
        free(L);
        free(off);
    }
    return failed ? -1 : 0;
}

/* ---------------------------------------------------------------------------------------
 * Stage 4: the simplex QP of every vertex on all handles, VB vertices at a time
 * ------------------------------------------------------------------------------------- */

/* weights.solve_weights_gram's active-set method, VB vertices at a time in lanes (each
 * array interleaved as entry * VB + lane, so that the factorisation and the products run
 * over the lanes in the innermost loops). Every round, each lane's vertex takes one
 * step: its free block solved (ridge RIDGE * mean diagonal, fixed indices on the
 * identity); an infeasible candidate steps to the boundary and fixes the blocking index,
 * a feasible one is taken and frees the index of the most negative multiplier, or is
 * optimal. A lane whose vertex is done (or at max_sweeps steps, <= 0: 4 H + 10) writes it
 * back and takes the next vertex of its chunk. U (N, H) warm starts on the simplex,
 * overwritten with the solutions (clipped at 0); steps (N) the steps each vertex took,
 * negated when the limit ended them first; E (N) u^T Q_i u - 2 q_i^T u at the solutions. */
#define QP_CHUNK 256
static void lane_load(double *Qb, double *q, double *w, char *fr, double *scale,
                      const double *QT, const double *qT, const double *U, i64 H, i64 N,
                      i64 i, int b) {
    double tr = 0.0;
    for (i64 t = 0; t < H * H; t++) Qb[t * VB + b] = QT[t * N + i];
    for (i64 h = 0; h < H; h++) {
        q[h * VB + b] = qT[h * N + i];
        w[h * VB + b] = U[i * H + h];
        fr[h * VB + b] = w[h * VB + b] > 0.0;
        tr += Qb[(h * H + h) * VB + b];
    }
    scale[b] = fmax(tr / H, 1e-300);
}

static void lane_idle(double *Qb, double *q, double *w, char *fr, double *scale, i64 H,
                      int b) {
    for (i64 t = 0; t < H * H; t++) Qb[t * VB + b] = t % (H + 1) == 0 ? 1.0 : 0.0;
    for (i64 h = 0; h < H; h++) {
        q[h * VB + b] = 0.0;
        w[h * VB + b] = 1.0 / H;
        fr[h * VB + b] = 1;
    }
    scale[b] = 1.0;
}

int hsis_simplex_qps(const double *QT, const double *qT, i64 H, i64 N, i64 max_sweeps,
                     double tol, double *U, i64 *steps, double *E) {
    const i64 limit = max_sweeps > 0 ? max_sweeps : 4 * H + 10;
    int failed = 0;
#pragma omp parallel reduction(| : failed)
    {
        const size_t HH = (size_t)H * H * VB, H1 = (size_t)H * VB;
        double *Qb = malloc(sizeof(double) * (2 * HH + 6 * H1 + 8 * VB));
        char *fr = malloc((size_t)H1);
        if (!Qb || !fr) failed = 1;
        double *A = Qb ? Qb + HH : NULL, *q = A ? A + HH : NULL;
        double *w = q ? q + H1 : NULL, *b0 = w ? w + H1 : NULL, *b1 = b0 ? b0 + H1 : NULL;
        double *cand = b1 ? b1 + H1 : NULL, *g = cand ? cand + H1 : NULL;
        double *scale = g ? g + H1 : NULL, *nu = scale ? scale + VB : NULL;
        double *rd = nu ? nu + VB : NULL;
        double *acc = rd ? rd + VB : NULL;
#pragma omp for schedule(dynamic, 1)
        for (i64 c0 = 0; c0 < N; c0 += QP_CHUNK) {
            if (!Qb || !fr) continue;
            const i64 c1 = N - c0 < QP_CHUNK ? N : c0 + QP_CHUNK;
            i64 next = c0, vtx[VB], taken[VB];
            int busy = 0;
            for (int b = 0; b < VB; b++) {
                if (next < c1) {
                    vtx[b] = next++;
                    lane_load(Qb, q, w, fr, scale, QT, qT, U, H, N, vtx[b], b);
                    busy++;
                } else {
                    vtx[b] = -1;
                    lane_idle(Qb, q, w, fr, scale, H, b);
                }
                taken[b] = 0;
            }
            while (busy) {
                /* the free block of each lane, fixed indices on the identity */
                for (i64 r = 0; r < H; r++) {
                    for (i64 c = 0; c <= r; c++) {
                        double *a = A + (r * H + c) * VB;
                        const double *qq = Qb + (r * H + c) * VB;
                        const char *f1 = fr + r * VB, *f2 = fr + c * VB;
                        for (int b = 0; b < VB; b++) a[b] = (f1[b] && f2[b]) ? qq[b] : 0.0;
                    }
                    double *a = A + (r * H + r) * VB;
                    const char *f1 = fr + r * VB;
                    for (int b = 0; b < VB; b++) {
                        a[b] += f1[b] ? RIDGE * scale[b] : 1.0;
                        b0[r * VB + b] = f1[b] ? q[r * VB + b] : 0.0;
                        b1[r * VB + b] = f1[b] ? 1.0 : 0.0;
                    }
                }
                /* Cholesky (left-looking, lower), then L y = b and L^T x = y, two columns */
                for (i64 j = 0; j < H; j++) {
                    double *ajj = A + (j * H + j) * VB;
                    for (i64 l = 0; l < j; l++) {
                        const double *ajl = A + (j * H + l) * VB;
                        block_fnmadd(ajj, ajl, ajl);
                    }
                    for (int b = 0; b < VB; b++) {
                        ajj[b] = sqrt(ajj[b] < 1e-300 ? 1e-300 : ajj[b]); /* a NaN stays NaN */
                        rd[b] = 1.0 / ajj[b];
                    }
                    for (i64 r = j + 1; r < H; r++) {
                        double *arj = A + (r * H + j) * VB;
                        for (i64 l = 0; l < j; l++)
                            block_fnmadd(arj, A + (r * H + l) * VB, A + (j * H + l) * VB);
                        block_scale(arj, rd);
                    }
                }
                for (int t = 0; t < 2; t++) {
                    double *x = t ? b1 : b0;
                    for (i64 j = 0; j < H; j++) {
                        for (i64 l = 0; l < j; l++)
                            block_fnmadd(x + j * VB, A + (j * H + l) * VB, x + l * VB);
                        for (int b = 0; b < VB; b++) x[j * VB + b] /= A[(j * H + j) * VB + b];
                    }
                    for (i64 j = H - 1; j >= 0; j--) {
                        for (i64 l = j + 1; l < H; l++)
                            block_fnmadd(x + j * VB, A + (l * H + j) * VB, x + l * VB);
                        for (int b = 0; b < VB; b++) x[j * VB + b] /= A[(j * H + j) * VB + b];
                    }
                }
                for (int b = 0; b < VB; b++) {
                    double sa = 0.0, sb = 0.0;
                    for (i64 h = 0; h < H; h++) {
                        sa += b0[h * VB + b];
                        sb += b1[h * VB + b];
                    }
                    nu[b] = (sa - 1.0) / sb;
                }
                for (i64 h = 0; h < H; h++)
                    for (int b = 0; b < VB; b++)
                        cand[h * VB + b] = fr[h * VB + b] ? b0[h * VB + b] - nu[b] * b1[h * VB + b]
                                                          : 0.0;
                /* g = Q cand - q, for the feasible candidates' multipliers */
                for (i64 h = 0; h < H; h++) {
                    for (int b = 0; b < VB; b++) acc[b] = -q[h * VB + b];
                    for (i64 c = 0; c < H; c++)
                        block_fmadd(acc, Qb + (h * H + c) * VB, cand + c * VB);
                    for (int b = 0; b < VB; b++) g[h * VB + b] = acc[b];
                }
                for (int b = 0; b < VB; b++) {
                    if (vtx[b] < 0) continue;
                    int finished = 0;
                    taken[b]++;
                    i64 jb = -1;
                    double ratio = INFINITY;
                    for (i64 h = 0; h < H; h++) {
                        const double c = cand[h * VB + b], u = w[h * VB + b];
                        if (fr[h * VB + b] && c < 0.0) {
                            const double rr = u / (u - c);
                            if (jb < 0 || rr < ratio) {
                                ratio = rr;
                                jb = h;
                            }
                        }
                    }
                    if (jb >= 0) { /* infeasible: step to the boundary, fix the blocking index */
                        const double alpha = fmin(fmax(ratio, 0.0), 1.0);
                        double tot = 0.0;
                        for (i64 h = 0; h < H; h++) {
                            double v = w[h * VB + b] + alpha * (cand[h * VB + b] - w[h * VB + b]);
                            v = h == jb ? 0.0 : fmax(v, 0.0);
                            w[h * VB + b] = v;
                            fr[h * VB + b] = fr[h * VB + b] && v > 0.0;
                            tot += v;
                        }
                        for (i64 h = 0; h < H; h++) w[h * VB + b] /= tot;
                    } else {
                        double gf = 0.0;
                        int nf = 0;
                        for (i64 h = 0; h < H; h++) {
                            w[h * VB + b] = cand[h * VB + b];
                            if (fr[h * VB + b]) {
                                gf += g[h * VB + b];
                                nf++;
                            }
                        }
                        gf /= nf;
                        i64 jr = -1;
                        double lam = INFINITY;
                        for (i64 h = 0; h < H; h++) {
                            if (!fr[h * VB + b] && g[h * VB + b] - gf < lam) {
                                lam = g[h * VB + b] - gf;
                                jr = h;
                            }
                        }
                        if (jr >= 0 && lam < -tol * scale[b])
                            fr[jr * VB + b] = 1;
                        else
                            finished = 1;
                    }
                    if (!finished && taken[b] < limit) continue;
                    /* this lane's vertex is done: write it back, take the next one */
                    const i64 i = vtx[b];
                    double e = 0.0;
                    for (i64 h = 0; h < H; h++) U[i * H + h] = fmax(w[h * VB + b], 0.0);
                    for (i64 h = 0; h < H; h++) {
                        double v = -2.0 * q[h * VB + b];
                        for (i64 c = 0; c < H; c++) v += Qb[(h * H + c) * VB + b] * U[i * H + c];
                        e += U[i * H + h] * v;
                    }
                    E[i] = e;
                    steps[i] = finished ? taken[b] : -taken[b];
                    taken[b] = 0;
                    if (next < c1) {
                        vtx[b] = next++;
                        lane_load(Qb, q, w, fr, scale, QT, qT, U, H, N, vtx[b], b);
                    } else {
                        vtx[b] = -1;
                        lane_idle(Qb, q, w, fr, scale, H, b);
                        busy--;
                    }
                }
            }
        }
        free(Qb);
        free(fr);
    }
    return failed ? -1 : 0;
}
