"""Fused CPU kernels for a Gauss-Newton step and for E_S, each the same computation as a PyTorch
reference function, written as one C++ loop over contiguous arrays.

The references (the specification, and what runs on CUDA, for tensors that need gradients,
without a compiler or with ``TORCHTRACK_FUSED=0``) and their kernels:

- ``body.kinematics.forward_kinematics``: ``forward_kinematics``
- ``fit.contour.SamplePlan.projected``, ``fit.contour.outline_points``: ``project_samples``, ``outline_points``
- ``fit.edges.search_edges``, ``fit.edges.ambiguity_weights``: ``search_edges``, ``ambiguity_weights``
- ``fit.tracker.Tracker.edgels`` (search, the feet's shadows, ambiguity): ``edgels``
- ``fit.tracker.Tracker.normal_systems`` (line residual): ``normal_systems``
- ``fit.solver.damped_step``, ``fit.stages.solve_stages``: ``damped_step``, ``solve_stages``
- ``fit.tracker.cropped_pyramid``: ``crop_pyramid``
- ``fit.render``'s pixel-centre rule: ``fill_outlines``, ``xor_counts``

A reference is a few dozen tensor operations: at small batches their per-call overhead is the
cost, at large ones their full-size intermediates; a kernel does the same work in one pass. The
two agree to float rounding (``tests/kernels/test_fused.py`` compares them in float64 to 1e-9).

The contract, in three parts:

* **Dispatch** (``usable``): a reference function runs its kernel only when the kernels are on and
  built (``backend() == "fused"``) and every tensor the operation reads is on the CPU, the
  floating ones all of one dtype (float32 or float64), and none needs a gradient
  (``torch.is_grad_enabled() and t.requires_grad``); otherwise the reference runs. Each call site
  passes all the tensors its operation reads (cameras and model included).
* **Signatures** (``signatures.py``): one table gives every kernel's C arguments; the ctypes
  argument types are made from it, and at load the library's own description of each declaration
  must match it (``build.py``).
* **Calls** (``calls.py``): each wrapper below prepares its arrays (contiguous copies, int64
  indices, outputs) and passes them by name to the kernel's checked call (``_kernel``), which
  checks the device, dtype, contiguity, shape and gradient of every array and the sizes'
  conditions against the table, raising ValueError / TypeError before any C code runs. The arrays
  are that call's arguments, so each stays referenced until the kernel returns.

``backend()`` names what this process runs (``"fused"`` or ``"torch"``); ``reference()`` switches
the kernels off within a block (the tests compare both paths). The kernels over many samples
(projection, edgels, normal equations) split large batches of hypotheses over PyTorch's thread
count (``--threads``), each thread a contiguous range of hypotheses: the same numbers on any count.
"""
from __future__ import annotations

import contextlib
import ctypes
import functools
import itertools

import numpy as np
import torch

from torchtrack.kernels import build, calls
from torchtrack.kernels.signatures import FLOAT_SUFFIX, KERNELS

_enabled = True        # reference() sets it False within a block; TORCHTRACK_FUSED=0 is build.load's


@functools.cache
def library() -> ctypes.CDLL | None:
    """The loaded kernels (``build.load``), or None where they are off or cannot be built (logged once)."""
    return build.load()


def backend() -> str:
    """``"fused"`` where the kernels are on and built on this machine (what runs for CPU tensors
    that need no gradient), else ``"torch"`` (the PyTorch reference everywhere). Builds the
    library on its first call if it is not cached; after that a flag test."""
    return "fused" if _enabled and library() is not None else "torch"


@contextlib.contextmanager
def reference():
    """Within this block the PyTorch reference runs everywhere."""
    global _enabled
    before, _enabled = _enabled, False
    try:
        yield
    finally:
        _enabled = before


def usable(*tensors: torch.Tensor | None) -> bool:
    """The dispatch rule: whether an operation reading ``tensors`` (all of them; None entries are
    absent optional ones) runs its kernel. True only when ``backend()`` is ``"fused"``, every
    tensor is on the CPU, the floating ones share one dtype, float32 or float64 (integer and
    bool tensors are indices and masks), and none needs a gradient."""
    if not _enabled or library() is None:
        return False
    grad = torch.is_grad_enabled()
    dtype = None
    for t in tensors:
        if t is None:
            continue
        if not t.is_cpu or (grad and t.requires_grad):
            return False
        d = t.dtype
        if d.is_floating_point:
            if dtype is None:
                dtype = d
            elif d is not dtype:
                return False
    return dtype is None or dtype in FLOAT_SUFFIX


