// The contour samples projected with their image normals and J^T n, and the outlines
// drawn for E_S (torchtrack/fit/contour.py).
#include "common.h"

namespace {

// [R | T] @ F for a shape frame F (4, 4) and a camera's Rv (3, 3), Tv (3): G (3 x 4) row-major, then
// the camera centre in the shape frame (3) -> G (15).
template <typename T>
inline void camera_from_shape(const T* F, const T* Rv, const T* Tv, T* G) {
    for (int r = 0; r < 3; ++r)
        for (int c = 0; c < 4; ++c)
            G[r * 4 + c] = Rv[r * 3] * F[c] + Rv[r * 3 + 1] * F[4 + c] + Rv[r * 3 + 2] * F[8 + c] + Tv[r] * F[12 + c];
    for (int j = 0; j < 3; ++j) G[12 + j] = -(G[j] * G[3] + G[4 + j] * G[7] + G[8 + j] * G[11]);
}

// An ellipsoid's contour point and tangent in its shape frame (torchtrack/fit/contour.py:
// _ellipsoid_local): semi-axes a (3), cos and sin of the angle along the contour, the camera
// centre (C0, C1, C2) in the shape frame -> L[0..5]; whether the camera is outside the ellipsoid.
template <typename T>
inline bool ellipsoid_local(const T* a, T co, T si, T C0, T C1, T C2, T* L) {
    const T y[3] = {C0 / a[0], C1 / a[1], C2 / a[2]};
    const T r2 = max_(y[0] * y[0] + y[1] * y[1] + y[2] * y[2], T(1e-12));
    const T inv = 1 / r2, radius = std::sqrt(max_(1 - inv, T(0))), s = std::sqrt(inv);
    const T d[3] = {y[0] * s, y[1] * s, y[2] * s};
    const T zf = T(0.9) - std::fabs(d[2]) > 0 ? T(1) : T(0), xf = 1 - zf;   // helper axis z, else x
    T e1[3] = {zf * d[1], xf * d[2] - zf * d[0], -xf * d[1]};
    const T l1 = std::sqrt(e1[0] * e1[0] + e1[1] * e1[1] + e1[2] * e1[2]);
    for (T& c : e1) c /= l1;
    const T e2[3] = {d[1] * e1[2] - d[2] * e1[1], d[2] * e1[0] - d[0] * e1[2], d[0] * e1[1] - d[1] * e1[0]};
    for (int c = 0; c < 3; ++c) {
        L[c] = a[c] * (y[c] * inv + radius * (e1[c] * co + e2[c] * si));
        L[3 + c] = a[c] * radius * (e2[c] * co - e1[c] * si);
    }
    return r2 > T(1 + 1e-9);
}

// OpenCV's distortion of normalized (x, y) by dist (5) = k1, k2, p1, p2, k3 -> (xd, yd).
template <typename T>
inline void distorted(T x, T y, const T* dv, T& xd, T& yd) {
    const T k1 = dv[0], k2 = dv[1], p1 = dv[2], p2 = dv[3], k3 = dv[4];
    const T xx = x * x, yy = y * y, xy = x * y, r2 = xx + yy;
    const T radial = 1 + r2 * (k1 + r2 * (k2 + r2 * k3));
    xd = x * radial + 2 * p1 * xy + p2 * (r2 + 2 * xx);
    yd = y * radial + 2 * p2 * xy + p1 * (r2 + 2 * yy);
}

// Outline points of parts for rendering (torchtrack/fit/contour.py: outline_points): a frustum's both
// end ellipses, given as shape-frame points, an ellipsoid's contour (n_pts angles, cos and sin) by
// the polar-plane construction; projected with distortion, points behind a camera clamped to 1 mm
// in front of it. frames (B, Pall, 4, 4); R (V, 3, 3), Tr (V, 3), K (V, 3, 3), dist (V, 5); parts
// (P,) indices into frames; local (P, M, 3) (frusta's rows); ell_axes (P, 3) semi-axes, 0 for a
// frustum; ecos, esin (M,). Out uv (B, V, P, M, 2).
template <typename T>
void outline_points(const T* frames, const T* R, const T* Tr, const T* K, const T* dist, const int64_t* parts,
                    const T* local, const T* ell_axes, const T* ecos, const T* esin, int64_t B, int64_t Pall,
                    int64_t P, int64_t V, int64_t M, T* uv) {
    T G[15], L[6];
    for (int64_t b = 0; b < B; ++b)
        for (int64_t v = 0; v < V; ++v) {
            const T *Kv = K + v * 9, *dv = dist + v * 5;
            for (int64_t p = 0; p < P; ++p) {
                camera_from_shape(frames + (b * Pall + parts[p]) * 16, R + v * 9, Tr + v * 3, G);
                const T* a = ell_axes + p * 3;
                T* o = uv + (((b * V + v) * P + p) * M) * 2;
                for (int64_t m = 0; m < M; ++m) {
                    const T* q = local + (p * M + m) * 3;
                    if (a[0] != 0) {
                        ellipsoid_local(a, ecos[m], esin[m], G[12], G[13], G[14], L);
                        q = L;
                    }
                    T pt[3];
                    for (int r = 0; r < 3; ++r) pt[r] = (G[r * 4] * q[0] + G[r * 4 + 1] * q[1] + G[r * 4 + 2] * q[2]) + G[r * 4 + 3];
                    const T iz = 1 / max_(pt[2], T(1e-3));
                    T xd, yd;
                    distorted(pt[0] * iz, pt[1] * iz, dv, xd, yd);
                    o[2 * m] = Kv[0] * xd + Kv[1] * yd + Kv[2];
                    o[2 * m + 1] = Kv[3] * xd + Kv[4] * yd + Kv[5];
                }
            }
        }
}

// Occluding contours, projection, image normals and J^T n of every sample of a SamplePlan
// (torchtrack/fit/contour.py: SamplePlan.camera_frame, _frustum, _ellipsoid_local, then
// Cameras.project_camera_frame, image_normals and PixelJacobian.apply_transposed).
// frames (B, P, 4, 4) shape frames; R (V, 3, 3), Tr (V, 3) world -> camera; K (V, 3, 3);
// dist (V, 5); part (N,); frustum rows (16, nf) as FRUSTUM_ROWS; is_gen (nf,); the ellipsoid
// samples' axes (3, N - nf), cos and sin (N - nf,). out (channels, B, V, N): camera-frame point (3),
// pixel (2), normal (2), J^T n (3) and, with 17 channels, the pixel Jacobian's factors M = K2 Jd
// row-major (4), normalized xy (2), 1/z (1) (written only where asked for); valid (B, V, N).
template <typename T>
void project_samples(const T* frames, const T* R, const T* Tr, const T* K, const T* dist, const int64_t* part,
                     const T* fr, const T* is_gen, const T* axes, const T* ecos, const T* esin, int64_t B, int64_t P,
                     int64_t V, int64_t N, int64_t nf, int64_t channels, T* out, uint8_t* valid, int64_t b0,
                     int64_t b1) {
    const int64_t E = N - nf, BVN = B * V * N;
    const T two_pi = T(2 * M_PI);
    std::vector<T> Gp(P * 15);                                     // per part: G (3 x 4), C (3)
    for (int64_t b = b0; b < b1; ++b)
        for (int64_t v = 0; v < V; ++v) {
            const T *Rv = R + v * 9, *Tv = Tr + v * 3, *Kv = K + v * 9, *dv = dist + v * 5;
            for (int64_t p = 0; p < P; ++p) camera_from_shape(frames + (b * P + p) * 16, Rv, Tv, Gp.data() + p * 15);
            const T k1 = dv[0], k2 = dv[1], p1 = dv[2], p2 = dv[3], k3 = dv[4];
            // a contour generator's angle is its part's and side's, a rim's arc its part's and end's:
            // computed once per run of samples
            int64_t gen_part = -1, rim_part = -1;
            T gen_key = 0, gen_co = 0, gen_si = 0, rim_key = 0, rim_phase = 0, rim_arc = 0;
            bool gen_ok = false, rim_ok = false;
            for (int64_t n = 0; n < N; ++n) {
                const T* G = Gp.data() + part[n] * 15;
                const T C0 = G[12], C1 = G[13], C2 = G[14];
                T L[7];                                            // shape frame: point, tangent, axis point's z
                bool ok;
                if (n < nf) {
                    const T* f = fr + n;
                    const T hb = f[0], ha = f[nf], abh = f[2 * nf], abk = f[3 * nf], cap_z = f[4 * nf],
                            cap_sign = f[5 * nf], gen_sign = f[6 * nf], rim_u = f[7 * nf], sa = f[8 * nf],
                            sb = f[9 * nf], sh = f[10 * nf], tx_cos = f[11 * nf], tx_sin = f[12 * nf],
                            ty_cos = f[13 * nf], ty_sin = f[14 * nf], tz = f[15 * nf];
                    const T gen = is_gen[n];
                    T co, si;
                    if (gen != 0 && part[n] == gen_part && gen_sign == gen_key) {
                        co = gen_co; si = gen_si; ok = gen_ok;             // the same ruling as the last sample
                    } else if (gen == 0 && part[n] == rim_part && cap_sign == rim_key) {
                        const T phi = rim_phase + rim_u * rim_arc;         // the same rim as the last sample
                        ok = rim_ok;
                        co = std::cos(phi);
                        si = std::sin(phi);
                    } else {
                        const T A = hb * C0, Bq = ha * C1, Rn = std::sqrt(A * A + Bq * Bq);
                        const T ratio = (abh + abk * C2) / max_(Rn, T(1e-12));
                        const T ca = min_(max_(ratio, T(-1)), T(1));   // cos(alpha)
                        if (gen != 0) {
                            // phi = phi0 + gen_sign alpha by the angle sum (no trigonometric calls):
                            // cos, sin phi0 = (A, Bq) / R, sin alpha >= 0
                            ok = (T(1 - 1e-6) - std::fabs(ratio)) > 0;
                            const T c0 = Rn > 0 ? A / Rn : T(1), s0 = Rn > 0 ? Bq / Rn : T(0);   // atan2(0, 0) = 0
                            const T sa_ = gen_sign * std::sqrt(max_(1 - ca * ca, T(0)));
                            co = c0 * ca - s0 * sa_;
                            si = s0 * ca + c0 * sa_;
                            gen_part = part[n]; gen_key = gen_sign; gen_co = co; gen_si = si; gen_ok = ok;
                        } else {                                       // a rim: the arc of its cap
                            const T alpha = std::acos(ca);
                            const T front = (C2 - cap_z) * cap_sign > 0 ? T(1) : T(0);
                            const T two_alpha = 2 * alpha;
                            const T arc = two_alpha + front * (two_pi - 2 * two_alpha);
                            const T phase = std::atan2(Bq, A) + (gen_sign + (2 * front - 1)) * alpha;
                            const T phi = phase + rim_u * arc;
                            ok = arc - T(1e-6) > 0;
                            co = std::cos(phi);
                            si = std::sin(phi);
                            rim_part = part[n]; rim_key = cap_sign; rim_phase = phase; rim_arc = arc; rim_ok = ok;
                        }
                    }
                    L[0] = sa * co; L[1] = sb * si; L[2] = sh;
                    L[3] = tx_cos * co + tx_sin * si; L[4] = ty_cos * co + ty_sin * si; L[5] = tz; L[6] = sh;
                } else {                                           // ellipsoid: the polar-plane construction
                    const int64_t e = n - nf;
                    const T a[3] = {axes[e], axes[E + e], axes[2 * E + e]};
                    ok = ellipsoid_local(a, ecos[e], esin[e], C0, C1, C2, L);
                    L[6] = 0;
                }
                T pt[3], tg[3], rd[3];                             // camera frame
                for (int r = 0; r < 3; ++r) {
                    const T* g = G + r * 4;
                    const T cp = g[0] * L[0] + g[1] * L[1] + g[2] * L[2];
                    tg[r] = g[0] * L[3] + g[1] * L[4] + g[2] * L[5];
                    pt[r] = cp + g[3];
                    rd[r] = cp - g[2] * L[6];
                }
                ok = ok && pt[2] > T(1e-2);                        // in front of the camera
                // projection with OpenCV's distortion; M = K2 @ d(distorted)/d(x, y)
                const T iz = 1 / max_(pt[2], T(1e-3)), x = pt[0] * iz, y = pt[1] * iz;
                const T xx = x * x, yy = y * y, xy = x * y, r2 = xx + yy;
                const T radial = 1 + r2 * (k1 + r2 * (k2 + r2 * k3));
                T xd, yd;
                distorted(x, y, dv, xd, yd);
                const T dr = k1 + r2 * (2 * k2 + r2 * (3 * k3));
                const T jxx = radial + 2 * xx * dr + 2 * p1 * y + 6 * p2 * x;
                const T jxy = 2 * xy * dr + 2 * p1 * x + 2 * p2 * y;
                const T jyy = radial + 2 * yy * dr + 6 * p1 * y + 2 * p2 * x;
                const T M00 = Kv[0] * jxx + Kv[1] * jxy, M01 = Kv[0] * jxy + Kv[1] * jyy;
                const T M10 = Kv[3] * jxx + Kv[4] * jxy, M11 = Kv[3] * jxy + Kv[4] * jyy;
                // image velocities of the tangent and the radial direction; the normal
                const T te0 = (tg[0] - x * tg[2]) * iz, te1 = (tg[1] - y * tg[2]) * iz;
                const T t0 = M00 * te0 + M01 * te1, t1 = M10 * te0 + M11 * te1;
                const T re0 = (rd[0] - x * rd[2]) * iz, re1 = (rd[1] - y * rd[2]) * iz;
                const T q0 = M00 * re0 + M01 * re1, q1 = M10 * re0 + M11 * re1;
                const T tl = max_(std::sqrt(t0 * t0 + t1 * t1), T(1e-12));
                T n0 = -t1 / tl, n1 = t0 / tl;
                if (-(q0 * n0 + q1 * n1) > 0) { n0 = -n0; n1 = -n1; }    // out of the part
                const T m0 = (M00 * n0 + M10 * n1) * iz, m1 = (M01 * n0 + M11 * n1) * iz;
                const int64_t i = (b * V + v) * N + n;
                const T o[17] = {pt[0], pt[1], pt[2], Kv[0] * xd + Kv[1] * yd + Kv[2], Kv[3] * xd + Kv[4] * yd + Kv[5],
                                 n0, n1, m0, m1, -(m0 * x + m1 * y), M00, M01, M10, M11, x, y, iz};
                for (int64_t c = 0; c < channels; ++c) out[c * BVN + i] = o[c];
                valid[i] = ok;
            }
        }
}

}  // namespace

