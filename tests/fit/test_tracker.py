"""The fit (paper §4): recovery of perturbed poses on model-rendered masks, batched vs loop,
degenerate inputs, hypotheses."""
import math

import pytest
import torch

from torchtrack.body.model import DOF_INDEX, BodyModel, DofSet, NUM_DOFS, PART_NAMES
from torchtrack.fit.render import render_silhouettes
from torchtrack.fit.tracker import Tracker, TrackerConfig, _boxes, _reduced_boxes, cropped_pyramid
from torchtrack.geometry.pyramid import mask_pyramid

# the legs' model (``body``'s staged fit has its own tests in test_stages.py: from these
# 5 cm / 3 cm translation offsets it does not end within this file's tolerances in ty)
DOF = "gait_rot"


@pytest.fixture(scope="module")
def scene(make_cameras):
    """A default body mid-stride seen by four cameras about 5 m away (side, front oblique,
    front, rear oblique), and its rendered silhouettes."""
    cams = make_cameras(azimuths_deg=(-90.0, -45.0, 0.0, -135.0), distance=5.0, focal=1000.0, size=(486, 640),
                        dist=(-0.12, 0.05, 0.0, 0.0, 0.0), dtype=torch.float32)
    model = BodyModel(dtype=torch.float64)
    truth = model.rest_pose(1)
    for name, value in (("l_hip_flex", 0.35), ("r_hip_flex", -0.2), ("l_knee_flex", 0.3), ("r_knee_flex", 0.6),
                        ("l_hip_abd", 0.05)):
        truth[0, DOF_INDEX[name]] = value
    parts = Tracker(model.to(torch.float32), cams, TrackerConfig(dof=DOF), truth[0, :3].float()).parts
    masks = render_silhouettes(model, truth, cams.to(dtype=torch.float64), parts)[0]
    return cams, truth.float(), masks


def _tracker(scene, **kw):
    cams, truth, _ = scene
    return Tracker(BodyModel(dtype=torch.float32), cams, TrackerConfig(**{"dof": DOF, **kw}), truth[0, :3])


def test_recovers_knee_and_translation_perturbation(scene):
    _, truth, masks = scene
    start = truth.clone()
    start[0, DOF_INDEX["r_knee_flex"]] += math.radians(10)
    start[0, DOF_INDEX["tx"]] += 0.05
    start[0, DOF_INDEX["ty"]] -= 0.03
    fitted, info = _tracker(scene).fit(start, masks)
    err = (fitted - truth)[0]
    assert abs(math.degrees(float(err[DOF_INDEX["r_knee_flex"]]))) < 1.5
    assert float(err[:3].norm()) < 0.01
    assert all(float(e.min()) > 50 for e in info.edgels)            # every view found edges
    # the start was really off: the same check fails on it
    assert abs(math.degrees(float((start - truth)[0, DOF_INDEX["r_knee_flex"]]))) > 9


def test_one_scale_two_row_residual_and_no_ambiguity_also_converge(scene):
    _, truth, masks = scene
    start = truth.clone()
    start[0, DOF_INDEX["l_hip_flex"]] -= math.radians(8)
    start[0, DOF_INDEX["tz"]] += 0.03
    # the paper's two-row form also asks for no motion along the contour, so it slides the
    # (vertical) leg and torso contours up and down reluctantly: with 5 iterations per level
    # it only has to halve the height error (with 3 it does not)
    for kw, tz_tol in (({"scales": 1, "iterations": 6}, 0.01), ({"residual": "point", "iterations": 5}, 0.015),
                       ({"ambiguity": False}, 0.01)):
        fitted, _ = _tracker(scene, **kw).fit(start, masks)
        assert abs(math.degrees(float((fitted - truth)[0, DOF_INDEX["l_hip_flex"]]))) < 2, kw
        assert abs(float((fitted - truth)[0, DOF_INDEX["tz"]])) < tz_tol, kw


def test_batched_fit_equals_per_hypothesis_loop(scene):
    _, truth, masks = scene
    g = torch.Generator().manual_seed(3)
    starts = truth.repeat(3, 1)
    tr = _tracker(scene)
    starts[:, tr.dofs] += 0.05 * torch.randn(3, len(tr.dofs), generator=g)
    batched, _ = tr.fit(starts, masks)
    for b in range(3):
        alone, _ = tr.fit(starts[b:b + 1], masks)
        assert torch.allclose(batched[b], alone[0], atol=2e-5), b


