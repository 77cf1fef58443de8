"""Edge search along normals and ambiguity weights (paper §4.1, §4.4), each test run on both
paths: the fused CPU kernels (``torchtrack.kernels``) and the PyTorch reference."""
import pytest
import torch

from torchtrack import kernels
from torchtrack.fit.edges import ambiguity_weights, point_segment_distance2, sample_chunks, search_edges


@pytest.fixture(autouse=True, params=["fused", "reference"])
def path(request):
    if request.param == "reference":
        with kernels.reference():
            yield
    else:
        if kernels.library() is None:
            pytest.skip("no C++ compiler here: the fused kernels are not built")
        yield


def _step_mask(edge_col: float, H=40, W=60):
    """Foreground left of a vertical edge at x = edge_col - 0.5, area-averaged like a pyramid
    level: the pixel the edge cuts is fractional."""
    x = torch.arange(W, dtype=torch.float64)
    row = ((edge_col - (x - 0.5)).clamp(0, 1))
    return row.expand(H, W)[None].clone()


def test_search_finds_subpixel_edge_both_directions():
    masks = _step_mask(30.3)
    # where the bilinear mask profile crosses 0.5 (ground truth by dense sampling)
    xs = torch.linspace(20, 40, 20001, dtype=torch.float64)
    prof = torch.nn.functional.grid_sample(masks[None], torch.stack([xs / 59 * 2 - 1, torch.zeros_like(xs)], -1)
                                           [None, None], align_corners=True)[0, 0, 0]
    crossing = float(xs[(prof >= 0.5).nonzero().max()])
    uv = torch.tensor([[[[25.0, 20.0], [34.0, 20.0], [10.0, 20.0]]]], dtype=torch.float64)
    n = torch.tensor([[[[1.0, 0.0], [1.0, 0.0], [1.0, 0.0]]]], dtype=torch.float64)
    disp, found = search_edges(masks, uv, n, window=8)
    assert found[0, 0, 0] and found[0, 0, 1]          # inside: outwards; outside: inwards
    assert not found[0, 0, 2]                         # 20 px inside: nothing within 8 px
    assert abs(float(disp[0, 0, 0]) - (crossing - 25.0)) < 1e-3
    assert abs(float(disp[0, 0, 1]) - (crossing - 34.0)) < 1e-3
    assert disp[0, 0, 2] == 0


def test_search_along_oblique_normals_batched_over_hypotheses(dtype):
    H, W = 80, 80
    yy, xx = torch.meshgrid(torch.arange(H, dtype=dtype), torch.arange(W, dtype=dtype), indexing="ij")
    disk = (((xx - 40) ** 2 + (yy - 40) ** 2) <= 20.0 ** 2).to(dtype)[None]
    ang = torch.linspace(0, 6.0, 12, dtype=dtype)
    n = torch.stack([ang.cos(), ang.sin()], -1)
    radii = torch.tensor([16.0, 24.0], dtype=dtype)                    # one hypothesis inside, one outside
    uv = 40 + radii[:, None, None, None] * n[None, None]               # (B=2, V=1, N=12, 2)
    disp, found = search_edges(disk, uv, n.expand(2, 1, -1, -1), window=8)
    assert found.all()
    assert torch.allclose(radii[:, None, None] + disp, torch.full_like(disp, 20.0), atol=0.6)
    # each hypothesis alone gives the same answer
    for b in range(2):
        d1, _ = search_edges(disk, uv[b:b + 1], n.expand(1, 1, -1, -1), window=8)
        assert torch.allclose(d1[0], disp[b])


def test_all_background_finds_nothing():
    masks = torch.zeros(2, 30, 30)
    uv = torch.full((3, 2, 5, 2), 15.0)
    n = torch.tensor([1.0, 0.0]).expand(3, 2, 5, 2)
    disp, found = search_edges(masks, uv, n)
    assert not found.any() and (disp == 0).all()


def test_point_segment_distance():
    a = torch.tensor([[0.0, 0.0]])[None]
    b = torch.tensor([[10.0, 0.0]])[None]
    p = torch.tensor([[5.0, 3.0], [-4.0, 3.0], [13.0, -4.0]])[:, None]
    d2 = point_segment_distance2(p, a, b)[:, 0]
    assert torch.allclose(d2, torch.tensor([9.0, 25.0, 25.0]))


def test_ambiguity_weight_is_the_papers_formula():
    # edgels of the sample's part at d_a = |disp| from its own edge; segment 0 (part 1) is the
    # line x = 3, segment 1 (part 0) the line x = -6
    edgels = torch.tensor([[[[0.0, 0.0], [0.0, 50.0]]]])
    disp = torch.tensor([[[2.0, -1.0]]])
    seg_a = torch.tensor([[[[3.0, -5.0], [-6.0, -5.0]]]])
    seg_b = torch.tensor([[[[3.0, 5.0], [-6.0, 5.0]]]])
    seg_part = torch.tensor([1, 0])
    valid = torch.ones(1, 1, 2, dtype=torch.bool)
    w = ambiguity_weights(edgels, disp, torch.tensor([0, 0]), seg_a, seg_b, seg_part, valid, 8.0)
    assert abs(float(w[0, 0, 0]) - 3.0 / (2 * (2.0 + 3.0))) < 1e-6     # d_b = 3 to part 1's edge
    assert float(w[0, 0, 1]) == 1.0                                     # ~50 px from any other edge
    # a part's own edges never count: for a part-1 sample the nearest other edge is part 0's
    w1 = ambiguity_weights(edgels, disp, torch.tensor([1, 1]), seg_a, seg_b, seg_part, valid, 8.0)
    assert abs(float(w1[0, 0, 0]) - 6.0 / (2 * (2.0 + 6.0))) < 1e-6
    # beyond reach: not ambiguous; invalid segments are ignored
    assert float(ambiguity_weights(edgels, disp, torch.tensor([1, 1]), seg_a, seg_b, seg_part, valid,
                                   5.0)[0, 0, 0]) == 1
    assert float(ambiguity_weights(edgels, disp, torch.tensor([0, 0]), seg_a, seg_b, seg_part,
                                   torch.tensor([[[False, True]]]), 8.0)[0, 0, 0]) == 1


