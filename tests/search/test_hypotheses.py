"""Hypotheses carried through time and the track decided over a window (torchtrack.search.hypotheses)."""
import shutil

import cv2
import numpy as np
import pytest
import torch

from torchtrack.body.fit import pose_from_joints, shape_from_joints
from torchtrack.body.kinematics import forward_kinematics
from torchtrack.body.model import DOF_NAMES, BodyModel
from torchtrack.commands.cli import main
from torchtrack.fit.tracker import _LEFT_LEG, _RIGHT_LEG, Tracker, TrackerConfig
from torchtrack.io.sequence import Sequence
from torchtrack.io.track import read_track
from torchtrack.metrics import ankle_errors, leg_swaps
from torchtrack.pipeline import (CARRIED_DOF, FEW_VIEWS_TRACKS, PipelineConfig, TrackState, first_frames, track_frame,
                                 track_sequence)
from torchtrack.search import hypotheses
from torchtrack.search.hypotheses import PathWindow, best_path, brute_force_path, distinct
from torchtrack.synth.synthesize import synthesize

VIEWS = ["vr03", "vr13"]


@pytest.mark.parametrize("seed", range(6))
def test_the_path_is_the_cheapest_of_all_hypothesis_sequences(seed):
    """Viterbi over pairs of frames finds what trying every sequence finds, on windows of 1-5
    frames with 1-3 hypotheses each (the acceleration term made to matter as much as E_S)."""
    rng = np.random.default_rng(seed)
    T = 1 + seed % 5
    sizes = rng.integers(1, 4, T)
    unary = [rng.uniform(0, 5, n) for n in sizes]
    points = [rng.normal(0, 0.05, (n, 4, 3)) for n in sizes]
    path, end = best_path(unary, points, 30.0)
    brute, cost = brute_force_path(unary, points, 30.0)
    assert path == brute
    assert end.min() == pytest.approx(cost)
    assert len(end) == sizes[-1]


@pytest.mark.parametrize("seed", range(6))
def test_the_path_with_restarts_is_the_cheapest_of_all_hypothesis_sequences(seed):
    """The same with restarting nodes, whose jumps cost no acceleration: Viterbi and trying
    every sequence agree, and waiving the jumps makes some path cheaper than without."""
    rng = np.random.default_rng(100 + seed)
    T = 3 + seed % 3
    sizes = rng.integers(1, 4, T)
    unary = [rng.uniform(0, 5, n) for n in sizes]
    points = [rng.normal(0, 0.05, (n, 4, 3)) for n in sizes]
    restart = [rng.random(n) < 0.4 for n in sizes]
    restart[1][0] = True
    path, end = best_path(unary, points, 30.0, restart)
    brute, cost = brute_force_path(unary, points, 30.0, restart)
    assert path == brute and end.min() == pytest.approx(cost)
    assert cost < brute_force_path(unary, points, 30.0)[1]


def test_a_restart_is_followed_where_its_jump_alone_would_keep_the_lost_lineage():
    """A lineage lost at frame 5 (its E_S 10 points worse from there on) and the body found again
    at frame 6 by a jump of 0.4 m: pushed as restarting, the decided path takes the found one
    from frame 6 on; pushed as an ordinary node, the jump costs more than the window's E_S gain
    and the lost lineage is written throughout."""
    pts = _crossing()
    found = pts + np.array([0.4, 0.0, 0.0])
    for restarting, expected in ((True, ["lost"] * 6 + ["found"] * 18), (False, ["lost"] * 24)):
        window, decided = PathWindow(delay=8, fps=30.0), []
        for f, p in enumerate(pts):
            if f < 6:
                decided += window.push(np.array([0.30]), p[None], ["lost"])
                continue
            restart = np.array([False, restarting and f == 6])
            decided += window.push(np.array([0.40, 0.30]), np.stack([p, found[f]]), ["lost", "found"], restart)
        decided += window.flush()
        assert decided == expected


