/* Per-edge kernels of the Gauss-Newton inner loop and its set-up (loaded with ctypes by pgo_chordal/core/accel/__init__.py).
 *
 * Each function is the fused form of a batched numpy expression in chordal_error.py, solver.py,
 * information.py or normal_equations.py, which stays the reference and the fallback: kernels.py
 * documents the correspondence and the tests
 * (test_kernels.py) hold the two to rounding. Arrays are C-contiguous float64 / int64:
 *   R (n,3,3), t (n,3) vertex poses; edge_i, edge_j (m,) vertex indices;
 *   e (m,d) residuals, omega (m,d,d) information; A (m,6,6), g (m,6) outputs.
 * No allocation; the only global state is the OpenMP entry points set once by pgo_set_parallel (below): safe
 * to call from several threads on disjoint outputs.
 */
#include <Python.h>
#include <float.h>
#include <math.h>
#include <stdint.h>
#include <time.h>

/* Two-way parallelism on the OpenMP runtime MKL already runs. After every PARDISO call MKL's worker thread spins
 * on the second core waiting for the next parallel region (KMP_BLOCKTIME), so a thread of our own would share
 * that core with it; a region started on the same runtime runs on that worker at once. kernels.py hands in
 * libiomp5's GNU-compatible GOMP_parallel and its omp_get_thread_num / omp_get_num_threads once MKL is loaded.
 * The work is always split into the same two halves, whether or not a second thread runs them, so results do
 * not depend on the thread count. */
typedef void (*gomp_parallel_fn)(void (*)(void *), void *, unsigned, unsigned);
typedef int (*omp_query_fn)(void);
static gomp_parallel_fn gomp_parallel = NULL;
static omp_query_fn omp_thread_num = NULL, omp_num_threads = NULL;

void pgo_set_parallel(void *parallel, void *thread_num, void *num_threads)
{
    gomp_parallel = (gomp_parallel_fn)parallel;
    omp_thread_num = (omp_query_fn)thread_num;
    omp_num_threads = (omp_query_fn)num_threads;
}

static int parallel_available(void)
{
    return gomp_parallel != NULL && omp_thread_num != NULL && omp_num_threads != NULL;
}

struct halves {
    void (*part)(void *, int);
    void *args;
};

static void run_half(void *data)
{
    const struct halves *h = data;
    const int k = omp_thread_num();
    if (omp_num_threads() < 2) {  /* the runtime gave one thread: it does both */
        h->part(h->args, 0);
        h->part(h->args, 1);
    } else if (k < 2) {
        h->part(h->args, k);
    }
}

/* part(args, 0) and part(args, 1), on two threads when parallel != 0 and the runtime is set. */
static void run_halves(void (*part)(void *, int), void *args, int64_t parallel)
{
    if (parallel && parallel_available()) {
        struct halves h = {part, args};
        gomp_parallel(run_half, &h, 2, 0);
    } else {
        part(args, 0);
        part(args, 1);
    }
}

/* [*lo, *hi) of half `half` of m items. */
static inline void half_range(int64_t m, int half, int64_t *lo, int64_t *hi)
{
    *lo = half ? m / 2 : 0;
    *hi = half ? m : m / 2;
}

/* RA = R_i^T R_j, tA = R_i^T (t_j - t_i) of one edge: se3.relative. */
static inline void relative_one(const double *Ri, const double *ti, const double *Rj, const double *tj, double *RA,
                                double *tA)
{
    for (int r = 0; r < 3; ++r)
        for (int c = 0; c < 3; ++c)
            RA[3 * r + c] = Ri[r] * Rj[c] + Ri[3 + r] * Rj[3 + c] + Ri[6 + r] * Rj[6 + c];
    const double d0 = tj[0] - ti[0], d1 = tj[1] - ti[1], d2 = tj[2] - ti[2];
    for (int r = 0; r < 3; ++r)
        tA[r] = Ri[r] * d0 + Ri[3 + r] * d1 + Ri[6 + r] * d2;
}

/* relative_one per edge. */
void pgo_relative_poses(int64_t m, const int64_t *edge_i, const int64_t *edge_j, const double *R,
                        const double *t, double *RA, double *tA)
{
    for (int64_t k = 0; k < m; ++k)
        relative_one(R + 9 * edge_i[k], t + 3 * edge_i[k], R + 9 * edge_j[k], t + 3 * edge_j[k], RA + 9 * k,
                     tA + 3 * k);
}

/* e^T O e of one d-vector and one row-major d x d matrix, as sum_c e_c (O^T e)_c with O^T e accumulated row
 * by row of O: the inner loop runs over independent outputs (vectorised; not one chain of dependent additions
 * per row, which bound the row-wise form by the adder's latency). Each (O^T e)_c sums over r in order: for a
 * symmetric O the same bits as the row-wise dot products. d <= 12 (the solver's errors); larger d row-wise. */
static inline double quadratic_form(int64_t d, const double *O, const double *e)
{
    double value = 0.0;
    if (d > 12) {
        for (int64_t r = 0; r < d; ++r) {
            double row = 0.0;
            for (int64_t c = 0; c < d; ++c)
                row += O[d * r + c] * e[c];
            value += e[r] * row;
        }
        return value;
    }
    double y[12] = {0.0};
    for (int64_t r = 0; r < d; ++r)
        for (int64_t c = 0; c < d; ++c)
            y[c] += O[d * r + c] * e[r];
    for (int64_t c = 0; c < d; ++c)
        value += e[c] * y[c];
    return value;
}

/* sum_k e_k^T omega_k e_k: solver._chi2. */
double pgo_quadratic_sum(int64_t m, int64_t d, const double *e, const double *omega)
{
    double total = 0.0;
    /* the two dimensions of the solver's errors as constants: unrolled loops */
    if (d == 12)
        for (int64_t k = 0; k < m; ++k)
            total += quadratic_form(12, omega + 144 * k, e + 12 * k);
    else if (d == 6)
        for (int64_t k = 0; k < m; ++k)
            total += quadratic_form(6, omega + 36 * k, e + 6 * k);
    else
        for (int64_t k = 0; k < m; ++k)
            total += quadratic_form(d, omega + d * d * k, e + d * k);
    return total;
}

/* The standard error of one edge from its relative pose A (standard_error.relative_residuals): E = Z^-1 A as
 * R_E = Z^T R_A (RE, row-major) and t_E = Z^T (t_A - t_Z), and, where trace(R_E) > 0, the quaternion of the w
 * branch w = sqrt(1 + trace) / 2, v = vee(R - R^T) / (4 w), normalised (standard_error._error_quaternion) into
 * q = (v, w) and e = (t_E, v). Returns 1 (slow: q and e[3..5] not written) for the other edges, whose
 * quaternion the caller takes from the general routine. */
static inline int standard_error_one(const double *A, const double *tA, const double *Z, const double *Zt,
                                     double *RE, double *q, double *e)
{
    relative_one(Z, Zt, A, tA, RE, e);  /* Z^-1 A is the relative pose of Z and A */
    const double trace = RE[0] + RE[4] + RE[8];
    if (!(trace > 0.0))
        return 1;
    const double w = 0.5 * sqrt(1.0 + trace), scale = 0.25 / w;
    const double x = (RE[7] - RE[5]) * scale, y = (RE[2] - RE[6]) * scale, z = (RE[3] - RE[1]) * scale;
    const double norm = sqrt(x * x + y * y + z * z + w * w);
    q[0] = x / norm, q[1] = y / norm, q[2] = z / norm, q[3] = w / norm;
    e[3] = q[0], e[4] = q[1], e[5] = q[2];
    return 0;
}

/* e^T omega e of the standard error of one edge (standard_error_one + solver._chi2). Returns 0 and sets *slow
 * for the edges standard_error_one leaves to the general routine. */
static inline double standard_chi2_one(const double *A, const double *tA, const double *Z, const double *Zt,
                                       const double *O, uint8_t *slow)
{
    double RE[9], q[4], e[6];
    *slow = (uint8_t)standard_error_one(A, tA, Z, Zt, RE, q, e);
    return *slow ? 0.0 : quadratic_form(6, O, e);
}

/* sum of standard_chi2_one over the edges (slow[] flags the ones left out). */
double pgo_standard_chi2(int64_t m, const double *RA, const double *tA, const double *ZR, const double *Zt,
                         const double *omega, uint8_t *slow)
{
    double total = 0.0;
    for (int64_t k = 0; k < m; ++k)
        total += standard_chi2_one(RA + 9 * k, tA + 3 * k, ZR + 9 * k, Zt + 3 * k, omega + 36 * k, slow + k);
    return total;
}