def test_inactive_dofs_are_untouched(scene):
    _, truth, masks = scene
    start = truth.clone()
    start[0, DOF_INDEX["l_shoulder_flex"]] = 0.4
    start[0, DOF_INDEX["tx"]] += 0.03
    tr = _tracker(scene)
    fitted, _ = tr.fit(start, masks)
    inactive = torch.ones(NUM_DOFS, dtype=torch.bool)
    inactive[tr.dofs] = False
    assert torch.equal(fitted[0, inactive], start[0, inactive])


def test_no_edges_leave_the_pose_unchanged(scene):
    _, truth, masks = scene
    tr = _tracker(scene)
    start = truth.repeat(2, 1)
    start[1, DOF_INDEX["tx"]] += 0.02
    fitted, info = tr.fit(start, torch.zeros_like(masks))              # all background
    assert torch.equal(fitted, start)
    assert all(int(e.sum()) == 0 for e in info.edgels)
    far = truth.clone()
    far[0, DOF_INDEX["tx"]] += 3.0                                      # the model is far from the person
    fitted, _ = tr.fit(far, masks)
    assert torch.isfinite(fitted).all()


def test_one_empty_view_still_fits_without_nan(scene):
    _, truth, masks = scene
    m = masks.clone()
    m[2] = 0
    start = truth.clone()
    start[0, DOF_INDEX["tx"]] += 0.04
    fitted, _ = _tracker(scene).fit(start, m)
    assert torch.isfinite(fitted).all()
    assert abs(float((fitted - truth)[0, DOF_INDEX["tx"]])) < 0.015


def test_hypotheses_include_prediction_and_leg_swap(scene):
    _, truth, _ = scene
    tr = _tracker(scene, hypotheses=5)
    h = tr.hypotheses(truth, torch.Generator().manual_seed(0))
    assert h.shape == (5, NUM_DOFS)
    assert torch.equal(h[0], truth[0])
    assert h[1, DOF_INDEX["l_knee_flex"]] == truth[0, DOF_INDEX["r_knee_flex"]]
    assert h[1, DOF_INDEX["r_hip_flex"]] == truth[0, DOF_INDEX["l_hip_flex"]]
    assert not torch.equal(h[2], h[3])


def test_score_prefers_the_truth(scene):
    _, truth, masks = scene
    tr = _tracker(scene)
    off = truth.clone()
    off[0, DOF_INDEX["tx"]] += 0.06
    es = tr.score(torch.cat([truth, off]), masks)
    assert float(es[0]) < 0.08 and float(es[0]) + 0.05 < float(es[1])   # half-res rasterization costs ~6%


def test_mask_pyramid_area_averages():
    m = torch.zeros(1, 8, 8)
    m[0, :4, :4] = 1
    m[0, 4, 4] = 1
    half, quarter = mask_pyramid(m, [0.5, 0.25])
    assert half.shape == (1, 4, 4) and quarter.shape == (1, 2, 2)
    assert float(half[0, 2, 2]) == 0.25 and float(quarter[0, 0, 0]) == 1.0


def test_cpu_pyramid_equals_avg_pool():
    import torch.nn.functional as F
    m = (torch.rand(3, 37, 50, generator=torch.Generator().manual_seed(0)) > 0.5).to(torch.uint8)
    half, quarter = mask_pyramid(m, [0.5, 0.25])
    ref = F.avg_pool2d(m.float()[:, None], 2)
    assert torch.allclose(half, ref[:, 0], atol=1e-6)
    assert torch.allclose(quarter, F.avg_pool2d(ref, 2)[:, 0], atol=1e-6)


@pytest.mark.parametrize("H, W, factors", [(486, 640, [0.5, 1.0]), (37, 51, [0.25, 0.5]),
                                           (37, 51, [0.125, 0.25, 0.5, 1.0])])
def test_cropped_pyramid_holds_every_nonzero_pixel_of_the_full_one(H, W, factors):
    """Crops of each level equal the full pyramid padded with zeros, at their origins, and
    the full pyramid is zero outside them: silhouettes inside, at the odd border (where the
    full pyramid drops a row and a column), filling the image, one pixel, none."""
    g = torch.Generator().manual_seed(0)
    m = torch.zeros(5, H, W, dtype=torch.uint8)
    boxes = [(3, 5, 10, 12), (H - 7, W - 9, 7, 9), (0, 0, H, W), (10, 20, 1, 1), (0, 0, 0, 0)]
    for i, (y0, x0, h, w) in enumerate(boxes):
        m[i, y0:y0 + h, x0:x0 + w] = (torch.rand(h, w, generator=g) > 0.3).to(torch.uint8)
    for full, (crops, origins) in zip(mask_pyramid(m, factors), cropped_pyramid(m, factors)):
        h, w = crops.shape[1:]
        for i in range(len(m)):
            x, y = origins[i].tolist()
            padded = torch.zeros(full.shape[1] + 2 * h, full.shape[2] + 2 * w)
            padded[h:h + full.shape[1], w:w + full.shape[2]] = full[i]
            assert torch.equal(padded[h + y:2 * h + y, w + x:2 * w + x], crops[i])
            outside = full[i].clone()
            outside[y:y + h, x:x + w] = 0
            assert not outside.any()


