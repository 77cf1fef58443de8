"""The fused CPU kernels (``torchtrack.fused``) against their PyTorch references in
``torchtrack.edges``, on inputs with every case the tracker meets (fractional mask pixels,
lockstep layouts, samples off the image, NaN edgels, invalid and degenerate segments), and the fallback
where no compiler builds them."""
import logging
import math

import pytest
import torch

from torchtrack import fused
from torchtrack.body.model import DOF_INDEX, BodyModel
from torchtrack.edges import ambiguity_weights, sample_chunks, search_edges
from torchtrack.render import render_silhouettes
from torchtrack.tracker import Tracker, TrackerConfig


@pytest.fixture(autouse=True)
def built():
    if fused.library() is None:
        pytest.skip("no C++ compiler here: the fused kernels are not built")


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
    with fused.reference():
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


def test_a_fit_is_the_same_on_both_paths(make_cameras):
    """Whole staged fits of perturbed hypotheses: float32 rounding apart, the same poses."""
    cams = make_cameras(azimuths_deg=(-90.0, -45.0, 0.0, -135.0), distance=5.0, focal=1000.0, size=(486, 640),
                        dtype=torch.float32)
    model = BodyModel(dtype=torch.float32)
    truth = model.rest_pose(1)
    truth[0, DOF_INDEX["l_hip_flex"]], truth[0, DOF_INDEX["r_knee_flex"]] = 0.3, 0.5
    tracker = Tracker(model, cams, TrackerConfig(dof="body"), truth[0, :3])
    masks = render_silhouettes(model.to(torch.float64), truth.double(), cams.to(dtype=torch.float64),
                               tracker.parts)[0]
    start = truth.repeat(4, 1)
    start[:, 6:] += 0.08 * torch.randn(4, 23, generator=torch.Generator().manual_seed(1))
    (pose, _), (ref, _) = _both(tracker.fit, start, masks)
    assert (pose - ref).abs().max() < 1e-4
    assert (ref - start).abs().max() > 0.05                                  # the fit moved them


def test_without_a_compiler_the_reference_runs(monkeypatch, tmp_path, caplog):
    monkeypatch.setenv("CXX", str(tmp_path / "no-such-compiler"))
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    fused.library.cache_clear()
    try:
        with caplog.at_level(logging.INFO, logger="torchtrack.fused"):
            assert fused.library() is None
        assert "reference runs" in caplog.text
        uv = torch.tensor([[[[25.0, 20.0]]]])
        assert not fused.usable(uv)
        masks = torch.zeros(1, 40, 60)
        masks[..., :30] = 1
        disp, found = search_edges(masks, uv, torch.tensor([[[[1.0, 0.0]]]]))
        assert found.all() and float(disp[0, 0, 0]) == pytest.approx(4.5, abs=1e-4)   # the edge at x = 29.5
    finally:
        fused.library.cache_clear()


def test_only_cpu_tensors_without_gradients_take_the_kernels():
    x = torch.zeros(2, 2)
    assert fused.usable(x, x) and fused.usable(x.double())
    assert not fused.usable(x, x.double())
    assert not fused.usable(x.requires_grad_())
    assert not fused.usable(torch.zeros(2, dtype=torch.float16))
    with fused.reference():
        assert not fused.usable(torch.zeros(2))