/* One pass of the chordal solver's evaluation (solver._Problem.evaluate + state_standard_chi2): per edge the
 * relative pose (RA, tA), the chordal residual e = flatten(RA, tA) - flatten(Z) (chordal_error.relative_residuals:
 * the columns of RA, then tA), e^T omega12 e and the standard chi2 of the same relative pose (slow[] as above).
 */
struct evaluate_args {
    const int64_t *edge_i, *edge_j;
    const double *R, *t, *Z_flat, *omega12, *ZR, *Zt, *omega6;
    double *RA, *tA, *e;
    uint8_t *slow;
    int64_t m;
    double chordal[2], standard[2];
};

static void evaluate_part(void *data, int half)
{
    struct evaluate_args *a = data;
    int64_t lo, hi;
    half_range(a->m, half, &lo, &hi);
    double chordal = 0.0, total_standard = 0.0;
    for (int64_t k = lo; k < hi; ++k) {
        double *A = a->RA + 9 * k, *ta = a->tA + 3 * k, *ek = a->e + 12 * k;
        const double *Zk = a->Z_flat + 12 * k;
        relative_one(a->R + 9 * a->edge_i[k], a->t + 3 * a->edge_i[k], a->R + 9 * a->edge_j[k],
                     a->t + 3 * a->edge_j[k], A, ta);
        for (int c = 0; c < 3; ++c)
            for (int r = 0; r < 3; ++r)
                ek[3 * c + r] = A[3 * r + c] - Zk[3 * c + r];
        for (int r = 0; r < 3; ++r)
            ek[9 + r] = ta[r] - Zk[9 + r];
        chordal += quadratic_form(12, a->omega12 + 144 * k, ek);
        total_standard += standard_chi2_one(A, ta, a->ZR + 9 * k, a->Zt + 3 * k, a->omega6 + 36 * k, a->slow + k);
    }
    a->chordal[half] = chordal;
    a->standard[half] = total_standard;
}

/* Returns the chordal chi2; the standard one (without the slow edges) in *standard. Each is the sum of the two
 * halves' sums (parallel: see run_halves). */
double pgo_chordal_evaluate(int64_t m, const int64_t *edge_i, const int64_t *edge_j, const double *R, const double *t,
                            const double *Z_flat, const double *omega12, const double *ZR, const double *Zt,
                            const double *omega6, double *RA, double *tA, double *e, uint8_t *slow, double *standard,
                            int64_t parallel)
{
    struct evaluate_args args = {edge_i, edge_j, R, t, Z_flat, omega12, ZR, Zt, omega6, RA, tA, e, slow, m,
                                 {0.0, 0.0}, {0.0, 0.0}};
    run_halves(evaluate_part, &args, parallel);
    *standard = args.standard[0] + args.standard[1];
    return args.chordal[0] + args.chordal[1];
}

/* One pass of the standard solver's evaluation (solver._Problem.evaluate): per edge the relative pose (RA, tA),
 * standard_error_one (R_E, q_E, e) and e^T omega e. slow[] flags the edges whose q_E, e[3..5] and chi2 the caller
 * computes with the general routine (RA, tA, R_E and e[0..2] are written for all). Returns the chi2 of the others,
 * the sum of the two halves' sums (run_halves). */
struct standard_evaluate_args {
    const int64_t *edge_i, *edge_j;
    const double *R, *t, *ZR, *Zt, *omega;
    double *RA, *tA, *e, *RE, *q;
    uint8_t *slow;
    int64_t m;
    double chi2[2];
};

static void standard_evaluate_part(void *data, int half)
{
    struct standard_evaluate_args *a = data;
    int64_t lo, hi;
    half_range(a->m, half, &lo, &hi);
    double chi2 = 0.0;
    for (int64_t k = lo; k < hi; ++k) {
        double *A = a->RA + 9 * k, *ta = a->tA + 3 * k, *ek = a->e + 6 * k;
        relative_one(a->R + 9 * a->edge_i[k], a->t + 3 * a->edge_i[k], a->R + 9 * a->edge_j[k],
                     a->t + 3 * a->edge_j[k], A, ta);
        a->slow[k] = (uint8_t)standard_error_one(A, ta, a->ZR + 9 * k, a->Zt + 3 * k, a->RE + 9 * k, a->q + 4 * k, ek);
        if (!a->slow[k])
            chi2 += quadratic_form(6, a->omega + 36 * k, ek);
    }
    a->chi2[half] = chi2;
}

double pgo_standard_evaluate(int64_t m, const int64_t *edge_i, const int64_t *edge_j, const double *R, const double *t,
                             const double *ZR, const double *Zt, const double *omega, double *RA, double *tA, double *e,
                             double *RE, double *q, uint8_t *slow, int64_t parallel)
{
    struct standard_evaluate_args args = {edge_i, edge_j, R, t, ZR, Zt, omega, RA, tA, e, RE, q, slow, m, {0.0, 0.0}};
    run_halves(standard_evaluate_part, &args, parallel);
    return args.chi2[0] + args.chi2[1];
}

/* X = K O K^T with K = blockdiag(R x4) (information._rotate_blocks): the 16 3x3 blocks B of the canonical
 * information O become R B R^T; the upper triangle is mirrored (exactly symmetric). */
static void rotate_one(const double *O, const double *Rk, double *X)
{
    for (int a = 0; a < 4; ++a)
        for (int b = a; b < 4; ++b) {
            double T[3][3];  /* B R^T */
            for (int r = 0; r < 3; ++r)
                for (int c = 0; c < 3; ++c)
                    T[r][c] = O[12 * (3 * a + r) + 3 * b] * Rk[3 * c] + O[12 * (3 * a + r) + 3 * b + 1] * Rk[3 * c + 1]
                              + O[12 * (3 * a + r) + 3 * b + 2] * Rk[3 * c + 2];
            for (int r = 0; r < 3; ++r)
                for (int c = 0; c < 3; ++c) {
                    const double v = Rk[3 * r] * T[0][c] + Rk[3 * r + 1] * T[1][c] + Rk[3 * r + 2] * T[2][c];
                    X[12 * (3 * a + r) + 3 * b + c] = v;
                    X[12 * (3 * b + c) + 3 * a + r] = v;
                }
        }
}

/* out_k = K_k omega0[index_k] K_k^T per edge. */
void pgo_rotate_information(int64_t m, const int64_t *index, const double *omega0, const double *R, double *out)
{
    for (int64_t k = 0; k < m; ++k)
        rotate_one(omega0 + 144 * index[k], R + 9 * k, out + 144 * k);
}

/* Lower Cholesky factor of a symmetric 6x6 matrix (read from its lower triangle); 0 if not positive definite. */
static int cholesky6(const double A[6][6], double L[6][6])
{
    for (int r = 0; r < 6; ++r)
        for (int c = 0; c < 6; ++c) {
            if (c > r) {
                L[r][c] = 0.0;
                continue;
            }
            double v = A[r][c];
            for (int k = 0; k < c; ++k)
                v -= L[r][k] * L[c][k];
            if (r == c) {
                if (!(v > 0.0))
                    return 0;
                L[r][r] = sqrt(v);
            } else {
                L[r][c] = v / L[c][c];
            }
        }
    return 1;
}

/* A^-1 = G^-T G^-1 of a symmetric positive definite 6x6 matrix A = G G^T; 0 if it is not one. */
static int spd_inverse6(const double A[6][6], double inverse[6][6])
{
    double G[6][6], Ginv[6][6] = {{0.0}};
    if (!cholesky6(A, G))
        return 0;
    for (int c = 0; c < 6; ++c) {  /* forward substitution, column c of G^-1 */
        Ginv[c][c] = 1.0 / G[c][c];
        for (int r = c + 1; r < 6; ++r) {
            double v = 0.0;
            for (int k = c; k < r; ++k)
                v -= G[r][k] * Ginv[k][c];
            Ginv[r][c] = v / G[r][r];
        }
    }
    for (int r = 0; r < 6; ++r)
        for (int c = 0; c <= r; ++c) {
            double v = 0.0;
            for (int k = r; k < 6; ++k)
                v += Ginv[k][r] * Ginv[k][c];
            inverse[r][c] = inverse[c][r] = v;
        }
    return 1;
}

/* Eigen-decomposition A = V diag(w) V^T of a symmetric 6x6 matrix by cyclic Jacobi rotations (A is
 * overwritten). Jacobi rather than LAPACK's tridiagonal QR: no call overhead for a 6x6, and small
 * eigenvalues come out to high relative accuracy, which the epsilon floor compares. */