def available(device: torch.device = torch.device("cpu")) -> bool:
    """Whether the kernels run for tensors on ``device``: ``usable`` of no tensors, on the CPU."""
    return device.type == "cpu" and usable()


# ---- calls -----------------------------------------------------------------------------------

_CALLS: dict = {}       # (name, suffix) -> the checked call (calls.checked) of the loaded library's symbol


def _kernel(name: str, suffix: str):
    """The checked call of kernel ``name`` for ``suffix`` (``calls.checked``): it takes the kernel's
    arguments by name, as ``signatures.KERNELS`` lists them."""
    lib = library()
    if lib is None or not _enabled:
        raise RuntimeError(f"{name}_{suffix}: the fused kernels are off or not built here (backend() is 'torch')")
    call = _CALLS.get((name, suffix))
    if call is None or call.library is not lib:
        kernel = KERNELS[name]
        call = calls.checked(kernel, suffix, getattr(lib, kernel.symbol(suffix)))
        call.library = lib
        _CALLS[name, suffix] = call
    return call


def _contiguous(t: torch.Tensor) -> torch.Tensor:
    """``t`` itself where it is contiguous (no call into PyTorch), else a contiguous copy (which the
    caller keeps until the kernel returns)."""
    return t if t.is_contiguous() else t.contiguous()


def _index(t: torch.Tensor) -> torch.Tensor:
    """An index tensor as contiguous int64 (a copy only where it is not)."""
    return t if t.dtype == torch.int64 and t.is_contiguous() else t.to(torch.int64).contiguous()


def _flag(t: torch.Tensor) -> torch.Tensor:
    """A mask as contiguous bool or uint8 (one byte 0/1: what ``u8`` arrays take)."""
    return t if t.dtype in (torch.bool, torch.uint8) and t.is_contiguous() else t.to(torch.uint8).contiguous()


def _sizes(symbol: str, name: str, t: torch.Tensor, dims: int) -> torch.Size:
    """``t``'s shape, which must have ``dims`` dimensions (ValueError naming the argument)."""
    if not isinstance(t, torch.Tensor):
        raise TypeError(f"{symbol}: {name} must be a torch.Tensor, got {type(t).__name__}")
    if t.dim() != dims:
        raise ValueError(f"{symbol}: {name} must have {dims} dimensions, got shape {tuple(t.shape)}")
    return t.shape


def _image(masks: torch.Tensor, dtype: torch.dtype) -> torch.Tensor:
    """Masks as a contiguous array of the kernel's float type: uint8 / bool masks converted (as the
    reference converts them), float ones as they are (another float dtype is the caller's error)."""
    return _contiguous(masks if masks.is_floating_point() else masks.to(dtype))


def _suffix(symbol: str, dtype: torch.dtype) -> str:
    if dtype not in FLOAT_SUFFIX:
        raise TypeError(f"{symbol}: the kernels take float32 or float64, got {dtype}")
    return FLOAT_SUFFIX[dtype]


#: Batches with fewer samples than this run on one thread (starting threads has a cost).
PARALLEL_SAMPLES = 16384


def _threads(B: int, samples: int) -> int:
    """Threads for a kernel over B hypotheses and ``samples`` samples in all: PyTorch's thread
    count (``--threads``; 1 by default) for large batches, else 1."""
    return torch.get_num_threads() if B > 1 and samples >= PARALLEL_SAMPLES else 1


# ---- the kernels -----------------------------------------------------------------------------

