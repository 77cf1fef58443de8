"""Pictures of a track (torchtrack.commands.viz): Figure-3 overlays, the video, the Figure-6 feet plot,
and ``torchtrack view``."""
from __future__ import annotations

import cv2
import numpy as np
import pytest

from torchtrack.body.model import PART_INDEX
from torchtrack.checks import InputError
from torchtrack.commands import viz
from torchtrack.fit.contour import GEN0
from torchtrack.fit.tracker import TrackerConfig
from torchtrack.io.sequence import Sequence
from torchtrack.pipeline import track_sequence
from torchtrack.synth.synthesize import synthesize

VIEWS = ["vr03", "vr13"]


@pytest.fixture(scope="module")
def tracked(tmp_path_factory):
    """A 4-frame, 2-view synthetic sequence tracked from ground truth (track.json in ``out``)."""
    root = tmp_path_factory.mktemp("viz")
    seq = Sequence.open(synthesize(root / "seq", frames=4, views=VIEWS))
    out = root / "out"
    out.mkdir()
    track = track_sequence(seq, VIEWS, TrackerConfig(), init="groundtruth", frames=range(4), out_dir=out)
    return seq, track, out


def test_overlay_colours_the_sample_pixels():
    mask = np.zeros((50, 60), np.uint8)
    mask[10:30, 10:30] = 1
    uv = np.array([[12.2, 20.4], [40.0, 5.0], [55.0, 45.0], [200.0, 10.0]])
    valid = np.array([True, True, False, True])
    part = np.array([PART_INDEX["l_thigh"], PART_INDEX["r_calf"], PART_INDEX["chest"], PART_INDEX["head"]])
    img = viz.overlay(mask, uv, valid, part)
    assert img.shape == (50, 60, 3) and img.dtype == np.uint8
    assert tuple(img[20, 12]) == viz.LEFT                # foreground pixel under a left-limb sample
    assert tuple(img[5, 40]) == viz.RIGHT                # background pixel under a right-limb sample
    assert tuple(img[45, 55]) == (viz.BACKGROUND,) * 3   # an invalid sample is not drawn
    assert tuple(img[25, 25]) == (viz.FOREGROUND,) * 3   # silhouette grey on dark
    assert tuple(img[0, 0]) == (viz.BACKGROUND,) * 3


def test_overlay_joins_consecutive_samples_of_one_curve():
    uv = np.array([[10.0, 10.0], [10.0, 20.0], [30.0, 10.0]])
    part = np.array([PART_INDEX["chest"]] * 3)
    kind = np.array([GEN0, GEN0, GEN0 + 1])
    img = viz.overlay(np.zeros((40, 40), np.uint8), uv, np.ones(3, bool), part, kind)
    assert all(tuple(img[y, 10]) == viz.CENTRE for y in range(10, 21))     # joined along the curve
    assert tuple(img[10, 20]) == (viz.BACKGROUND,) * 3                     # not across curves