static void jacobi6(double A[6][6], double w[6], double V[6][6])
{
    for (int r = 0; r < 6; ++r)
        for (int c = 0; c < 6; ++c)
            V[r][c] = r == c ? 1.0 : 0.0;
    for (int sweep = 0; sweep < 60; ++sweep) {
        int rotated = 0;
        for (int p = 0; p < 5; ++p)
            for (int q = p + 1; q < 6; ++q) {
                const double apq = A[p][q];
                /* negligible next to both diagonal entries: a rotation would not change them in floating point */
                if (fabs(apq) <= 1e-18 * (fabs(A[p][p]) + fabs(A[q][q])) || apq == 0.0) {
                    A[p][q] = A[q][p] = 0.0;
                    continue;
                }
                rotated = 1;
                const double theta = (A[q][q] - A[p][p]) / (2.0 * apq);
                const double t = fabs(theta) > 1e150 ? 0.5 / theta
                                 : (theta >= 0.0 ? 1.0 : -1.0) / (fabs(theta) + sqrt(theta * theta + 1.0));
                const double c = 1.0 / sqrt(t * t + 1.0), s = t * c;
                A[p][p] -= t * apq;
                A[q][q] += t * apq;
                A[p][q] = A[q][p] = 0.0;
                for (int r = 0; r < 6; ++r) {
                    if (r != p && r != q) {
                        const double arp = A[r][p], arq = A[r][q];
                        A[r][p] = A[p][r] = c * arp - s * arq;
                        A[r][q] = A[q][r] = s * arp + c * arq;
                    }
                    const double vrp = V[r][p], vrq = V[r][q];
                    V[r][p] = c * vrp - s * vrq;
                    V[r][q] = s * vrp + c * vrq;
                }
            }
        if (!rotated)
            break;
    }
    for (int r = 0; r < 6; ++r)
        w[r] = A[r][r];
}

/* The parity basis of information.py (_INDEX_A/_INDEX_B/_COEF_A/_COEF_B): row k of the basis is
 * COEF_A[k] e_INDEX_A[k] + COEF_B[k] e_INDEX_B[k] in flatten()'s coordinates. */
#define SQRT_HALF 0.70710678118654752440
static const int PARITY_INDEX_A[12] = {9, 10, 11, 5, 6, 1, 0, 4, 8, 5, 6, 1};
static const int PARITY_INDEX_B[12] = {9, 10, 11, 7, 2, 3, 0, 4, 8, 7, 2, 3};
static const double PARITY_COEF_A[12] = {1, 1, 1, SQRT_HALF, SQRT_HALF, SQRT_HALF, 1, 1, 1, SQRT_HALF, SQRT_HALF,
                                         SQRT_HALF};
static const double PARITY_COEF_B[12] = {0, 0, 0, -SQRT_HALF, -SQRT_HALF, -SQRT_HALF, 0, 0, 0, SQRT_HALF, SQRT_HALF,
                                         SQRT_HALF};

/* Omega_bar(I) (12x12, row-major) of one standard 6x6 information: information._canonical_covariance_blocks,
 * the floor of _floor_singular_values on the 12 singular values of both blocks, the inverse of each block and
 * the change back from the parity basis (information.project_information_12d). scale = n + lambda, wc0 / wc1
 * the covariance weights of the centre / other sigma points. 0 if a covariance is not positive definite. */
/* information.RANK_TOLERANCE (the kernel tests compare this path with numpy's) */
#define RANK_TOLERANCE 1e-12

static int canonical_information_one(const double *information, double epsilon, double tolerance, double scale,
                                     double wc0, double wc1, double *omega0)
{
    double Om[6][6], Sigma[6][6], L[6][6];
    for (int r = 0; r < 6; ++r)
        for (int c = 0; c < 6; ++c)
            Om[r][c] = 0.5 * (information[6 * r + c] + information[6 * c + r]);
    if (!spd_inverse6(Om, Sigma))
        return 0;
    for (int r = 0; r < 6; ++r)
        for (int c = 0; c < 6; ++c)
            Sigma[r][c] *= scale;
    if (!cholesky6(Sigma, L))
        return 0;
    double odd[6][6], even[6][6], mean_even[6] = {0.0};
    const double root8 = sqrt(8.0);
    for (int k = 0; k < 6; ++k) {  /* sigma point +L_k: column k of L */
        const double v0 = L[3][k], v1 = L[4][k], v2 = L[5][k];
        const double n2 = v0 * v0 + v1 * v1 + v2 * v2;
        double x, y, z, w;
        if (n2 <= 1.0) {  /* se3.quat_from_vector */
            x = v0, y = v1, z = v2, w = sqrt(1.0 - n2);
        } else {
            const double n = sqrt(n2);
            x = v0 / n, y = v1 / n, z = v2 / n, w = 0.0;
        }
        const double norm = sqrt(x * x + y * y + z * z + w * w);  /* what quat_to_rotmat does */
        x /= norm, y /= norm, z /= norm, w /= norm;
        odd[k][0] = L[0][k], odd[k][1] = L[1][k], odd[k][2] = L[2][k];
        odd[k][3] = root8 * w * x, odd[k][4] = root8 * w * y, odd[k][5] = root8 * w * z;
        even[k][0] = -2.0 * (y * y + z * z), even[k][1] = -2.0 * (x * x + z * z), even[k][2] = -2.0 * (x * x + y * y);
        even[k][3] = root8 * y * z, even[k][4] = root8 * x * z, even[k][5] = root8 * x * y;
        for (int d = 0; d < 6; ++d)
            mean_even[d] += 2.0 * wc1 * even[k][d];
    }
    double block[2][6][6];
    for (int r = 0; r < 6; ++r)
        for (int c = 0; c <= r; ++c) {
            double so = 0.0, se = 0.0;
            for (int k = 0; k < 6; ++k) {
                so += odd[k][r] * odd[k][c];
                se += (even[k][r] - mean_even[r]) * (even[k][c] - mean_even[c]);
            }
            block[0][r][c] = block[0][c][r] = 2.0 * wc1 * so;
            block[1][r][c] = block[1][c][r] = 2.0 * wc1 * se + wc0 * mean_even[r] * mean_even[c];
        }
    double s[2][6], V[2][6][6];
    for (int b = 0; b < 2; ++b) {
        jacobi6(block[b], s[b], V[b]);
        for (int k = 0; k < 6; ++k)
            s[b][k] = fabs(s[b][k]);
    }
    if (epsilon < 0.0) {  /* a relative epsilon's factor: times the weakest measured value (information.py,
                             _floor_singular_values): the odd block's smallest above rank_tolerance * the largest */
        double top = 0.0, weakest = INFINITY, sorted[12];
        for (int k = 0; k < 12; ++k)
            top = fmax(top, s[k / 6][k % 6]);
        for (int k = 0; k < 6; ++k)
            if (s[0][k] > RANK_TOLERANCE * top)
                weakest = fmin(weakest, s[0][k]);
        if (!isfinite(weakest)) {  /* none kept: the sixth largest of the 12 */
            for (int k = 0; k < 12; ++k)
                sorted[k] = s[k / 6][k % 6];
            for (int a = 0; a < 6; ++a)
                for (int k = a + 1; k < 12; ++k)
                    if (sorted[k] > sorted[a]) {
                        const double swap = sorted[a];
                        sorted[a] = sorted[k], sorted[k] = swap;
                    }
            weakest = sorted[5];
        }
        epsilon = -epsilon * (weakest > 0.0 ? weakest : DBL_MIN);
    }
    double largest = epsilon;
    for (int b = 0; b < 2; ++b)
        for (int k = 0; k < 6; ++k)
            if (s[b][k] > largest)
                largest = s[b][k];
    /* the tolerance is at most half of epsilon (information.py, _floor_singular_values) */
    const double threshold = epsilon - fmin(tolerance * largest, 0.5 * epsilon);
    double parity[12][12] = {{0.0}};
    for (int b = 0; b < 2; ++b) {
        double inverse_s[6];
        for (int k = 0; k < 6; ++k)
            inverse_s[k] = 1.0 / (s[b][k] < threshold ? s[b][k] + epsilon : s[b][k]);
        for (int r = 0; r < 6; ++r)
            for (int c = 0; c <= r; ++c) {
                double v = 0.0;
                for (int k = 0; k < 6; ++k)
                    v += V[b][r][k] * inverse_s[k] * V[b][c][k];
                parity[6 * b + r][6 * b + c] = parity[6 * b + c][6 * b + r] = v;
            }
    }
    for (int i = 0; i < 144; ++i)
        omega0[i] = 0.0;
    for (int k = 0; k < 12; ++k)  /* omega0 = P^T parity P */
        for (int l = 0; l < 12; ++l) {
            const double v = parity[k][l];
            if (v == 0.0)
                continue;
            const int ka = PARITY_INDEX_A[k], kb = PARITY_INDEX_B[k], la = PARITY_INDEX_A[l], lb = PARITY_INDEX_B[l];
            const double cka = PARITY_COEF_A[k], ckb = PARITY_COEF_B[k], cla = PARITY_COEF_A[l], clb = PARITY_COEF_B[l];
            omega0[12 * ka + la] += cka * v * cla;
            if (clb != 0.0)
                omega0[12 * ka + lb] += cka * v * clb;
            if (ckb != 0.0) {
                omega0[12 * kb + la] += ckb * v * cla;
                if (clb != 0.0)
                    omega0[12 * kb + lb] += ckb * v * clb;
            }
        }
    return 1;
}

