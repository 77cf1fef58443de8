"""The fused CPU kernels (``torchtrack.kernels``) against their PyTorch references (in
``torchtrack.fit.edges``, ``contour``, ``body.kinematics``, ``solver`` and ``tracker``), on inputs
with every case the tracker meets (fractional mask pixels, lockstep layouts, samples off the
image or behind a camera, NaN edgels, invalid and degenerate segments, rims and the head's
ellipsoid, lens distortion, limit violations, failed factorizations); the fallback where no
compiler builds them; and the contract (``torchtrack.kernels``): the signature table against the
library, the wrappers' checks, the dispatch rule (gradients reach the cameras), the cache key."""
import ctypes
import logging
import math
import subprocess
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

from torchtrack import kernels
from torchtrack.body.kinematics import forward_kinematics
from torchtrack.body.model import DOF_INDEX, BodyModel, default_shape, NUM_DOFS
from torchtrack.fit.contour import ContourTemplate, SamplePlan, outline_points
from torchtrack.fit.edges import ambiguity_weights, sample_chunks, search_edges
from torchtrack.fit.render import _outline_pixels, render_silhouettes, silhouette_error_at
from torchtrack.fit.solver import damped_step
from torchtrack.fit.stages import solve_stages
from torchtrack.fit.tracker import Tracker, TrackerConfig, cropped_pyramid
from torchtrack.kernels import build, signatures


@pytest.fixture(autouse=True)
def built():
    if not kernels.available(torch.device("cpu")):
        pytest.skip("the fused kernels are not built here (no C++ compiler) or TORCHTRACK_FUSED=0")


def _blobs(n: int, H: int, W: int, g: torch.Generator) -> torch.Tensor:
    """n masks of random ellipses, area-averaged to half size as a pyramid level is: (n, H, W)
    with fractional pixels along the edges."""
    y, x = torch.meshgrid(torch.arange(2 * H, dtype=torch.float64), torch.arange(2 * W, dtype=torch.float64),
                          indexing="ij")
    out = []
    for _ in range(n):
        m = torch.zeros(2 * H, 2 * W, dtype=torch.float64)
        for _ in range(3):
            cx, cy, a, b = (torch.rand(4, generator=g, dtype=torch.float64) * torch.tensor([2 * W, 2 * H, W / 2, H / 2],
                                                                                           dtype=torch.float64)).tolist()
            m = torch.maximum(m, (((x - cx) / (a + 4)) ** 2 + ((y - cy) / (b + 4)) ** 2 < 1).double())
        out.append(torch.nn.functional.avg_pool2d(m[None, None], 2)[0, 0])
    return torch.stack(out)


def _both(fn, *args, **kw):
    with kernels.reference():
        ref = fn(*args, **kw)
    return fn(*args, **kw), ref


@pytest.mark.parametrize("window", [3, 8])
def test_search_equals_the_reference_in_lockstep_layout(window):
    g = torch.Generator().manual_seed(5)
    S, K, V, N, H, W = 2, 3, 2, 400, 50, 70
    masks = _blobs(S * V, H, W, g).reshape(S, V, H, W)
    # most samples near an edge (a fractional pixel), within the window or just beyond; some anywhere
    edge = ((masks > 0) & (masks < 1)).nonzero()[:, [3, 2]].double()         # (E, 2) x, y
    pick = torch.randint(0, len(edge), (S * K, V, N), generator=g)
    uv = edge[pick] + (torch.rand(S * K, V, N, 2, generator=g, dtype=torch.float64) - 0.5) * 2 * (window + 2)
    anywhere = torch.rand(S * K, V, N, generator=g) < 0.1
    uv[anywhere] = (torch.rand(int(anywhere.sum()), 2, generator=g, dtype=torch.float64)
                    * torch.tensor([W + 20.0, H + 20.0]) - 10)
    angle = torch.rand(S * K, V, N, generator=g, dtype=torch.float64) * 2 * math.pi
    normals = torch.stack([angle.cos(), angle.sin()], -1)
    (disp, found), (rdisp, rfound) = _both(search_edges, masks, uv, normals, window)
    assert torch.equal(found, rfound)
    assert 0.05 < float(found.double().mean()) < 0.9                     # both cases occur, edges in and out
    assert bool((disp[found] > 0).any()) and bool((disp[found] < 0).any())
    assert torch.allclose(disp, rdisp, atol=1e-9)
    assert (disp[~found] == 0).all()


def test_search_in_float32_matches_to_rounding():
    g = torch.Generator().manual_seed(6)
    masks = _blobs(3, 60, 80, g).float()
    uv = (torch.rand(4, 3, 500, 2, generator=g) * torch.tensor([80.0, 60.0]))
    angle = torch.rand(4, 3, 500, generator=g) * 2 * math.pi
    normals = torch.stack([angle.cos(), angle.sin()], -1)
    (disp, found), (rdisp, rfound) = _both(search_edges, masks, uv, normals)
    same = found == rfound                                  # a mask value at 0.5 may round either way
    assert float(same.double().mean()) > 0.999
    assert torch.allclose(disp[same], rdisp[same], atol=1e-3)