def test_cropped_pyramid_crops_small_silhouettes():
    m = torch.zeros(2, 486, 640, dtype=torch.uint8)
    m[0, 100:180, 201:241] = 1
    m[1, 300:350, 500:560] = 1
    (half, at_half), (full, at_full) = cropped_pyramid(m, [0.5, 1.0])
    assert full.shape == (2, 80, 60) and half.shape == (2, 40, 30)          # the larger box, even
    assert at_full.tolist() == [[200, 100], [500, 300]] and at_half.tolist() == [[100, 50], [250, 150]]


def test_boxes_off_the_cpu_path_equal_opencv():
    """The reductions used on other devices (run here on the CPU) give cv2.boundingRect's boxes,
    empty and one-pixel masks included."""
    g = torch.Generator().manual_seed(1)
    m = torch.zeros(4, 30, 40, dtype=torch.uint8)
    m[0, 3:9, 5:22] = (torch.rand(6, 17, generator=g) > 0.5).to(torch.uint8)
    m[1, 29, 39] = 1
    m[2] = 1
    ref = _boxes(m)
    assert ref[3].tolist() == [0, 0, 0, 0] and ref[1].tolist() == [39, 29, 1, 1] and ref[2].tolist() == [0, 0, 40, 30]
    assert (_reduced_boxes(m) == ref).all()


def test_end_spacing_thins_only_the_last_stage_of_a_staged_set(scene):
    """At the finest level ``body``'s last stage (head, arms, hands, feet) is sampled
    ``end_spacing`` apart, its trunk and legs ``spacing`` apart; the coarser level and an
    unstaged set keep ``spacing`` on every part."""
    cams, truth, _ = scene
    counts = lambda dof, level=-1, **kw: torch.bincount(
        Tracker(BodyModel(dtype=torch.float32), cams, TrackerConfig(dof=dof, **kw), truth[0, :3]).levels[level]
        .samples.part, minlength=len(PART_NAMES))
    last = torch.zeros(len(PART_NAMES), dtype=torch.bool)
    last[DofSet.named("body").stages[-1].part_indices] = True
    dense, sparse = counts("body", end_spacing=2.0), counts("body", end_spacing=3.0)
    assert torch.equal(dense[~last], sparse[~last]) and bool((dense[~last] > 0).any())
    ratio = sparse[last].double() / dense[last]
    assert bool(((ratio > 0.55) & (ratio < 0.8)).all()), ratio        # 2/3 the samples, rounded up per curve
    assert torch.equal(counts("body", 0, end_spacing=3.0), counts("body", 0, end_spacing=2.0))
    assert torch.equal(counts("gait", end_spacing=3.0), counts("gait", end_spacing=2.0))


def test_the_motion_prior_holds_the_legs_at_the_coarse_levels_only(scene):
    """A start 10 deg off at the right knee: pulled towards it (the carried hypotheses'
    ``motion``), one Gauss-Newton iteration per level ends farther from the truth than the free
    fit; with the default iterations the finest level, which refines freely, brings it within a
    few degrees too; one level alone is the free fit whatever the pull."""
    _, truth, masks = scene
    start = truth.clone()
    start[0, DOF_INDEX["r_knee_flex"]] += math.radians(10)
    knee = lambda pose: abs(math.degrees(float((pose - truth)[0, DOF_INDEX["r_knee_flex"]])))
    short = _tracker(scene, iterations=1)
    assert knee(short.fit(start, masks, motion=0.5)[0]) > knee(short.fit(start, masks)[0]) + 0.3
    tracker = _tracker(scene)
    assert knee(tracker.fit(start, masks)[0]) < 1.5 and knee(tracker.fit(start, masks, motion=0.5)[0]) < 3.0
    one = _tracker(scene, scales=1)
    torch.testing.assert_close(one.fit(start, masks, motion=0.5)[0], one.fit(start, masks)[0])
