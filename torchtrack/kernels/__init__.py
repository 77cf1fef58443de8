"""Fused CPU kernels for a Gauss-Newton step (``fused.cpp``): forward kinematics, the contour
samples with their projection, image normals and J^T n, the edgels (edge search, the feet's
shadows, ambiguity weights), the line residual's normal equations per stage and the damped,
limit-penalized solve -- with them a step is a handful of calls instead of ~650 PyTorch
operations; and E_S's drawing: the outlines' points (``contour.outline_points``) and their
exact fill with the XOR counts (``fill_outlines``, ``xor_counts``: the rule of
``torchtrack.fit.render``, for which cv2's four fills are the fallback).

Each PyTorch reference (``body.kinematics.forward_kinematics``, ``contour.SamplePlan.projected``,
``tracker.Tracker.edgels`` and ``normal_systems``, ``solver.damped_step``,
``contour.outline_points``; ``edges.search_edges`` and ``ambiguity_weights`` alone) is a few
dozen operations. With one hypothesis their cost was
the operations' overhead (~5-7 us a call), with many the full-size intermediates (and a
sample's search stops at the first edge here; the reference samples the whole window).
``fused.cpp`` computes the same in one loop each: plain C++ on contiguous arrays, no torch
headers, built with the system's C++ compiler the first time it is needed (about a second)
into ``$XDG_CACHE_HOME/torchtrack`` (default ``~/.cache/torchtrack``), keyed by the source's
hash, and called through ``ctypes``. ``torch.utils.cpp_extension`` was the alternative: it
needs ninja and compiles the torch headers (about a minute per build).

The kernels over many samples (projection, edgels, normal equations) split large batches of
hypotheses over PyTorch's thread count (``--threads``; 1 by default), each thread a contiguous
range of hypotheses: the same numbers on any count.

The PyTorch functions stay the reference and the code that runs wherever this does not: on
CUDA, for tensors that need gradients, without a compiler (one log line says why), or with
``TORCHTRACK_FUSED=0`` in the environment (``TORCHTRACK_FUSED=0 torchtrack bench`` times the
reference); ``reference()`` switches it off within a block (the tests compare both paths). The
two agree to float rounding (``tests/test_fused.py``).
"""
from __future__ import annotations

import contextlib
import ctypes
import functools
import hashlib
import logging
import os
import subprocess
import tempfile
from pathlib import Path

import numpy as np
import torch

log = logging.getLogger(__name__)

SOURCE = Path(__file__).with_name("fused.cpp")
FLAGS = ("-O3", "-std=c++17", "-shared", "-fPIC", "-pthread", "-fno-math-errno", "-ffp-contract=off")
_enabled = os.environ.get("TORCHTRACK_FUSED", "1") != "0"
_P, _I, _D = ctypes.c_void_p, ctypes.c_int64, ctypes.c_double


def cache_dir() -> Path:
    return Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "torchtrack"