def _dense_ambiguity(edgels, disp, sample_part, seg_a, seg_b, seg_part, seg_valid, reach):
    """The weights by every point-segment distance (the reference for the culled version)."""
    d2 = point_segment_distance2(edgels[..., :, None, :], seg_a[..., None, :, :], seg_b[..., None, :, :])
    other = (sample_part[:, None] != seg_part[None, :]) & seg_valid[..., None, :]
    d_b = d2.masked_fill(~other, float("inf")).min(-1).values.sqrt()
    w = d_b / (2 * (disp.abs() + d_b)).clamp(min=1e-9)
    return torch.where(d_b <= reach, w, torch.ones_like(w))


def test_culled_ambiguity_equals_all_pairs():
    g = torch.Generator().manual_seed(3)
    B, V, N, S = 5, 3, 70, 12
    sample_part = torch.arange(N) // 12                                  # runs of one part, like a template
    seg_part = torch.randint(0, 6, (S,), generator=g)
    # clustered so that many edgels are within reach of some segments and many are not
    edgels = torch.rand(B, V, N, 2, generator=g, dtype=torch.float64) * 60
    seg_a = torch.rand(B, V, S, 2, generator=g, dtype=torch.float64) * 60
    seg_b = seg_a + torch.randn(B, V, S, 2, generator=g, dtype=torch.float64) * 10
    disp = torch.randn(B, V, N, generator=g, dtype=torch.float64) * 3
    valid = torch.rand(B, V, S, generator=g) > 0.2
    edgels[0, 0, 5] = float("nan")                                       # an invalid sample
    args = (edgels, disp, sample_part, seg_a, seg_b, seg_part, valid, 8.0)
    ref = _dense_ambiguity(*args)
    assert 0.2 < float((ref < 1).double().mean()) < 0.9                  # both cases occur
    for length in (1, 5, 16):
        chunks = sample_chunks(sample_part, length)
        assert sorted(chunks[chunks >= 0].tolist()) == list(range(N))
        assert all(len(set(sample_part[c[c >= 0]].tolist())) == 1 for c in chunks)
        assert torch.allclose(ambiguity_weights(*args, chunks=chunks), ref, atol=1e-12)


def test_search_takes_masks_of_another_dtype_than_the_pixels():
    """The tracker's pyramid levels are float32 while poses may be float64 (and masks uint8)."""
    masks = _step_mask(30.3)
    uv = torch.tensor([[[[25.0, 20.0], [34.0, 20.0]]]], dtype=torch.float64)
    n = torch.tensor([[[[1.0, 0.0], [1.0, 0.0]]]], dtype=torch.float64)
    ref, _ = search_edges(masks, uv, n)
    for m in (masks.float(), (masks > 0.5).to(torch.uint8)):
        disp, found = search_edges(m, uv, n)
        assert found.all() and disp.dtype == torch.float64
        assert torch.allclose(disp, ref, atol=0.5)


def test_point_segment_distance_to_short_and_degenerate_segments():
    """Segments shorter than a pixel (coarse pyramid levels) project exactly; a point segment is
    its point."""
    a = torch.tensor([[[0.0, 0.0], [2.0, 2.0]]])                        # (1, S=2, 2)
    b = torch.tensor([[[0.5, 0.0], [2.0, 2.0]]])
    p = torch.tensor([[0.25, 3.0], [2.0, 5.0]])[:, None]                # (N=2, 1, 2)
    d2 = point_segment_distance2(p, a, b)
    assert torch.allclose(d2[0, 0], torch.tensor(9.0)) and torch.allclose(d2[1, 1], torch.tensor(9.0))


def test_ambiguity_weight_close_to_both_edges_and_at_the_reach():
    """d_a = 0.1, d_b = 0.2 px: 0.2 / (2 * 0.3) (no floor at a pixel); d_b exactly the reach is still
    ambiguous."""
    seg_a = torch.tensor([[[[0.2, -5.0]]]])
    seg_b = torch.tensor([[[[0.2, 5.0]]]])
    valid = torch.ones(1, 1, 1, dtype=torch.bool)
    w = ambiguity_weights(torch.zeros(1, 1, 1, 2), torch.tensor([[[0.1]]]), torch.tensor([0]), seg_a, seg_b,
                          torch.tensor([1]), valid, 8.0)
    assert abs(float(w[0, 0, 0]) - 0.2 / 0.6) < 1e-6
    at_reach = ambiguity_weights(torch.zeros(1, 1, 1, 2), torch.tensor([[[2.0]]]), torch.tensor([0]),
                                 seg_a * 0 + torch.tensor([4.0, -5.0]), seg_b * 0 + torch.tensor([4.0, 5.0]),
                                 torch.tensor([1]), valid, 4.0)
    assert abs(float(at_reach[0, 0, 0]) - 4.0 / 12.0) < 1e-6