def search_edges(masks: torch.Tensor, uv: torch.Tensor, normals: torch.Tensor, window: int
                 ) -> tuple[torch.Tensor, torch.Tensor]:
    """``torchtrack.fit.edges.search_edges``: masks (V, H, W) or (S, V, H, W) of uv's dtype (or uint8 / bool); uv,
    normals (B, V, N, 2), B = S K  ->  disp (B, V, N), found (B, V, N) bool."""
    B, V, N, _ = _sizes("search_edges", "uv", uv, 4)
    masks = masks[None] if masks.dim() == 3 else masks
    S, _, H, W = _sizes("search_edges", "masks", masks, 4)
    disp = torch.empty(B, V, N, dtype=uv.dtype)
    found = torch.empty(B, V, N, dtype=torch.bool)
    _kernel("search_edges", _suffix("search_edges", uv.dtype))(
        masks=_image(masks, uv.dtype), uv=_contiguous(uv), normals=_contiguous(normals), S=S, K=B // max(S, 1), V=V,
        N=N, H=H, W=W, window=int(window), disp=disp, found=found, B=B)
    return disp, found


def ambiguity_weights(edgels: torch.Tensor, disp: torch.Tensor, sample_part: torch.Tensor, seg_a: torch.Tensor,
                      seg_b: torch.Tensor, seg_part: torch.Tensor, seg_valid: torch.Tensor, reach: float,
                      chunks: torch.Tensor) -> torch.Tensor:
    """``torchtrack.fit.edges.ambiguity_weights`` (``chunks`` given): edgels (B, V, N, 2); disp (B, V, N);
    sample_part (N,); seg_a, seg_b (B, V, Sg, 2); seg_part (Sg,); seg_valid broadcastable to
    (B, V, Sg); chunks (C, L)  ->  (B, V, N)."""
    B, V, N, _ = _sizes("ambiguity_weights", "edgels", edgels, 4)
    Sg = _sizes("ambiguity_weights", "seg_a", seg_a, 4)[2]
    C, L = _sizes("ambiguity_weights", "chunks", chunks, 2)
    nearest = torch.empty(B, V, N, dtype=edgels.dtype)
    weight = torch.empty(B, V, N, dtype=edgels.dtype)
    _kernel("ambiguity_weights", _suffix("ambiguity_weights", edgels.dtype))(
        edgels=_contiguous(edgels), disp=_contiguous(disp), sample_part=_index(sample_part),
        seg_a=_contiguous(seg_a), seg_b=_contiguous(seg_b), seg_part=_index(seg_part),
        seg_valid=_flag(seg_valid.expand(B, V, Sg)), B=B, V=V, N=N, Sg=Sg, chunks=_index(chunks), C=C, L=L,
        reach=reach, nearest=nearest, weight=weight)
    return weight


def project_samples(plan, frames: torch.Tensor, cams, jacobian: bool) -> tuple[torch.Tensor, torch.Tensor]:
    """``torchtrack.fit.contour.SamplePlan.projected``'s numbers: plan a ``SamplePlan``; frames (B, P, 4, 4)
    the parts' shape frames; cams the ``Cameras`` -> out (C, B, V, N): camera-frame points (3),
    pixels (2), normals (2), J^T n (3) and with ``jacobian`` (C = 17) M row-major (4), xy (2), 1/z (1);
    valid (B, V, N) bool."""
    B, P, _, _ = _sizes("project_samples", "frames", frames, 4)
    V, N, nf = len(cams), plan.part.shape[0], plan.num_frusta
    axes, cos, sin = plan.ellipsoid
    C = 17 if jacobian else 10
    out = torch.empty(C, B, V, N, dtype=frames.dtype)
    valid = torch.empty(B, V, N, dtype=torch.bool)
    _kernel("project_samples", _suffix("project_samples", frames.dtype))(
        frames=_contiguous(frames), R=_contiguous(cams.R), Tr=_contiguous(cams.T), K=_contiguous(cams.K),
        dist=_contiguous(cams.dist), part=_index(plan.part), frustum=_contiguous(plan.frustum),
        is_gen=_contiguous(plan.is_gen), axes=_contiguous(axes), cos=_contiguous(cos), sin=_contiguous(sin),
        B=B, P=P, V=V, N=N, nf=nf, C=C, out=out, valid=valid, threads=_threads(B, B * V * N))
    return out, valid