@functools.cache
def library() -> ctypes.CDLL | None:
    """The built kernels, or None (logged once) where no compiler builds them."""
    compiler = os.environ.get("CXX", "c++")
    source = SOURCE.read_bytes()
    key = hashlib.sha256(source + " ".join((compiler,) + FLAGS).encode()).hexdigest()[:16]
    path = cache_dir() / f"fused-{key}.so"
    try:
        if not path.exists():
            path.parent.mkdir(parents=True, exist_ok=True)
            # built beside its final name and renamed: processes building at once never load half a file
            fd, tmp = tempfile.mkstemp(suffix=".so", dir=path.parent)
            os.close(fd)
            try:
                subprocess.run([compiler, *FLAGS, str(SOURCE), "-o", tmp], check=True, capture_output=True, text=True)
                os.replace(tmp, path)
            finally:
                if os.path.exists(tmp):
                    os.unlink(tmp)
        lib = ctypes.CDLL(str(path))
    except (OSError, subprocess.CalledProcessError) as e:
        detail = e.stderr.strip().splitlines()[-1:] if isinstance(e, subprocess.CalledProcessError) else [str(e)]
        log.info("fused kernels not built (%s): the PyTorch reference runs", " ".join(detail) or e)
        return None
    lib.crop_pyramid_f32.argtypes = [_P] + [_I] * 3 + [_P] + [_I] * 3 + [_P]
    lib.fill_outlines_u8.argtypes = [_P] + [_I] * 3 + [_P] + [_I] * 4
    lib.xor_counts_u8.argtypes = [_P] + [_I] * 4 + [_P] + [_I] * 3 + [_P, _P]
    for dtype in ("f32", "f64"):
        getattr(lib, f"search_edges_{dtype}").argtypes = [_P, _P, _P] + [_I] * 7 + [_P, _P]
        getattr(lib, f"ambiguity_weights_{dtype}").argtypes = ([_P] * 7 + [_I] * 4 + [_P, _I, _I, _D, _P, _P])
        getattr(lib, f"project_samples_{dtype}").argtypes = [_P] * 11 + [_I] * 6 + [_P, _P, _I]
        getattr(lib, f"outline_points_{dtype}").argtypes = [_P] * 10 + [_I] * 5 + [_P]
        getattr(lib, f"forward_kinematics_{dtype}").argtypes = [_P] * 9 + [_I] * 4 + [_P] * 4
        getattr(lib, f"normal_systems_{dtype}").argtypes = ([_P, _P, _I, _I, _I, _P, _P, _P, _I, _P, _P, _P, _I, _P,
                                                             _P, _I, _P, _I, _I, _I, _P, _I])
        getattr(lib, f"damped_step_{dtype}").argtypes = [_P] * 5 + [_I] * 2 + [_D] * 3 + [_P]
        getattr(lib, f"solve_stages_{dtype}").argtypes = [_P] * 4 + [_I] * 3 + [_P] * 2 + [_D] * 3 + [_P]
        getattr(lib, f"edgels_{dtype}").argtypes = ([_P] * 5 + [_I] * 5 + [_P, _I, _I, _I, _P, _I, _P, _P, _P, _D]
                                                    + [_P, _I] + [_P] * 3 + [_I, _I, _D, _P, _P, _P, _I])
    return lib


@contextlib.contextmanager
def reference():
    """Within this block the PyTorch reference runs everywhere."""
    global _enabled
    before, _enabled = _enabled, False
    try:
        yield
    finally:
        _enabled = before


def available(device: torch.device) -> bool:
    """Whether the kernels run for tensors on ``device``: on, built and the CPU."""
    return _enabled and device.type == "cpu" and library() is not None


def usable(*tensors: torch.Tensor) -> bool:
    """Whether the kernels take these floating tensors: ``available`` on the CPU, one float
    dtype, no gradients."""
    dtype = tensors[0].dtype
    return (dtype in (torch.float32, torch.float64)
            and all(t.device.type == "cpu" and t.dtype == dtype and not t.requires_grad for t in tensors)
            and available(tensors[0].device))


def _arr(t: torch.Tensor, dtype: torch.dtype | None = None) -> torch.Tensor:
    """``t`` as a contiguous array of ``dtype`` (bool passes as uint8), without a call into
    PyTorch where it is one already (a ``.to``/``.contiguous`` call costs microseconds, and a
    step passes dozens of arrays)."""
    if (dtype is None or t.dtype == dtype or (dtype == torch.uint8 and t.dtype == torch.bool)) and t.is_contiguous():
        return t
    return t.to(dtype or t.dtype).contiguous()


#: Batches with fewer samples than this run on one thread (starting threads costs ~50 us).
PARALLEL_SAMPLES = 16384


