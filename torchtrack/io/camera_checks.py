"""The one check every calibration passes through, whatever its format (``io.calibration.
read_calibration``: intri/extri.yml, Pose2Sim TOML, OpenCV XML/YAML per camera, a MoBo
sequence's; so ``track``, ``masks``, ``calib convert`` and ``calib check`` all see it).

A camera is refused, in one InputError line naming its file, the camera and the value, unless

* every number of K, the distortion, R and T is finite;
* K's focal lengths are > 0 and its last row is (0, 0, 1);
* R is a rotation: ``max |R R^T - I| <= ORTHONORMAL_TOL`` (1e-3: a matrix written with six
  significant digits is within 1e-5) and ``det R > 0`` (not a reflection);
* the lens is one the pinhole-plus-distortion model describes: from the image centre to its
  farthest corner, the radial factor ``1 + k1 r^2 + k2 r^4 + k3 r^6`` stays within
  ``RADIAL_FACTOR`` (no pixel drawn more than twice or half as far from the centre as a pinhole
  would) and the distorted radius keeps growing with r; ``|p1|, |p2| <= TANGENTIAL_MAX``;
* no camera is listed twice, nor has a translation beyond ``FARTHEST`` file units;
* with two cameras or more whose optical axes are not all parallel, the capture volume -- the
  point nearest to all their optical axes (least squares) -- lies in front of every camera.

Image sizes (positive whole pixels, or unknown until the masks give them) are checked where
they are read (``io.easymocap.image_size``).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from torchtrack.checks import InputError
from torchtrack.geometry.camera import Cameras

ORTHONORMAL_TOL = 1e-3
RADIAL_FACTOR = (0.5, 2.0)
TANGENTIAL_MAX = 0.1
FARTHEST = 1e7           # file units a camera centre may lie from the origin (10 km in millimetres)
PARALLEL_EIG = 1e-3      # smallest eigenvalue of sum(I - d d^T) / V below which the axes count as parallel


def _fmt(a) -> str:
    """A value on one line, 4 significant digits."""
    return str(np.vectorize(lambda x: float(f"{x:.4g}"))(np.asarray(a, dtype=np.float64)).tolist())


def check_cameras(cams: Cameras, intrinsics: list[Path], extrinsics: list[Path]) -> None:
    """InputError for the first camera that fails (the module's docstring). ``intrinsics``,
    ``extrinsics``: per camera, the file its K and distortion, and its R and T, came from."""
    twice = sorted({n for n in cams.names if cams.names.count(n) > 1})
    if twice:
        where = intrinsics[cams.names.index(twice[0])]
        raise InputError(f"{where}: camera {', '.join(twice)} is listed more than once")
    K, D = cams.K.double().cpu().numpy(), cams.dist.double().cpu().numpy()
    R, T = cams.R.double().cpu().numpy(), cams.T.double().cpu().numpy()
    sizes = cams.sizes.cpu().numpy()
    for i, name in enumerate(cams.names):
        fi, fe = intrinsics[i], extrinsics[i]
        for what, value, where in (("K", K[i], fi), ("distortion", D[i], fi), ("R", R[i], fe), ("T", T[i], fe)):
            if not np.isfinite(value).all():
                raise InputError(f"{where}: camera {name}'s {what} is not finite: {_fmt(value)}")
        far = float(np.abs(T[i]).max())                        # |C| = |T| for a rotation R
        if far > FARTHEST:
            raise InputError(f"{fe}: camera {name}'s translation reaches {far:.3g} file units (at most "
                             f"{FARTHEST:g}: 10 km in millimetres)")
        fx, fy = K[i, 0, 0], K[i, 1, 1]
        if not (fx > 0 and fy > 0):
            raise InputError(f"{fi}: camera {name}'s focal lengths (fx {fx:g}, fy {fy:g} px) must be positive")
        if np.abs(K[i, 2] - (0.0, 0.0, 1.0)).max() > 1e-9:
            raise InputError(f"{fi}: camera {name}'s K has last row {_fmt(K[i, 2])}, expected [0, 0, 1]")
        err = float(np.abs(R[i] @ R[i].T - np.eye(3)).max())
        if err > ORTHONORMAL_TOL:
            raise InputError(f"{fe}: camera {name}'s rotation is not orthonormal (max |R R^T - I| = {err:.3g}, "
                             f"at most {ORTHONORMAL_TOL:g}): {_fmt(R[i])}")
        if np.linalg.det(R[i]) < 0:
            raise InputError(f"{fe}: camera {name}'s rotation is a reflection (determinant "
                             f"{np.linalg.det(R[i]):.3g}, not +1)")
        _check_lens(name, fi, K[i], D[i], sizes[i])
    _check_facing(cams.names, R, T, extrinsics)


def _check_lens(name: str, path: Path, K: np.ndarray, d: np.ndarray, size: np.ndarray) -> None:
    k1, k2, p1, p2, k3 = d
    if max(abs(p1), abs(p2)) > TANGENTIAL_MAX:
        raise InputError(f"{path}: camera {name}'s tangential distortion (p1 {p1:g}, p2 {p2:g}) exceeds "
                         f"{TANGENTIAL_MAX:g}")
    h, w = size if size.min() > 0 else (2 * (K[1, 2] + 0.5), 2 * (K[0, 2] + 0.5))   # unknown: centred
    corners = np.array([[-0.5, -0.5], [w - 0.5, -0.5], [-0.5, h - 0.5], [w - 0.5, h - 0.5]])
    reach = float(np.hypot((corners[:, 0] - K[0, 2]) / K[0, 0], (corners[:, 1] - K[1, 2]) / K[1, 1]).max())
    r = np.linspace(0.0, reach, 256)
    factor = 1 + k1 * r ** 2 + k2 * r ** 4 + k3 * r ** 6
    low, high = RADIAL_FACTOR
    bad = (factor < low) | (factor > high)
    if bad.any() or np.any(np.diff(r * factor) <= 0):
        at = float(r[np.argmax(bad)]) if bad.any() else float(r[1:][np.argmax(np.diff(r * factor) <= 0)])
        raise InputError(f"{path}: camera {name}'s radial distortion (k1 {k1:g}, k2 {k2:g}, k3 {k3:g}) is not a "
                         f"lens this model describes: at {at:.2f} focal lengths from the centre (its image "
                         f"reaches {reach:.2f}) it scales the radius by {1 + k1 * at**2 + k2 * at**4 + k3 * at**6:.3g} "
                         f"(within {low:g}-{high:g}, growing with the radius)")


def _check_facing(names: list[str], R: np.ndarray, T: np.ndarray, files: list[Path]) -> None:
    """InputError unless the point nearest to all optical axes is in front of every camera."""
    if len(names) < 2:
        return
    centres = -np.einsum("vji,vj->vi", R, T)                   # C = -R^T T
    axes = R[:, 2]                                             # the optical axes' world directions
    P = np.eye(3)[None] - axes[:, :, None] * axes[:, None, :]  # (V, 3, 3) projections off each axis
    A, b = P.sum(0), np.einsum("vij,vj->i", P, centres)
    if np.linalg.eigvalsh(A / len(names))[0] < PARALLEL_EIG:  # axes (nearly) parallel: no one nearest point
        return
    point = np.linalg.solve(A, b)
    depth = np.einsum("vij,j->vi", R, point)[:, 2] + T[:, 2]
    behind = np.flatnonzero(depth <= 0)
    if behind.size:
        i = behind[0]
        raise InputError(f"{files[i]}: camera {names[i]} faces away from the capture volume: the point nearest "
                         f"to all cameras' optical axes, {_fmt(point)}, is {-depth[i]:.3g} (file units) behind it")
