// Fused CPU kernels for a Gauss-Newton step of the tracker (torchtrack/kernels/__init__.py).
//
// Each function is the same computation as its PyTorch reference (named above it), written as
// one loop: the reference is a few dozen tensor operations whose per-call overhead is the cost
// at small batches, and whose full-size intermediates are the cost at large ones. The
// references define the semantics (and are what runs on CUDA or without a compiler);
// tests/test_fused.py checks these against them. No torch headers: plain C++ on contiguous
// arrays, called through ctypes, so a build takes about a second.
//
// Layouts (row-major, contiguous): masks (S*V, H, W); uv, normals, edgels, segment ends
// (B, V, N or Sg, 2) in search_edges and ambiguity_weights; per-sample outputs (B, V, N).
// B = S * K hypotheses, sequence-major. The contour samples (project_samples, edgels,
// normal_systems) are coordinates first, (k, B, V, N), as torchtrack/fit/contour.py has them.
#include <algorithm>
#include <cmath>
#include <cstdint>
#include <limits>
#include <thread>
#include <vector>

namespace {

// floor of a finite value within int64's range, without a libm call (std::floor is one
// unless the target has SSE4.1, and it was most of the kernels' time)
template <typename T>
inline T floor_(T x) {
    const T i = T(int64_t(x));
    return i > x ? i - 1 : i;
}

// grid_sample(mode="bilinear", padding_mode="zeros", align_corners=True) at normalized (gx, gy),
// with the reference's arithmetic: unnormalize, then the four corners' weights as ATen has them.
template <typename T>
inline T bilinear(const T* img, int64_t H, int64_t W, T gx, T gy) {
    const T x = ((gx + 1) / 2) * (W - 1), y = ((gy + 1) / 2) * (H - 1);
    if (!(x > -1 && x < W && y > -1 && y < H)) return 0;     // no corner inside (NaN too)
    const T x0 = floor_(x), y0 = floor_(y);
    const int64_t ix = (int64_t)x0, iy = (int64_t)y0;
    const T nw = (x0 + 1 - x) * (y0 + 1 - y), ne = (x - x0) * (y0 + 1 - y);
    const T sw = (x0 + 1 - x) * (y - y0), se = (x - x0) * (y - y0);
    if (ix >= 0 && ix + 1 < W && iy >= 0 && iy + 1 < H) {   // all four corners inside: no tests each
        const T* p = img + iy * W + ix;
        T out = 0;
        out += p[0] * nw;
        out += p[1] * ne;
        out += p[W] * sw;
        out += p[W + 1] * se;
        return out;
    }
    const bool l = ix >= 0, r = ix + 1 < W, t = iy >= 0, b = iy + 1 < H;
    T out = 0;
    if (t && l) out += img[iy * W + ix] * nw;
    if (t && r) out += img[iy * W + ix + 1] * ne;
    if (b && l) out += img[(iy + 1) * W + ix] * sw;
    if (b && r) out += img[(iy + 1) * W + ix + 1] * se;
    return out;
}

template <typename T>
inline T at_least_half(T v) { return v * 2 >= 1 ? T(1) : T(0); }   // min(floor(2 v), 1): masks are in [0, 1]

template <typename T>
inline T min_(T a, T b) { return b < a ? b : a; }   // std::fmin is a libm call; no NaN reaches these
template <typename T>
inline T max_(T a, T b) { return b > a ? b : a; }

// Runs run(b0, b1) over [0, B) split into `threads` contiguous ranges, one std::thread each but
// the first (the kernels below take ranges of hypotheses, each with its own scratch; hypotheses
// are independent, so the results do not depend on the split).
template <typename F>
void over_hypotheses(int64_t B, int64_t threads, F run) {
    threads = threads < B ? threads : B;
    if (threads <= 1) { run(int64_t(0), B); return; }
    std::vector<std::thread> pool;
    for (int64_t t = 1; t < threads; ++t) pool.emplace_back(run, B * t / threads, B * (t + 1) / threads);
    run(int64_t(0), B / threads);
    for (auto& th : pool) th.join();
}

// One sample's search from pixel (u, v) along the unit normal (nx, ny) (sx, sy: pixels to
// grid_sample's normalized units): the signed displacement to the edge, or false if none.
template <typename T>
inline bool search_one(const T* img, int64_t H, int64_t W, T sx, T sy, T u, T v, T nx, T ny, int64_t window,
                       T& disp) {
    const T cx = u * sx - 1, cy = v * sy - 1;
    const T v0 = bilinear(img, H, W, cx, cy);
    const T inside = at_least_half(v0), sign = 2 * inside - 1;
    const T stx = sign * (nx * sx), sty = sign * (ny * sy);
    // offsets on p's side before the first one beyond (the reference samples them all;
    // the answer depends on the first beyond, v2, and the one before it, v1, only)
    int64_t j = 0;
    T v1 = v0, v2 = v0;
    for (; j < window; ++j) {
        v2 = bilinear(img, H, W, cx + T(j + 1) * stx, cy + T(j + 1) * sty);
        if ((1 - inside) + at_least_half(v2) * sign == 0) break;
        v1 = v2;
    }
    if (j == window) { disp = 0; return false; }
    T denom = v1 - v2;
    if (std::fabs(denom) < T(1e-6)) denom = T(1e-6);
    T frac = (v1 - T(0.5)) / denom;
    frac = frac < 0 ? T(0) : (frac > 1 ? T(1) : frac);
    disp = sign * (T(j) + frac);
    return true;
}

template <typename T>
inline T grid_scale(int64_t size) { return T(2) / T(size > 1 ? size - 1 : 1); }

template <typename T>
void search_edges(const T* masks, const T* uv, const T* normals, int64_t S, int64_t K, int64_t V, int64_t N,
                  int64_t H, int64_t W, int64_t window, T* disp, uint8_t* found) {
    const T sx = grid_scale<T>(W), sy = grid_scale<T>(H);
    for (int64_t s = 0; s < S; ++s)
        for (int64_t k = 0; k < K; ++k)
            for (int64_t v = 0; v < V; ++v) {
                const T* img = masks + (s * V + v) * H * W;
                const int64_t base = ((s * K + k) * V + v) * N;
                for (int64_t i = base; i < base + N; ++i)
                    found[i] = search_one(img, H, W, sx, sy, uv[2 * i], uv[2 * i + 1], normals[2 * i],
                                          normals[2 * i + 1], window, disp[i]);
            }
}

// The ambiguity weights of one view's N edgels e (N, 2) (NaN allowed) given Sg segments a-b
// (Sg, 2 each) of the parts seg_part, valid or not; nearest (N,), box (4 Sg) and idx (L) are
// scratch (the callers' own, allocated once a call, not per view). With keep (N,)
// (or null: all), samples where it is 0 are left out (their weight, 1, goes unused): the
// culling is exact for each sample, so a smaller chunk box changes no kept sample's answer.
template <typename T>
void ambiguity_view(const T* e, const T* disp, const int64_t* sample_part, const T* a, const T* b,
                    const int64_t* seg_part, const uint8_t* valid, int64_t N, int64_t Sg, const int64_t* chunks,
                    int64_t C, int64_t L, T reach, const T* keep, T* nearest, T* box, int64_t* idx, T* weight) {
    const T inf = std::numeric_limits<T>::infinity();
    for (int64_t n = 0; n < N; ++n) nearest[n] = inf;
    for (int64_t s = 0; s < Sg; ++s) {                             // each segment's box grown by reach
        const T ax = a[2 * s], ay = a[2 * s + 1], bx = b[2 * s], by = b[2 * s + 1];
        box[4 * s] = min_(ax, bx) - reach; box[4 * s + 1] = max_(ax, bx) + reach;
        box[4 * s + 2] = min_(ay, by) - reach; box[4 * s + 3] = max_(ay, by) + reach;
    }
    for (int64_t c = 0; c < C; ++c) {
        const int64_t* ch = chunks + c * L;
        T lox = inf, loy = inf, hix = -inf, hiy = -inf;            // the chunk's box, NaN edgels left out
        int64_t len = 0;
        for (int64_t l = 0; l < L && ch[l] >= 0; ++l) {
            const int64_t n = ch[l];
            if (keep && keep[n] == 0) continue;
            idx[len++] = n;
            const T x = e[2 * n], y = e[2 * n + 1];
            if (!std::isnan(x)) { lox = min_(lox, x); hix = max_(hix, x); }
            if (!std::isnan(y)) { loy = min_(loy, y); hiy = max_(hiy, y); }
        }
        if (len == 0) continue;
        const int64_t part = sample_part[ch[0]];
        for (int64_t s = 0; s < Sg; ++s) {
            if (!valid[s] || seg_part[s] == part) continue;
            const T* g = box + 4 * s;
            if (!(lox <= g[1] && hix >= g[0] && loy <= g[3] && hiy >= g[2])) continue;
            const T ax = a[2 * s], ay = a[2 * s + 1], bx = b[2 * s], by = b[2 * s + 1];
            const T abx = bx - ax, aby = by - ay;
            T len2 = abx * abx + aby * aby;
            if (len2 < T(1e-12)) len2 = T(1e-12);
            for (int64_t l = 0; l < len; ++l) {
                const int64_t n = idx[l];
                const T apx = e[2 * n] - ax, apy = e[2 * n + 1] - ay;
                T t = (apx * abx + apy * aby) / len2;
                t = t < 0 ? T(0) : (t > 1 ? T(1) : t);
                const T dx = apx - t * abx, dy = apy - t * aby, d2 = dx * dx + dy * dy;
                if (d2 < nearest[n]) nearest[n] = d2;                  // NaN never: it stays beyond reach
            }
        }
    }
    for (int64_t n = 0; n < N; ++n) {
        const T d = min_(std::sqrt(nearest[n]), 2 * reach);
        T w = T(1);
        if (d <= reach) {
            T den = 2 * (std::fabs(disp[n]) + d);
            w = d / (den < T(1e-9) ? T(1e-9) : den);
        }
        weight[n] = w;
    }
}

template <typename T>
void ambiguity_weights(const T* edgels, const T* disp, const int64_t* sample_part, const T* seg_a, const T* seg_b,
                       const int64_t* seg_part, const uint8_t* seg_valid, int64_t B, int64_t V, int64_t N, int64_t Sg,
                       const int64_t* chunks, int64_t C, int64_t L, T reach, T* best, T* weight) {
    std::vector<T> box(4 * Sg);
    std::vector<int64_t> idx(L);
    for (int64_t bv = 0; bv < B * V; ++bv)
        ambiguity_view(edgels + bv * N * 2, disp + bv * N, sample_part, seg_a + bv * Sg * 2, seg_b + bv * Sg * 2,
                       seg_part, seg_valid + bv * Sg, N, Sg, chunks, C, L, reach, static_cast<const T*>(nullptr),
                       best + bv * N, box.data(), idx.data(), weight + bv * N);
}

// The edgels of one Gauss-Newton iteration (torchtrack/fit/tracker.py: Tracker.edgels): each residual
// sample's edge search, the feet's shadows dropped (torchtrack/fit/shadows.py: floor_facing) and the
// ambiguity weights against the predicted-edge polylines (edges.ambiguity_weights).
// points, jtn (3, B, V, N), uv, normals (2, B, V, N) camera frame / pixels, coordinates first;
// valid (B, V, N); residual samples n0 .. n0 + Ni; masks (S * V, H, W) whose pixel [0, 0] is level
// pixel origin (B, V, 2) (or null: 0); shadows: R (V, 3, 3), Tr (V, 3), lower (Ni,) 0/1 the parts
// whose floor-facing samples are dropped, floor_reach (or lower null: none); ambiguity (or segments
// null: none): segments (Sg, 2) sample pairs, seg_part (Sg,), sample_part (Ni,), chunks (C, L),
// reach. Out disp, weight (B, V, Ni); used (B, V) edgels with weight.
template <typename T>
void edgels(const T* points, const T* jtn, const T* uv, const T* normals, const uint8_t* valid, int64_t B, int64_t V,
            int64_t N, int64_t n0, int64_t Ni, const T* masks, int64_t S, int64_t H, int64_t W, const T* origin,
            int64_t window, const T* R, const T* Tr, const uint8_t* lower, T floor_reach, const int64_t* segments,
            int64_t Sg, const int64_t* seg_part, const int64_t* sample_part, const int64_t* chunks, int64_t C,
            int64_t L, T reach, T* disp, T* weight, int64_t* used, int64_t b0, int64_t b1) {
    const int64_t BVN = B * V * N, K = B / S;
    const T sx = grid_scale<T>(W), sy = grid_scale<T>(H);
    std::vector<T> e(2 * Ni), a(2 * Sg), bb(2 * Sg), nearest(Ni), amb(Ni), box(4 * Sg);
    std::vector<int64_t> idx(L);
    std::vector<uint8_t> seg_valid(Sg);
    for (int64_t b = b0; b < b1; ++b)
        for (int64_t v = 0; v < V; ++v) {
            const int64_t bv = b * V + v, i0 = bv * N + n0;
            const T* img = masks + ((b / K) * V + v) * H * W;
            const T ox = origin ? origin[2 * bv] : T(0), oy = origin ? origin[2 * bv + 1] : T(0);
            T* d = disp + bv * Ni;
            T* w = weight + bv * Ni;
            const T* up = lower ? R + v * 9 : nullptr;             // world z in the camera frame: R's 3rd column
            for (int64_t n = 0; n < Ni; ++n) {
                const int64_t i = i0 + n;
                const T x = uv[i], y = uv[BVN + i], nx = normals[i], ny = normals[BVN + i];
                bool keep = search_one(img, H, W, sx, sy, x - ox, y - oy, nx, ny, window, d[n]) && valid[i];
                if (keep && lower && lower[n]) {
                    const T u0 = up[2], u1 = up[5], u2 = up[8];
                    const T height = ((points[i] - Tr[v * 3]) * u0 + (points[BVN + i] - Tr[v * 3 + 1]) * u1) +
                                     (points[2 * BVN + i] - Tr[v * 3 + 2]) * u2;
                    const T down = -((jtn[i] * u0 + jtn[BVN + i] * u1) + jtn[2 * BVN + i] * u2);
                    keep = !(down > 0 && height < floor_reach);
                }
                w[n] = keep ? T(1) : T(0);
                e[2 * n] = x + d[n] * nx;
                e[2 * n + 1] = y + d[n] * ny;
            }
            if (segments) {
                for (int64_t s = 0; s < Sg; ++s) {
                    const int64_t j0 = bv * N + segments[2 * s], j1 = bv * N + segments[2 * s + 1];
                    a[2 * s] = uv[j0]; a[2 * s + 1] = uv[BVN + j0];
                    bb[2 * s] = uv[j1]; bb[2 * s + 1] = uv[BVN + j1];
                    seg_valid[s] = valid[j0] && valid[j1];
                }
                ambiguity_view(e.data(), d, sample_part, a.data(), bb.data(), seg_part, seg_valid.data(), Ni, Sg, chunks,
                               C, L, reach, w, nearest.data(), box.data(), idx.data(), amb.data());   // the kept only
                for (int64_t n = 0; n < Ni; ++n) w[n] *= amb[n];
            }
            int64_t count = 0;
            for (int64_t n = 0; n < Ni; ++n) count += w[n] != 0;
            used[bv] = count;
        }
}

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
// row-major (4), normalized xy (2), 1/z (1) (writing them cost a fifth of the loop); valid (B, V, N).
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
                            // phi = phi0 + gen_sign alpha by the angle sum (no trigonometric calls, which
                            // were most of this loop's time): cos, sin phi0 = (A, Bq) / R, sin alpha >= 0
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

// Forward kinematics by the product of exponentials (torchtrack/body/kinematics.py:
// forward_kinematics, with twists.exp_from_terms and twists.adjoint_apply). pose (B, D);
// terms (3, D, 4, 4) as twists.exp_terms; order (D,) the DOFs with every parent before its
// children; parent (D,) the parent DOF or -1; xi (D, 6) rest twists; part_dof (P,);
// rest_frames (P, 4, 4); joint_part (J,); rest_joints (J, 3). Out: motions, frames (B, P, 4, 4),
// joints (B, J, 3), twists (B, D, 6). Transforms are affine: bottom rows (0, 0, 0, 1).
template <typename T>
void forward_kinematics(const T* pose, const T* terms, const int64_t* order, const int64_t* parent, const T* xi,
                        const int64_t* part_dof, const T* rest_frames, const int64_t* joint_part, const T* rest_joints,
                        int64_t B, int64_t D, int64_t P, int64_t J, T* motions, T* frames, T* joints, T* twists) {
    std::vector<T> G(D * 12);                                      // per DOF: the top 3 x 4 rows
    static const T I[12] = {1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1, 0};
    for (int64_t b = 0; b < B; ++b) {
        for (int64_t o = 0; o < D; ++o) {
            const int64_t k = order[o];
            const T th = pose[b * D + k], s = std::sin(th), c1 = 1 - std::cos(th);
            const T *T0 = terms + k * 16, *T1 = terms + (D + k) * 16, *T2 = terms + (2 * D + k) * 16;
            T E[12];
            for (int i = 0; i < 12; ++i) E[i] = I[i] + s * T0[i] + c1 * T1[i] + th * T2[i];
            const T* Gp = parent[k] >= 0 ? G.data() + parent[k] * 12 : I;
            T* Gk = G.data() + k * 12;
            for (int r = 0; r < 3; ++r)
                for (int c = 0; c < 4; ++c)
                    Gk[r * 4 + c] = Gp[r * 4] * E[c] + Gp[r * 4 + 1] * E[4 + c] + Gp[r * 4 + 2] * E[8 + c] +
                                    (c == 3 ? Gp[r * 4 + 3] : T(0));
            // the world twist Ad(G_parent) xi: w' = R w, v' = R v + p x w'
            const T* x = xi + k * 6;
            T Rv[3], Rw[3];
            for (int r = 0; r < 3; ++r) {
                Rv[r] = Gp[r * 4] * x[0] + Gp[r * 4 + 1] * x[1] + Gp[r * 4 + 2] * x[2];
                Rw[r] = Gp[r * 4] * x[3] + Gp[r * 4 + 1] * x[4] + Gp[r * 4 + 2] * x[5];
            }
            const T p0 = Gp[3], p1 = Gp[7], p2 = Gp[11];
            T* tw = twists + (b * D + k) * 6;
            tw[0] = Rv[0] + (p1 * Rw[2] - p2 * Rw[1]);
            tw[1] = Rv[1] + (p2 * Rw[0] - p0 * Rw[2]);
            tw[2] = Rv[2] + (p0 * Rw[1] - p1 * Rw[0]);
            tw[3] = Rw[0]; tw[4] = Rw[1]; tw[5] = Rw[2];
        }
        for (int64_t p = 0; p < P; ++p) {
            const T* Gm = G.data() + part_dof[p] * 12;
            T* m = motions + (b * P + p) * 16;
            T* f = frames + (b * P + p) * 16;
            const T* Fr = rest_frames + p * 16;
            for (int i = 0; i < 12; ++i) m[i] = Gm[i];
            m[12] = m[13] = m[14] = 0; m[15] = 1;
            for (int r = 0; r < 3; ++r)
                for (int c = 0; c < 4; ++c)
                    f[r * 4 + c] = Gm[r * 4] * Fr[c] + Gm[r * 4 + 1] * Fr[4 + c] + Gm[r * 4 + 2] * Fr[8 + c] +
                                   Gm[r * 4 + 3] * Fr[12 + c];
            f[12] = f[13] = f[14] = 0; f[15] = 1;
        }
        for (int64_t j = 0; j < J; ++j) {
            const T* Gm = G.data() + part_dof[joint_part[j]] * 12;
            const T* q = rest_joints + j * 3;
            for (int r = 0; r < 3; ++r)
                joints[(b * J + j) * 3 + r] = (Gm[r * 4] * q[0] + Gm[r * 4 + 1] * q[1] + Gm[r * 4 + 2] * q[2]) + Gm[r * 4 + 3];
        }
    }
}

// The normal equations of the line residual, per stage (torchtrack/fit/tracker.py: Tracker.linearize's
// rows, then solver.normal_equations or stages.staged_step's products): for each hypothesis and
// stage s, F_s = sum over its parts' samples of w [r; t] [r; t]^T, (D + 1) x (D + 1), with the row
// r_d = a . v_d + (x x a) . w_d of DOF d's twist (v, w) in the sample's camera frame (zero where
// d does not move the sample's part), a = J^T n and x the camera-frame point, t the displacement.
// points, jtn (3, B, V, N) of which samples n0 .. n0 + Ni are the residual's; disp, weight
// (B, V, Ni); twists (B, 29, 6) world; R (V, 3, 3), Tr (V, 3); dofs (D,); moves (P, D) 0/1;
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

// ---- E_S's rasterization (torchtrack/fit/render.py) ------------------------------------------
// A pixel is in a part's silhouette when its centre (integer image coordinates, OpenCV's
// convention) lies inside or on the convex hull of the part's outline points, given in fixed
// point (1/16 px, int32): decided exactly in integer arithmetic (render.py's cv2 fallback
// approximates the same rule with four shifted fills).

inline int64_t floor_div(int64_t a, int64_t b) { return a / b - ((a % b != 0) && ((a < 0) != (b < 0))); }
inline int64_t ceil_div(int64_t a, int64_t b) { return -floor_div(-a, b); }

// The convex hull (Andrew's monotone chain) of n points p (n, 2) into h (2 per vertex,
// counter-clockwise, at most n + 1 vertices); sorted is scratch of n pairs. -> vertices.
inline int64_t convex_hull(const int32_t* p, int64_t n, std::vector<std::pair<int64_t, int64_t>>& sorted, int64_t* h) {
    sorted.resize(n);
    for (int64_t i = 0; i < n; ++i) sorted[i] = {p[2 * i], p[2 * i + 1]};
    std::sort(sorted.begin(), sorted.end());
    sorted.erase(std::unique(sorted.begin(), sorted.end()), sorted.end());
    const int64_t m = static_cast<int64_t>(sorted.size());
    if (m < 3) {
        for (int64_t i = 0; i < m; ++i) { h[2 * i] = sorted[i].first; h[2 * i + 1] = sorted[i].second; }
        return m;
    }
    auto cross = [&](int64_t k, const std::pair<int64_t, int64_t>& c) {
        const int64_t ax = h[2 * (k - 2)], ay = h[2 * (k - 2) + 1], bx = h[2 * (k - 1)], by = h[2 * (k - 1) + 1];
        return (bx - ax) * (c.second - ay) - (by - ay) * (c.first - ax);
    };
    int64_t k = 0;
    for (int64_t i = 0; i < m; ++i) {                                 // lower hull
        while (k >= 2 && cross(k, sorted[i]) <= 0) --k;
        h[2 * k] = sorted[i].first; h[2 * k + 1] = sorted[i].second; ++k;
    }
    for (int64_t i = m - 2, t = k + 1; i >= 0; --i) {                 // upper hull
        while (k >= t && cross(k, sorted[i]) <= 0) --k;
        h[2 * k] = sorted[i].first; h[2 * k + 1] = sorted[i].second; ++k;
    }
    return k - 1;                                                     // the last vertex repeats the first
}

// Sets to 1 the pixels of a canvas covering image columns [x0, x1) and rows [y0, y1) (pixel
// (x0, y0) at canvas[0], rows `stride` apart) whose centres lie in the hull h (nh vertices, 1/16
// px); lo, hi: scratch of y1 - y0. Each row's span is the exact ceil / floor of the hull's
// crossings (every edge's, both ends included: a convex hull's extent along a row).
inline void fill_hull(const int64_t* h, int64_t nh, uint8_t* canvas, int64_t stride, int64_t x0, int64_t y0,
                      int64_t x1, int64_t y1, std::vector<int64_t>& lo, std::vector<int64_t>& hi) {
    if (nh == 0) return;
    int64_t ymin = h[1], ymax = h[1];
    for (int64_t i = 1; i < nh; ++i) { ymin = std::min(ymin, h[2 * i + 1]); ymax = std::max(ymax, h[2 * i + 1]); }
    const int64_t r0 = std::max(ceil_div(ymin, 16), y0), r1 = std::min(floor_div(ymax, 16), y1 - 1);
    if (r0 > r1) return;
    for (int64_t r = r0; r <= r1; ++r) { lo[r - y0] = std::numeric_limits<int64_t>::max(); hi[r - y0] = std::numeric_limits<int64_t>::min(); }
    for (int64_t i = 0; i < nh; ++i) {
        const int64_t* a = h + 2 * i;
        const int64_t* b = h + 2 * ((i + 1) % nh);
        const int64_t ya = std::min(a[1], b[1]), yb = std::max(a[1], b[1]);
        const int64_t e0 = std::max(ceil_div(ya, 16), r0), e1 = std::min(floor_div(yb, 16), r1);
        for (int64_t r = e0; r <= e1; ++r) {
            int64_t cl, fl;
            if (a[1] == b[1]) {                                       // a horizontal edge on this row
                cl = ceil_div(std::min(a[0], b[0]), 16);
                fl = floor_div(std::max(a[0], b[0]), 16);
            } else {                                                  // x = a + (16 r - ya) (b - a) / (yb - ya), in px
                int64_t num = a[0] * (b[1] - a[1]) + (16 * r - a[1]) * (b[0] - a[0]), den = 16 * (b[1] - a[1]);
                if (den < 0) { num = -num; den = -den; }
                cl = ceil_div(num, den);
                fl = floor_div(num, den);
            }
            lo[r - y0] = std::min(lo[r - y0], cl);
            hi[r - y0] = std::max(hi[r - y0], fl);
        }
    }
    for (int64_t r = r0; r <= r1; ++r) {
        const int64_t c0 = std::max(lo[r - y0], x0), c1 = std::min(hi[r - y0], x1 - 1);
        if (c0 <= c1) std::fill(canvas + (r - y0) * stride + (c0 - x0), canvas + (r - y0) * stride + (c1 - x0) + 1, uint8_t(1));
    }
}

// Canvases n = 0 .. N-1 (each h x w, image pixel `origin` (x, y) at its [0, 0]) filled with the
// union of their P parts' silhouettes: pts (N, P, M, 2) fixed point (render.py: _outline_pixels).
void fill_outlines(const int32_t* pts, int64_t N, int64_t P, int64_t M, uint8_t* canvases, int64_t h, int64_t w,
                   int64_t ox, int64_t oy) {
    std::vector<std::pair<int64_t, int64_t>> sorted;
    std::vector<int64_t> hull(2 * (M + 1)), lo(h), hi(h);
    for (int64_t n = 0; n < N; ++n)
        for (int64_t p = 0; p < P; ++p) {
            const int64_t nh = convex_hull(pts + ((n * P + p) * M) * 2, M, sorted, hull.data());
            fill_hull(hull.data(), nh, canvases + n * h * w, w, ox, oy, ox + w, oy + h, lo, hi);
        }
}

// |model XOR observed| per hypothesis and view (render.py: _xor_counts): each (b, v) drawn into
// a scratch canvas within the box around its outline points (2 px more each way, 3 past the
// far side; outside it the model is empty and the XOR is the observed area there). pts (B, V,
// P, M, 2) fixed point; observed (S, V, H, W) 0/1, B = S * K sequence-major; area (S, V) ->
// out (B, V).
void xor_counts(const int32_t* pts, int64_t B, int64_t V, int64_t P, int64_t M, const uint8_t* observed, int64_t S,
                int64_t H, int64_t W, const int64_t* area, int64_t* out) {
    const int64_t K = B / S;
    std::vector<std::pair<int64_t, int64_t>> sorted;
    std::vector<int64_t> hull(2 * (M + 1)), lo(H), hi(H);
    std::vector<uint8_t> canvas;
    for (int64_t b = 0; b < B; ++b)
        for (int64_t v = 0; v < V; ++v) {
            const int64_t s = b / K;
            const int32_t* q = pts + ((b * V + v) * P * M) * 2;
            int64_t mx = std::numeric_limits<int64_t>::max(), my = mx, Mx = std::numeric_limits<int64_t>::min(), My = Mx;
            for (int64_t i = 0; i < P * M; ++i) {
                mx = std::min<int64_t>(mx, q[2 * i]); Mx = std::max<int64_t>(Mx, q[2 * i]);
                my = std::min<int64_t>(my, q[2 * i + 1]); My = std::max<int64_t>(My, q[2 * i + 1]);
            }
            const int64_t x0 = std::max<int64_t>(floor_div(mx, 16) - 2, 0), y0 = std::max<int64_t>(floor_div(my, 16) - 2, 0);
            const int64_t x1 = std::min<int64_t>(ceil_div(Mx, 16) + 3, W), y1 = std::min<int64_t>(ceil_div(My, 16) + 3, H);
            if (P * M == 0 || x1 <= x0 || y1 <= y0) { out[b * V + v] = area[s * V + v]; continue; }
            const int64_t w = x1 - x0, h = y1 - y0;
            canvas.assign(w * h, 0);
            for (int64_t p = 0; p < P; ++p) {
                const int64_t nh = convex_hull(q + p * M * 2, M, sorted, hull.data());
                fill_hull(hull.data(), nh, canvas.data(), w, x0, y0, x1, y1, lo, hi);
            }
            const uint8_t* o = observed + (s * V + v) * H * W;
            int64_t inside = 0, differ = 0;
            for (int64_t r = 0; r < h; ++r) {
                const uint8_t* orow = o + (y0 + r) * W + x0;
                const uint8_t* crow = canvas.data() + r * w;
                for (int64_t c = 0; c < w; ++c) {
                    inside += orow[c];
                    differ += orow[c] != crow[c];
                }
            }
            out[b * V + v] = area[s * V + v] - inside + differ;
        }
}


// The masks' cropped pyramid (torchtrack/fit/tracker.py: cropped_pyramid, with pyramid.mask_pyramid's
// 2 x 2 area averages): masks (M, H, W) uint8; each mask's crop of h x w pixels at origin (M, 2)
// (x, y; h and w multiples of 2^(L - 1)) and its L - 1 halvings, as float, into out: level l's
// crops (M, h >> l, w >> l) one after the other; pixels past the full pyramid's level image
// (W >> l, H >> l; odd last rows and columns dropped) are 0.
template <typename T>
void crop_pyramid(const uint8_t* masks, int64_t M, int64_t H, int64_t W, const int64_t* origin, int64_t h, int64_t w,
                  int64_t L, T* out) {
    T* level = out;
    for (int64_t m = 0; m < M; ++m) {                              // level 0: the crops
        const int64_t ox = origin[2 * m], oy = origin[2 * m + 1];
        const int64_t rows = min_(h, H - oy), cols = min_(w, W - ox);   // the part inside the image
        T* c = level + m * h * w;
        for (int64_t y = 0; y < h; ++y) {
            T* row = c + y * w;
            int64_t x = 0;
            if (y < rows) {
                const uint8_t* src = masks + (m * H + oy + y) * W + ox;
                for (; x < cols; ++x) row[x] = T(src[x]);
            }
            for (; x < w; ++x) row[x] = 0;
        }
    }
    for (int64_t l = 1; l < L; ++l) {
        const int64_t ph = h >> (l - 1), pw = w >> (l - 1), lh = h >> l, lw = w >> l;
        T* next = level + M * ph * pw;
        for (int64_t m = 0; m < M; ++m) {
            const T* a = level + m * ph * pw;
            T* c = next + m * lh * lw;
            const int64_t rows = min_(lh, (H >> l) - (origin[2 * m + 1] >> l)), cols = min_(lw, (W >> l) - (origin[2 * m] >> l));
            for (int64_t y = 0; y < lh; ++y) {
                T* row = c + y * lw;
                const T *q0 = a + 2 * y * pw, *q1 = q0 + pw;
                int64_t x = 0;
                if (y < rows)
                    for (; x < cols; ++x) row[x] = (q0[2 * x] + q0[2 * x + 1] + q1[2 * x] + q1[2 * x + 1]) * T(0.25);
                for (; x < lw; ++x) row[x] = 0;
            }
        }
        level = next;
    }
}

}  // namespace

