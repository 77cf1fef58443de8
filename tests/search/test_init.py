"""Initialization: the paper's ground-truth protocol and automatic hypothesis testing."""
import math
from dataclasses import replace

import pytest
import torch

from torchtrack.body.kinematics import forward_kinematics
from torchtrack.body.model import DOF_INDEX, JOINT_INDEX, NUM_DOFS, BodyModel, default_shape
from torchtrack.fit.tracker import TrackerConfig
from torchtrack.geometry.camera import Cameras
from torchtrack.geometry.triangulation import triangulate_centroid
from torchtrack.io.sequence import Sequence
from torchtrack.pipeline import track_sequence
from torchtrack.search.init import automatic, from_groundtruth
from torchtrack.synth.synthesize import synthesize

VIEWS = ["vr03", "vr05", "vr07", "vr13"]


@pytest.fixture(scope="module")
def seq(tmp_path_factory):
    return Sequence.open(synthesize(tmp_path_factory.mktemp("walk"), frames=3, views=VIEWS, noise=1.0, seed=5))


def test_triangulated_centroid_is_near_the_pelvis(seq):
    c = triangulate_centroid(seq.cameras, seq.masks(0))
    pelvis = seq.groundtruth[0, JOINT_INDEX["pelvis"]].double()
    assert float((c[:2] - pelvis[:2]).norm()) < 0.1 and abs(float(c[2] - pelvis[2])) < 0.25


def test_groundtruth_init_reproduces_the_joints(seq):
    start = from_groundtruth(seq.groundtruth[0])
    joints = forward_kinematics(start.model, start.pose).joints[0]
    limb = [JOINT_INDEX[n] for n in ("l_hip", "r_hip", "l_knee", "r_knee", "l_ankle", "r_ankle")]
    assert float((joints[limb] - seq.groundtruth[0, limb]).norm(dim=-1).max()) < 0.01


def test_automatic_init_finds_the_legs_without_ground_truth(seq):
    start = automatic(seq.cameras, seq.masks(0), TrackerConfig())
    joints = forward_kinematics(start.model, start.pose).joints[0]
    truth = seq.groundtruth[0]
    for side in ("l", "r"):
        for j in ("knee", "ankle"):
            i = JOINT_INDEX[f"{side}_{j}"]
            assert float((joints[i] - truth[i]).norm()) < 0.06, f"{side}_{j}"
    assert 1.5 <= start.model.shape["height"] <= 1.95
    assert start.es < 0.45


def test_multi_hypothesis_tracking_runs_and_keeps_one_pose_per_frame(seq):
    track = track_sequence(seq, VIEWS[:2], TrackerConfig(hypotheses=3), init="groundtruth")
    assert track.poses.shape == (3, NUM_DOFS) and torch.isfinite(track.poses).all()
    err = (track.joints[:, JOINT_INDEX["l_ankle"]] - seq.groundtruth[:, JOINT_INDEX["l_ankle"]].double()).norm(dim=-1)
    assert float(err.max()) < 0.05


@pytest.mark.fused_only
def test_automatic_init_finds_a_subject_that_faces_another_way(tmp_path_factory):
    """The same walk in a world turned by 100 deg about z: the subject faces that way."""
    seq = Sequence.open(synthesize(tmp_path_factory.mktemp("turned"), frames=15, views=VIEWS, noise=1.0, seed=7))
    angle = math.radians(100)
    c, s = math.cos(angle), math.sin(angle)
    Rz = torch.tensor([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]], dtype=seq.cameras.R.dtype)
    cams = seq.cameras
    turned = Cameras(cams.names, cams.K, cams.dist, cams.R @ Rz.T, cams.T, cams.sizes)   # X' = Rz X
    start = automatic(turned, seq.masks(0), TrackerConfig(), frame_masks=seq.masks, num_frames=seq.num_frames)
    heading = float(start.pose[0, DOF_INDEX["rz"]])
    assert abs(math.remainder(heading - angle, 2 * math.pi)) < 0.4
    joints = forward_kinematics(start.model, start.pose).joints[0].double()
    truth = seq.groundtruth[0].double() @ Rz.double().T
    for name in ("l_knee", "r_knee", "l_ankle", "r_ankle"):
        assert float((joints[JOINT_INDEX[name]] - truth[JOINT_INDEX[name]]).norm()) < 0.08, name