// The C entry points, one per kernel and float type (T, suffix X).
#define EXPORTS(T, X)                                                                                                \
    void project_samples_##X(const T* fm, const T* R, const T* Tr, const T* K, const T* d, const int64_t* part,   \
                             const T* fr, const T* g, const T* ax, const T* c, const T* s, int64_t B, int64_t P,  \
                             int64_t V, int64_t N, int64_t nf, int64_t ch, T* o, uint8_t* ok, int64_t threads) { \
        over_hypotheses(B, threads, [&](int64_t b0, int64_t b1) {                                                 \
            project_samples(fm, R, Tr, K, d, part, fr, g, ax, c, s, B, P, V, N, nf, ch, o, ok, b0, b1);           \
        });                                                                                                        \
    }                                                                                                              \
    void outline_points_##X(const T* fm, const T* R, const T* Tr, const T* K, const T* d, const int64_t* parts,    \
                            const T* loc, const T* ax, const T* c, const T* s, int64_t B, int64_t Pall, int64_t P,\
                            int64_t V, int64_t M, T* uv) {                                                        \
        outline_points(fm, R, Tr, K, d, parts, loc, ax, c, s, B, Pall, P, V, M, uv);                              \
    }

#define SIGNATURES(X) \
    TORCHTRACK_SIGNATURE(outline_points_##X) \
    TORCHTRACK_SIGNATURE(project_samples_##X)

TORCHTRACK_INSTANTIATE(EXPORTS, SIGNATURES)