def _threads(B: int, samples: int) -> int:
    """Threads for a kernel over B hypotheses and ``samples`` samples in all: PyTorch's thread
    count (``--threads``; 1 by default) for large batches, else 1."""
    return torch.get_num_threads() if B > 1 and samples >= PARALLEL_SAMPLES else 1


def _suffix(dtype: torch.dtype) -> str:
    return "f32" if dtype == torch.float32 else "f64"


def search_edges(masks: torch.Tensor, uv: torch.Tensor, normals: torch.Tensor, window: int
                 ) -> tuple[torch.Tensor, torch.Tensor]:
    """``torchtrack.fit.edges.search_edges`` (same arguments and results)."""
    B, V, N, _ = uv.shape
    H, W = masks.shape[-2:]
    S = masks.shape[0] if masks.dim() == 4 else 1
    m, uv, normals = _arr(masks), _arr(uv), _arr(normals)
    disp = torch.empty(B, V, N, dtype=uv.dtype)
    found = torch.empty(B, V, N, dtype=torch.bool)
    getattr(library(), f"search_edges_{_suffix(uv.dtype)}")(
        m.data_ptr(), uv.data_ptr(), normals.data_ptr(), S, B // S, V, N, H, W, window, disp.data_ptr(),
        found.data_ptr())
    return disp, found


def ambiguity_weights(edgels: torch.Tensor, disp: torch.Tensor, sample_part: torch.Tensor, seg_a: torch.Tensor,
                      seg_b: torch.Tensor, seg_part: torch.Tensor, seg_valid: torch.Tensor, reach: float,
                      chunks: torch.Tensor) -> torch.Tensor:
    """``torchtrack.fit.edges.ambiguity_weights`` (same arguments and result; ``chunks`` given)."""
    B, V, N, _ = edgels.shape
    Sg = seg_a.shape[2]
    args = [_arr(edgels), _arr(disp), _arr(sample_part, torch.int64), _arr(seg_a), _arr(seg_b),
            _arr(seg_part, torch.int64), _arr(seg_valid.expand(B, V, Sg), torch.uint8), _arr(chunks, torch.int64)]
    nearest = torch.empty(B, V, N, dtype=edgels.dtype)
    weight = torch.empty(B, V, N, dtype=edgels.dtype)
    getattr(library(), f"ambiguity_weights_{_suffix(edgels.dtype)}")(
        *(a.data_ptr() for a in args[:7]), B, V, N, Sg, args[7].data_ptr(), *chunks.shape, float(reach),
        nearest.data_ptr(), weight.data_ptr())
    return weight


def project_samples(plan, frames: torch.Tensor, cams, jacobian: bool) -> tuple[torch.Tensor, torch.Tensor]:
    """``torchtrack.fit.contour.SamplePlan.projected``'s numbers: plan a ``SamplePlan``; frames (B, P, 4, 4)
    the parts' shape frames; cams the ``Cameras`` -> out (C, B, V, N): camera-frame points (3),
    pixels (2), normals (2), J^T n (3) and with ``jacobian`` (C = 17) M row-major (4), xy (2), 1/z (1);
    valid (B, V, N) bool."""
    B, P = frames.shape[:2]
    V, N, nf = len(cams), len(plan.part), plan.num_frusta
    dt = frames.dtype
    axes, cos, sin = plan.ellipsoid
    args = [_arr(x, dt) for x in (frames, cams.R, cams.T, cams.K, cams.dist)]
    args += [_arr(plan.part, torch.int64)]
    args += [_arr(x, dt) for x in (plan.frustum, plan.is_gen, axes, cos, sin)]
    C = 17 if jacobian else 10
    out = torch.empty(C, B, V, N, dtype=dt)
    valid = torch.empty(B, V, N, dtype=torch.bool)
    getattr(library(), f"project_samples_{_suffix(dt)}")(*(a.data_ptr() for a in args), B, P, V, N, nf, C,
                                                         out.data_ptr(), valid.data_ptr(), _threads(B, B * V * N))
    return out, valid