def test_overlay_draws_the_tracked_contour_where_it_projects(tracked):
    seq, track, _ = tracked
    tc = viz.TrackContours.of(seq, track, VIEWS)
    uv, valid = tc.contours(track.poses[:1])
    part = tc.template.part.numpy()
    mask = seq.mask(track.first_frame, "vr03")
    img = viz.overlay(mask, uv[0, 0], valid[0, 0], part, tc.template.kind.numpy())
    idx = np.nonzero(valid[0, 0])[0]
    assert len(idx) > 100
    pix = np.round(uv[0, 0]).astype(int)
    checked = 0
    for i in idx[:: max(1, len(idx) // 25)]:
        x, y = pix[i]
        shared = valid[0, 0] & (pix == pix[i]).all(-1) & (part != part[i])   # another part's sample on that pixel
        if not shared.any():
            assert tuple(img[y, x]) == viz.part_colour(int(part[i])), (i, x, y)
            checked += 1
    assert checked >= 20                                  # the skip is the exception
    # the tracked contour hugs the silhouette: most samples are within a few pixels of its edge
    edge = cv2.morphologyEx(mask, cv2.MORPH_GRADIENT, np.ones((3, 3), np.uint8))
    dist = cv2.distanceTransform((edge == 0).astype(np.uint8), cv2.DIST_L2, 3)
    pix = np.round(uv[0, 0, idx]).astype(int)
    assert np.median(dist[pix[:, 1], pix[:, 0]]) < 3.0


def test_write_overlays(tracked, tmp_path):
    seq, track, _ = tracked
    paths = viz.write_overlays(seq, track, tmp_path)
    assert [p.name for p in paths] == ["overlay_vr03.png", "overlay_vr13.png"]
    for p in paths:
        img = cv2.imread(str(p))
        assert img is not None and img.shape == (486, 640, 3)
        assert (img.astype(int).std(-1) > 30).sum() > 200          # coloured contour pixels
    assert viz.write_overlays(seq, track, tmp_path, frame=3, views=["vr13"])[0].is_file()
    with pytest.raises(InputError, match="--frame"):
        viz.write_overlays(seq, track, tmp_path, frame=4)
    with pytest.raises(InputError, match="no view named"):
        viz.write_overlays(seq, track, tmp_path, views=["vr99"])


def test_write_video(tracked, tmp_path):
    seq, track, _ = tracked
    path = viz.write_video(seq, track, tmp_path / "track.mp4", views=VIEWS * 2)   # 4 tiles: downscaled
    assert path.is_file() and path.stat().st_size > 0
    cap = cv2.VideoCapture(str(path))
    frames = []
    while True:
        ok, frame = cap.read()
        if not ok:
            break
        frames.append(frame)
    cap.release()
    assert len(frames) >= 1
    h, w = frames[0].shape[:2]
    assert w <= 1280 and w == 4 * (w // 4) and h < 486


def test_plot_feet_x(tracked, tmp_path):
    pytest.importorskip("matplotlib")
    seq, track, _ = tracked
    assert viz.default_plot_view(seq, track) == "vr03"
    path = viz.plot_feet_x(seq, track, tmp_path / "feet.png", view="vr13")
    img = cv2.imread(str(path))
    assert img is not None and img.shape == (420, 800, 3)


def test_view_command(tracked, capsys):
    from torchtrack.commands.cli import main
    seq, _, out = tracked
    assert main(["view", str(seq.path), str(out), "--frame", "1", "--quiet"]) == 0
    printed = capsys.readouterr().out.split()
    for name in ("overlay_vr03.png", "overlay_vr13.png", "track.mp4", "feet_x.png"):
        assert (out / name).is_file() and str(out / name) in printed
    assert main(["view", str(seq.path), str(out), "--frame", "9", "--no-video", "--quiet"]) == 2
    assert main(["view", str(seq.path), str(out / "missing"), "--quiet"]) == 2


def test_drawn_samples_are_the_trackers_finest_level(tracked):
    """The overlay's template is the one the tracker fitted with (one home: TrackerConfig.template),
    at the image scale the track recorded, not one rebuilt from another pose."""
    from torchtrack.fit.tracker import Tracker
    from torchtrack.io.track import read_track
    from torchtrack.search.init import from_groundtruth
    seq, _, out = tracked
    track = read_track(out)
    start = from_groundtruth(seq.groundtruth[0])
    tracker = Tracker(start.model, seq.cameras.select(VIEWS), TrackerConfig(dof=track.config["dof"]),
                      start.pose[0, :3])                  # the DOF set the track was fitted with
    assert track.config["pixels_per_metre"] == pytest.approx(tracker.pixels_per_metre)
    drawn = viz.TrackContours.of(seq, track, VIEWS).template
    used = tracker.levels[-1].samples
    assert (np.array_equal(drawn.part.numpy(), used.part.numpy())
            and np.array_equal(drawn.kind.numpy(), used.kind.numpy()))
    # the trunk's samples are placed by its parts' heights, which track.json's body rounds to 10 um
    assert np.allclose(drawn.u.numpy(), used.u.double().numpy(), atol=1e-4)
