"""Occluding contours against rendered silhouettes: every sample lies on the outline of its own
part, and its normal points out of it."""
import math

import cv2
import numpy as np
import pytest
import torch

from torchtrack.body.kinematics import forward_kinematics
from torchtrack.body.model import DOF_INDEX, LUMBAR_DOFS, NUM_DOFS, PART_NAMES, BodyModel
from torchtrack.fit.contour import ELLIPSOID, GEN0, GEN1, RIM0, RIM1, ContourTemplate, occluding_contours
from torchtrack.fit.render import render_silhouettes

UPSAMPLE = 4        # the outlines are rendered at 4x to measure distances to 1/4 pixel
PARTS = list(range(len(PART_NAMES)))


@pytest.fixture(scope="module")
def scene(make_cameras):
    model = BodyModel(dtype=torch.float64)
    # 800 px focal length at 4 m: 200 px per metre at the subject, mild barrel distortion
    cams = make_cameras(azimuths_deg=(90.0, 20.0, 150.0), focal=800.0, distance=4.0, size=(480, 640),
                        dist=(-0.05, 0.01, 0.0, 0.0, 0.0))
    gen = torch.Generator().manual_seed(0)
    pose = model.rest_pose(2)
    lo, hi = model.lower.clamp(min=-0.6), model.upper.clamp(max=0.6)
    pose[:, 6:] = (lo + (hi - lo) * torch.rand(2, NUM_DOFS, generator=gen, dtype=torch.float64))[:, 6:]
    pose[1, 3] = 0.7                                                     # the second one turned
    tpl = ContourTemplate.build(model, PARTS, samples_per_metre=200)
    contours = occluding_contours(model, forward_kinematics(model, pose), cams, tpl)
    return model, cams, pose, tpl, contours


def _bilinear(img, p):
    x = np.clip(p[:, 0], 0, img.shape[1] - 1.001)
    y = np.clip(p[:, 1], 0, img.shape[0] - 1.001)
    x0, y0 = np.floor(x).astype(int), np.floor(y).astype(int)
    fx, fy = x - x0, y - y0
    return (img[y0, x0] * (1 - fx) * (1 - fy) + img[y0, x0 + 1] * fx * (1 - fy)
            + img[y0 + 1, x0] * (1 - fx) * fy + img[y0 + 1, x0 + 1] * fx * fy)


