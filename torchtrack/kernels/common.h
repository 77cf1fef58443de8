// Shared by the fused CPU kernels (torchtrack/kernels): types, small helpers, the threading
// over hypotheses and the signature each exported kernel reports.
//
// Each kernel is the same computation as its PyTorch reference (named above it), written as one
// loop: the reference is a few dozen tensor operations whose per-call overhead is the cost at small
// batches, and whose full-size intermediates are the cost at large ones. The references define the
// semantics (and are what runs on CUDA, for tensors that need gradients, or without a compiler);
// tests/kernels/test_fused.py checks these against them. No torch headers: plain C++ on contiguous
// arrays, called through ctypes. The .cpp files beside this one are compiled together into one
// shared library (torchtrack/kernels/build.py).
//
// Layouts (row-major, contiguous): masks (S*V, H, W); uv, normals, edgels, segment ends
// (B, V, N or Sg, 2) in search_edges and ambiguity_weights; per-sample outputs (B, V, N).
// B = S * K hypotheses, sequence-major. The contour samples (project_samples, edgels,
// normal_systems) are coordinates first, (k, B, V, N), as torchtrack/fit/contour.py has them.
//
// The C interface is declared once, in torchtrack/kernels/signatures.py. Every exported kernel
// also exports `<symbol>_signature()` (TORCHTRACK_SIGNATURE below): its name and argument kinds as
// the compiler sees its declaration, which the loader compares with that table before any call.
#pragma once

#include <algorithm>
#include <cmath>
#include <cstddef>
#include <cstdint>
#include <limits>
#include <string>
#include <thread>
#include <vector>

namespace {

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

// ---- signatures -------------------------------------------------------------------------------
// The kind of each argument type, as torchtrack/kernels/signatures.py spells it.
template <typename X>
struct Kind;
#define TORCHTRACK_KIND(type, text) \
    template <>                     \
    struct Kind<type> {             \
        static constexpr const char* name = text; \
    };
TORCHTRACK_KIND(void, "void")
TORCHTRACK_KIND(int64_t, "i64")
TORCHTRACK_KIND(double, "f64")
TORCHTRACK_KIND(const float*, "const f32*")
TORCHTRACK_KIND(float*, "f32*")
TORCHTRACK_KIND(const double*, "const f64*")
TORCHTRACK_KIND(double*, "f64*")
TORCHTRACK_KIND(const int64_t*, "const i64*")
TORCHTRACK_KIND(int64_t*, "i64*")
TORCHTRACK_KIND(const int32_t*, "const i32*")
TORCHTRACK_KIND(int32_t*, "i32*")
TORCHTRACK_KIND(const uint8_t*, "const u8*")
TORCHTRACK_KIND(uint8_t*, "u8*")
#undef TORCHTRACK_KIND

// "name(kind, kind, ...) -> kind" of a function: from its type, so it cannot disagree with it.
template <typename R, typename... A>
std::string signature_of(const char* name, R (*)(A...)) {
    const char* kinds[] = {Kind<A>::name..., nullptr};
    std::string s = std::string(name) + "(";
    for (std::size_t i = 0; i < sizeof...(A); ++i) s += std::string(i ? ", " : "") + kinds[i];
    return s + ") -> " + Kind<R>::name;
}

}  // namespace

// Exports `<fn>_signature()` for the exported kernel fn (after its definition).
#define TORCHTRACK_SIGNATURE(fn)                                    \
    extern "C" const char* fn##_signature() {                       \
        static const std::string s = signature_of(#fn, &fn);        \
        return s.c_str();                                           \
    }

// Instantiates a file's kernels for float (suffix f32) and double (f64) and their signatures:
// EXPORTS(T, X) defines the extern "C" entry points, SIGNATURES(X) their <symbol>_signature().
#define TORCHTRACK_INSTANTIATE(EXPORTS, SIGNATURES) \
    extern "C" {                                  \
    EXPORTS(float, f32)                           \
    EXPORTS(double, f64)                          \
    }                                             \
    SIGNATURES(f32)                               \
    SIGNATURES(f64)