def outline_points(frames: torch.Tensor, cams, parts: torch.Tensor, local: torch.Tensor, ell_axes: torch.Tensor,
                   cos: torch.Tensor, sin: torch.Tensor) -> torch.Tensor:
    """``torchtrack.fit.contour.outline_points``'s pixels: frames (B, P_all, 4, 4) shape frames; parts
    (P,) the parts drawn; local (P, M, 3) the frusta's end-ellipse points in their shape frames;
    ell_axes (P, 3) an ellipsoid's semi-axes (0 for a frustum); cos, sin (M,) of its contour's
    angles -> (B, V, P, M, 2)."""
    B, Pall, _, _ = _sizes("outline_points", "frames", frames, 4)
    P, M, _ = _sizes("outline_points", "local", local, 3)
    V = len(cams)
    uv = torch.empty(B, V, P, M, 2, dtype=frames.dtype)
    _kernel("outline_points", _suffix("outline_points", frames.dtype))(
        frames=_contiguous(frames), R=_contiguous(cams.R), Tr=_contiguous(cams.T), K=_contiguous(cams.K),
        dist=_contiguous(cams.dist), parts=_index(parts), local=_contiguous(local),
        ell_axes=_contiguous(ell_axes), cos=_contiguous(cos), sin=_contiguous(sin), B=B, Pall=Pall, P=P, V=V,
        M=M, uv=uv)
    return uv


def forward_kinematics(model, pose: torch.Tensor) -> tuple[torch.Tensor, ...]:
    """``torchtrack.body.kinematics.forward_kinematics``'s numbers: pose (B, D) -> motions,
    frames (B, P, 4, 4), joints (B, J, 3), twists (B, D, 6)."""
    B, D = _sizes("forward_kinematics", "pose", pose, 2)
    P, J, dt = model.part_dof.shape[0], model.joint_part.shape[0], pose.dtype
    motions, frames = torch.empty(B, P, 4, 4, dtype=dt), torch.empty(B, P, 4, 4, dtype=dt)
    joints, twists = torch.empty(B, J, 3, dtype=dt), torch.empty(B, D, 6, dtype=dt)
    _kernel("forward_kinematics", _suffix("forward_kinematics", dt))(
        pose=_contiguous(pose), terms=_contiguous(model.exp_terms), order=_index(model.dof_order),
        parent=_index(model.parent_dof), xi=_contiguous(model.twists), part_dof=_index(model.part_dof),
        rest_frames=_contiguous(model.rest_frames), joint_part=_index(model.joint_part),
        rest_joints=_contiguous(model.rest_joints), B=B, D=D, P=P, J=J, motions=motions, frames=frames,
        joints=joints, twists=twists)
    return motions, frames, joints, twists


def normal_systems(points: torch.Tensor, jtn: torch.Tensor, inner: slice, disp: torch.Tensor, weight: torch.Tensor,
                   twists: torch.Tensor, R: torch.Tensor, T: torch.Tensor, dofs: torch.Tensor, moves: torch.Tensor,
                   part: torch.Tensor, member: torch.Tensor) -> torch.Tensor:
    """The line residual's normal equations per stage (``torchtrack.fit.tracker.Tracker.normal_systems``):
    points, jtn (3, B, V, N) camera frame, of which ``inner`` are the residual's Ni samples;
    disp, weight (B, V, Ni);  twists (B, 36, 6) world;  R (V, 3, 3), T (V, 3) the views;  dofs (D,);
    moves (P, D) bool;  part (Ni,);  member (P, St) bool  ->  (B, St, D + 1, D + 1)."""
    _, B, V, N = _sizes("normal_systems", "points", points, 4)
    n0, n1, _ = inner.indices(N)
    D = dofs.shape[0]
    P, St = _sizes("normal_systems", "member", member, 2)
    out = torch.empty(B, St, D + 1, D + 1, dtype=points.dtype)
    _kernel("normal_systems", _suffix("normal_systems", points.dtype))(
        points=_contiguous(points), jtn=_contiguous(jtn), N=N, n0=n0, Ni=n1 - n0, disp=_contiguous(disp),
        weight=_contiguous(weight), twists=_contiguous(twists), ND=twists.shape[1], R=_contiguous(R),
        Tr=_contiguous(T), dofs=_index(dofs), D=D, moves=_flag(moves), part=_index(part), P=P,
        member=_flag(member), St=St, B=B, V=V, out=out, threads=_threads(B, B * V * N))
    return out


