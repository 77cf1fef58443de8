"""Views of different image sizes on one canvas: ``Sequence.masks`` pads the smaller images with zeros
right and bottom, and a padded view tracks and scores as it does alone (E_S counts a view's own image only,
the pyramid's levels hold what the view's own image gives)."""
from __future__ import annotations

import shutil

import cv2
import numpy as np
import pytest
import torch

from torchtrack.fit import render
from torchtrack.body.model import DOF_INDEX, PART_NAMES
from torchtrack.fit.render import render_silhouettes, silhouette_error_at, silhouette_error_product
from torchtrack.fit.tracker import TrackerConfig, cropped_pyramid
from torchtrack.geometry.pyramid import mask_pyramid
from torchtrack.io.easymocap import read_easymocap, write_easymocap
from torchtrack.io.sequence import Sequence
from torchtrack.pipeline import track_sequence
from torchtrack.search.init import from_groundtruth
from torchtrack.synth.synthesize import synthesize

VIEWS = ["vr03", "vr05", "vr07", "vr13"]
LARGER = "vr05"         # its images PAD larger: the other views are padded onto its canvas
PAD = (48, 32)          # rows at the bottom, columns at the right: 640 x 486 -> 672 x 534 (as dev_walk1's test)
FRAMES = 6


@pytest.fixture(scope="module")
def pair(tmp_path_factory):
    """A synthetic 4-view sequence and a copy whose vr05 images are PAD larger (its masks padded with
    zeros, H_/W_ in its intri.yml, the calibration otherwise the same): on the copy's canvas the other
    three views are the padded ones."""
    root = tmp_path_factory.mktemp("padded")
    plain = Sequence.open(synthesize(root / "plain" / "seq", frames=FRAMES, views=VIEWS, noise=1.0, seed=3))
    copy = root / "padded" / "seq"
    for v in VIEWS:
        if v != LARGER:
            shutil.copytree(plain.path / "masks" / v, copy / "masks" / v)
    (copy / "masks" / LARGER).mkdir(parents=True)
    for f in plain.frames[LARGER]:
        m = cv2.imread(str(f), cv2.IMREAD_GRAYSCALE)
        cv2.imwrite(str(copy / "masks" / LARGER / f.name), np.pad(m, ((0, PAD[0]), (0, PAD[1]))))
    shutil.copy(plain.path / "groundtruth.json", copy / "groundtruth.json")
    cams = read_easymocap(plain.path / "intri.yml", plain.path / "extri.yml", dtype=torch.float64)
    cams.sizes[cams.names.index(LARGER)] += torch.tensor(PAD)
    write_easymocap(cams, copy / "intri.yml", copy / "extri.yml")
    return plain, Sequence.open(copy)


def test_masks_share_the_largest_canvas(pair):
    plain, padded = pair
    H, W = (int(s) for s in plain.cameras.sizes[0])
    m = padded.masks(2, VIEWS)
    assert padded.canvas(VIEWS) == (H + PAD[0], W + PAD[1]) and m.shape == (4, H + PAD[0], W + PAD[1])
    assert torch.equal(m[:, :H, :W], plain.masks(2, VIEWS)) and m[:, H:].sum() == 0 and m[:, :, W:].sum() == 0
    assert padded.masks(2, ["vr03", "vr13"]).shape == (2, H, W)      # the canvas of the views asked for


def test_padded_view_tracks_as_unpadded(pair):
    plain, padded = pair
    a, b = (track_sequence(s, VIEWS, TrackerConfig(), init="groundtruth", frames=range(FRAMES)) for s in pair)
    assert torch.allclose(a.poses, b.poses, atol=1e-5)
    assert torch.allclose(a.es, b.es, atol=1e-6) and a.lost == b.lost


def _crossing(seq):
    """The ground truth's frame-0 model and poses moved sideways so that vr03's outline crosses the
    right or bottom edge of its image in some of them: (model, (K, 36))."""
    start = from_groundtruth(seq.groundtruth[0], torch.float64)
    shifts = torch.linspace(-1.5, 1.5, 13, dtype=torch.float64)
    poses = start.pose.repeat(len(shifts) ** 2, 1)
    poses[:, DOF_INDEX["tx"]] += shifts.repeat_interleave(len(shifts))
    poses[:, DOF_INDEX["ty"]] += shifts.repeat(len(shifts))
    return start.model, poses


