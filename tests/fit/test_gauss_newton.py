"""``Tracker.step`` against a Gauss-Newton step computed independently (paper §4.3-4.4).

The step's data -- where the contour samples are and how far the silhouette edge is along
their normals -- come from ``occluding_contours`` and ``search_edges`` (tested on their own in
test_contour.py / test_edges.py). From those data the reference here builds, without any of
the tracker's Jacobian code: each sample as a point fixed on its part, its image motion by
central finite differences of forward kinematics projected with ``cv2.projectPoints`` (lens
distortion included), the ambiguity weights by a plain loop over the predicted edges, and
the weighted least-squares step by ``numpy.linalg.lstsq``. The tracker's step must equal it
(damping off), so a scaled step, a wrong sign or lost weights fail.
"""
import math

import cv2
import numpy as np
import pytest
import torch

from torchtrack.body.kinematics import forward_kinematics
from torchtrack.body.model import DOF_INDEX, PART_INDEX, BodyModel, NUM_DOFS, PART_NAMES
from torchtrack.fit.contour import occluding_contours
from torchtrack.fit.edges import search_edges
from torchtrack.fit.render import render_silhouettes
from torchtrack.fit.shadows import FLOOR_REACH, SHADOW_PARTS
from torchtrack.fit.tracker import Tracker, TrackerConfig
from torchtrack.geometry.pyramid import mask_pyramid


@pytest.fixture(scope="module")
def problem(make_cameras):
    """Two views (the side, where the legs overlap, and a front oblique), a walking pose, its
    silhouettes, and a start 6 deg / 3 cm off."""
    cams = make_cameras(azimuths_deg=(-90.0, -40.0), distance=5.0, focal=1000.0, size=(486, 640),
                        dist=(-0.12, 0.05, 0.001, -0.001, 0.0), dtype=torch.float64)
    model = BodyModel(dtype=torch.float64)
    truth = model.rest_pose(1)
    for name, value in (("l_hip_flex", 0.3), ("r_hip_flex", -0.15), ("l_knee_flex", 0.25), ("r_knee_flex", 0.5)):
        truth[0, DOF_INDEX[name]] = value
    masks = render_silhouettes(model, truth, cams, list(range(len(PART_NAMES))))[0]
    start = truth.clone()
    start[0, DOF_INDEX["r_knee_flex"]] += math.radians(6)
    start[0, DOF_INDEX["l_hip_flex"]] -= math.radians(4)
    start[0, DOF_INDEX["tx"]] += 0.03
    start[0, DOF_INDEX["tz"]] -= 0.015
    return model, cams, masks, start


def _tracker(problem, **kw):
    model, cams, _, start = problem
    cfg = TrackerConfig(scales=1, dof="walk", damping=0.0, **kw)
    return Tracker(model, cams, cfg, start[0, :3])


def _project(cams, v: int, X: np.ndarray) -> np.ndarray:
    """cv2.projectPoints of world points (N, 3) in view v -> (N, 2)."""
    rvec = cv2.Rodrigues(cams.R[v].numpy())[0]
    uv, _ = cv2.projectPoints(X.reshape(-1, 1, 3), rvec, cams.T[v].numpy(), cams.K[v].numpy(), cams.dist[v].numpy())
    return uv[:, 0]


def _fd_rows(model, cams, pose, points, part, normals, dofs, eps=1e-6) -> np.ndarray:
    """n . d(uv)/d(theta) of points fixed on their parts, by central differences.

    points: (V, N, 3) world at ``pose``;  part: (N,);  normals: (V, N, 2)  ->  (V, N, D)"""
    frames = forward_kinematics(model, pose).frames[0, part]               # (N, 4, 4)
    local = (frames[:, :3, :3].transpose(1, 2) @ (points - frames[:, :3, 3])[..., None])[..., 0]   # (V, N, 3)
    rows = np.zeros(points.shape[:2] + (len(dofs),))
    for j, k in enumerate(dofs):
        uv = []
        for sign in (1, -1):
            p = pose.clone()
            p[0, k] += sign * eps
            f = forward_kinematics(model, p).frames[0, part]
            X = ((f[:, :3, :3] @ local[..., None])[..., 0] + f[:, :3, 3]).numpy()
            uv.append(np.stack([_project(cams, v, X[v]) for v in range(len(cams))]))
        rows[..., j] = ((uv[0] - uv[1]) / (2 * eps) * normals.numpy()).sum(-1)
    return rows


def _ambiguity_by_loops(edgels, disp, sample_part, seg_a, seg_b, seg_part, seg_valid, reach) -> np.ndarray:
    """The paper's weights d_b / (2 (d_a + d_b)) with a plain loop over segments (one view).
    edgels: (N, 2);  disp: (N,);  seg_a, seg_b: (S, 2) -> (N,)"""
    w = np.ones(len(edgels))
    for i, (p, d) in enumerate(zip(edgels, disp)):
        best = math.inf
        for a, b, sp, ok in zip(seg_a, seg_b, seg_part, seg_valid):
            if not ok or sp == sample_part[i]:
                continue
            ab, ap = b - a, p - a
            t = min(1.0, max(0.0, float(ap @ ab) / max(float(ab @ ab), 1e-12)))
            best = min(best, float(np.linalg.norm(ap - t * ab)))
        if best <= reach:
            w[i] = best / (2 * (abs(d) + best))
    return w