def damped_step(H: torch.Tensor, g: torch.Tensor, theta: torch.Tensor, lower: torch.Tensor, upper: torch.Tensor,
                stiffness: float, damping: float, ridge: float) -> torch.Tensor:
    """``torchtrack.fit.solver.damped_step``: H (B, D, D); g, theta (B, D); lower, upper (D,) -> (B, D)."""
    B, D = _sizes("damped_step", "g", g, 2)
    delta = torch.empty(B, D, dtype=g.dtype)
    _kernel("damped_step", _suffix("damped_step", g.dtype))(
        H=_contiguous(H), g=_contiguous(g), theta=_contiguous(theta), lower=_contiguous(lower),
        upper=_contiguous(upper), B=B, D=D, stiffness=stiffness, damping=damping, ridge=ridge, delta=delta)
    return delta


def solve_stages(F: torch.Tensor, theta: torch.Tensor, lower: torch.Tensor, upper: torch.Tensor, columns: list,
                 stiffness: float, damping: float, ridge: float = 1e-9) -> torch.Tensor:
    """``torchtrack.fit.stages.solve_stages``: F (B, St, D + 1, D + 1); theta (B, D); lower, upper (D,);
    columns St index tensors (D_s,) -> (B, D)."""
    B, D = _sizes("solve_stages", "theta", theta, 2)
    cols = _index(columns[0] if len(columns) == 1 else torch.cat(list(columns)))
    start = torch.tensor(list(itertools.accumulate((c.shape[0] for c in columns), initial=0)), dtype=torch.int64)
    delta = torch.empty(B, D, dtype=theta.dtype)
    _kernel("solve_stages", _suffix("solve_stages", theta.dtype))(
        F=_contiguous(F), theta=_contiguous(theta), lower=_contiguous(lower), upper=_contiguous(upper), B=B,
        D=D, St=len(columns), cols=cols, start=start, stiffness=stiffness, damping=damping, ridge=ridge,
        delta=delta, Nc=cols.shape[0])
    return delta


def edgels(points: torch.Tensor, jtn: torch.Tensor, uv: torch.Tensor, normals: torch.Tensor, valid: torch.Tensor,
           inner: slice, masks: torch.Tensor, origin: torch.Tensor | None, window: int, shadows: tuple | None,
           ambiguity: tuple | None) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``torchtrack.fit.tracker.Tracker.edgels``'s search, shadows and weights in one loop.

    points, jtn (3, B, V, N), uv, normals (2, B, V, N), valid (B, V, N): the projected samples
    (``contour.ProjectedSamples``), of which ``inner`` are the residual's Ni;  masks (V, h, w) or
    (S, V, h, w) whose pixel [0, 0] is level pixel ``origin`` (B or 1, V, 1, 2) (None: 0);
    shadows: None or (R (V, 3, 3), T (V, 3), lower (Ni,) bool, floor reach in metres);
    ambiguity: None or (segments (Sg, 2), segment part (Sg,), sample part (Ni,), chunks (C, L), reach)
    -> disp, weight (B, V, Ni), used (B, V) int64"""
    _, B, V, N = _sizes("edgels", "points", points, 4)
    n0, n1, _ = inner.indices(N)
    Ni, dt = n1 - n0, points.dtype
    masks = masks[None] if masks.dim() == 3 else masks
    S, _, H, W = _sizes("edgels", "masks", masks, 4)
    R, T, lower, floor = shadows if shadows else (None, None, None, 0.0)
    segments, seg_part, sample_part, chunks, reach = ambiguity if ambiguity else (None, None, None, None, 0.0)
    C, L = chunks.shape if ambiguity else (0, 0)
    disp, weight = torch.empty(B, V, Ni, dtype=dt), torch.empty(B, V, Ni, dtype=dt)
    used = torch.empty(B, V, dtype=torch.int64)
    opt = lambda f, x: None if x is None else f(x)
    _kernel("edgels", _suffix("edgels", dt))(
        points=_contiguous(points), jtn=_contiguous(jtn), uv=_contiguous(uv), normals=_contiguous(normals),
        valid=_flag(valid), B=B, V=V, N=N, n0=n0, Ni=Ni, masks=_image(masks, dt), S=S, H=H, W=W,
        origin=None if origin is None else origin.expand(B, V, 1, 2).reshape(B, V, 2).contiguous(),
        window=int(window), R=opt(_contiguous, R), Tr=opt(_contiguous, T), lower=opt(_flag, lower),
        floor_reach=floor, segments=opt(_index, segments), Sg=0 if segments is None else segments.shape[0],
        seg_part=opt(_index, seg_part), sample_part=opt(_index, sample_part), chunks=opt(_index, chunks), C=C,
        L=L, reach=reach, disp=disp, weight=weight, used=used, threads=_threads(B, B * V * Ni))
    return disp, weight, used


def crop_pyramid(masks: torch.Tensor, origin: torch.Tensor, size: tuple[int, int], levels: int) -> list[torch.Tensor]:
    """``torchtrack.fit.tracker.cropped_pyramid``'s crops of uint8 masks (M, H, W): each mask's
    ``size`` (w, h) pixels at ``origin`` (M, 2) (x, y), inside the image, and ``levels - 1``
    halvings of them -> per level l (factor 2^-l) float32 crops (M, h >> l, w >> l), zero past the
    full pyramid's images."""
    M, H, W = _sizes("crop_pyramid", "masks", masks, 3)
    w, h = (int(s) for s in size)
    origin = _index(origin)
    if origin.numel() and bool((origin < 0).any()):
        raise ValueError("crop_pyramid_f32: origins must not be negative")
    counts = [M * (h >> lv) * (w >> lv) for lv in range(levels)]
    out = torch.empty(sum(counts), dtype=torch.float32)
    _kernel("crop_pyramid", "f32")(masks=_contiguous(masks), M=M, H=H, W=W, origin=origin, h=h, w=w, L=int(levels),
                                     out=out, total=sum(counts))
    return list(out.split(counts))