@pytest.mark.parametrize("dtype, atol", [(torch.float64, 1e-12), (torch.float32, 1e-5)])
def test_ambiguity_equals_the_reference(dtype, atol):
    g = torch.Generator().manual_seed(7)
    B, V, N, S = 4, 3, 90, 30
    sample_part = torch.arange(N) // 15
    seg_part = torch.randint(0, 6, (S,), generator=g)
    edgels = (torch.rand(B, V, N, 2, generator=g, dtype=torch.float64) * 60).to(dtype)
    seg_a = (torch.rand(B, V, S, 2, generator=g, dtype=torch.float64) * 60).to(dtype)
    seg_b = seg_a + (torch.randn(B, V, S, 2, generator=g, dtype=torch.float64) * 10).to(dtype)
    seg_b[0, 0, 0] = seg_a[0, 0, 0]                                      # a degenerate segment
    disp = (torch.randn(B, V, N, generator=g, dtype=torch.float64) * 3).to(dtype)
    valid = torch.rand(B, V, S, generator=g) > 0.2
    edgels[0, 0, 5] = float("nan")
    edgels[1, 2, 40, 0] = float("nan")                                   # one coordinate only
    for length in (1, 16):
        w, ref = _both(ambiguity_weights, edgels, disp, sample_part, seg_a, seg_b, seg_part, valid, 8.0,
                       chunks=sample_chunks(sample_part, length))
        assert 0.2 < float((ref < 1).double().mean()) < 0.9
        assert w.dtype == dtype and torch.allclose(w, ref, atol=atol)


def _poses(model: BodyModel, B: int, seed: int, spread: float = 0.4) -> torch.Tensor:
    """B random poses around the rest pose: (B, 36) in the model's dtype."""
    g = torch.Generator().manual_seed(seed)
    pose = model.rest_pose(B).double()
    pose[:, 3:] += spread * torch.randn(B, NUM_DOFS - 3, generator=g, dtype=torch.float64)
    pose[:, :3] += 0.1 * torch.randn(B, 3, generator=g, dtype=torch.float64)
    return pose.to(model.dtype)


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_forward_kinematics_equals_the_reference(dtype):
    shape = default_shape(1.62)
    shape["thigh_length"] *= 1.1
    model = BodyModel(shape, dtype=dtype)
    pose = _poses(model, 5, 11, spread=1.0)
    kin, ref = _both(forward_kinematics, model, pose)
    atol = 1e-12 if dtype == torch.float64 else 2e-6
    for name in ("motions", "frames", "joints", "twists"):
        a, b = getattr(kin, name), getattr(ref, name)
        assert a.shape == b.shape and a.dtype == dtype and torch.allclose(a, b, atol=atol), name
    assert (ref.joints[0] - ref.joints[1]).abs().max() > 0.1                  # the poses differ


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_projected_samples_equal_the_reference(make_cameras, dtype):
    """Contour generators, rims (hands, feet), the head's ellipsoid and the predicted-edge
    polylines, with lens distortion and a skewed K, one view with parts behind the camera."""
    cams = make_cameras(azimuths_deg=(-90.0, 0.0, 150.0), distance=4.0, focal=900.0,
                        dist=(-0.2, 0.05, 1e-3, -2e-3, 0.01), dtype=dtype)
    cams.K[:, 0, 1] = 3.0
    cams.T[2, 2] = 0.2                                        # the third camera inside the subject
    model = BodyModel(dtype=dtype)
    parts = list(range(len(model.part_params)))
    samples = ContourTemplate.build(model, parts, 200.0)
    both, _ = ContourTemplate.joined(samples, ContourTemplate.polylines(model, parts))
    plan = SamplePlan.of(model, both.to("cpu", dtype))
    kin = forward_kinematics(model, _poses(model, 6, 3))
    out, ref = _both(plan.projected, kin, cams)
    assert plan.num_frusta < len(plan.part)                                     # an ellipsoid's samples too
    assert torch.equal(out.valid, ref.valid)
    assert 0.2 < float(ref.valid[:, 2].double().mean()) < 0.9                   # some behind the third camera
    assert float(ref.valid[:, :2].double().mean()) > 0.9
    # float32: one value of the 36 DOFs' poses, in the camera inside the subject (its points a
    # few decimetres away), comes out 2.2e-3 apart (measured)
    rtol, atol = (1e-9, 1e-9) if dtype == torch.float64 else (3e-3, 2e-3)
    ok = ref.valid
    for name in ("points", "uv", "normals", "jtn"):
        a, b = getattr(out, name), getattr(ref, name)
        assert a.shape == b.shape and torch.allclose(a[:, ok], b[:, ok], rtol=rtol, atol=atol), name
    for name in ("M", "xy", "inv_z"):
        a, b = getattr(out.dj, name), getattr(ref.dj, name)
        assert torch.allclose(a[..., ok], b[..., ok], rtol=rtol, atol=atol), name
    lean = plan.projected(kin, cams, jacobian=False)                           # what the line residual asks
    assert lean.dj is None and all(torch.equal(getattr(lean, k), getattr(out, k)) for k in ("points", "uv", "jtn"))


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_outline_points_equal_the_reference(make_cameras, dtype):
    """The outlines drawn for E_S: every part (the head's view-dependent contour among them) of a
    non-default body, a subset of parts in another order, lens distortion, a skewed K, one camera
    inside the subject (points behind it clamped as the reference does); and E_S from them."""
    cams = make_cameras(azimuths_deg=(-90.0, 0.0, 150.0), distance=4.0, focal=900.0,
                        dist=(-0.2, 0.05, 1e-3, -2e-3, 0.01), dtype=dtype)
    cams.K[:, 0, 1] = 3.0
    cams.T[2, 2] = 0.2
    shape = default_shape(1.62)
    shape["lower_arm_a"] *= 1.3
    model = BodyModel(shape, dtype=dtype)
    kin = forward_kinematics(model, _poses(model, 5, 4))
    atol = 1e-9 if dtype == torch.float64 else 2e-3
    for parts in (list(range(len(model.part_params))), [13, 1, 0, 6]):
        out, ref = _both(outline_points, model, kin, cams, parts)
        assert out.shape == ref.shape == (5, 3, len(parts), 48, 2)
        assert torch.allclose(out, ref, rtol=atol, atol=atol)
    assert float(ref[:, 2].abs().max()) > 1e4 > float(ref[:, :2].abs().max())   # clamped behind camera 3
    if dtype == torch.float64:                                                 # the fixed-point vertices drawn
        assert np.array_equal(*_both(_outline_pixels, model, _poses(model, 4, 4), cams, parts))