def _signed_distance(mask):
    """Approximate signed distance (pixels, negative inside) to the outline of a binary mask,
    whose pixels are foreground when their centre is inside: half a pixel short of the
    distance between the centres on either side."""
    d_in = cv2.distanceTransform(mask, cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
    d_out = cv2.distanceTransform(1 - mask, cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
    return np.where(mask > 0, 0.5 - d_in, d_out - 0.5)


def _at(mask, p):
    x = np.clip(np.round(p[:, 0]).astype(int), 0, mask.shape[1] - 1)
    y = np.clip(np.round(p[:, 1]).astype(int), 0, mask.shape[0] - 1)
    return mask[y, x]


def test_template_covers_the_parts(scene):
    model, cams, pose, tpl, c = scene
    kinds = {(int(p), int(k)) for p, k in zip(tpl.part, tpl.kind)}
    for p, name in enumerate(PART_NAMES):
        if name == "head":
            assert (p, ELLIPSOID) in kinds
        else:
            assert (p, GEN0) in kinds and (p, GEN1) in kinds
    assert (PART_NAMES.index("l_foot"), RIM0) in kinds and (PART_NAMES.index("l_hand"), RIM1) in kinds
    assert (PART_NAMES.index("l_thigh"), RIM0) not in kinds       # ends inside the torso
    # about one sample per pixel at 200 px/m: a 0.43 m thigh generator has ~86 samples
    thigh = (tpl.part == PART_NAMES.index("l_thigh")) & (tpl.kind == GEN0)
    h = float(model.part_params[PART_NAMES.index("l_thigh"), 0])
    assert int(thigh.sum()) == math.ceil(h * 200)
    B, V, N = c.valid.shape
    assert (B, V, N) == (2, 3, len(tpl.part)) and c.uv.shape == (2, 3, N, 2) and c.jac.shape == (2, 3, N, 2, 3)
    assert float(c.valid.double().mean()) > 0.9


def test_the_trunk_is_sampled_as_one_torso(scene):
    """With the lumbar angles 0 the pelvis and the chest are one frustum: each generator's samples
    run along one straight line, evenly spaced across the cut (one curve, cut between the parts),
    and the ambiguity test sees one part there (``surface``); alone, each part is its own curve."""
    model, cams, pose, tpl, _ = scene
    pelvis, chest = PART_NAMES.index("pelvis"), PART_NAMES.index("chest")
    straight = pose[:1].clone()
    straight[:, [DOF_INDEX[n] for n in LUMBAR_DOFS]] = 0.0
    c = occluding_contours(model, forward_kinematics(model, straight), cams, tpl)
    for k in (GEN0, GEN1):
        on = ((tpl.part == pelvis) | (tpl.part == chest)) & (tpl.kind == k)
        assert tpl.part[on].tolist() == sorted(tpl.part[on].tolist())   # the pelvis's samples, then the chest's
        x = c.points[0, 0][on]                                          # (n, 3) world, view 0
        steps = (x[1:] - x[:-1]).norm(dim=-1)
        assert float(steps.max() - steps.min()) < 1e-9                  # evenly spaced, across the cut too
        ends = (x[-1] - x[0]) / (x[-1] - x[0]).norm()
        assert float(((x - x[0]) - ((x - x[0]) @ ends)[:, None] * ends).norm(dim=-1).max()) < 1e-9   # one line
    assert set(tpl.surface[(tpl.part == pelvis) | (tpl.part == chest)].tolist()) == {pelvis}
    alone = ContourTemplate.build(model, [chest], samples_per_metre=200)
    h = float(model.part_params[chest, 0])
    assert int((alone.kind == GEN0).sum()) == math.ceil(h * 200)
    torch.testing.assert_close(c.normals.norm(dim=-1)[c.valid], torch.ones(int(c.valid.sum()), dtype=torch.float64))


def test_samples_lie_on_the_outline_of_their_part(scene):
    model, cams, pose, tpl, c = scene
    big = cams.scaled(UPSAMPLE)
    uv, valid, part = c.uv.numpy(), c.valid.numpy(), tpl.part.numpy()
    H, W = (int(s) for s in cams.sizes[0])
    assert (uv[valid] > 0).all() and (uv[valid][:, 0] < W - 1).all() and (uv[valid][:, 1] < H - 1).all()
    for p in PARTS:
        masks = render_silhouettes(model, pose, big, [p]).numpy()             # (B, V, 4H, 4W)
        for b in range(2):
            for v in range(3):
                sel = (part == p) & valid[b, v]
                q = (uv[b, v, sel] + 0.5) * UPSAMPLE - 0.5                     # high-resolution pixels
                lo = np.floor(q.min(0)).astype(int) - 8 * UPSAMPLE
                hi = np.ceil(q.max(0)).astype(int) + 8 * UPSAMPLE
                lo, hi = np.maximum(lo, 0), np.minimum(hi, [W * UPSAMPLE, H * UPSAMPLE])
                crop = np.ascontiguousarray(masks[b, v, lo[1]:hi[1], lo[0]:hi[0]])
                assert crop.any(), f"{PART_NAMES[p]} not rendered in pose {b} view {v}"
                d = np.abs(_bilinear(_signed_distance(crop), q - lo)) / UPSAMPLE   # original pixels
                where = f"{PART_NAMES[p]}, pose {b}, view {v}"
                assert d.max() < 1.0, f"{where}: a sample is {d.max():.2f} px off the outline"
                assert d.mean() < 0.4, f"{where}: samples are {d.mean():.2f} px off on average"


def test_normals_point_outward(scene):
    model, cams, pose, tpl, c = scene
    uv, nrm, valid, part = c.uv.numpy(), c.normals.numpy(), c.valid.numpy(), tpl.part.numpy()
    for p in PARTS:
        masks = render_silhouettes(model, pose, cams, [p]).numpy()
        for b in range(2):
            for v in range(3):
                sel = (part == p) & valid[b, v]
                out = _at(masks[b, v], uv[b, v, sel] + 2 * nrm[b, v, sel]) == 0
                inside = _at(masks[b, v], uv[b, v, sel] - 2 * nrm[b, v, sel]) == 1
                where = f"{PART_NAMES[p]}, pose {b}, view {v}"
                assert out.mean() > 0.95, f"{where}: {out.mean():.1%} of normals point out"
                assert inside.mean() > 0.95, f"{where}: {inside.mean():.1%} of samples have the part behind"


def test_contour_jacobian_is_the_projection_jacobian(scene):
    model, cams, pose, tpl, c = scene
    _, J = cams.project_with_jacobian(c.points)
    torch.testing.assert_close(c.jac, J)
    torch.testing.assert_close(c.uv, cams.project(c.points))
