// Edgels: the edge search along contour normals, the ambiguity weights and both with the
// shadows in one loop (torchtrack/fit/edges.py, torchtrack/fit/tracker.py: Tracker.edgels).
#include "common.h"

namespace {

// floor of a finite value within int64's range, without a libm call (std::floor is one
// unless the target has SSE4.1)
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

}  // namespace

// The C entry points, one per kernel and float type (T, suffix X).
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

#define SIGNATURES(X) \
    TORCHTRACK_SIGNATURE(search_edges_##X) \
    TORCHTRACK_SIGNATURE(ambiguity_weights_##X) \
    TORCHTRACK_SIGNATURE(edgels_##X)

TORCHTRACK_INSTANTIATE(EXPORTS, SIGNATURES)