def outline_points(frames: torch.Tensor, cams, parts: torch.Tensor, local: torch.Tensor, ell_axes: torch.Tensor,
                   cos: torch.Tensor, sin: torch.Tensor) -> torch.Tensor:
    """``torchtrack.fit.contour.outline_points``'s pixels: frames (B, P_all, 4, 4) shape frames; parts
    (P,) the parts drawn; local (P, M, 3) the frusta's end-ellipse points in their shape frames;
    ell_axes (P, 3) an ellipsoid's semi-axes (0 for a frustum); cos, sin (M,) of its contour's
    angles -> (B, V, P, M, 2)."""
    B, Pall = frames.shape[:2]
    (P, M), V, dt = local.shape[:2], len(cams), frames.dtype
    args = [_arr(x, dt) for x in (frames, cams.R, cams.T, cams.K, cams.dist)] + [_arr(parts, torch.int64)]
    args += [_arr(x, dt) for x in (local, ell_axes, cos, sin)]
    uv = torch.empty(B, V, P, M, 2, dtype=dt)
    getattr(library(), f"outline_points_{_suffix(dt)}")(*(a.data_ptr() for a in args), B, Pall, P, V, M,
                                                        uv.data_ptr())
    return uv


def forward_kinematics(model, pose: torch.Tensor) -> tuple[torch.Tensor, ...]:
    """``torchtrack.body.kinematics.forward_kinematics``'s numbers: pose (B, D) -> motions,
    frames (B, P, 4, 4), joints (B, J, 3), twists (B, D, 6)."""
    B, D = pose.shape
    P, J = len(model.part_dof), len(model.joint_part)
    dt = pose.dtype
    args = [_arr(pose), _arr(model.exp_terms, dt), _arr(model.dof_order, torch.int64),
            _arr(model.parent_dof, torch.int64),
            _arr(model.twists, dt), _arr(model.part_dof, torch.int64), _arr(model.rest_frames, dt),
            _arr(model.joint_part, torch.int64), _arr(model.rest_joints, dt)]
    motions, frames = torch.empty(B, P, 4, 4, dtype=dt), torch.empty(B, P, 4, 4, dtype=dt)
    joints, twists = torch.empty(B, J, 3, dtype=dt), torch.empty(B, D, 6, dtype=dt)
    getattr(library(), f"forward_kinematics_{_suffix(dt)}")(*(a.data_ptr() for a in args), B, D, P, J,
                                                            motions.data_ptr(), frames.data_ptr(), joints.data_ptr(),
                                                            twists.data_ptr())
    return motions, frames, joints, twists


def normal_systems(points: torch.Tensor, jtn: torch.Tensor, inner: slice, disp: torch.Tensor, weight: torch.Tensor,
                   twists: torch.Tensor, R: torch.Tensor, T: torch.Tensor, dofs: torch.Tensor, moves: torch.Tensor,
                   part: torch.Tensor, member: torch.Tensor) -> torch.Tensor:
    """The line residual's normal equations per stage (``torchtrack.fit.tracker.Tracker.normal_systems``):
    points, jtn (3, B, V, N) camera frame, of which ``inner`` are the residual's Ni samples;
    disp, weight (B, V, Ni);  twists (B, 29, 6) world;  R (V, 3, 3), T (V, 3) the views;  dofs (D,);
    moves (P, D) bool;  part (Ni,);  member (P, St) bool  ->  (B, St, D + 1, D + 1)."""
    _, B, V, N = points.shape
    n0, n1, _ = inner.indices(N)
    D, (P, St) = len(dofs), member.shape
    dt = points.dtype
    args = [_arr(points), _arr(jtn), N, n0, n1 - n0, _arr(disp), _arr(weight), _arr(twists), twists.shape[1],
            _arr(R, dt), _arr(T, dt), _arr(dofs, torch.int64), D, _arr(moves, torch.uint8), _arr(part, torch.int64), P,
            _arr(member, torch.uint8), St,
            B, V]
    out = torch.empty(B, St, D + 1, D + 1, dtype=dt)
    getattr(library(), f"normal_systems_{_suffix(dt)}")(
        *(a.data_ptr() if isinstance(a, torch.Tensor) else a for a in args), out.data_ptr(), _threads(B, B * V * N))
    return out