def _crossing(frames: int = 24):
    """Two legs' knees and ankles swinging past each other along x (a leg crossing every 10
    frames, 30 fps): (F, 4, 3) as (l_knee, l_ankle, r_knee, r_ankle)."""
    t = np.arange(frames) / 30.0
    swing = 0.3 * np.sin(2 * np.pi * t / (20 / 30.0))                        # crossings at frames 0, 10, 20
    pts = np.zeros((frames, 4, 3))
    pts[:, 0, 0], pts[:, 1, 0] = swing / 2, swing
    pts[:, 2, 0], pts[:, 3, 0] = -swing / 2, -swing
    pts[:, :, 1] = [0.1, 0.1, -0.1, -0.1]
    pts[:, :, 2] = [0.5, 0.1, 0.5, 0.1]
    return pts


def test_a_window_keeps_the_crossing_where_each_frame_alone_swaps():
    """At every frame the legs' true assignment and the swapped one (legs that bounce off each
    other at the crossing) are offered; the swapped one explains a little more of the
    silhouettes from frame 12 on, so the best of each frame swaps there. The path decided over
    the window keeps the true crossing, since bouncing legs jump in velocity."""
    pts = _crossing()
    window, decided, per_frame = PathWindow(delay=8, fps=30.0), [], []
    for f, p in enumerate(pts):
        swapped = p[[2, 3, 0, 1]]
        es = np.array([0.300, 0.297 if f >= 12 else 0.330])
        per_frame.append(int(es.argmin()))
        decided += window.push(es, np.stack([p, swapped]), ["true", "swapped"])
    decided += window.flush()
    assert per_frame[12:] == [1] * (len(pts) - 12)             # one hypothesis swaps ...
    assert decided == ["true"] * len(pts)                        # ... the decided path does not


def test_without_the_acceleration_term_the_window_swaps_too(monkeypatch):
    """The same crossing with the path cost of E_S alone: the decision follows the swap (so the
    test above checks the acceleration term, not an accident of the costs)."""
    monkeypatch.setattr(hypotheses, "ACCEL_UNIT", np.inf)
    pts = _crossing()
    window, decided = PathWindow(delay=8, fps=30.0), []
    for f, p in enumerate(pts):
        es = np.array([0.300, 0.297 if f >= 12 else 0.330])
        decided += window.push(es, np.stack([p, p[[2, 3, 0, 1]]]), ["true", "swapped"])
    decided += window.flush()
    assert "swapped" in decided


def test_the_window_decides_each_frame_once_in_order():
    """With delay d, frame t is decided when frame t + d is pushed; flush decides the rest."""
    pts = _crossing(12)
    window, out = PathWindow(delay=3, fps=30.0), []
    for f, p in enumerate(pts):
        got = window.push(np.array([0.3]), p[None], [f])
        assert got == ([f - 3] if f >= 3 else [])
        out += got
    assert len(window) == 3
    out += window.flush()
    assert out == list(range(12)) and len(window) == 0 and window.flush() == []


def test_distinct_drops_near_copies():
    pts = np.zeros((4, 4, 3))
    pts[1, 0, 0] = 0.01                  # 1 cm from the first: a copy
    pts[2, 3, 1] = 0.2                   # an ankle 20 cm away: distinct
    pts[3, 3, 1] = 0.21                  # 1 cm from the third
    assert distinct(np.array([0.0, 1.0, 2.0, 3.0]), pts, 4) == [0, 2]
    assert distinct(np.array([3.0, 1.0, 2.0, 0.0]), pts, 4) == [3, 1]
    assert distinct(np.array([0.0, 1.0, 2.0, 3.0]), pts, 1) == [0]


@pytest.fixture(scope="module")
def walk(tmp_path_factory):
    return Sequence.open(synthesize(tmp_path_factory.mktemp("walk"), frames=40, views=VIEWS, noise=1.0, seed=11,
                                    gait="normal"))


def _from_swapped(walk, first: int, frames: int, tracks: int) -> tuple[torch.Tensor, list]:
    """Track ``frames`` frames from ``first`` with two views, started from the true pose with
    the legs' angles exchanged -> the decided joints (F, 17, 3) and, per frame, whether its kept
    hypotheses hold both leg assignments."""
    model = BodyModel(shape_from_joints(walk.groundtruth[first]))
    pose = pose_from_joints(model, walk.groundtruth[first:first + 1])
    pose[:, _LEFT_LEG], pose[:, _RIGHT_LEG] = pose[:, _RIGHT_LEG].clone(), pose[:, _LEFT_LEG].clone()
    cams = walk.cameras.select(VIEWS)
    tracker = Tracker(model, cams, TrackerConfig(), pose[0, :3])
    state, out, both = TrackState(torch.Generator().manual_seed(0), fps=walk.fps), [], []
    for f in range(first, first + frames):
        pose, *_ = track_frame(tracker, cams, pose, walk.masks(f, VIEWS), [state], PipelineConfig(tracks=tracks))
        out += state.take()
        kept = state.kept if state.kept is not None else pose
        swapped = leg_swaps(forward_kinematics(model, kept).joints.double(),
                            walk.groundtruth[f:f + 1].double().expand(len(kept), -1, -1))
        both.append(bool(swapped.any() and not swapped.all()))
    out += state.finish()
    assert len(out) == frames
    return torch.stack([d.joints for d in out]).double(), both