def test_the_refined_headings_are_the_best_axes_each_facing_both_ways():
    """A coarse stage whose three best headings are two axes' twins (180 and 225 deg, 45 deg)
    still refines the third axis, and every kept axis facing both ways: the truth (0 deg, the
    twin of 180) is among the starts."""
    from torchtrack.search.init import HEADINGS, KEEP, _kept_axes
    es = {180: 0.30, 225: 0.31, 45: 0.32, 270: 0.33, 0: 0.34, 90: 0.35, 135: 0.36, 315: 0.37}
    coarse = [(es[round(math.degrees(h)) % 360], 1.7, h) for h in HEADINGS]
    kept = _kept_axes(coarse)
    degrees = [round(math.degrees(h)) % 360 for _, h in kept]
    assert degrees == [180, 0, 225, 45, 270, 90][:2 * KEEP]
    assert all(h in HEADINGS for _, h in kept)                          # the grid's own values, not recomputed
    # two heights: an axis is a (height, axis) pair, its two headings of that height
    coarse2 = coarse + [(e + 0.001, 1.75, h) for e, _, h in coarse]
    assert _kept_axes(coarse2)[:4] == [(1.7, HEADINGS[4]), (1.7, HEADINGS[0]), (1.75, HEADINGS[4]), (1.75, HEADINGS[0])]


def test_another_axis_within_its_margin_is_the_rival_of_the_best_start():
    """Of the starts refined from the grid's headings, the best one along another walking axis
    than the best start's (its twin facing the other way does not count), and only where it
    explains the frame within ``AXIS_RIVAL``; the axis is the grid heading's, not the refined
    pose's (two starts of one grid axis refined to 94 and 107 deg are not rivals)."""
    from torchtrack.search.init import AXIS_RIVAL, HEADINGS, Initialization, _other_axis
    model = BodyModel()

    def start(es: float, degrees: float) -> Initialization:
        pose = torch.zeros(1, NUM_DOFS)
        pose[0, DOF_INDEX["rz"]] = math.radians(degrees)
        return Initialization(model, pose, es)
    headings = [HEADINGS[2], HEADINGS[6], HEADINGS[2], HEADINGS[0], HEADINGS[4]]     # 90, 270, 90, 0, 180 deg
    refined = [start(0.358, 94), start(0.392, 281), start(0.369, 107), start(0.379, -7), start(0.508, 180)]
    assert _other_axis(refined, headings) is refined[3]
    refined[3] = replace(refined[3], es=refined[0].es + AXIS_RIVAL + 0.001)
    assert _other_axis(refined, headings) is None                 # the 90 deg axis only, or too far


def test_steadier_keeps_the_initialization_the_next_frames_follow(seq):
    """Of a right start and one with the legs bent wrong on a taller body (models of their own:
    tracked each alone) or on the same body (one batch), the right one, whichever is given first."""
    from torchtrack.body.model import BodyModel
    from torchtrack.search.init import Initialization, steadier
    right = from_groundtruth(seq.groundtruth[0])
    bent = right.pose.clone()
    bent[0, DOF_INDEX["l_knee_flex"]] = bent[0, DOF_INDEX["r_knee_flex"]] = 1.4
    shape = dict(right.model.shape, thigh_length=right.model.shape["thigh_length"] * 1.15)
    for model in (right.model, BodyModel(shape)):
        wrong = Initialization(model, bent, float("nan"))
        for a, b in ((right, wrong), (wrong, right)):
            assert steadier(a, b, seq.cameras, seq.masks, seq.num_frames, TrackerConfig()) is right


def test_refined_starts_of_other_heights_that_tie_are_kept_as_rivals(seq, monkeypatch):
    """The refined start that explains frame 0 best wins; those of other heights within ``RIVAL``
    of it come along as its rivals (one each), the others and those of its own height do not."""
    from torchtrack.search import init
    calls = []

    def standing_start(model, cams, masks, config, score, centre, heading, starts=8):
        height = model.shape["height"]
        es = 0.20 if not calls else 0.30 if height == calls[0] else 0.205 if abs(height - calls[0]) < 0.06 else 0.25
        calls.append(height)
        pose = torch.zeros(1, NUM_DOFS)
        pose[0, DOF_INDEX["rz"]] = heading
        return init.Initialization(model, pose, es)
    monkeypatch.setattr(init, "standing_start", standing_start)
    monkeypatch.setattr(init, "any_posture", lambda standing, *a: (replace(standing, es=1.0), None))
    start = automatic(seq.cameras, seq.masks(0), TrackerConfig())
    assert start.es == 0.20 and start.model.shape["height"] == calls[0]
    expected = {h for h in calls if h != calls[0] and abs(h - calls[0]) < 0.06}
    assert expected and {r.model.shape["height"] for r in start.rivals} == expected
    assert len(start.rivals) == len(expected) and all(r.es == 0.205 and not r.rivals for r in start.rivals)


