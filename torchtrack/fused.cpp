// Fused CPU kernels for the per-sample chain of a Gauss-Newton step (torchtrack/fused.py).
//
// Each function is the same computation as its PyTorch reference in torchtrack/edges.py,
// written as one loop over the samples: the reference is a few dozen tensor operations whose
// per-call overhead is the cost at small batches, and whose full-size intermediates are the
// cost at large ones. The references define the semantics (and are what runs on CUDA or
// without a compiler); tests/test_fused.py checks these against them. No torch headers: plain
// C++ on contiguous arrays, called through ctypes, so a build takes about a second.
//
// Layouts (row-major, contiguous): masks (S*V, H, W); uv, normals, edgels, segment ends
// (B, V, N or Sg, 2); per-sample outputs (B, V, N). B = S * K hypotheses, sequence-major.
#include <cmath>
#include <cstdint>
#include <limits>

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
    const bool l = ix >= 0, r = ix + 1 < W, t = iy >= 0, b = iy + 1 < H;
    T out = 0;
    if (t && l) out += img[iy * W + ix] * nw;
    if (t && r) out += img[iy * W + ix + 1] * ne;
    if (b && l) out += img[(iy + 1) * W + ix] * sw;
    if (b && r) out += img[(iy + 1) * W + ix + 1] * se;
    return out;
}

template <typename T>
inline T at_least_half(T v) { return v * 2 >= 1 ? T(1) : floor_(v * 2); }   // min(floor(2 v), 1)

template <typename T>
inline T min_(T a, T b) { return b < a ? b : a; }   // std::fmin is a libm call; no NaN reaches these
template <typename T>
inline T max_(T a, T b) { return b > a ? b : a; }

template <typename T>
void search_edges(const T* masks, const T* uv, const T* normals, int64_t S, int64_t K, int64_t V, int64_t N,
                  int64_t H, int64_t W, int64_t window, T* disp, uint8_t* found) {
    const T sx = T(2) / T(W > 1 ? W - 1 : 1), sy = T(2) / T(H > 1 ? H - 1 : 1);
    for (int64_t s = 0; s < S; ++s)
        for (int64_t k = 0; k < K; ++k)
            for (int64_t v = 0; v < V; ++v) {
                const T* img = masks + (s * V + v) * H * W;
                const int64_t base = ((s * K + k) * V + v) * N;
                for (int64_t n = 0; n < N; ++n) {
                    const int64_t i = base + n;
                    const T cx = uv[2 * i] * sx - 1, cy = uv[2 * i + 1] * sy - 1;
                    const T v0 = bilinear(img, H, W, cx, cy);
                    const T inside = at_least_half(v0), sign = 2 * inside - 1;
                    const T stx = sign * (normals[2 * i] * sx), sty = sign * (normals[2 * i + 1] * sy);
                    // offsets on p's side before the first one beyond (the reference samples them all;
                    // the answer depends on the first beyond, v2, and the one before it, v1, only)
                    int64_t j = 0;
                    T v1 = v0, v2 = v0;
                    for (; j < window; ++j) {
                        v2 = bilinear(img, H, W, cx + T(j + 1) * stx, cy + T(j + 1) * sty);
                        if ((1 - inside) + at_least_half(v2) * sign == 0) break;
                        v1 = v2;
                    }
                    if (j == window) { disp[i] = 0; found[i] = 0; continue; }
                    T denom = v1 - v2;
                    if (std::fabs(denom) < T(1e-6)) denom = T(1e-6);
                    T frac = (v1 - T(0.5)) / denom;
                    frac = frac < 0 ? T(0) : (frac > 1 ? T(1) : frac);
                    disp[i] = sign * (T(j) + frac);
                    found[i] = 1;
                }
            }
}