def damped_step(H: torch.Tensor, g: torch.Tensor, theta: torch.Tensor, lower: torch.Tensor, upper: torch.Tensor,
                stiffness: float, damping: float, ridge: float) -> torch.Tensor:
    """``torchtrack.fit.solver.damped_step`` (same arguments and result)."""
    B, D = g.shape
    args = [_arr(x) for x in (H, g, theta, lower, upper)]
    delta = torch.empty(B, D, dtype=g.dtype)
    getattr(library(), f"damped_step_{_suffix(g.dtype)}")(*(a.data_ptr() for a in args), B, D, float(stiffness),
                                                          float(damping), float(ridge), delta.data_ptr())
    return delta


def solve_stages(F: torch.Tensor, theta: torch.Tensor, lower: torch.Tensor, upper: torch.Tensor, columns: list,
                 stiffness: float, damping: float, ridge: float = 1e-9) -> torch.Tensor:
    """``torchtrack.fit.stages.solve_stages`` (same arguments and result)."""
    B, D = theta.shape
    cols = _arr(torch.cat(columns) if len(columns) > 1 else columns[0], torch.int64)
    start = [0]
    for c in columns:
        start.append(start[-1] + len(c))
    args = [_arr(F), _arr(theta), _arr(lower), _arr(upper)]
    delta = torch.empty(B, D, dtype=theta.dtype)
    getattr(library(), f"solve_stages_{_suffix(theta.dtype)}")(
        *(a.data_ptr() for a in args), B, D, len(columns), cols.data_ptr(), (ctypes.c_int64 * len(start))(*start),
        float(stiffness), float(damping), float(ridge), delta.data_ptr())
    return delta