def _rendered(make_cameras, dtype, dof, B, body_model="paper"):
    cams = make_cameras(azimuths_deg=(-90.0, -45.0, 0.0, -135.0), distance=5.0, focal=1000.0, size=(486, 640),
                        dtype=dtype)
    model = BodyModel(dtype=dtype)
    truth = model.rest_pose(1)
    truth[0, DOF_INDEX["l_hip_flex"]], truth[0, DOF_INDEX["r_knee_flex"]] = 0.3, 0.5
    tracker = Tracker(model, cams, TrackerConfig(dof=dof, body_model=body_model), truth[0, :3])
    masks = render_silhouettes(model.to(torch.float64), truth.double(), cams.to(dtype=torch.float64),
                               tracker.parts)[0].to(dtype)
    start = truth.repeat(B, 1)
    start[1:, 6:] += (0.08 * torch.randn(B - 1, NUM_DOFS - 6, generator=torch.Generator().manual_seed(1))).to(dtype)
    return tracker, masks, start


@pytest.mark.parametrize("dof, body_model", [("gait", "paper"), ("body", "paper"), ("body", "bending")])
def test_normal_systems_equal_the_reference(make_cameras, dof, body_model):
    """The summed normal equations per stage against the rows multiplied (float64)."""
    tracker, masks, start = _rendered(make_cameras, torch.float64, dof, 3, body_model)
    level = tracker.levels[-1]
    (F, used), (ref, rused) = _both(tracker.normal_systems, start, masks, level)
    D = len(tracker.dofs)
    assert F.shape == (3, max(len(tracker.blocks), 1), D + 1, D + 1) and torch.equal(used, rused)
    assert torch.allclose(F, F.transpose(-1, -2)) and float(ref[..., :D, D].abs().max()) > 1
    assert torch.allclose(F, ref, rtol=1e-9, atol=1e-6 * float(ref.abs().max()))


@pytest.mark.parametrize("shadows, ambiguity", [(True, True), (False, True), (True, False)])
def test_edgels_equal_the_reference(make_cameras, shadows, ambiguity):
    """Search, shadows and ambiguity weights on crops of two sequences' masks in lockstep
    (each crop's origin), float64; the feet on the floor, so shadowed samples occur; one camera
    with part of the body behind it (segments with one end invalid)."""
    cams = make_cameras(azimuths_deg=(-90.0, -45.0, 0.0, 180.0), distance=4.0, focal=900.0, size=(486, 640),
                        dist=(-0.1, 0.02, 0.0, 0.0, 0.0))
    cams.T[3, 2] = 0.05                                     # the fourth camera's plane through the subject
    model = BodyModel(dtype=torch.float64)
    truth = model.rest_pose(2)
    truth[1, DOF_INDEX["l_hip_flex"]], truth[1, DOF_INDEX["r_knee_flex"]] = 0.4, 0.6
    config = TrackerConfig(dof="body", shadows=shadows, ambiguity=ambiguity)
    tracker = Tracker(model, cams, config, truth[0, :3])
    masks = render_silhouettes(model, truth, cams, tracker.parts)                     # (S=2, V, H, W)
    K = 3
    start = truth.repeat_interleave(K, 0)
    start[:, 6:] += 0.05 * torch.randn(2 * K, NUM_DOFS - 6, generator=torch.Generator().manual_seed(2),
                                       dtype=torch.float64)
    level = tracker.levels[-1]
    crops, origin = cropped_pyramid(masks.flatten(0, 1), [level.factor])[0]
    crops = crops.reshape(2, len(cams), *crops.shape[-2:]).double()
    origin = origin.double().reshape(2, 1, len(cams), 1, 2).expand(2, K, -1, -1, -1).flatten(0, 1)
    e, ref = _both(tracker.edgels, start, crops, level, origin)
    assert torch.equal(e.used, ref.used) and int(ref.used.sum()) > 100
    assert torch.allclose(e.disp, ref.disp, atol=1e-9) and torch.allclose(e.weight, ref.weight, atol=1e-9)
    assert 0 < float((ref.weight == 0).double().mean()) < 0.9
    if ambiguity:
        assert bool(((ref.weight > 0) & (ref.weight < 1)).any())                      # de-weighted edgels
    if shadows:                                                                       # some were dropped
        unshadowed = Tracker(model, cams, replace(config, shadows=False), truth[0, :3])
        assert (unshadowed.edgels(start, crops, level, origin).used > e.used).any()