/* Omega_bar(I) of u information matrices (u,6,6) into omega0 (u,12,12); failed[k] = 1 where a covariance is not
 * positive definite (the caller then takes the numpy path, which names the error). Returns the failures. */
int64_t pgo_canonical_information(int64_t u, const double *information, double epsilon, double tolerance,
                                  double scale, double wc0, double wc1, double *omega0, uint8_t *failed)
{
    int64_t failures = 0;
    for (int64_t k = 0; k < u; ++k) {
        failed[k] = !canonical_information_one(information + 36 * k, epsilon, tolerance, scale, wc0, wc1,
                                               omega0 + 144 * k);
        failures += failed[k];
    }
    return failures;
}

/* out_k = K_k Omega_bar(I; information_k) K_k^T per edge, without the (m,12,12) canonical stack in between
 * (for graphs whose edges have distinct information matrices). Returns the failures, as above. */
int64_t pgo_project_information(int64_t m, const double *information, const double *R, double epsilon,
                                double tolerance, double scale, double wc0, double wc1, double *out, uint8_t *failed)
{
    int64_t failures = 0;
    for (int64_t k = 0; k < m; ++k) {
        double omega0[144];
        failed[k] = !canonical_information_one(information + 36 * k, epsilon, tolerance, scale, wc0, wc1, omega0);
        failures += failed[k];
        if (!failed[k])
            rotate_one(omega0, R + 9 * k, out + 144 * k);
    }
    return failures;
}

/* A = J^T Omega J and g = J^T Omega e per edge, J = J_j of the chordal error (chordal_error.jacobian_j):
 * rows 3k..3k+2 (k = 0..2: column k of R_j; k = 3: t_j as c) hold -R_i^T [c]_x in the rotation columns
 * 3..5, rows 9..11 hold R_i^T in the translation columns 0..2, every other entry is zero. */
static inline void chordal_normal_one(const double *Ri, const double *Rj, const double *tj, const double *O,
                                      const double *ek, double *Ak, double *gk)
{
    double J[12][6] = {{0.0}};
    double Rit[3][3];
    for (int r = 0; r < 3; ++r)
        for (int c = 0; c < 3; ++c)
            Rit[r][c] = Ri[3 * c + r];
    for (int b = 0; b < 4; ++b) {
        const double c0 = b < 3 ? Rj[b] : tj[0], c1 = b < 3 ? Rj[3 + b] : tj[1],
                     c2 = b < 3 ? Rj[6 + b] : tj[2];
        const double S[3][3] = {{0.0, -c2, c1}, {c2, 0.0, -c0}, {-c1, c0, 0.0}};  /* [c]_x */
        for (int r = 0; r < 3; ++r)
            for (int s = 0; s < 3; ++s)
                J[3 * b + r][3 + s] = -(Rit[r][0] * S[0][s] + Rit[r][1] * S[1][s] + Rit[r][2] * S[2][s]);
    }
    for (int r = 0; r < 3; ++r)
        for (int c = 0; c < 3; ++c)
            J[9 + r][c] = Rit[r][c];
    /* JtO = J^T O (= (O J)^T, O symmetric), accumulated row by row of O so that the inner loops run over 12
     * independent outputs; each entry sums over s in order (the translation columns of J are zero outside
     * rows 9..11) */
    double JtO[6][12] = {{0.0}};
    for (int s = 0; s < 12; ++s) {
        const double *Os = O + 12 * s;
        for (int c = s < 9 ? 3 : 0; c < 6; ++c) {
            const double j = J[s][c];
            for (int r = 0; r < 12; ++r)
                JtO[c][r] += j * Os[r];
        }
    }
    double upper[21], gradient[6] = {0.0};
    for (int c1 = 0, u = 0; c1 < 6; ++c1) {
        const int first = c1 < 3 ? 9 : 0;
        for (int c2 = c1; c2 < 6; ++c2, ++u) {
            double sum = 0.0;
            for (int r = first; r < 12; ++r)
                sum += J[r][c1] * JtO[c2][r];
            upper[u] = sum;
        }
    }
    for (int r = 0; r < 12; ++r)
        for (int c = 0; c < 6; ++c)
            gradient[c] += JtO[c][r] * ek[r];
    for (int c1 = 0, u = 0; c1 < 6; ++c1) {
        for (int c2 = c1; c2 < 6; ++c2, ++u)
            Ak[6 * c1 + c2] = Ak[6 * c2 + c1] = upper[u];
        gk[c1] = gradient[c1];
    }
}

void pgo_chordal_normal_blocks(int64_t m, const int64_t *edge_i, const int64_t *edge_j, const double *R,
                               const double *t, const double *e, const double *omega, double *A, double *g)
{
    for (int64_t k = 0; k < m; ++k)
        chordal_normal_one(R + 9 * edge_i[k], R + 9 * edge_j[k], t + 3 * edge_j[k], omega + 144 * k, e + 12 * k,
                           A + 36 * k, g + 6 * k);
}

/* One step of Newton's iteration for the polar factor, X <- (X + X^-T) / 2 (chordal_error.nearest_rotation), with
 * det(X) X^-T from the cross products of X's columns. Returns det(X) before the step; *gram_error is
 * max |X^T X - I| after it. */
static inline double polar_step(double X[3][3], double *gram_error)
{
    double C[3][3];
    for (int c = 0; c < 3; ++c) {
        const int a = (c + 1) % 3, b = (c + 2) % 3;
        C[0][c] = X[1][a] * X[2][b] - X[2][a] * X[1][b];
        C[1][c] = X[2][a] * X[0][b] - X[0][a] * X[2][b];
        C[2][c] = X[0][a] * X[1][b] - X[1][a] * X[0][b];
    }
    const double det = X[0][0] * C[0][0] + X[1][0] * C[1][0] + X[2][0] * C[2][0];
    for (int r = 0; r < 3; ++r)
        for (int c = 0; c < 3; ++c)
            X[r][c] = 0.5 * (X[r][c] + C[r][c] / det);
    double worst = 0.0;
    for (int r = 0; r < 3; ++r)
        for (int c = 0; c < 3; ++c) {
            const double gram = X[0][r] * X[0][c] + X[1][r] * X[1][c] + X[2][r] * X[2][c] - (r == c);
            worst = fmax(worst, fabs(gram));
        }
    *gram_error = worst;
    return det;
}

/* X <- ev2t(dx) X with the rotation made orthonormal again (chordal_error.retract): R' = polar(dR R),
 * t' = dR t + dt, dR = Rz(yaw) Ry(pitch) Rx(roll). The polar factor by Newton's iteration
 * X <- (X + X^-T) / 2 (chordal_error.nearest_rotation), at most max_iterations steps, stopping once
 * |X^T X - I| < 1e-12 entrywise. Returns the number of matrices flagged in bad[] (not converged, or
 * det(dR R) <= 0): the caller projects those with an SVD. */