// The C entry points, one per kernel and float type (T, suffix); the crop pyramid's only as float.
#define EXPORTS(T, X)                                                                                                \
    void search_edges_##X(const T* m, const T* uv, const T* nr, int64_t S, int64_t K, int64_t V, int64_t N,       \
                          int64_t H, int64_t W, int64_t w, T* d, uint8_t* f) {                                    \
        search_edges(m, uv, nr, S, K, V, N, H, W, w, d, f);                                                       \
    }                                                                                                              \
    void ambiguity_weights_##X(const T* e, const T* d, const int64_t* sp, const T* a, const T* b,                 \
                               const int64_t* segp, const uint8_t* valid, int64_t B, int64_t V, int64_t N,        \
                               int64_t Sg, const int64_t* ch, int64_t C, int64_t L, double reach, T* best, T* w) { \
        ambiguity_weights(e, d, sp, a, b, segp, valid, B, V, N, Sg, ch, C, L, (T)reach, best, w);                 \
    }                                                                                                              \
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
    }                                                                                                              \
    void forward_kinematics_##X(const T* pose, const T* terms, const int64_t* order, const int64_t* parent,       \
                                const T* xi, const int64_t* part_dof, const T* rf, const int64_t* jp, const T* rj, \
                                int64_t B, int64_t D, int64_t P, int64_t J, T* m, T* f, T* j, T* tw) {            \
        forward_kinematics(pose, terms, order, parent, xi, part_dof, rf, jp, rj, B, D, P, J, m, f, j, tw);        \
    }                                                                                                              \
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
    }                                                                                                              \
    void edgels_##X(const T* x, const T* a, const T* uv, const T* nr, const uint8_t* ok, int64_t B, int64_t V,    \
                    int64_t N, int64_t n0, int64_t Ni, const T* m, int64_t S, int64_t H, int64_t W, const T* o,   \
                    int64_t window, const T* R, const T* Tr, const uint8_t* lower, double floor,                  \
                    const int64_t* seg, int64_t Sg, const int64_t* segp, const int64_t* sp, const int64_t* ch,    \
                    int64_t C, int64_t L, double reach, T* d, T* w, int64_t* used, int64_t threads) {             \
        over_hypotheses(B, threads, [&](int64_t b0, int64_t b1) {                                                 \
            edgels(x, a, uv, nr, ok, B, V, N, n0, Ni, m, S, H, W, o, window, R, Tr, lower, (T)floor, seg, Sg,     \
                   segp, sp, ch, C, L, (T)reach, d, w, used, b0, b1);                                             \
        });                                                                                                        \
    }

extern "C" {
EXPORTS(float, f32)
EXPORTS(double, f64)
void fill_outlines_u8(const int32_t* pts, int64_t N, int64_t P, int64_t M, uint8_t* canvases, int64_t h, int64_t w,
                      int64_t ox, int64_t oy) {
    fill_outlines(pts, N, P, M, canvases, h, w, ox, oy);
}
void xor_counts_u8(const int32_t* pts, int64_t B, int64_t V, int64_t P, int64_t M, const uint8_t* observed, int64_t S,
                   int64_t H, int64_t W, const int64_t* area, int64_t* out) {
    xor_counts(pts, B, V, P, M, observed, S, H, W, area, out);
}
void crop_pyramid_f32(const uint8_t* m, int64_t M, int64_t H, int64_t W, const int64_t* o, int64_t h, int64_t w,
                      int64_t L, float* out) {
    crop_pyramid(m, M, H, W, o, h, w, L, out);
}
}