@pytest.mark.parametrize("stages", [[[0, 1, 2, 3, 4, 5, 6, 7, 8]], [[0, 2, 4, 6, 8], [1, 3, 5]]])
def test_solve_stages_equals_the_reference(stages):
    """Two stages (the second's target moved by the first's step; DOF 7 in neither) and one."""
    g = torch.Generator().manual_seed(10)
    B, D = 5, 9
    A = torch.randn(B, len(stages), 4 * D, D + 1, generator=g, dtype=torch.float64)
    F = A.transpose(-1, -2) @ A                                              # (B, St, D + 1, D + 1)
    theta = torch.randn(B, D, generator=g, dtype=torch.float64)
    lower, upper = torch.full((D,), -0.6, dtype=torch.float64), torch.full((D,), 0.6, dtype=torch.float64)
    columns = [torch.tensor(c) for c in stages]
    delta, ref = _both(solve_stages, F, theta, lower, upper, columns, 10.0, 1e-2)
    assert torch.allclose(delta, ref, rtol=1e-9, atol=1e-12) and (ref[:, columns[0]] != 0).all()
    if len(stages) > 1:
        assert (ref[:, 7] == 0).all()
        alone = solve_stages(F[:, 1:], theta, lower, upper, columns[1:], 10.0, 1e-2)
        assert not torch.allclose(alone[:, columns[1]], ref[:, columns[1]])     # the first stage's step counted


@pytest.mark.parametrize("factors", [[0.5, 1.0], [0.125, 0.25, 1.0]])
def test_cropped_pyramid_equals_the_reference(factors):
    """uint8 masks of odd sizes whose silhouettes reach the images' last rows and columns (where
    the full pyramid drops pixels), any values 0..255, one mask empty: the same crops, bit for bit."""
    g = torch.Generator().manual_seed(9)
    masks = (torch.rand(5, 101, 131, generator=g) * 255).to(torch.uint8)
    masks[:, :9], masks[:, :, :7] = 0, 0
    masks[1, 60:], masks[1, :, 90:] = 0, 0                                   # one inside the image
    masks[2] = 0
    out = cropped_pyramid(masks, factors)
    with kernels.reference():
        ref = cropped_pyramid(masks, factors)
    for (crops, origin), (rcrops, rorigin) in zip(out, ref):
        assert crops.dtype == torch.float32 and torch.equal(crops, rcrops) and torch.equal(origin, rorigin)
    assert (ref[-1][0][0, -1] == 0).all() and (ref[-1][0] > 0).any()


def test_edgels_kernel_on_segments_with_one_end_invalid():
    """``kernels.edgels`` against the reference's composition (search, then ambiguity with a segment
    valid only where both its ends are) on made-up samples: a segment of part 1 runs past part 0's
    edgels, with the far end valid or not -- only a valid segment down-weights them."""
    H, W, Ni, Sg = 40, 60, 8, 1
    masks = torch.zeros(1, H, W, dtype=torch.float64)
    masks[0, :, :30] = 1                                              # the edge at x = 29.5
    uv = torch.zeros(2, 1, 1, Ni + 2, dtype=torch.float64)
    uv[0, 0, 0, :Ni] = 27.0                                            # part 0's samples, 2.5 px inside
    uv[1, 0, 0, :Ni] = torch.arange(Ni, dtype=torch.float64) * 2 + 10
    uv[:, 0, 0, Ni], uv[:, 0, 0, Ni + 1] = torch.tensor([31.0, 5.0]), torch.tensor([31.0, 35.0])   # segment ends
    normals = torch.zeros_like(uv)
    normals[0] = 1.0
    points, jtn = torch.ones(3, 1, 1, Ni + 2, dtype=torch.float64), torch.zeros(3, 1, 1, Ni + 2, dtype=torch.float64)
    parts = torch.zeros(Ni, dtype=torch.long)
    segments, seg_part = torch.tensor([[Ni, Ni + 1]]), torch.ones(Sg, dtype=torch.long)
    chunks = sample_chunks(parts, 4)
    for far_valid in (True, False):
        valid = torch.ones(1, 1, Ni + 2, dtype=torch.bool)
        valid[0, 0, Ni + 1] = far_valid
        disp, weight, used = kernels.edgels(points, jtn, uv, normals, valid, slice(0, Ni), masks, None, 8, None,
                                          (segments, seg_part, parts, chunks, 8.0))
        with kernels.reference():
            rdisp, found = search_edges(masks, uv[..., :Ni].movedim(0, -1), normals[..., :Ni].movedim(0, -1), 8)
            ends = uv.movedim(0, -1)
            edgels = ends[..., :Ni, :] + rdisp[..., None] * normals[..., :Ni].movedim(0, -1)
            amb = ambiguity_weights(edgels, rdisp, parts, ends[:, :, segments[:, 0]], ends[:, :, segments[:, 1]],
                                    seg_part, valid[:, :, segments[:, 0]] & valid[:, :, segments[:, 1]], 8.0, chunks)
        assert found.all() and torch.allclose(disp, rdisp) and torch.allclose(weight, amb * found)
        assert int(used) == Ni
        assert bool((weight < 1).all()) == far_valid                    # the edgels at 29.5, 1.5 px from x = 31