int64_t pgo_chordal_retract(int64_t n, const double *R, const double *t, const double *dx, int64_t max_iterations,
                            double *R_out, double *t_out, uint8_t *bad)
{
    int64_t flagged = 0;
    for (int64_t k = 0; k < n; ++k) {
        const double *v = dx + 6 * k, *Rk = R + 9 * k, *tk = t + 3 * k;
        const double cr = cos(v[3]), sr = sin(v[3]), cp = cos(v[4]), sp = sin(v[4]), cy = cos(v[5]), sy = sin(v[5]);
        const double dR[3][3] = {{cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr},
                                 {sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr},
                                 {-sp, cp * sr, cp * cr}};
        double X[3][3];
        for (int r = 0; r < 3; ++r) {
            for (int c = 0; c < 3; ++c)
                X[r][c] = dR[r][0] * Rk[c] + dR[r][1] * Rk[3 + c] + dR[r][2] * Rk[6 + c];
            t_out[3 * k + r] = dR[r][0] * tk[0] + dR[r][1] * tk[1] + dR[r][2] * tk[2] + v[r];
        }
        double det_first = 0.0, gram_error = 1.0;
        for (int64_t it = 0; it < max_iterations; ++it) {
            const double det = polar_step(X, &gram_error);
            if (it == 0)
                det_first = det;
            if (gram_error < 1e-12)
                break;
        }
        bad[k] = !(gram_error < 1e-12) || !(det_first > 0.0);
        flagged += bad[k];
        for (int r = 0; r < 3; ++r)
            for (int c = 0; c < 3; ++c)
                R_out[9 * k + 3 * r + c] = X[r][c];
    }
    return flagged;
}

/* X <- X v2t_quat(dx) (standard_error.retract, g2o's VertexSE3::oplusImpl): dx = (dt, q_v), q_w =
 * sqrt(1 - |q_v|^2); a vector part of norm > 1 is normalised (q_w = 0), or with g2o_compatible the identity
 * rotation (se3.v2t_quat). The quaternion is normalised before its matrix is formed, as se3.quat_to_rotmat.
 * R' = R dR, t' = t + R dt. */
void pgo_standard_retract(int64_t n, const double *R, const double *t, const double *dx, int64_t g2o_compatible,
                          double *R_out, double *t_out)
{
    for (int64_t k = 0; k < n; ++k) {
        const double *v = dx + 6 * k, *Rk = R + 9 * k, *tk = t + 3 * k;
        double x = v[3], y = v[4], z = v[5], w;
        const double n2 = x * x + y * y + z * z;
        if (n2 <= 1.0) {
            w = sqrt(1.0 - n2);
        } else if (g2o_compatible) {
            x = y = z = 0.0;
            w = 1.0;
        } else {
            const double norm = sqrt(n2);
            x /= norm, y /= norm, z /= norm;
            w = 0.0;
        }
        const double norm = sqrt(x * x + y * y + z * z + w * w);
        x /= norm, y /= norm, z /= norm, w /= norm;
        const double dR[3][3] = {{1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)},
                                 {2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)},
                                 {2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)}};
        for (int r = 0; r < 3; ++r) {
            for (int c = 0; c < 3; ++c)
                R_out[9 * k + 3 * r + c] = Rk[3 * r] * dR[0][c] + Rk[3 * r + 1] * dR[1][c] + Rk[3 * r + 2] * dR[2][c];
            t_out[3 * k + r] = tk[r] + Rk[3 * r] * v[0] + Rk[3 * r + 1] * v[1] + Rk[3 * r + 2] * v[2];
        }
    }
}

/* How many of index[0..m) lie outside [0, n): the wrappers' check before a kernel gathers by them. */
int64_t pgo_indices_outside(int64_t m, const int64_t *index, int64_t n)
{
    int64_t outside = 0;
    for (int64_t k = 0; k < m; ++k)
        outside += (uint64_t)index[k] >= (uint64_t)n;
    return outside;
}

/* H_ii = J_i^T Omega J_i, H_jj = J_j^T Omega J_j, H_ij = J_i^T Omega J_j, g_i = J_i^T Omega e, g_j = J_j^T Omega e
 * per edge for the standard error (solver._Problem.linear_system_at), with standard_error.jacobians:
 * J_j = [[R_E, 0], [0, w I + [v]_x]], J_i = [[-R_Z^T, 2 R_Z^T [t_A]_x], [0, ([v]_x - w I) R_Z^T]],
 * q_E = (v, w). Inputs per edge: t_A (3), R_E (3x3), q_E (4), R_Z (3x3), Omega (6x6), e (6). */
struct standard_blocks_args {
    const double *tA, *RE, *q, *ZR, *omega, *e;
    double *H_ii, *H_jj, *H_ij, *g_i, *g_j;
    int64_t m;
};

/* The five blocks of one edge: t_A (3), R_E (3x3), q_E (4), R_Z (3x3), Omega (6x6), e (6) in; H_ii, H_jj, H_ij
 * (6x6, row-major), g_i, g_j (6) out. */
static inline void standard_normal_one(const double *t, const double *E, const double *qk, const double *Z,
                                       const double *O, const double *ek, double *Hii, double *Hjj, double *Hij,
                                       double *gi_out, double *gj_out)
{
    const double v0 = qk[0], v1 = qk[1], v2 = qk[2], w = qk[3];
    const double V[3][3] = {{0.0, -v2, v1}, {v2, 0.0, -v0}, {-v1, v0, 0.0}};
    const double Tx[3][3] = {{0.0, -t[2], t[1]}, {t[2], 0.0, -t[0]}, {-t[1], t[0], 0.0}};
    double Zt[3][3];
    for (int r = 0; r < 3; ++r)
        for (int c = 0; c < 3; ++c)
            Zt[r][c] = Z[3 * c + r];
    double Ji[6][6] = {{0.0}}, Jj[6][6] = {{0.0}};
    for (int r = 0; r < 3; ++r)
        for (int c = 0; c < 3; ++c) {
            Jj[r][c] = E[3 * r + c];
            Jj[3 + r][3 + c] = w * (r == c) + V[r][c];
            Ji[r][c] = -Zt[r][c];
            double zt = 0.0, vz = 0.0;
            for (int u = 0; u < 3; ++u) {
                zt += Zt[r][u] * Tx[u][c];
                vz += (V[r][u] - w * (r == u)) * Zt[u][c];
            }
            Ji[r][3 + c] = 2.0 * zt;
            Ji[3 + r][3 + c] = vz;
        }
    double OJi[6][6], OJj[6][6];
    for (int r = 0; r < 6; ++r)
        for (int c = 0; c < 6; ++c) {
            double si = 0.0, sj = 0.0;
            for (int u = 0; u < 6; ++u) {
                si += O[6 * r + u] * Ji[u][c];
                sj += O[6 * r + u] * Jj[u][c];
            }
            OJi[r][c] = si, OJj[r][c] = sj;
        }
    for (int a = 0; a < 6; ++a) {
        for (int b = 0; b < 6; ++b) {
            double sii = 0.0, sjj = 0.0, sij = 0.0;
            for (int u = 0; u < 6; ++u) {
                sii += Ji[u][a] * OJi[u][b];
                sjj += Jj[u][a] * OJj[u][b];
                sij += Ji[u][a] * OJj[u][b];
            }
            Hii[6 * a + b] = sii, Hjj[6 * a + b] = sjj, Hij[6 * a + b] = sij;
        }
        double gi = 0.0, gj = 0.0;
        for (int u = 0; u < 6; ++u) {
            gi += ek[u] * OJi[u][a];
            gj += ek[u] * OJj[u][a];
        }
        gi_out[a] = gi, gj_out[a] = gj;
    }
}

static void standard_normal_part(void *data, int half)
{
    const struct standard_blocks_args *s = data;
    int64_t lo, hi;
    half_range(s->m, half, &lo, &hi);
    for (int64_t k = lo; k < hi; ++k)
        standard_normal_one(s->tA + 3 * k, s->RE + 9 * k, s->q + 4 * k, s->ZR + 9 * k, s->omega + 36 * k, s->e + 6 * k,
                            s->H_ii + 36 * k, s->H_jj + 36 * k, s->H_ij + 36 * k, s->g_i + 6 * k, s->g_j + 6 * k);
}

/* The five blocks per edge, the two halves of the edges on two threads when parallel != 0 (run_halves). */
void pgo_standard_normal_blocks(int64_t m, const double *tA, const double *RE, const double *q, const double *ZR,
                                const double *omega, const double *e, double *H_ii, double *H_jj, double *H_ij,
                                double *g_i, double *g_j, int64_t parallel)
{
    struct standard_blocks_args args = {tA, RE, q, ZR, omega, e, H_ii, H_jj, H_ij, g_i, g_j, m};
    run_halves(standard_normal_part, &args, parallel);
}