template <typename T>
void ambiguity_weights(const T* edgels, const T* disp, const int64_t* sample_part, const T* seg_a, const T* seg_b,
                       const int64_t* seg_part, const uint8_t* seg_valid, int64_t B, int64_t V, int64_t N, int64_t Sg,
                       const int64_t* chunks, int64_t C, int64_t L, T reach, T* best, T* weight) {
    const T inf = std::numeric_limits<T>::infinity();
    for (int64_t bv = 0; bv < B * V; ++bv) {
        const T* e = edgels + bv * N * 2;
        const T *a = seg_a + bv * Sg * 2, *b = seg_b + bv * Sg * 2;
        const uint8_t* valid = seg_valid + bv * Sg;
        T* nearest = best + bv * N;
        for (int64_t n = 0; n < N; ++n) nearest[n] = inf;
        for (int64_t c = 0; c < C; ++c) {
            const int64_t* ch = chunks + c * L;
            T lox = inf, loy = inf, hix = -inf, hiy = -inf;        // the chunk's box, NaN edgels left out
            int64_t len = 0;
            for (; len < L && ch[len] >= 0; ++len) {
                const T x = e[2 * ch[len]], y = e[2 * ch[len] + 1];
                if (!std::isnan(x)) { lox = min_(lox, x); hix = max_(hix, x); }
                if (!std::isnan(y)) { loy = min_(loy, y); hiy = max_(hiy, y); }
            }
            const int64_t part = sample_part[ch[0]];
            for (int64_t s = 0; s < Sg; ++s) {
                if (!valid[s] || seg_part[s] == part) continue;
                const T ax = a[2 * s], ay = a[2 * s + 1], bx = b[2 * s], by = b[2 * s + 1];
                if (!(lox <= max_(ax, bx) + reach && hix >= min_(ax, bx) - reach &&
                      loy <= max_(ay, by) + reach && hiy >= min_(ay, by) - reach)) continue;
                const T abx = bx - ax, aby = by - ay;
                T len2 = abx * abx + aby * aby;
                if (len2 < T(1e-12)) len2 = T(1e-12);
                for (int64_t l = 0; l < len; ++l) {
                    const int64_t n = ch[l];
                    const T apx = e[2 * n] - ax, apy = e[2 * n + 1] - ay;
                    T t = (apx * abx + apy * aby) / len2;
                    t = t < 0 ? T(0) : (t > 1 ? T(1) : t);
                    const T dx = apx - t * abx, dy = apy - t * aby, d2 = dx * dx + dy * dy;
                    if (d2 < nearest[n]) nearest[n] = d2;              // NaN never: it stays beyond reach
                }
            }
        }
        for (int64_t n = 0; n < N; ++n) {
            const T d = min_(std::sqrt(nearest[n]), 2 * reach);
            T w = T(1);
            if (d <= reach) {
                T den = 2 * (std::fabs(disp[bv * N + n]) + d);
                w = d / (den < T(1e-9) ? T(1e-9) : den);
            }
            weight[bv * N + n] = w;
        }
    }
}

}  // namespace

extern "C" {
void search_edges_f32(const float* m, const float* uv, const float* nr, int64_t S, int64_t K, int64_t V, int64_t N,
                      int64_t H, int64_t W, int64_t w, float* d, uint8_t* f) {
    search_edges(m, uv, nr, S, K, V, N, H, W, w, d, f);
}
void search_edges_f64(const double* m, const double* uv, const double* nr, int64_t S, int64_t K, int64_t V, int64_t N,
                      int64_t H, int64_t W, int64_t w, double* d, uint8_t* f) {
    search_edges(m, uv, nr, S, K, V, N, H, W, w, d, f);
}
void ambiguity_weights_f32(const float* e, const float* d, const int64_t* sp, const float* a, const float* b,
                           const int64_t* segp, const uint8_t* valid, int64_t B, int64_t V, int64_t N, int64_t Sg,
                           const int64_t* ch, int64_t C, int64_t L, double reach, float* best, float* w) {
    ambiguity_weights(e, d, sp, a, b, segp, valid, B, V, N, Sg, ch, C, L, (float)reach, best, w);
}
void ambiguity_weights_f64(const double* e, const double* d, const int64_t* sp, const double* a, const double* b,
                           const int64_t* segp, const uint8_t* valid, int64_t B, int64_t V, int64_t N, int64_t Sg,
                           const int64_t* ch, int64_t C, int64_t L, double reach, double* best, double* w) {
    ambiguity_weights(e, d, sp, a, b, segp, valid, B, V, N, Sg, ch, C, L, reach, best, w);
}
}