def test_damped_step_equals_the_reference():
    """Limit violations, a system whose first factorization fails (indefinite: the damped retry
    solves it) and one that fails both (the step is zero)."""
    g = torch.Generator().manual_seed(8)
    B, D = 6, 9
    A = torch.randn(B, 3 * D, D, generator=g, dtype=torch.float64)
    H = A.transpose(1, 2) @ A
    # indefinite by a coupling the damping outweighs at 100 x 1e-2 only; indefinite at both
    H[1] = torch.diag_embed(H[1].diagonal())
    H[1, 0, 1] = H[1, 1, 0] = 1.05 * (H[1, 0, 0] * H[1, 1, 1]).sqrt()
    H[2, 0, 0] = -5.0 * H[2, 0, 0]
    grad = torch.randn(B, D, generator=g, dtype=torch.float64)
    theta = torch.randn(B, D, generator=g, dtype=torch.float64)
    lower, upper = -torch.ones(D, dtype=torch.float64) * 0.5, torch.ones(D, dtype=torch.float64) * 0.5
    delta, ref = _both(damped_step, H, grad, theta, lower, upper, 10.0, 1e-2)
    assert torch.allclose(delta, ref, rtol=1e-9, atol=1e-12)
    assert (ref[2] == 0).all() and (ref[0] != 0).all() and (ref[1] != 0).all()
    with kernels.reference():
        # retried: the step of damping 100 x 1e-2 from the start
        assert torch.allclose(damped_step(H[1:2], grad[1:2], theta[1:2], lower, upper, 10.0, 1.0)[0], ref[1])
    delta32, ref32 = _both(damped_step, H.float(), grad.float(), theta.float(), lower.float(), upper.float(), 10.0)
    assert torch.allclose(delta32, ref32, rtol=1e-3, atol=1e-4)


def test_a_fit_is_the_same_on_both_paths(make_cameras):
    """Whole staged fits of perturbed hypotheses: float32 rounding apart, the same poses; the
    bending body's, so that its lumbar angles and their prior are fitted on both paths."""
    cams = make_cameras(azimuths_deg=(-90.0, -45.0, 0.0, -135.0), distance=5.0, focal=1000.0, size=(486, 640),
                        dtype=torch.float32)
    model = BodyModel(dtype=torch.float32)
    truth = model.rest_pose(1)
    truth[0, DOF_INDEX["l_hip_flex"]], truth[0, DOF_INDEX["r_knee_flex"]] = 0.3, 0.5
    tracker = Tracker(model, cams, TrackerConfig(dof="body", body_model="bending"), truth[0, :3])
    assert tracker.prior is not None
    masks = render_silhouettes(model.to(torch.float64), truth.double(), cams.to(dtype=torch.float64),
                               tracker.parts)[0]
    start = truth.repeat(4, 1)
    start[:, 6:] += 0.08 * torch.randn(4, NUM_DOFS - 6, generator=torch.Generator().manual_seed(1))
    (pose, _), (ref, _) = _both(tracker.fit, start, masks)
    assert (pose - ref).abs().max() < 2e-4                                   # measured 1.0e-4 (the lumbar angles free)
    assert (ref - start).abs().max() > 0.05                                  # the fit moved them


def test_threads_give_the_same_fit(make_cameras, monkeypatch):
    """Batches split over threads (``--threads``) give bit-identical poses."""
    tracker, masks, start = _rendered(make_cameras, torch.float32, "body", 5)
    one, _ = tracker.fit(start, masks)
    monkeypatch.setattr(kernels, "PARALLEL_SAMPLES", 0)
    before = torch.get_num_threads()
    torch.set_num_threads(3)                                    # uneven ranges: 5 hypotheses over 3 threads
    try:
        assert kernels._threads(5, 1) == 3
        three, _ = tracker.fit(start, masks)
    finally:
        torch.set_num_threads(before)
    assert torch.equal(one, three) and (one - start).abs().max() > 1e-3


def test_without_a_compiler_the_reference_runs(monkeypatch, tmp_path, caplog):
    monkeypatch.setenv("CXX", str(tmp_path / "no-such-compiler"))
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    kernels.library.cache_clear()
    try:
        with caplog.at_level(logging.INFO, logger="torchtrack.kernels"):
            assert kernels.library() is None
        assert [r.levelname for r in caplog.records] == ["WARNING"]
        assert "no-such-compiler" in caplog.text and "reference runs" in caplog.text
        assert kernels.backend() == "torch"
        uv = torch.tensor([[[[25.0, 20.0]]]])
        assert not kernels.usable(uv)
        masks = torch.zeros(1, 40, 60)
        masks[..., :30] = 1
        disp, found = search_edges(masks, uv, torch.tensor([[[[1.0, 0.0]]]]))
        assert found.all() and float(disp[0, 0, 0]) == pytest.approx(4.5, abs=1e-4)   # the edge at x = 29.5
    finally:
        kernels.library.cache_clear()