def fill_outlines(pts: np.ndarray, canvases: np.ndarray, origin: tuple[int, int] = (0, 0)) -> None:
    """Fill ``canvases`` (N, h, w) uint8 (image pixel ``origin`` (x, y) at [0, 0]; set to 1, never
    cleared) with the union of their parts' silhouettes: pts (N, P, M, 2) int32 outline points
    in 1/16 px (``render._outline_pixels``), a pixel in where its centre is in a part's hull."""
    if not (isinstance(canvases, np.ndarray) and canvases.flags.c_contiguous and canvases.dtype == np.uint8
            and canvases.flags.writeable and canvases.ndim == 3):
        raise ValueError("fill_outlines: canvases must be a writeable C-contiguous uint8 array (N, h, w)")
    pts = np.ascontiguousarray(pts, np.int32)
    if pts.ndim != 4:
        raise ValueError(f"fill_outlines: pts must be (N, P, M, 2), got shape {pts.shape}")
    N, P, M, _ = pts.shape
    _kernel("fill_outlines", "u8")(pts=torch.from_numpy(pts), N=N, P=P, M=M, canvases=torch.from_numpy(canvases),
                                     h=canvases.shape[1], w=canvases.shape[2], ox=int(origin[0]), oy=int(origin[1]))


def xor_counts(pts: np.ndarray, observed: np.ndarray, area: np.ndarray) -> np.ndarray:
    """``render._xor_counts`` with ``fill_outlines``' rule: pts (B, V, P, M, 2) int32; observed
    (S, V, H, W) uint8 {0, 1} (B = S * K sequence-major); area (S, V) -> (B, V) int64."""
    pts, observed = np.ascontiguousarray(pts, np.int32), np.ascontiguousarray(observed, np.uint8)
    area = np.ascontiguousarray(area, np.int64)
    if pts.ndim != 5 or observed.ndim != 4:
        raise ValueError(f"xor_counts: pts must be (B, V, P, M, 2) and observed (S, V, H, W), got {pts.shape} and "
                         f"{observed.shape}")
    B, V, P, M, _ = pts.shape
    S, _, H, W = observed.shape
    out = np.empty((B, V), np.int64)
    _kernel("xor_counts", "u8")(pts=torch.from_numpy(pts), B=B, V=V, P=P, M=M, observed=torch.from_numpy(observed),
                                  S=S, H=H, W=W, area=torch.from_numpy(area), out=torch.from_numpy(out))
    return out