/* The assembly of per-edge blocks into H's lower CSC values and the gradient (normal_equations.assemble): per edge
 * its free vertex indices a, b (-1: gauge), its off-diagonal block o (-1: none) and whether H_ij lands in it
 * transposed; diag_start / off_start (per block, 6) where each block column starts in values. A diagonal block's
 * entry (r >= c, c) is at diag_start[c] + r - c, an off-diagonal block's (r, c) at off_start[c] + r. signs: of
 * H_ii, H_jj, H_ij, g_i, g_j. Edges are added in order (the numpy path's sparse operators add block kind by block
 * kind: the same sums to rounding). */
static inline void assemble_diagonal_one(int64_t a, int64_t b, const int64_t *diag_start, const double *Hii,
                                         const double *Hjj, const double *gi, const double *gj, const double *signs,
                                         double *values, double *gradient)
{
    const int64_t vertex[2] = {a, b};
    const double *diagonal[2] = {Hii, Hjj}, *vector[2] = {gi, gj};
    for (int side = 0; side < 2; ++side) {
        if (vertex[side] < 0)
            continue;
        const int64_t *start = diag_start + 6 * vertex[side];
        const double *H = diagonal[side], sign = signs[side];
        for (int c = 0; c < 6; ++c)
            for (int r = c; r < 6; ++r)
                values[start[c] + r - c] += sign * H[6 * r + c];
        for (int r = 0; r < 6; ++r)
            gradient[6 * vertex[side] + r] += signs[3 + side] * vector[side][r];
    }
}

static inline void assemble_off_one(int64_t off, uint8_t transposed, const int64_t *off_start, const double *Hij,
                                    double sign, double *values)
{
    if (off < 0)
        return;
    const int64_t *start = off_start + 6 * off;
    if (transposed) {
        for (int r = 0; r < 6; ++r)
            for (int c = 0; c < 6; ++c)
                values[start[r] + c] += sign * Hij[6 * r + c];
    } else {
        for (int c = 0; c < 6; ++c)
            for (int r = 0; r < 6; ++r)
                values[start[c] + r] += sign * Hij[6 * r + c];
    }
}

/* The diagonal blocks and gradient entries touch other values than the off-diagonal blocks: the two can be added
 * by two threads, each entry still in edge order (the same bits as one pass). */
static inline void assemble_one(int64_t a, int64_t b, int64_t off, uint8_t transposed, const int64_t *diag_start,
                                const int64_t *off_start, const double *Hii, const double *Hjj, const double *Hij,
                                const double *gi, const double *gj, const double *signs, double *values,
                                double *gradient)
{
    assemble_diagonal_one(a, b, diag_start, Hii, Hjj, gi, gj, signs, values, gradient);
    assemble_off_one(off, transposed, off_start, Hij, signs[2], values);
}

struct assemble_args {
    const int64_t *a, *b, *off;
    const uint8_t *transposed;
    const int64_t *diag_start, *off_start;
    const double *Hii, *Hjj, *Hij, *gi, *gj, *signs;
    double *values, *gradient;
    int64_t m;
};

/* half 0: the diagonal blocks and the gradient, half 1: the off-diagonal blocks (assemble_one). */
static void assemble_part(void *data, int half)
{
    const struct assemble_args *n = data;
    if (half == 0) {
        for (int64_t k = 0; k < n->m; ++k)
            assemble_diagonal_one(n->a[k], n->b[k], n->diag_start, n->Hii + 36 * k, n->Hjj + 36 * k, n->gi + 6 * k,
                                  n->gj + 6 * k, n->signs, n->values, n->gradient);
    } else {
        for (int64_t k = 0; k < n->m; ++k)
            assemble_off_one(n->off[k], n->transposed[k], n->off_start, n->Hij + 36 * k, n->signs[2], n->values);
    }
}

void pgo_assemble_blocks(int64_t m, const int64_t *a, const int64_t *b, const int64_t *off, const uint8_t *transposed,
                         const int64_t *diag_start, const int64_t *off_start, const double *Hii, const double *Hjj,
                         const double *Hij, const double *gi, const double *gj, const double *signs, double *values,
                         double *gradient, int64_t parallel)
{
    if (!parallel) {  /* one pass: each edge's data read once */
        for (int64_t k = 0; k < m; ++k)
            assemble_one(a[k], b[k], off[k], transposed[k], diag_start, off_start, Hii + 36 * k, Hjj + 36 * k,
                         Hij + 36 * k, gi + 6 * k, gj + 6 * k, signs, values, gradient);
        return;
    }
    struct assemble_args args = {a, b, off, transposed, diag_start, off_start, Hii, Hjj, Hij, gi, gj, signs,
                                 values, gradient, m};
    run_halves(assemble_part, &args, 1);
}

/* pgo_chordal_normal_blocks and pgo_assemble_blocks (the chordal error's J_i = -J_j: H_ii = H_jj = A,
 * H_ij = -A, b_i = -g, b_j = g). Serial: in one pass, without the (m,6,6) stack of A in between. parallel != 0
 * (and the runtime set): the blocks of the two halves of the edges into A_stack (m,6,6) / g_stack (m,6) on two
 * threads, then the diagonal blocks and gradient on one and the off-diagonal blocks on the other. The same
 * arithmetic and, per entry, the same order either way: the same bits as the two calls. */
struct normal_args {
    const int64_t *edge_i, *edge_j;
    const double *R, *t, *e, *omega;
    double *A, *g;
    int64_t m;
};

static const double PAIR_SIGNS[5] = {1.0, 1.0, -1.0, -1.0, 1.0};

static void normal_blocks_part(void *data, int half)
{
    const struct normal_args *n = data;
    int64_t lo, hi;
    half_range(n->m, half, &lo, &hi);
    for (int64_t k = lo; k < hi; ++k)
        chordal_normal_one(n->R + 9 * n->edge_i[k], n->R + 9 * n->edge_j[k], n->t + 3 * n->edge_j[k],
                           n->omega + 144 * k, n->e + 12 * k, n->A + 36 * k, n->g + 6 * k);
}

void pgo_chordal_normal_assemble(int64_t m, const int64_t *edge_i, const int64_t *edge_j, const double *R,
                                 const double *t, const double *e, const double *omega, const int64_t *a,
                                 const int64_t *b, const int64_t *off, const uint8_t *transposed,
                                 const int64_t *diag_start, const int64_t *off_start, double *values, double *gradient,
                                 double *A_stack, double *g_stack, int64_t parallel)
{
    if (parallel && parallel_available()) {
        struct normal_args n = {edge_i, edge_j, R, t, e, omega, A_stack, g_stack, m};
        run_halves(normal_blocks_part, &n, 1);
        struct assemble_args assemble = {a, b, off, transposed, diag_start, off_start, A_stack, A_stack, A_stack,
                                         g_stack, g_stack, PAIR_SIGNS, values, gradient, m};
        run_halves(assemble_part, &assemble, 1);
        return;
    }
    for (int64_t k = 0; k < m; ++k) {
        double A[36], g[6];
        chordal_normal_one(R + 9 * edge_i[k], R + 9 * edge_j[k], t + 3 * edge_j[k], omega + 144 * k, e + 12 * k, A, g);
        assemble_one(a[k], b[k], off[k], transposed[k], diag_start, off_start, A, A, A, g, g, PAIR_SIGNS, values,
                     gradient);
    }
}

/* ------------------------------------------------------------------------------------------- small graphs, dense
 * A graph whose normal equations have at most linear_solver.DENSE_UP_TO unknowns costs the solver a few microseconds
 * of arithmetic an iteration and tens of microseconds of calls from Python, one a kernel: its chordal initialisation
 * and its Gauss-Newton iterations run here whole, on dense systems (solver._run_dense, initialization.py). */

/* In-place Cholesky A = L L^T of a symmetric positive definite dim x dim row-major matrix: its lower triangle is read
 * and L written over it. Returns 0, or the order of the first leading minor that is not positive definite (LAPACK
 * potrf's info, as linear_solver.DenseCholeskySolver reports it). */
static int64_t dense_cholesky(int64_t dim, double *A)
{
    for (int64_t j = 0; j < dim; ++j) {
        double *Aj = A + dim * j;
        double d = Aj[j];
        for (int64_t k = 0; k < j; ++k)
            d -= Aj[k] * Aj[k];
        if (!(d > 0.0))
            return j + 1;
        d = sqrt(d);
        Aj[j] = d;
        for (int64_t i = j + 1; i < dim; ++i) {
            double *Ai = A + dim * i;
            double v = Ai[j];
            for (int64_t k = 0; k < j; ++k)
                v -= Ai[k] * Aj[k];
            Ai[j] = v / d;
        }
    }
    return 0;
}