def test_only_cpu_tensors_without_gradients_take_the_kernels():
    x = torch.zeros(2, 2)
    assert kernels.usable(x, x) and kernels.usable(x.double())
    assert not kernels.usable(x, x.double())
    assert not kernels.usable(x.requires_grad_())
    assert not kernels.usable(torch.zeros(2, dtype=torch.float16))
    with kernels.reference():
        assert not kernels.usable(torch.zeros(2))


def _centres_in_hulls(pts: np.ndarray, H: int, W: int, origin=(0, 0)) -> np.ndarray:
    """Brute force: the pixels of an (H, W) canvas at ``origin`` whose centres lie in or on the
    convex hull of any part's points (pts (P, M, 2), 1/16 px), by the hull's edge half-planes."""
    import cv2
    ys, xs = np.mgrid[0:H, 0:W]
    X, Y = (xs + origin[0]) * 16, (ys + origin[1]) * 16
    out = np.zeros((H, W), bool)
    for q in pts.astype(np.int64):
        u = np.unique(q, axis=0)
        h = cv2.convexHull(u.astype(np.int32))[:, 0].astype(np.int64) if len(u) >= 3 else u
        a_s, b_s = h, np.roll(h, -1, axis=0)
        side = [(b[0] - a[0]) * (Y - a[1]) - (b[1] - a[1]) * (X - a[0]) for a, b in zip(a_s, b_s)]
        if len(h) >= 3 and any(s.any() for s in side):
            out |= np.all([s >= 0 for s in side], 0) | np.all([s <= 0 for s in side], 0)
        else:                                                      # a point or a segment: centres on it
            a, b = h[0], h[-1]
            out |= ((b[0] - a[0]) * (Y - a[1]) == (b[1] - a[1]) * (X - a[0])) & (X >= min(a[0], b[0])) & \
                (X <= max(a[0], b[0])) & (Y >= min(a[1], b[1])) & (Y <= max(a[1], b[1]))
    return out


def test_outline_fill_is_the_pixel_centre_rule_exactly():
    """Random hulls (up to 4 parts of 1-12 points), vertices on pixel centres and edges along rows
    among them, degenerate ones (a point, a segment), parts past the canvas' edges, a canvas away
    from the image origin: the kernel's pixels are those whose centres lie in or on a hull."""
    rng = np.random.default_rng(0)
    H, W = 40, 50
    for t in range(200):
        P, M = int(rng.integers(1, 5)), int(rng.integers(1, 13))
        origin = (7, -3) if t % 4 == 1 else (0, 0)
        pts = (rng.normal(size=(P, M, 2)) * rng.uniform(1, 25) + [25 + origin[0], 20 + origin[1]]) * 16
        if t % 3 == 0:
            pts = np.round(pts / 16) * 16                           # vertices on pixel centres
        if t % 5 == 0:
            pts[..., 1] = np.round(pts[..., 1] / 16) * 16           # edges along rows
        pts = np.round(pts).astype(np.int32)
        out = np.zeros((1, H, W), np.uint8)
        kernels.fill_outlines(pts[None], out, origin)
        assert np.array_equal(out[0].astype(bool), _centres_in_hulls(pts, H, W, origin)), t


def test_xor_counts_equal_the_rendered_masks_xor_in_lockstep(make_cameras):
    """E_S's counts (S = 2 sequences x K = 2 hypotheses) are |rendered mask XOR observed|, and
    the cv2 four-fill fallback differs from the exact rule only along boundaries."""
    cams = make_cameras(azimuths_deg=(-90.0, -30.0), distance=4.0, focal=800.0, dtype=torch.float64)
    model = BodyModel(dtype=torch.float64)
    parts = list(range(len(model.part_params)))
    observed = render_silhouettes(model, _poses(model, 2, 11, 0.2), cams, parts)        # (S, V, H, W)
    pose = _poses(model, 4, 12, 0.2)
    masks = render_silhouettes(model, pose, cams, parts)                               # (B, V, H, W)
    es = silhouette_error_at(model, pose, cams, parts, observed)
    xor = (masks ^ observed.repeat_interleave(2, 0)).flatten(2).sum(-1).double()
    assert torch.equal(es, xor / observed.flatten(2).sum(-1).repeat_interleave(2, 0).double())
    with kernels.reference():
        approx = render_silhouettes(model, pose, cams, parts)
        es_approx = silhouette_error_at(model, pose, cams, parts, observed)
    edge = masks.double()
    perimeter = (edge[..., 1:, :] != edge[..., :-1, :]).sum() + (edge[..., :, 1:] != edge[..., :, :-1]).sum()
    assert 0 < int((approx ^ masks).sum()) < 0.15 * int(perimeter)                     # within 0.15 px on average
    assert float((es - es_approx).abs().max()) < 0.01


