// The line residual's normal equations per stage and the damped, limit-penalized solves
// (torchtrack/fit/tracker.py: Tracker.normal_systems, torchtrack/fit/solver.py, torchtrack/fit/stages.py).
#include "common.h"

namespace {

// The normal equations of the line residual, per stage (torchtrack/fit/tracker.py: Tracker.linearize's
// rows, then solver.normal_equations or stages.staged_step's products): for each hypothesis and
// stage s, F_s = sum over its parts' samples of w [r; t] [r; t]^T, (D + 1) x (D + 1), with the row
// r_d = a . v_d + (x x a) . w_d of DOF d's twist (v, w) in the sample's camera frame (zero where
// d does not move the sample's part), a = J^T n and x the camera-frame point, t the displacement.
// points, jtn (3, B, V, N) of which samples n0 .. n0 + Ni are the residual's; disp, weight
// (B, V, Ni); twists (B, 36, 6) world; R (V, 3, 3), Tr (V, 3); dofs (D,); moves (P, D) 0/1;
// part (Ni,); member (P, St) 0/1. Sums in double. Out F (B, St, D + 1, D + 1).
template <typename T>
void normal_systems(const T* points, const T* jtn, int64_t N, int64_t n0, int64_t Ni, const T* disp, const T* weight,
                    const T* twists, int64_t ND, const T* R, const T* Tr, const int64_t* dofs, int64_t D,
                    const uint8_t* moves, const int64_t* part, int64_t P, const uint8_t* member, int64_t St,
                    int64_t B, int64_t V, T* out, int64_t b0, int64_t b1) {
    const int64_t BVN = B * V * N, D1 = D + 1;
    std::vector<int64_t> cols(P * D), ncols(P);                    // per part: the DOFs that move it
    for (int64_t p = 0; p < P; ++p) {
        ncols[p] = 0;
        for (int64_t d = 0; d < D; ++d)
            if (moves[p * D + d]) cols[p * D + ncols[p]++] = d;
    }
    // sums per part first, over its own columns (dense and contiguous: no scatter per sample), the
    // target as its last column; then each part's block added to its stages' systems
    std::vector<int64_t> offset(P + 1, 0);
    for (int64_t p = 0; p < P; ++p) offset[p + 1] = offset[p] + (ncols[p] + 1) * (ncols[p] + 1);
    std::vector<double> A(offset[P]), F(St * D1 * D1), r(D + 1);
    std::vector<T> tw(D * 6);
    for (int64_t b = b0; b < b1; ++b) {
        std::fill(A.begin(), A.end(), 0.0);
        for (int64_t v = 0; v < V; ++v) {
            const T *Rv = R + v * 9, *Tv = Tr + v * 3;
            for (int64_t d = 0; d < D; ++d) {                      // the twists in this camera's frame
                const T* x = twists + (b * ND + dofs[d]) * 6;
                T Rx[3], Rw[3];
                for (int c = 0; c < 3; ++c) {
                    Rx[c] = Rv[c * 3] * x[0] + Rv[c * 3 + 1] * x[1] + Rv[c * 3 + 2] * x[2];
                    Rw[c] = Rv[c * 3] * x[3] + Rv[c * 3 + 1] * x[4] + Rv[c * 3 + 2] * x[5];
                }
                T* t = tw.data() + d * 6;
                t[0] = Rx[0] + (Tv[1] * Rw[2] - Tv[2] * Rw[1]);
                t[1] = Rx[1] + (Tv[2] * Rw[0] - Tv[0] * Rw[2]);
                t[2] = Rx[2] + (Tv[0] * Rw[1] - Tv[1] * Rw[0]);
                t[3] = Rw[0]; t[4] = Rw[1]; t[5] = Rw[2];
            }
            for (int64_t n = 0; n < Ni; ++n) {
                const int64_t k = (b * V + v) * Ni + n, i = (b * V + v) * N + n0 + n;
                const T w = weight[k];
                if (!(w != 0)) continue;                           // no edgel: contributes nothing
                const T px = points[i], py = points[BVN + i], pz = points[2 * BVN + i];
                const T ax = jtn[i], ay = jtn[BVN + i], az = jtn[2 * BVN + i];
                const T a6[6] = {ax, ay, az, py * az - pz * ay, pz * ax - px * az, px * ay - py * ax};
                const int64_t p = part[n], nc = ncols[p], n1 = nc + 1;
                const int64_t* cp = cols.data() + p * D;
                for (int64_t j = 0; j < nc; ++j) {
                    const T* t = tw.data() + cp[j] * 6;
                    r[j] = a6[0] * t[0] + a6[1] * t[1] + a6[2] * t[2] + a6[3] * t[3] + a6[4] * t[4] + a6[5] * t[5];
                }
                r[nc] = disp[k];
                double* Ap = A.data() + offset[p];
                for (int64_t j = 0; j <= nc; ++j) {
                    const double wr = double(w) * r[j];
                    double* row = Ap + j * n1;
                    for (int64_t l = j; l <= nc; ++l) row[l] += wr * r[l];
                }
            }
        }
        std::fill(F.begin(), F.end(), 0.0);
        for (int64_t p = 0; p < P; ++p) {
            const int64_t nc = ncols[p], n1 = nc + 1;
            const int64_t* cp = cols.data() + p * D;
            const double* Ap = A.data() + offset[p];
            for (int64_t s = 0; s < St; ++s) {
                if (!member[p * St + s]) continue;
                double* Fs = F.data() + s * D1 * D1;
                for (int64_t j = 0; j <= nc; ++j)
                    for (int64_t l = j; l <= nc; ++l) {
                        const int64_t cj = j < nc ? cp[j] : D, cl = l < nc ? cp[l] : D;   // cj <= cl: ascending
                        Fs[cj * D1 + cl] += Ap[j * n1 + l];
                    }
            }
        }
        for (int64_t s = 0; s < St; ++s) {                         // the upper triangle mirrored
            const double* Fs = F.data() + s * D1 * D1;
            T* o = out + (b * St + s) * D1 * D1;
            for (int64_t j = 0; j < D1; ++j)
                for (int64_t l = j; l < D1; ++l) o[j * D1 + l] = o[l * D1 + j] = T(Fs[j * D1 + l]);
        }
    }
}

// Cholesky factorization and solve of one symmetric positive definite system in place (A's
// lower triangle, D x D; g -> the solution); false where a pivot is not positive (LAPACK's
// potrf fails there too).
template <typename T>
bool cholesky_solve(T* A, T* g, int64_t D) {
    for (int64_t j = 0; j < D; ++j) {
        T d = A[j * D + j];
        for (int64_t k = 0; k < j; ++k) d -= A[j * D + k] * A[j * D + k];
        if (!(d > 0)) return false;
        d = std::sqrt(d);
        A[j * D + j] = d;
        for (int64_t i = j + 1; i < D; ++i) {
            T x = A[i * D + j];
            for (int64_t k = 0; k < j; ++k) x -= A[i * D + k] * A[j * D + k];
            A[i * D + j] = x / d;
        }
    }
    for (int64_t i = 0; i < D; ++i) {                              // L y = g
        T x = g[i];
        for (int64_t k = 0; k < i; ++k) x -= A[i * D + k] * g[k];
        g[i] = x / A[i * D + i];
    }
    for (int64_t i = D - 1; i >= 0; --i) {                         // L^T x = y
        T x = g[i];
        for (int64_t k = i + 1; k < D; ++k) x -= A[k * D + i] * g[k];
        g[i] = x / A[i * D + i];
    }
    return true;
}

// One damped Gauss-Newton step with limit penalties for one system (torchtrack/fit/solver.py:
// limit_penalty, then compute_delta): H (D, D) with row stride ld, g, th (D,); lower, upper (D,)
// -> x (D,); Hp, A (D * D) and gp (D) are scratch.
template <typename T>
void damped_one(const T* H, int64_t ld, const T* g, const T* th, const T* lower, const T* upper, int64_t D, T stiffness,
                T damping, T ridge, T* Hp, T* gp, T* A, T* x) {
    T mean = 0;
    for (int64_t i = 0; i < D; ++i)
        for (int64_t j = 0; j < D; ++j) Hp[i * D + j] = H[i * ld + j];
    for (int64_t d = 0; d < D; ++d) {
        const T viol = th[d] > upper[d] ? th[d] - upper[d] : (th[d] < lower[d] ? th[d] - lower[d] : T(0));
        const T mu = viol != 0 ? stiffness * (Hp[d * D + d] + 1) : T(0);
        Hp[d * D + d] += mu;
        gp[d] = g[d] + (-mu * viol);
        mean += Hp[d * D + d];
    }
    const T base = ridge * (1 + mean / T(D));
    bool ok = false;
    for (const T lam : {damping, 100 * damping}) {
        for (int64_t d = 0; d < D * D; ++d) A[d] = Hp[d];
        for (int64_t d = 0; d < D; ++d) {
            A[d * D + d] += lam * Hp[d * D + d] + base;
            x[d] = gp[d];
        }
        if ((ok = cholesky_solve(A, x, D))) break;
    }
    for (int64_t d = 0; d < D; ++d) x[d] = ok && std::isfinite(x[d]) ? x[d] : T(0);
}

// damped_one for B systems: H (B, D, D), g, theta (B, D) -> delta (B, D).
template <typename T>
void damped_step(const T* H, const T* g, const T* theta, const T* lower, const T* upper, int64_t B, int64_t D,
                 T stiffness, T damping, T ridge, T* delta) {
    std::vector<T> Hp(D * D), gp(D), A(D * D);
    for (int64_t b = 0; b < B; ++b)
        damped_one(H + b * D * D, D, g + b * D, theta + b * D, lower, upper, D, stiffness, damping, ridge, Hp.data(),
                   gp.data(), A.data(), delta + b * D);
}

// The stages' steps one after the other (torchtrack/fit/stages.py: solve_stages): F (B, St, D + 1,
// D + 1) each stage's normal equations over all D columns and the target; stage s solves its
// columns cols[start[s] .. start[s + 1]) from its own system, the target moved by the earlier
// stages' steps; theta (B, D); lower, upper (D,) -> delta (B, D) (0 outside every stage).
template <typename T>
void solve_stages(const T* F, const T* theta, const T* lower, const T* upper, int64_t B, int64_t D, int64_t St,
                  const int64_t* cols, const int64_t* start, T stiffness, T damping, T ridge, T* delta) {
    const int64_t D1 = D + 1;
    std::vector<T> H(D * D), g(D), th(D), lo(D), hi(D), x(D), Hp(D * D), gp(D), A(D * D);
    for (int64_t b = 0; b < B; ++b) {
        T* out = delta + b * D;
        for (int64_t d = 0; d < D; ++d) out[d] = 0;
        for (int64_t s = 0; s < St; ++s) {
            const T* Fs = F + (b * St + s) * D1 * D1;
            const int64_t* c = cols + start[s];
            const int64_t Ds = start[s + 1] - start[s];
            for (int64_t i = 0; i < Ds; ++i) {
                T gi = Fs[c[i] * D1 + D];
                for (int64_t r = 0; r < start[s]; ++r)             // t - J_r d_r of the earlier stages
                    gi -= Fs[c[i] * D1 + cols[r]] * out[cols[r]];
                g[i] = gi;
                for (int64_t j = 0; j < Ds; ++j) H[i * Ds + j] = Fs[c[i] * D1 + c[j]];
                th[i] = theta[b * D + c[i]];
                lo[i] = lower[c[i]];
                hi[i] = upper[c[i]];
            }
            damped_one(H.data(), Ds, g.data(), th.data(), lo.data(), hi.data(), Ds, stiffness, damping, ridge, Hp.data(),
                       gp.data(), A.data(), x.data());
            for (int64_t i = 0; i < Ds; ++i) out[c[i]] = x[i];
        }
    }
}

}  // namespace

