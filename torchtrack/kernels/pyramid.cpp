// The masks' cropped pyramid (torchtrack/fit/tracker.py: cropped_pyramid).
#include "common.h"

namespace {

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

extern "C" {
void crop_pyramid_f32(const uint8_t* m, int64_t M, int64_t H, int64_t W, const int64_t* o, int64_t h, int64_t w,
                      int64_t L, float* out) {
    crop_pyramid(m, M, H, W, o, h, w, L, out);
}
}
TORCHTRACK_SIGNATURE(crop_pyramid_f32)