def test_a_failed_build_or_the_switch_leaves_the_reference(monkeypatch, tmp_path, caplog):
    """A compiler that fails is a WARNING with its message; TORCHTRACK_FUSED=0 a choice, at INFO.
    The build is given every kernel family's source."""
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    seen = []

    def failing(cmd, **kw):
        if "--version" in cmd:
            return subprocess.CompletedProcess(cmd, 0, "c++ (test) 1.0\n", "")
        seen.append(cmd)
        raise subprocess.CalledProcessError(1, cmd, "", "fused.cpp:1: error: something broke")

    monkeypatch.setattr(build.subprocess, "run", failing)
    kernels.library.cache_clear()
    try:
        with caplog.at_level(logging.INFO, logger="torchtrack.kernels"):
            assert kernels.library() is None
        assert caplog.records[-1].levelname == "WARNING" and "something broke" in caplog.text
        names = {Path(a).name for a in seen[0]}
        assert {"edges.cpp", "projection.cpp", "kinematics.cpp", "solve.cpp", "raster.cpp", "pyramid.cpp"} <= names
        caplog.clear()
        monkeypatch.setenv("TORCHTRACK_FUSED", "0")
        kernels.library.cache_clear()
        with caplog.at_level(logging.INFO, logger="torchtrack.kernels"):
            assert kernels.backend() == "torch"
        assert [r.levelname for r in caplog.records] == ["INFO"] and "TORCHTRACK_FUSED=0" in caplog.text
    finally:
        kernels.library.cache_clear()


def test_the_cache_key_follows_platform_compiler_flags_and_sources(monkeypatch):
    key = build.cache_key("/usr/bin/c++", "c++ 12.2")
    assert key == build.cache_key("/usr/bin/c++", "c++ 12.2")
    assert key != build.cache_key("/usr/bin/c++", "c++ 13.1") != build.cache_key("/opt/bin/c++", "c++ 12.2")
    monkeypatch.setattr(build.platform, "machine", lambda: "aarch64")
    assert build.cache_key("/usr/bin/c++", "c++ 12.2") != key
    monkeypatch.undo()
    monkeypatch.setattr(build.sys, "platform", "darwin")
    assert build.cache_key("/usr/bin/c++", "c++ 12.2") != key
    monkeypatch.undo()
    monkeypatch.setattr(build, "FLAGS", build.FLAGS + ("-march=native",))
    assert build.cache_key("/usr/bin/c++", "c++ 12.2") != key


def test_the_library_matches_the_signature_table(monkeypatch):
    """Every kernel of the table is exported with the declaration the table describes; a table that
    disagrees with the library (an argument too few) is refused before any call."""
    lib = kernels.library()
    for kernel, suffix in signatures.symbols():
        assert getattr(lib, kernel.symbol(suffix) + "_signature")().decode() == kernel.c_signature(suffix)
        assert len(getattr(lib, kernel.symbol(suffix)).argtypes) == len(kernel.args)
    assert signatures.KERNELS["search_edges"].c_signature("f64").startswith(
        "search_edges_f64(const f64*, const f64*, const f64*, i64,")
    edges = signatures.KERNELS["search_edges"]
    wrong = {**signatures.KERNELS, "search_edges": replace(edges, args=edges.args[:-1])}
    monkeypatch.setattr(build, "symbols", lambda: [(k, s) for k in wrong.values() for s in k.suffixes])
    with pytest.raises(build.SignatureMismatch, match="search_edges_f32: the library has"):
        build.check_signatures(ctypes.CDLL(lib._name))         # its own handle: the loaded one keeps its argtypes