// The C entry points, one per kernel and float type (T, suffix X).
#define EXPORTS(T, X)                                                                                                \
    void normal_systems_##X(const T* x, const T* a, int64_t N, int64_t n0, int64_t Ni, const T* d, const T* w,    \
                            const T* tw, int64_t ND, const T* R, const T* Tr, const int64_t* dofs, int64_t D,     \
                            const uint8_t* mv, const int64_t* part, int64_t P, const uint8_t* mb, int64_t St,    \
                            int64_t B, int64_t V, T* out, int64_t threads) {                                      \
        over_hypotheses(B, threads, [&](int64_t b0, int64_t b1) {                                                 \
            normal_systems(x, a, N, n0, Ni, d, w, tw, ND, R, Tr, dofs, D, mv, part, P, mb, St, B, V, out, b0, b1);\
        });                                                                                                        \
    }                                                                                                              \
    void damped_step_##X(const T* H, const T* g, const T* th, const T* lo, const T* hi, int64_t B, int64_t D,     \
                         double stiffness, double damping, double ridge, T* delta) {                              \
        damped_step(H, g, th, lo, hi, B, D, (T)stiffness, (T)damping, (T)ridge, delta);                           \
    }                                                                                                              \
    void solve_stages_##X(const T* F, const T* th, const T* lo, const T* hi, int64_t B, int64_t D, int64_t St,    \
                          const int64_t* cols, const int64_t* start, double stiffness, double damping,            \
                          double ridge, T* delta) {                                                               \
        solve_stages(F, th, lo, hi, B, D, St, cols, start, (T)stiffness, (T)damping, (T)ridge, delta);            \
    }

#define SIGNATURES(X) \
    TORCHTRACK_SIGNATURE(normal_systems_##X) \
    TORCHTRACK_SIGNATURE(damped_step_##X) \
    TORCHTRACK_SIGNATURE(solve_stages_##X)

TORCHTRACK_INSTANTIATE(EXPORTS, SIGNATURES)
