// E_S's rasterization: the outlines' exact fill and the XOR counts (torchtrack/fit/render.py).
#include "common.h"

namespace {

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

}  // namespace

extern "C" {
void fill_outlines_u8(const int32_t* pts, int64_t N, int64_t P, int64_t M, uint8_t* canvases, int64_t h, int64_t w,
                      int64_t ox, int64_t oy) {
    fill_outlines(pts, N, P, M, canvases, h, w, ox, oy);
}
void xor_counts_u8(const int32_t* pts, int64_t B, int64_t V, int64_t P, int64_t M, const uint8_t* observed, int64_t S,
                   int64_t H, int64_t W, const int64_t* area, int64_t* out) {
    xor_counts(pts, B, V, P, M, observed, S, H, W, area, out);
}
}
TORCHTRACK_SIGNATURE(fill_outlines_u8)
TORCHTRACK_SIGNATURE(xor_counts_u8)