def test_es_counts_a_views_own_image_only(pair):
    """E_S of bodies leaving vr03's image: the same on the padded canvas as on vr03's own image,
    at every pyramid level, by poses and by a product grid."""
    plain, padded = pair
    model, poses = _crossing(plain)
    parts = list(range(len(PART_NAMES)))
    cams = plain.cameras.select(VIEWS).to(dtype=torch.float64)
    own = render_silhouettes(model, poses, plain.cameras.select(["vr03"]).to(dtype=torch.float64), parts)[:, 0]
    H, W = own.shape[-2:]
    pad = render_silhouettes(model, poses, padded.cameras.select(VIEWS).to(dtype=torch.float64), parts)[:, 0]
    edge = (own[:, :, -1].sum(-1) + own[:, -1].sum(-1)) > 0              # outlines cut by the image's border
    assert edge.sum() >= 5
    obs_plain, obs_padded = plain.masks(0, VIEWS), padded.masks(0, VIEWS)
    same = [i for i, v in enumerate(VIEWS) if v != LARGER]              # vr05's larger image holds more
    for factor in (1.0, 0.5, 0.25):
        a = silhouette_error_at(model, poses, cams, parts, obs_plain, factor)
        b = silhouette_error_at(model, poses, padded.cameras.select(VIEWS).to(dtype=torch.float64), parts,
                                obs_padded, factor)
        assert torch.equal(a[:, same], b[:, same]), factor
    hips = torch.linspace(-0.5, 1.0, 4, dtype=torch.float64)[:, None]
    groups = [([DOF_INDEX["l_hip_flex"]], hips), ([DOF_INDEX["r_hip_flex"]], hips)]
    for base in poses[edge.nonzero()[:3, 0]]:
        a = silhouette_error_product(model, base, groups, cams, parts, obs_plain, 0.5)
        b = silhouette_error_product(model, base, groups, padded.cameras.select(VIEWS).to(dtype=torch.float64),
                                     parts, obs_padded, 0.5)
        assert torch.equal(a[..., same], b[..., same])
    assert pad[:, H:].sum() == 0 and pad[:, :, W:].sum() == 0
    if render._exact():
        assert torch.equal(pad[:, :H, :W], own)
    else:       # cv2's four half-pixel-moved fills (the fallback, an approximation) vary with the canvas
        assert int((pad[:, :H, :W] ^ own).sum()) <= 1e-4 * int(own.sum())


def test_pyramid_of_a_padded_view_is_its_own(pair):
    """A silhouette cut by an odd-sized image's border: the cropped pyramid of the padded canvas holds
    the own image's levels, zero past them (as the edge search's zero padding reads off-image pixels)."""
    plain, _ = pair
    m = plain.masks(0, ["vr03"])[0]
    cols = torch.nonzero(m.any(0))[:, 0]
    w = int(cols.float().mean()) | 1                                     # odd, through the silhouette
    h = m.shape[0] - 1                                                   # 485: odd
    own = m[:h, :w].clone()
    canvas = torch.zeros_like(m)
    canvas[:h, :w] = own
    factors = [1.0, 0.5, 0.25]
    got = cropped_pyramid(canvas[None], factors, np.array([[h, w]]))
    for f, ref, (crop, origin) in zip(factors, mask_pyramid(own[None], factors), got):
        x, y = origin[0].tolist()
        placed = torch.zeros(y + crop.shape[1], x + crop.shape[2])       # the level's pixels from (0, 0)
        placed[y:, x:] = crop[0]
        rh, rw = ref.shape[1:]
        assert torch.equal(placed[:rh, :rw], ref[0][:placed.shape[0], :placed.shape[1]]), f
        assert ref[0][placed.shape[0]:].sum() == 0 and ref[0][:, placed.shape[1]:].sum() == 0, f
        assert placed[rh:].sum() == 0 and placed[:, rw:].sum() == 0, f