/* x <- (L L^T)^-1 x for the factor of dense_cholesky; x is dim x columns, row-major. */
static void dense_cholesky_solve(int64_t dim, const double *L, int64_t columns, double *x)
{
    for (int64_t i = 0; i < dim; ++i)
        for (int64_t c = 0; c < columns; ++c) {
            double v = x[columns * i + c];
            for (int64_t k = 0; k < i; ++k)
                v -= L[dim * i + k] * x[columns * k + c];
            x[columns * i + c] = v / L[dim * i + i];
        }
    for (int64_t i = dim - 1; i >= 0; --i)
        for (int64_t c = 0; c < columns; ++c) {
            double v = x[columns * i + c];
            for (int64_t k = i + 1; k < dim; ++k)
                v -= L[dim * k + i] * x[columns * k + c];
            x[columns * i + c] = v / L[dim * i + i];
        }
}

/* H[3a.., 3b..] += sign * B (transposed: B^T) for the 3x3 block B of a dense matrix with dim columns. */
static inline void add_block3(double *H, int64_t dim, int64_t a, int64_t b, const double B[3][3], double sign,
                              int transposed)
{
    for (int r = 0; r < 3; ++r)
        for (int c = 0; c < 3; ++c)
            H[dim * (3 * a + r) + 3 * b + c] += sign * (transposed ? B[c][r] : B[r][c]);
}

/* The chordal initialisation (initialization.chordal_initialization) with both stages' 3F x 3F systems dense:
 * free_index (n) the free vertex's block (-1: held at its value in R, t); ZR (m,3,3), Zt (m,3), omega (m,6,6) the
 * measurements and their information; R (n,3,3), t (n,3) the held poses in, the free ones written. work: 9F^2 + 9F
 * doubles. Returns 0; 1 / 2 when the rotation / translation system is not positive definite (*order: potrf's info);
 * 3 when a free vertex's relaxed rotation has no polar factor of positive determinant by Newton's iteration (R and t
 * then partly written: the caller takes the SVD path). */
int64_t pgo_dense_chordal_initialization(int64_t n, int64_t m, const int64_t *edge_i, const int64_t *edge_j,
                                         const int64_t *free_index, int64_t F, const double *ZR, const double *Zt,
                                         const double *omega, double *R, double *t, double *work, int64_t *order)
{
    const int64_t dim = 3 * F;
    double *H = work, *x = work + dim * dim;
    /* stage 1: sum_e w ||Y_j - Z^T Y_i||^2 over Y = R^T, w = trace(Omega_qq) / 3: H_ii = H_jj = w I, H_ij = -w Z,
     * a held vertex's term on the right-hand side */
    for (int64_t k = 0; k < dim * dim + 3 * dim; ++k)
        work[k] = 0.0;
    for (int64_t k = 0; k < m; ++k) {
        const double *O = omega + 36 * k, *Zk = ZR + 9 * k;
        const double w = (O[21] + O[28] + O[35]) / 3.0;
        const int64_t i = edge_i[k], j = edge_j[k], a = free_index[i], b = free_index[j];
        double C[3][3];
        for (int r = 0; r < 3; ++r)
            for (int c = 0; c < 3; ++c)
                C[r][c] = -w * Zk[3 * r + c];
        for (int r = 0; r < 3; ++r) {
            if (a >= 0)
                H[dim * (3 * a + r) + 3 * a + r] += w;
            if (b >= 0)
                H[dim * (3 * b + r) + 3 * b + r] += w;
        }
        if (a >= 0 && b >= 0) {
            add_block3(H, dim, a, b, C, 1.0, 0);
            add_block3(H, dim, b, a, C, 1.0, 1);
        } else if (b >= 0 || a >= 0) {  /* -C^T Y_i into b's rows, or -C Y_j into a's (Y = R^T of the held one) */
            const int64_t row = b >= 0 ? b : a;
            const double *Rh = R + 9 * (b >= 0 ? i : j);
            for (int r = 0; r < 3; ++r)
                for (int c = 0; c < 3; ++c) {
                    double v = 0.0;
                    for (int u = 0; u < 3; ++u)
                        v += (b >= 0 ? C[u][r] : C[r][u]) * Rh[3 * c + u];
                    x[3 * (3 * row + r) + c] -= v;
                }
        }
    }
    if ((*order = dense_cholesky(dim, H)) != 0)
        return 1;
    dense_cholesky_solve(dim, H, 3, x);
    for (int64_t v = 0; v < n; ++v) {
        const int64_t a = free_index[v];
        if (a < 0)
            continue;
        double X[3][3], gram_error = 1.0, det_first = 0.0;
        for (int r = 0; r < 3; ++r)
            for (int c = 0; c < 3; ++c)
                X[r][c] = x[3 * (3 * a + c) + r];  /* Y^T */
        /* to the polar factor: Newton's iteration until orthonormal to 1e-12, then one more step (quadratic
         * convergence: to rounding), so that it is the SVD projection's rotation (se3.project_to_so3) to rounding */
        int converged = 0;
        for (int it = 0; it < 60 && converged < 2; ++it) {
            const double det = polar_step(X, &gram_error);
            if (it == 0)
                det_first = det;
            converged += converged || gram_error < 1e-12;
        }
        if (converged < 2 || !(det_first > 0.0))
            return 3;
        for (int r = 0; r < 3; ++r)
            for (int c = 0; c < 3; ++c)
                R[9 * v + 3 * r + c] = X[r][c];
    }
    /* stage 2: sum_e r^T W r, r = t_j - t_i - R_i Z_t, W = R_i Omega_tt R_i^T: H_ii = H_jj = W, H_ij = -W */
    for (int64_t k = 0; k < dim * dim + dim; ++k)
        work[k] = 0.0;
    for (int64_t k = 0; k < m; ++k) {
        const double *O = omega + 36 * k, *Zk = Zt + 3 * k;
        const int64_t i = edge_i[k], j = edge_j[k], a = free_index[i], b = free_index[j];
        if (a < 0 && b < 0)
            continue;
        const double *Ri = R + 9 * i;
        double RO[3][3], W[3][3], d[3], Wd[3];
        for (int r = 0; r < 3; ++r) {
            d[r] = Ri[3 * r] * Zk[0] + Ri[3 * r + 1] * Zk[1] + Ri[3 * r + 2] * Zk[2];
            for (int c = 0; c < 3; ++c)
                RO[r][c] = Ri[3 * r] * O[c] + Ri[3 * r + 1] * O[6 + c] + Ri[3 * r + 2] * O[12 + c];
        }
        for (int r = 0; r < 3; ++r)
            for (int c = 0; c < 3; ++c)
                W[r][c] = RO[r][0] * Ri[3 * c] + RO[r][1] * Ri[3 * c + 1] + RO[r][2] * Ri[3 * c + 2];
        for (int r = 0; r < 3; ++r)
            Wd[r] = W[r][0] * d[0] + W[r][1] * d[1] + W[r][2] * d[2];
        const double *ti = t + 3 * i, *tj = t + 3 * j;
        if (a >= 0) {
            add_block3(H, dim, a, a, W, 1.0, 0);
            for (int r = 0; r < 3; ++r)
                x[3 * a + r] -= Wd[r];
        }
        if (b >= 0) {
            add_block3(H, dim, b, b, W, 1.0, 0);
            for (int r = 0; r < 3; ++r)
                x[3 * b + r] += Wd[r];
        }
        if (a >= 0 && b >= 0) {
            add_block3(H, dim, a, b, W, -1.0, 0);
            add_block3(H, dim, b, a, W, -1.0, 1);
        } else if (b >= 0) {  /* -C^T t_i = W^T t_i */
            for (int r = 0; r < 3; ++r)
                x[3 * b + r] += W[0][r] * ti[0] + W[1][r] * ti[1] + W[2][r] * ti[2];
        } else {  /* -C t_j = W t_j */
            for (int r = 0; r < 3; ++r)
                x[3 * a + r] += W[r][0] * tj[0] + W[r][1] * tj[1] + W[r][2] * tj[2];
        }
    }
    if ((*order = dense_cholesky(dim, H)) != 0)
        return 2;
    dense_cholesky_solve(dim, H, 1, x);
    for (int64_t v = 0; v < n; ++v)
        if (free_index[v] >= 0)
            for (int r = 0; r < 3; ++r)
                t[3 * v + r] = x[3 * free_index[v] + r];
    return 0;
}