def edgels(points: torch.Tensor, jtn: torch.Tensor, uv: torch.Tensor, normals: torch.Tensor, valid: torch.Tensor,
           inner: slice, masks: torch.Tensor, origin: torch.Tensor | None, window: int, shadows: tuple | None,
           ambiguity: tuple | None) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``torchtrack.fit.tracker.Tracker.edgels``'s search, shadows and weights in one loop.

    points, jtn (3, B, V, N), uv, normals (2, B, V, N), valid (B, V, N): the projected samples
    (``contour.ProjectedSamples``), of which ``inner`` are the residual's Ni;  masks (V, h, w) or
    (S, V, h, w) whose pixel [0, 0] is level pixel ``origin`` (B, V, 1, 2) (None: 0);
    shadows: None or (R (V, 3, 3), T (V, 3), lower (Ni,) bool, floor reach in metres);
    ambiguity: None or (segments (Sg, 2), segment part (Sg,), sample part (Ni,), chunks (C, L), reach)
    -> disp, weight (B, V, Ni), used (B, V) int64"""
    _, B, V, N = points.shape
    n0, n1, _ = inner.indices(N)
    Ni, dt = n1 - n0, points.dtype
    H, W = masks.shape[-2:]
    S = masks.shape[0] if masks.dim() == 4 else 1
    keep = [_arr(points), _arr(jtn), _arr(uv), _arr(normals), _arr(valid, torch.uint8), _arr(masks, dt)]
    o = None if origin is None else _arr(origin.expand(B, V, 1, 2), dt)
    R, T, lower, floor = shadows if shadows else (None, None, None, 0.0)
    if shadows:
        R, T, lower = _arr(R, dt), _arr(T, dt), _arr(lower, torch.uint8)
    segments, seg_part, sample_part, chunks, reach = ambiguity if ambiguity else (None, None, None, None, 0.0)
    if ambiguity:
        segments, seg_part, sample_part, chunks = (_arr(x, torch.int64) for x in (segments, seg_part, sample_part,
                                                                                   chunks))
    ptr = lambda x: None if x is None else x.data_ptr()
    disp, weight = torch.empty(B, V, Ni, dtype=dt), torch.empty(B, V, Ni, dtype=dt)
    used = torch.empty(B, V, dtype=torch.int64)
    getattr(library(), f"edgels_{_suffix(dt)}")(
        *(x.data_ptr() for x in keep[:5]), B, V, N, n0, Ni, keep[5].data_ptr(), S, H, W, ptr(o), window, ptr(R),
        ptr(T), ptr(lower), float(floor), ptr(segments), 0 if segments is None else len(segments), ptr(seg_part),
        ptr(sample_part), ptr(chunks), *(chunks.shape if ambiguity else (0, 0)), float(reach), disp.data_ptr(),
        weight.data_ptr(), used.data_ptr(), _threads(B, B * V * Ni))
    return disp, weight, used


def crop_pyramid(masks: torch.Tensor, origin: torch.Tensor, size: tuple[int, int], levels: int) -> list[torch.Tensor]:
    """``torchtrack.fit.tracker.cropped_pyramid``'s crops of uint8 masks (M, H, W): each mask's
    ``size`` (w, h) pixels at ``origin`` (M, 2) (x, y) and ``levels - 1`` halvings of them
    -> per level l (factor 2^-l) float32 crops (M, h >> l, w >> l), zero past the full pyramid's images."""
    M, H, W = masks.shape
    w, h = size
    shapes = [(M, h >> l, w >> l) for l in range(levels)]
    out = torch.empty(sum(a * b * c for a, b, c in shapes), dtype=torch.float32)
    library().crop_pyramid_f32(_arr(masks).data_ptr(), M, H, W, _arr(origin, torch.int64).data_ptr(), h, w, levels,
                               out.data_ptr())
    return list(out.split([a * b * c for a, b, c in shapes]))


def fill_outlines(pts: np.ndarray, canvases: np.ndarray, origin: tuple[int, int] = (0, 0)) -> None:
    """Fill ``canvases`` (N, h, w) uint8 (image pixel ``origin`` (x, y) at [0, 0]; set to 1, never
    cleared) with the union of their parts' silhouettes: pts (N, P, M, 2) int32 outline points
    in 1/16 px (``render._outline_pixels``), a pixel in where its centre is in a part's hull."""
    N, P, M, _ = pts.shape
    pts = np.ascontiguousarray(pts, np.int32)
    if not (canvases.flags.c_contiguous and canvases.dtype == np.uint8):
        raise ValueError("fill_outlines: canvases must be C-contiguous uint8")
    library().fill_outlines_u8(pts.ctypes.data, N, P, M, canvases.ctypes.data, canvases.shape[-2], canvases.shape[-1],
                               int(origin[0]), int(origin[1]))


def xor_counts(pts: np.ndarray, observed: np.ndarray, area: np.ndarray) -> np.ndarray:
    """``render._xor_counts`` with ``fill_outlines``' rule: pts (B, V, P, M, 2) int32; observed
    (S, V, H, W) uint8 {0, 1} (B = S * K sequence-major); area (S, V) -> (B, V) int64."""
    B, V, P, M, _ = pts.shape
    S, _, H, W = observed.shape
    pts, observed = np.ascontiguousarray(pts, np.int32), np.ascontiguousarray(observed, np.uint8)
    area = np.ascontiguousarray(area, np.int64)
    out = np.empty((B, V), np.int64)
    library().xor_counts_u8(pts.ctypes.data, B, V, P, M, observed.ctypes.data, S, H, W, area.ctypes.data,
                            out.ctypes.data)
    return out