def test_a_two_view_crossing_started_swapped_is_tracked_unswapped(walk):
    """Started with the legs exchanged a few frames before they cross, one hypothesis (the
    paper's tracker) follows the swapped legs for many frames; four carried through time keep
    the other assignment alive, and the decided path has no frame swapped."""
    truth = walk.groundtruth[15:40].double()
    one, _ = _from_swapped(walk, 15, 25, tracks=1)
    assert int(leg_swaps(one, truth).sum()) >= 10
    four, both = _from_swapped(walk, 15, 25, tracks=4)
    assert int(leg_swaps(four, truth).sum()) == 0
    assert sum(both) >= 5                                      # the swapped assignment was carried along


def test_a_full_set_of_kept_hypotheses_also_proposes_the_first_ones_motion(walk):
    """Each kept hypothesis proposes itself and its legs swapped; with no room left to fill, the
    first (cheapest) one's constant-velocity prediction takes the last one's swap's place, so a
    motion's onset is followed even when K distinct hypotheses are kept; with room, it fills."""
    model = BodyModel(shape_from_joints(walk.groundtruth[10]))
    now = pose_from_joints(model, walk.groundtruth[10:13])                      # 3 kept, cheapest first
    before = pose_from_joints(model, walk.groundtruth[8:11])                    # each one's pose before
    tracker = Tracker(model, walk.cameras.select(VIEWS), TrackerConfig(), now[0, :3])

    def swap(p):
        out = p.clone()
        out[_LEFT_LEG], out[_RIGHT_LEG] = p[_RIGHT_LEG], p[_LEFT_LEG]
        return out
    starts, origins = hypotheses.proposals(tracker, now, before, 6, None)
    moving = now[0].clone()
    moving[tracker.dofs] += now[0, tracker.dofs] - before[0, tracker.dofs]
    torch.testing.assert_close(starts[5], model.clamp_to_limits(moving[None])[0])
    assert not torch.allclose(starts[5], now[0]) and origins == [0, 0, 1, 1, 2, 0]
    for k in range(3):
        torch.testing.assert_close(starts[2 * k], now[k])
    for k in range(2):
        torch.testing.assert_close(starts[2 * k + 1], swap(now[k]))
    roomy, origins = hypotheses.proposals(tracker, now, before, 8, torch.Generator().manual_seed(0))
    torch.testing.assert_close(roomy[5], swap(now[2]))
    torch.testing.assert_close(roomy[6], starts[5])
    assert origins == [0, 0, 1, 1, 2, 2, 0, 0]


def test_an_interrupted_track_keeps_its_undecided_frames(walk, tmp_path, monkeypatch):
    """Ctrl-C after 20 frames, with 15 of them undecided: track.json holds all 20."""
    real = Sequence.stream

    def stream(self, frames, views):
        inner = real(self, frames, views)
        try:
            for n, m in enumerate(inner):
                if n == 19:
                    raise KeyboardInterrupt
                yield m
        finally:
            inner.close()
    monkeypatch.setattr(Sequence, "stream", stream)
    with pytest.raises(KeyboardInterrupt):
        track_sequence(walk, VIEWS, TrackerConfig(), init="groundtruth", out_dir=tmp_path,
                       settings=PipelineConfig(delay=15))
    track = read_track(tmp_path / "track.json")
    assert track.num_frames == 20
    assert int(leg_swaps(track.joints.double(), walk.groundtruth[:20].double()).sum()) == 0