def test_of_rival_bodies_the_one_that_explains_the_fitted_frames_best_is_kept(monkeypatch):
    """``fit_bodies`` fits the start, its splits of legs and trunk (``LEG_SPLITS``) and each rival;
    the lowest mean E_S over the fitted frames wins whichever explained frame 0 better; a
    rejected fit (NaN) never wins, unless all are; the winner's start with its shoulders dropped
    below the neck is kept where it explains its frames better still."""
    from torchtrack.search import init
    bodies = {h: BodyModel(default_shape(h)) for h in (1.60, 1.65, 1.70)}
    made = lambda h, es: init.Initialization(bodies[h], torch.zeros(1, NUM_DOFS), es)
    frames_es = {}

    def fit_body(start, cams, frame_masks, num_frames, config, track=None):
        assert not start.rivals and track == "tracked"
        height = round(start.model.shape["height"], 2)
        key = ("dropped", height) if start.model.shape["shoulder_drop"] else height
        return replace(start, frames_es=frames_es.get(key, math.nan))
    monkeypatch.setattr(init, "fit_body", fit_body)
    monkeypatch.setattr(init, "LEG_SPLITS", (0.96, 1.04))      # 1.65 m: bodies of 1.58 and 1.72 m
    start = replace(made(1.65, 0.20), rivals=[made(1.60, 0.205), made(1.70, 0.209)])
    frames_es.update({1.65: 0.22, 1.60: 0.21, 1.70: 0.215})
    assert init.fit_bodies(start, None, None, 30, None, "tracked").model is bodies[1.60]
    frames_es.update({1.60: float("nan")})
    assert init.fit_bodies(start, None, None, 30, None, "tracked").model is bodies[1.70]
    frames_es.update({1.65: float("nan"), 1.70: float("nan")})
    assert init.fit_bodies(start, None, None, 30, None, "tracked").model is bodies[1.65]
    frames_es.update({1.72: 0.18})
    split = init.fit_bodies(start, None, None, 30, None, "tracked").model.shape
    assert split["thigh_length"] == pytest.approx(1.04 * bodies[1.65].shape["thigh_length"])
    assert split["torso_length"] < bodies[1.65].shape["torso_length"]
    frames_es.update({("dropped", 1.60): 0.17})               # the winner's start is not 1.60's
    assert init.fit_bodies(start, None, None, 30, None, "tracked").model.shape["shoulder_drop"] == 0
    frames_es.update({("dropped", 1.72): 0.18})               # not better: not kept
    assert init.fit_bodies(start, None, None, 30, None, "tracked").model.shape["shoulder_drop"] == 0
    frames_es.update({("dropped", 1.72): 0.175})
    dropped = init.fit_bodies(start, None, None, 30, None, "tracked").model.shape
    assert dropped["shoulder_drop"] == pytest.approx(init.SHOULDER_DROP * dropped["height"])
    assert dropped["thigh_length"] == split["thigh_length"] and dropped["torso_length"] == split["torso_length"]


def test_the_initialization_reads_each_frames_masks_once(seq, monkeypatch):
    """``pipeline._read_once``: the masks the body fit and the rival starts ask for again and again are
    those of ``Sequence.masks`` (bit-packed in between), read from disk once each; frame 0 is the
    one given."""
    from torchtrack.pipeline import _read_once
    views = ["vr03", "vr05", "vr13"]
    frames = range(3)
    truth = {i: seq.masks(frames[i], views) for i in range(1, len(frames))}
    reads = []
    read = seq.masks
    monkeypatch.setattr(seq, "masks", lambda f, v: reads.append(f) or read(f, v))
    first = read(frames[0], views)
    frame_masks = _read_once(seq, views, frames, first)
    assert frame_masks(0) is first
    for _ in range(3):
        for i, m in truth.items():
            got = frame_masks(i)
            assert got.dtype == torch.uint8 and torch.equal(got, m) and int(m.sum()) > 0
    assert sorted(reads) == [1, 2]