def test_the_wrappers_check_their_arguments():
    """Shapes, dtypes, devices, contiguity, gradients and the sizes' conditions raise before C runs."""
    masks = torch.zeros(2, 3, 20, 30, dtype=torch.float64)                    # S = 2 sequences, V = 3
    uv = torch.rand(4, 3, 10, 2, dtype=torch.float64) * 20
    normals = torch.nn.functional.normalize(torch.randn(4, 3, 10, 2, dtype=torch.float64), dim=-1)
    kernels.search_edges(masks, uv, normals, 8)                                  # B = 4 = S K
    with pytest.raises(ValueError, match=r"search_edges_f64: B % S == 0 does not hold \(sizes S=2, .*B=5\)"):
        kernels.search_edges(masks, uv[:1].expand(5, -1, -1, -1), normals[:1].expand(5, -1, -1, -1), 8)
    with pytest.raises(ValueError, match=r"normals has shape \(4, 3, 9, 2\), expected \(4, 3, 10, 2\)"):
        kernels.search_edges(masks, uv, normals[:, :, :9], 8)
    with pytest.raises(ValueError, match=r"masks has shape \(2, 2, 20, 30\)"):
        kernels.search_edges(masks[:, :2], uv, normals, 8)
    with pytest.raises(TypeError, match="masks is torch.float32, expected torch.float64"):
        kernels.search_edges(masks.float(), uv, normals, 8)
    with pytest.raises(TypeError, match="float32 or float64"):
        kernels.search_edges(masks.half(), uv.half(), normals.half(), 8)
    with pytest.raises(ValueError, match="is on meta"):
        kernels.search_edges(masks, uv, normals.to("meta"), 8)
    with pytest.raises(ValueError, match="must have 4 dimensions"):
        kernels.search_edges(masks, uv[0], normals, 8)
    with pytest.raises(ValueError, match="uv needs a gradient"):
        kernels.search_edges(masks, uv.clone().requires_grad_(), normals, 8)
    with torch.no_grad():                                                     # no graph: nothing to lose
        kernels.search_edges(masks, uv.clone().requires_grad_(), normals, 8)
    F = torch.eye(4, dtype=torch.float64).expand(2, 1, 4, 4).contiguous()
    theta, lim = torch.zeros(2, 3, dtype=torch.float64), torch.ones(3, dtype=torch.float64)
    with pytest.raises(ValueError, match=r"F has shape"):
        kernels.solve_stages(F[:, :, :3], theta, -lim, lim, [torch.arange(3)], 1.0, 1e-2)
    call = kernels._kernel("damped_step", "f64")                             # the checked call itself
    H, g = torch.eye(3, dtype=torch.float64).expand(2, 3, 3).contiguous(), torch.ones(2, 3, dtype=torch.float64)
    args = dict(H=H, g=g, theta=theta, lower=-lim, upper=lim, B=2, D=3, stiffness=1.0, damping=1e-2, ridge=1e-9)
    with pytest.raises(TypeError, match="damped_step_f64: lower must be a torch.Tensor, got ndarray"):
        call(**{**args, "lower": -lim.numpy()}, delta=torch.empty(2, 3, dtype=torch.float64))
    with pytest.raises(TypeError, match="size D must be an int"):
        call(**{**args, "D": 3.0}, delta=torch.empty(2, 3, dtype=torch.float64))
    with pytest.raises(ValueError, match="delta has shape"):
        call(**args, delta=torch.empty(3, 2, dtype=torch.float64))
    with pytest.raises(ValueError, match="H is not contiguous"):
        call(**{**args, "H": H.transpose(1, 2)}, delta=torch.empty(2, 3, dtype=torch.float64))
    with torch.no_grad():                                                      # a Parameter is a tensor too
        call(**{**args, "upper": torch.nn.Parameter(lim.clone())}, delta=torch.empty(2, 3, dtype=torch.float64))
    with pytest.raises(ValueError, match="origins must not be negative"):
        kernels.crop_pyramid(torch.zeros(1, 8, 8, dtype=torch.uint8), torch.tensor([[-2, 0]]), (4, 4), 2)
    with pytest.raises(ValueError, match="canvases must be"):
        kernels.fill_outlines(np.zeros((1, 1, 3, 2), np.int32), np.zeros((1, 4, 4), np.int64))
    with pytest.raises(ValueError, match=r"xor_counts_u8: B % S == 0"):
        kernels.xor_counts(np.zeros((3, 1, 1, 3, 2), np.int32), np.zeros((2, 1, 4, 4), np.uint8),
                           np.zeros((2, 1), np.int64))


def test_the_wrappers_keep_their_copies_alive():
    """Arguments that need a copy (not contiguous, another integer dtype, bool flags, a broadcast
    origin) give the same numbers as contiguous ones: each copy lives until the kernel returns."""
    g = torch.Generator().manual_seed(3)
    masks = (torch.rand(3, 400, 500, generator=g) * 255).to(torch.uint8)      # copies the allocator unmaps
    origin = torch.tensor([[2, 4], [0, 0], [6, 2]])
    want = kernels.crop_pyramid(masks, origin, (256, 256), 3)
    got = kernels.crop_pyramid(masks.transpose(1, 2).contiguous().transpose(1, 2), origin.int(), (256, 256), 3)
    assert all(torch.equal(a, b) for a, b in zip(got, want))


def test_gradients_reach_the_cameras_through_the_reference(make_cameras):
    """A camera tensor that needs a gradient sends the projection and the outlines to the reference
    (the kernels would drop it) and gets its gradient; without one the kernels run."""
    cams = make_cameras(azimuths_deg=(-90.0, 0.0), distance=4.0, focal=900.0, dist=(-0.1, 0.02, 0.0, 0.0, 0.0))
    model = BodyModel(dtype=torch.float64)
    parts = list(range(len(model.part_params)))
    plan = SamplePlan.of(model, ContourTemplate.build(model, parts, 200.0))
    kin = forward_kinematics(model, _poses(model, 2, 5))
    for name in ("T", "R", "K", "dist"):
        leaf = getattr(cams, name).clone().requires_grad_()
        graded = replace(cams, **{name: leaf})
        assert not kernels.usable(kin.frames, graded.R, graded.T, graded.K, graded.dist)
        out = plan.projected(kin, graded)
        (out.uv[:, out.valid].sum() + outline_points(model, kin, graded, parts).sum()).backward()
        assert leaf.grad is not None and bool((leaf.grad != 0).any()), name
        with pytest.raises(ValueError, match="needs a gradient"):
            kernels.project_samples(plan, kin.frames, graded, True)
        with torch.no_grad():
            fast, ref = plan.projected(kin, graded), None
        with kernels.reference():
            ref = plan.projected(kin, cams)
        assert torch.allclose(fast.uv[:, ref.valid], ref.uv[:, ref.valid], atol=1e-9)
    pose = _poses(model, 2, 5).requires_grad_()
    forward_kinematics(model, pose).joints.sum().backward()
    assert pose.grad is not None and bool((pose.grad != 0).any())


def test_backend_names_the_path():
    assert kernels.backend() == "fused"
    with kernels.reference():
        assert kernels.backend() == "torch" and not kernels.usable(torch.zeros(2))
    assert kernels.backend() == "fused"