def test_hypotheses_are_carried_by_default_with_two_views_only():
    """Two views carry ``FEW_VIEWS_TRACKS`` hypotheses and track the whole body (whose swaps the
    path decides); three or four carry one, their DOF set unchanged; a DOF set asked for stays."""
    settings = PipelineConfig()
    assert settings.tracks_for(2) == FEW_VIEWS_TRACKS > 1 and settings.tracks_for(3) == settings.tracks_for(4) == 1
    assert settings.asked(TrackerConfig(), 2).resolved(2).dof == CARRIED_DOF
    assert settings.asked(TrackerConfig(), 4) == TrackerConfig()
    assert settings.asked(TrackerConfig(dof="gait"), 2).dof == "gait"
    assert PipelineConfig(tracks=1).asked(TrackerConfig(), 2).resolved(2).dof == "gait_feet"


@pytest.mark.parametrize("flag", ["--tracks", "--delay", "--motion-prior"])
def test_negative_tracks_delay_or_motion_prior_are_one_line_and_exit_2(walk, tmp_path, capsys, flag):
    assert main(["track", str(walk.path), "--out", str(tmp_path / "o"), flag, "-1", "--quiet"]) == 2
    err = capsys.readouterr().err.strip()
    assert flag in err and len(err.splitlines()) == 1 and not (tmp_path / "o").exists()


def test_blank_frames_keep_the_hypotheses_and_are_listed_lost(walk, tmp_path):
    """Frames 10-14 blank in both views: carried through them unfitted, each listed lost, every
    frame written, and the walk tracked again after them."""
    path = tmp_path / "gap"
    shutil.copytree(walk.path, path)
    for v in VIEWS:
        for f in range(10, 15):
            name = str(path / "masks" / v / f"{f:06d}.png")
            cv2.imwrite(name, np.zeros_like(cv2.imread(name, cv2.IMREAD_GRAYSCALE)))
    seq = Sequence.open(path)
    track = track_sequence(seq, VIEWS, TrackerConfig(), init="groundtruth", frames=range(30),
                           settings=PipelineConfig(tracks=4))
    assert track.num_frames == 30 and set(range(10, 15)) <= set(track.lost)
    assert torch.equal(track.poses[10], track.poses[14])                # not fitted while blank
    err = ankle_errors(seq.cameras.select(VIEWS).to(dtype=torch.float64), track.joints.double(),
                       seq.groundtruth[:30].double()).nanmean(dim=(1, 2))
    assert float(err[20:].max()) < 5, err.tolist()


def test_the_body_fit_tracks_its_first_frames_through_time_and_beyond_them(walk):
    """``first_frames`` (how the body fit tracks its first frames with two views), started with
    the legs exchanged before they cross: its ``count`` poses have no frame swapped where the
    body fit's one pose a frame swaps most, and it read ``delay`` frames further so that the last
    ones were decided with the frames after them."""
    model = BodyModel(shape_from_joints(walk.groundtruth[15]))
    pose = pose_from_joints(model, walk.groundtruth[15:16])
    pose[:, _LEFT_LEG], pose[:, _RIGHT_LEG] = pose[:, _RIGHT_LEG].clone(), pose[:, _LEFT_LEG].clone()
    cams = walk.cameras.select(VIEWS)
    settings = PipelineConfig(delay=8)
    config = settings.asked(TrackerConfig(), 2).resolved(2)
    read = []
    frame_masks = lambda i: read.append(i) or walk.masks(15 + i, VIEWS)
    track = first_frames(settings, walk.fps, config)
    poses = track(Tracker(model, cams, TrackerConfig(dof="full"), pose[0, :3]), pose, frame_masks, 14, 25)
    assert poses.shape == (14, len(DOF_NAMES)) and read == list(range(22))
    joints = forward_kinematics(model, poses).joints.double()
    assert int(leg_swaps(joints, walk.groundtruth[15:29].double()).sum()) == 0
    one, p = Tracker(model, cams, TrackerConfig(dof="full"), pose[0, :3]), pose
    alone = torch.cat([p := one.fit(p, walk.masks(15 + i, VIEWS))[0] for i in range(14)])
    assert int(leg_swaps(forward_kinematics(model, alone).joints.double(), walk.groundtruth[15:29].double()).sum()) >= 7
    assert len(track(Tracker(model, cams, config, pose[0, :3]), pose, frame_masks, 3, 5)) == 3