/* A small graph's Gauss-Newton run (solver._run_dense): the graph, both errors' measurements and information, the
 * free vertices' block index (-1: held) and two estimate slots, each with the per-edge state its evaluation leaves
 * (solver._State: relative poses, residuals and, for the standard error, R_E and q_E). accel.DenseProblem builds it
 * and owns every array; the layout is mirrored there (pgo_dense_problem_size checks it). */
struct dense_problem {
    int64_t n, m, dim;
    const int64_t *edge_i, *edge_j, *free_index;
    const double *Z_flat, *omega12, *ZR, *Zt, *omega6;
    int64_t g2o_compatible;
    double *H, *gradient, *dx, *dx_vertex;       /* dim x dim, dim, dim, (n,6) */
    double *R[2], *t[2];                         /* (n,3,3), (n,3) */
    double *RA[2], *tA[2], *e[2], *RE[2], *q[2]; /* (m,9), (m,3), (m,12) or (m,6), (m,9), (m,4) */
    uint8_t *slow, *bad;                         /* (m), (n) */
};

int64_t pgo_dense_problem_size(void) { return (int64_t)sizeof(struct dense_problem); }

enum { DENSE_OK = 0, DENSE_NOT_POSITIVE_DEFINITE = 1, DENSE_GENERAL = 2, DENSE_NOT_FINITE = 3 };

static double seconds_now(void)
{
    struct timespec now;
    clock_gettime(CLOCK_MONOTONIC, &now);
    return (double)now.tv_sec + 1e-9 * (double)now.tv_nsec;
}

/* The evaluation of slot s (solver._Problem.evaluate) with the chordal (kind 0) or standard (1) error: out[0] its
 * chi2, out[1] the standard chi2. Returns DENSE_GENERAL when an edge's error rotation is 120 degrees or more (its
 * quaternion is the general routine's: the caller continues on the general path). */
int64_t pgo_dense_evaluate(const struct dense_problem *p, int64_t kind, int64_t s, double *out)
{
    double standard = 0.0;
    if (kind == 0) {
        out[0] = pgo_chordal_evaluate(p->m, p->edge_i, p->edge_j, p->R[s], p->t[s], p->Z_flat, p->omega12, p->ZR, p->Zt,
                                      p->omega6, p->RA[s], p->tA[s], p->e[s], p->slow, &standard, 0);
        out[1] = standard;
    } else {
        out[0] = out[1] = pgo_standard_evaluate(p->m, p->edge_i, p->edge_j, p->R[s], p->t[s], p->ZR, p->Zt, p->omega6,
                                                p->RA[s], p->tA[s], p->e[s], p->RE[s], p->q[s], p->slow, 0);
    }
    for (int64_t k = 0; k < p->m; ++k)
        if (p->slow[k])
            return DENSE_GENERAL;
    return DENSE_OK;
}

/* One Gauss-Newton iteration (solver._run's) from the evaluated slot `from`, whose chi2 is chi2, into slot 1 - from:
 * the dense H and gradient, H dx = -b, the retraction and the evaluation of the new estimate. out: [0] the step's
 * model chi2 (chi2 + b.dx), [1] the new chi2, [2] the new standard chi2, [3] |dx|, [4] 1 if dx is finite (else
 * nothing after it is computed), [5] [6] [7] the seconds of the linear system, the factorisation and the solve.
 * Returns DENSE_OK; DENSE_NOT_POSITIVE_DEFINITE (out[0]: potrf's info); DENSE_NOT_FINITE (the linear system);
 * DENSE_GENERAL (a retraction Newton's iteration did not make orthonormal, or an edge the new evaluation leaves to
 * the general routine): the caller redoes the iteration on the general path. */
int64_t pgo_dense_step(const struct dense_problem *p, int64_t kind, int64_t from, double chi2, double *out)
{
    const int64_t dim = p->dim, to = 1 - from;
    const double *R = p->R[from], *t = p->t[from], *e = p->e[from];
    double *H = p->H, *b = p->gradient;
    const double start = seconds_now();
    for (int64_t k = 0; k < dim * dim; ++k)
        H[k] = 0.0;
    for (int64_t k = 0; k < dim; ++k)
        b[k] = 0.0;
    for (int64_t k = 0; k < p->m; ++k) {
        const int64_t i = p->edge_i[k], j = p->edge_j[k], a = p->free_index[i], c = p->free_index[j];
        if (a < 0 && c < 0)
            continue;
        double Hii[36], Hjj[36], Hij[36], gi[6], gj[6];
        if (kind == 0) {  /* J_i = -J_j: H_ii = H_jj = A, H_ij = -A, b_i = -g, b_j = g */
            chordal_normal_one(R + 9 * i, R + 9 * j, t + 3 * j, p->omega12 + 144 * k, e + 12 * k, Hii, gj);
            for (int u = 0; u < 36; ++u)
                Hjj[u] = Hii[u], Hij[u] = -Hii[u];
            for (int u = 0; u < 6; ++u)
                gi[u] = -gj[u];
        } else {
            standard_normal_one(p->tA[from] + 3 * k, p->RE[from] + 9 * k, p->q[from] + 4 * k, p->ZR + 9 * k,
                                p->omega6 + 36 * k, e + 6 * k, Hii, Hjj, Hij, gi, gj);
        }
        for (int r = 0; r < 6; ++r)
            for (int s = 0; s < 6; ++s) {
                if (a >= 0)
                    H[dim * (6 * a + r) + 6 * a + s] += Hii[6 * r + s];
                if (c >= 0)
                    H[dim * (6 * c + r) + 6 * c + s] += Hjj[6 * r + s];
                if (a >= 0 && c >= 0) {
                    H[dim * (6 * a + r) + 6 * c + s] += Hij[6 * r + s];
                    H[dim * (6 * c + s) + 6 * a + r] += Hij[6 * r + s];
                }
            }
        for (int r = 0; r < 6; ++r) {
            if (a >= 0)
                b[6 * a + r] += gi[r];
            if (c >= 0)
                b[6 * c + r] += gj[r];
        }
    }
    for (int64_t k = 0; k < dim * dim; ++k)
        if (!isfinite(H[k]))
            return DENSE_NOT_FINITE;
    for (int64_t k = 0; k < dim; ++k)
        if (!isfinite(b[k]))
            return DENSE_NOT_FINITE;
    const double linearised = seconds_now();
    const int64_t info = dense_cholesky(dim, H);
    const double factorised = seconds_now();
    out[5] = linearised - start, out[6] = factorised - linearised;
    if (info != 0) {
        out[0] = (double)info;
        return DENSE_NOT_POSITIVE_DEFINITE;
    }
    double model = chi2, norm2 = 0.0;
    int finite = 1;
    for (int64_t k = 0; k < dim; ++k)
        p->dx[k] = -b[k];
    dense_cholesky_solve(dim, H, 1, p->dx);
    out[7] = seconds_now() - factorised;
    for (int64_t k = 0; k < dim; ++k) {
        model += b[k] * p->dx[k];
        norm2 += p->dx[k] * p->dx[k];
        finite &= isfinite(p->dx[k]) != 0;
    }
    out[0] = model, out[3] = sqrt(norm2), out[4] = finite;
    out[1] = out[2] = NAN;
    int64_t code = DENSE_OK;
    if (finite) {
        for (int64_t v = 0; v < p->n; ++v)
            for (int r = 0; r < 6; ++r)
                p->dx_vertex[6 * v + r] = p->free_index[v] >= 0 ? p->dx[6 * p->free_index[v] + r] : 0.0;
        if (kind == 0) {
            if (pgo_chordal_retract(p->n, R, t, p->dx_vertex, 3, p->R[to], p->t[to], p->bad))
                code = DENSE_GENERAL;
        } else {
            pgo_standard_retract(p->n, R, t, p->dx_vertex, p->g2o_compatible, p->R[to], p->t[to]);
        }
        if (code == DENSE_OK)
            code = pgo_dense_evaluate(p, kind, to, out + 1);
    }
    return code;
}

/* The first 16 hex digits of this file's sha256 when it was built (setup.py defines it): kernels.py compares it
 * with the source beside the library, so a build older than its source is not used silently. */
#ifndef PGO_KERNELS_SOURCE_STAMP
#define PGO_KERNELS_SOURCE_STAMP "unstamped"
#endif

const char *pgo_source_stamp(void) { return PGO_KERNELS_SOURCE_STAMP; }

/* An importable (empty) module, so that setuptools builds this file as an ordinary extension. */
static struct PyModuleDef kernels_module = {PyModuleDef_HEAD_INIT, "_kernels", NULL, -1, NULL};

PyMODINIT_FUNC PyInit__kernels(void) { return PyModule_Create(&kernels_module); }