def _reference_step(tracker, model, masks, start, ambiguity: bool):
    """-> (step (D,), per-view-and-sample weights (V, N)) of the independent reference."""
    level = tracker.levels[0]
    cams = level.cams
    m = mask_pyramid(masks, [level.factor])[0].double()
    kin = forward_kinematics(model, start)
    c = occluding_contours(model, kin, cams, level.samples)
    disp, found = search_edges(m, c.uv, c.normals, tracker.config.window)
    w = (found & c.valid)[0].double().numpy()                              # (V, N)
    part = level.samples.part
    if tracker.config.shadows:
        # the lower legs' samples near the floor whose normal points at the image's "down"
        # (the motion of the point 0.1 mm lower, by OpenCV) are dropped (torchtrack.fit.shadows)
        lower = np.isin(part.numpy(), [PART_INDEX[p] for p in SHADOW_PARTS])
        for v in range(len(cams)):
            X = c.points[0, v].numpy()
            down = _project(cams, v, X - [0.0, 0.0, 1e-4]) - _project(cams, v, X)
            w[v] *= ~(lower & (X[:, 2] < FLOOR_REACH) & ((c.normals[0, v].numpy() * down).sum(-1) > 0))
    if ambiguity:
        e = occluding_contours(model, kin, cams, tracker.edges, normals=False)
        segs = tracker.edges.segments.numpy()
        # the trunk's two parts are one surface: neither's edges are "another part's" for the other
        one = lambda p: np.where(p == PART_INDEX["chest"], PART_INDEX["pelvis"], p)
        seg_part = one(tracker.edges.part.numpy()[segs[:, 0]])
        edgels = (c.uv + disp[..., None] * c.normals)[0].numpy()
        for v in range(len(cams)):
            uv, ok = e.uv[0, v].numpy(), e.valid[0, v].numpy()
            amb = _ambiguity_by_loops(edgels[v], disp[0, v].numpy(), one(part.numpy()), uv[segs[:, 0]], uv[segs[:, 1]],
                                      seg_part, ok[segs[:, 0]] & ok[segs[:, 1]], float(tracker.config.window))
            w[v] *= amb
    rows = _fd_rows(model, cams, start, c.points[0], part, c.normals[0], tracker.dofs.tolist())
    sw = np.sqrt(w.reshape(-1))[:, None]
    step = np.linalg.lstsq(rows.reshape(-1, rows.shape[-1]) * sw, disp[0].numpy().reshape(-1) * sw[:, 0],
                           rcond=None)[0]
    return step, w


@pytest.mark.parametrize("ambiguity", [False, True], ids=["plain", "ambiguity"])
def test_step_equals_a_finite_difference_gauss_newton_step(problem, ambiguity):
    model, _, masks, start = problem
    tracker = _tracker(problem, ambiguity=ambiguity, shadows=True)
    level = tracker.levels[0]
    new, used = tracker.step(start, mask_pyramid(masks, [level.factor])[0].double(), level)
    step = (new - start)[0, tracker.dofs].numpy()
    ref, w = _reference_step(tracker, model, masks, start, ambiguity)
    assert int(used.min()) > 100                                           # both views found edges
    err = np.abs(step - ref).max() / np.abs(ref).max()
    # measured 1.05e-7 / 1.02e-7 (the finite differences' error); a halved step would be 0.5
    assert err < 3e-7, f"step {step} vs reference {ref}"
    assert np.abs(ref).max() > 0.01                                        # a real step, not ~0
    # the calves' lower ends face the floor here: keeping them changes the step (measured by
    # 0.068 / 0.079 of its size, far above the 3e-7 of the comparison)
    kept = _tracker(problem, ambiguity=ambiguity, shadows=False)
    other = (kept.step(start, mask_pyramid(masks, [level.factor])[0].double(), level)[0] - start)[0, tracker.dofs]
    assert np.abs(other.numpy() - ref).max() / np.abs(ref).max() > 0.02
    if ambiguity:
        # the de-weighting matters here: dropping it changes the step by far more than the tolerance
        plain, _ = _reference_step(tracker, model, masks, start, ambiguity=False)
        assert ((w > 0) & (w < 1)).sum() > 100                            # measured 168 of 876 edgels
        # measured 0.050, well above the tolerance
        assert np.abs(plain - ref).max() / np.abs(ref).max() > 0.02


def test_score_is_es_at_the_finest_level(problem):
    """Tracker.score renders at the finest tracking level (here 1/2) and compares with the area-
    averaged masks thresholded strictly above 0.5 (a 2x2 block half covered is background)."""
    from torchtrack.fit.render import silhouette_error
    from torchtrack.geometry.pyramid import mask_pyramid
    model, cams, masks, start = problem
    tracker = Tracker(model, cams, TrackerConfig(scales=2, finest=0.5), start[0, :3])
    poses = torch.cat([start, start + 0.02])
    half = mask_pyramid(masks, [0.5])[0]
    assert bool((half == 0.5).any())
    ref = silhouette_error(render_silhouettes(model, poses, cams.scaled(0.5), tracker.parts, size=half.shape[-2:]),
                           half > 0.5).mean(-1)
    torch.testing.assert_close(tracker.score(poses, masks), ref)


def test_two_hypotheses_are_the_prediction_and_its_legs_swapped(problem):
    model, cams, _, start = problem
    h = Tracker(model, cams, TrackerConfig(hypotheses=2), start[0, :3]).hypotheses(start, torch.Generator())
    assert h.shape == (2, NUM_DOFS) and torch.equal(h[0], start[0])
    assert h[1, DOF_INDEX["l_knee_flex"]] == start[0, DOF_INDEX["r_knee_flex"]]
