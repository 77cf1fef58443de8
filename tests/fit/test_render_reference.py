"""The renderer against rasterizations that share none of its code (paper eq. 12's model masks).

References, per part, from the part's pose (``forward_kinematics``) and the camera matrices:

* the head (an ellipsoid): its exact image, the conic ``C = (P Q* P^T)^-1`` of the dual
  quadric ``Q*``, filled by testing every pixel centre against the conic;
* a frustum: the convex hull of its two end ellipses projected densely (1024 points each)
  with ``cv2.projectPoints``, filled by testing every pixel centre against the hull's edges.

For a pinhole camera both are exact outlines (a frustum is the convex hull of its end
ellipses). A mask's boundary error is measured as ``|mask XOR reference| / perimeter`` (the
mean distance between the two boundaries, in pixels) and its bias as the shift of its
centroid; half a pixel of shift is far outside either tolerance.

``cv2.ellipse``/``cv2.fillConvexPoly`` are no reference: they fill rounded spans, i.e. also
pixels whose centres are up to half a pixel outside (cv2.ellipse of the exact conic is 0.43 px
off the pixel-centre fill); that is how the renderer's own bias showed (see torchtrack.fit.render).
"""

import cv2
import numpy as np
import pytest
import torch

from torchtrack.body.kinematics import forward_kinematics
from torchtrack.body.model import DOF_INDEX, PART_INDEX, PART_NAMES, BodyModel
from torchtrack.fit.render import render_silhouettes

H, W = 486, 640


@pytest.fixture(scope="module")
def scene(make_cameras):
    """A pinhole (no distortion) side view and a front-oblique one, ~200 px per metre, of a pose
    with bent, turned and raised limbs."""
    cams = make_cameras(azimuths_deg=(-90.0, -35.0), distance=4.0, focal=800.0, size=(H, W))
    model = BodyModel(dtype=torch.float64)
    pose = model.rest_pose(1)
    for name, v in (("l_hip_flex", 0.5), ("r_hip_flex", -0.3), ("r_knee_flex", 0.9), ("l_shoulder_abd", 0.6),
                    ("r_shoulder_flex", 0.8), ("r_elbow_flex", 1.1), ("l_ankle_flex", 0.3), ("neck_flex", 0.3),
                    ("rz", 0.25), ("ry", 0.1)):
        pose[0, DOF_INDEX[name]] = v
    return model, cams, pose


def _conic(model, kin, cams, v):
    """The head's image conic in view v (3, 3), scaled so that the inside is negative."""
    p = PART_INDEX["head"]
    c, a, b, _ = model.part_params[p].tolist()
    F = kin.frames[0, p].numpy()
    Qd = F @ np.diag([a * a, b * b, c * c, -1.0]) @ F.T
    P = cams.K[v].numpy() @ np.hstack([cams.R[v].numpy(), cams.T[v].numpy()[:, None]])
    Cd = P @ Qd @ P.T
    C = np.linalg.inv(Cd)
    centre = Cd[:2, 2] / Cd[2, 2]
    return C if np.array([*centre, 1]) @ C @ np.array([*centre, 1]) < 0 else -C


def _pixel_centres():
    v, u = np.mgrid[0:H, 0:W]
    return np.stack([u.ravel(), v.ravel()], -1).astype(np.float64)


def _head_exact(C) -> np.ndarray:
    x = np.hstack([_pixel_centres(), np.ones((H * W, 1))])
    return (np.einsum("ni,ij,nj->n", x, C, x) <= 0).reshape(H, W).astype(np.uint8)


def _frustum_exact(model, kin, cams, v, p, n=1024) -> np.ndarray:
    h, a, b, m = model.part_params[p].tolist()
    phi = np.arange(n) * (2 * np.pi / n)
    ends = [np.stack([a * np.cos(phi), b * np.sin(phi), np.zeros(n)], -1),
            np.stack([m * a * np.cos(phi), m * b * np.sin(phi), np.full(n, h)], -1)]
    F = kin.frames[0, p].numpy()
    X = np.concatenate(ends) @ F[:3, :3].T + F[:3, 3]
    rvec = cv2.Rodrigues(cams.R[v].numpy())[0]
    uv = cv2.projectPoints(X[:, None], rvec, cams.T[v].numpy(), cams.K[v].numpy(), np.zeros(5))[0][:, 0]
    hull = cv2.convexHull(uv.astype(np.float32))[:, 0].astype(np.float64)
    # pixel centres inside every edge of the (counter-clockwise in image axes) hull
    lo, hi = np.floor(hull.min(0)).astype(int) - 1, np.ceil(hull.max(0)).astype(int) + 1
    lo, hi = np.maximum(lo, 0), np.minimum(hi, [W - 1, H - 1])
    vv, uu = np.mgrid[lo[1]:hi[1] + 1, lo[0]:hi[0] + 1]
    q = np.stack([uu.ravel(), vv.ravel()], -1).astype(np.float64)
    e0, e1 = hull, np.roll(hull, -1, axis=0)
    cross = (e1[:, 0] - e0[:, 0])[None] * (q[:, 1:2] - e0[:, 1][None]) - \
            (e1[:, 1] - e0[:, 1])[None] * (q[:, 0:1] - e0[:, 0][None])
    inside = (cross >= 0).all(1) | (cross <= 0).all(1)
    out = np.zeros((H, W), np.uint8)
    out[vv.ravel()[inside], uu.ravel()[inside]] = 1
    return out


def _boundary_error(mask: np.ndarray, ref: np.ndarray) -> tuple[float, float]:
    """(mean boundary distance = |XOR| / perimeter, centroid shift) in pixels."""
    contours, _ = cv2.findContours(ref, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    perimeter = sum(cv2.arcLength(c, True) for c in contours)
    xor = float((mask ^ ref).sum())
    cm, cr = (np.argwhere(x).mean(0) for x in (mask, ref))
    return xor / perimeter, float(np.abs(cm - cr).max())


def _render_part(model, cams, pose, p):
    return render_silhouettes(model, pose, cams, [p])[0].numpy()


def test_head_matches_its_exact_projected_conic(scene):
    model, cams, pose = scene
    kin = forward_kinematics(model, pose)
    for v in range(len(cams)):
        C = _conic(model, kin, cams, v)
        exact = _head_exact(C)
        ours = _render_part(model, cams, pose, PART_INDEX["head"])[v]
        assert 1000 < exact.sum() < 3000                                  # ~40 x 48 px
        err, shift = _boundary_error(ours, exact)
        assert err < 0.25 and shift < 0.2, (v, err, shift)                # measured <= 0.10 px, 0.09 px


@pytest.mark.parametrize("part", [p for p in PART_NAMES if p != "head"])
def test_frustum_matches_its_exact_projected_outline(scene, part):
    model, cams, pose = scene
    kin = forward_kinematics(model, pose)
    p = PART_INDEX[part]
    ours = _render_part(model, cams, pose, p)
    for v in range(len(cams)):
        ref = _frustum_exact(model, kin, cams, v, p)
        assert ref.sum() > 20
        err, shift = _boundary_error(ours[v], ref)
        assert err < 0.25 and shift < 0.3, (part, v, err, shift)          # measured <= 0.14 px, 0.16 px
