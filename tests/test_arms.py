"""The folded forearms' re-search (``torchtrack.arms``) on model-rendered masks: a forearm
left folded onto its upper arm while the real one is out stays folded under the plain fit
and is found by the search, through ``pipeline.track_frame`` as tracking runs it; an arm
lost with its forearm is found by the whole arm's grid; an arm that is not folded is not
searched."""
import math

import pytest
import torch

from torchtrack.arms import FOLDED, folded_arm_candidate, tracks_arms
from torchtrack.body.kinematics import forward_kinematics
from torchtrack.body.model import DOF_INDEX, JOINT_INDEX, PART_NAMES, BodyModel
from torchtrack.pipeline import TrackState, track_frame
from torchtrack.render import render_silhouettes
from torchtrack.tracker import Tracker, TrackerConfig

ARM = ("r_shoulder_flex", "r_shoulder_abd", "r_shoulder_rot", "r_elbow_flex")


def _scene(cams, **arm):
    """A default body mid-stride, the right arm forwards with the elbow bent 0.7 rad unless
    ``arm`` says otherwise; its silhouettes rendered with all 14 parts."""
    model = BodyModel(dtype=torch.float64)
    truth = model.rest_pose(1)
    for name, value in {"l_hip_flex": 0.35, "r_hip_flex": -0.2, "l_knee_flex": 0.3, "r_knee_flex": 0.6,
                        "l_shoulder_flex": -0.35, "r_shoulder_flex": 0.4, "l_shoulder_abd": 0.12,
                        "r_shoulder_abd": 0.15, "l_elbow_flex": 0.3, "r_elbow_flex": 0.7, **arm}.items():
        truth[0, DOF_INDEX[name]] = value
    masks = render_silhouettes(model, truth, cams.to(dtype=torch.float64), list(range(len(PART_NAMES))))[0]
    return cams, truth.float(), masks


@pytest.fixture(scope="module")
def cameras(make_cameras):
    """Four cameras: side, front oblique, front, rear oblique."""
    return make_cameras(azimuths_deg=(-90.0, -45.0, 0.0, -135.0), distance=5.0, focal=1000.0, size=(486, 640),
                        dist=(-0.12, 0.05, 0.0, 0.0, 0.0), dtype=torch.float32)


@pytest.fixture(scope="module")
def scene(cameras):
    return _scene(cameras)


def _tracker(scene, **config) -> Tracker:
    cams, truth, _ = scene
    return Tracker(BodyModel(dtype=torch.float32), cams, TrackerConfig(dof="body", **config), truth[0, :3])


def _folded(truth):
    start = truth.clone()
    start[0, DOF_INDEX["r_elbow_flex"]] = 2.6                          # at its limit, along the upper arm
    return start


def _degrees(pose, truth, names=ARM):
    return [abs(math.degrees(float((pose - truth)[0, DOF_INDEX[n]]))) for n in names]


def test_a_folded_forearm_is_found_where_the_fit_leaves_it(scene):
    _, truth, masks = scene
    tracker = _tracker(scene)
    fitted, _ = tracker.fit(_folded(truth), masks)
    assert float(fitted[0, DOF_INDEX["r_elbow_flex"]]) > FOLDED         # the fit alone keeps it folded
    candidate = folded_arm_candidate(tracker, fitted, masks)
    assert candidate is not None
    refitted, _ = tracker.fit(candidate, masks)
    assert max(_degrees(refitted, truth)) < 3.0
    es = tracker.score(torch.cat([fitted, refitted]), masks)
    assert float(es[1]) < 0.5 * float(es[0])


def test_an_arm_lost_with_its_forearm_is_found_by_the_whole_arms_grid(cameras):
    """The true arm raised forwards (1.2 rad) nearly straight; tracked hanging down, folded:
    no forearm pose about that upper arm explains more, the whole arm's grid does."""
    scene = _scene(cameras, r_shoulder_flex=1.2, r_elbow_flex=0.3)
    _, truth, masks = scene
    tracker = _tracker(scene)
    start = _folded(truth)
    start[0, DOF_INDEX["r_shoulder_flex"]], start[0, DOF_INDEX["r_shoulder_abd"]] = -0.3, 0.1
    fitted, _ = tracker.fit(start, masks)
    assert float(fitted[0, DOF_INDEX["r_elbow_flex"]]) > FOLDED
    assert folded_arm_candidate(tracker, fitted, masks, whole_arm=False) is None
    refitted, _ = tracker.fit(folded_arm_candidate(tracker, fitted, masks), masks)
    joints = lambda p: forward_kinematics(tracker.model, p).joints[0]
    err = lambda p, name: float((joints(p)[JOINT_INDEX[name]] - joints(truth)[JOINT_INDEX[name]]).norm())
    assert err(fitted, "r_elbow") > 0.3 and err(refitted, "r_elbow") < 0.05          # metres: the upper arm found
    assert err(refitted, "r_wrist") < 0.5 * err(fitted, "r_wrist")                     # the forearm on its way
    assert max(_degrees(refitted, truth, ("r_shoulder_flex", "r_shoulder_abd"))) < 8
    es = tracker.score(torch.cat([fitted, refitted]), masks)
    assert float(es[1]) < 0.5 * float(es[0])


def test_an_arm_that_is_not_folded_is_not_searched(scene):
    _, truth, masks = scene
    tracker = _tracker(scene)
    assert folded_arm_candidate(tracker, truth, masks) is None
    start = truth.clone()
    start[0, DOF_INDEX["r_elbow_flex"]] = FOLDED - 0.05                # bent, wrongly, but not folded
    assert folded_arm_candidate(tracker, start, masks) is None


@pytest.mark.parametrize("search", [False, True])
def test_track_frame_runs_the_search_as_configured(scene, search):
    cams, truth, masks = scene
    tracker = _tracker(scene, arm_search=search)
    state = TrackState(torch.Generator().manual_seed(0))
    pose, es, _, lost = track_frame(tracker, cams, _folded(truth), masks, [state])
    elbow = _degrees(pose, truth, ("r_elbow_flex",))[0]
    if search:
        assert elbow < 3.0 and not lost[0]
    else:
        assert elbow > math.degrees(FOLDED - 0.7)


@pytest.mark.parametrize("dof, searched", [("body", True), ("full", True), ("gait", False), ("gait_feet", False),
                                           ("legs", False)])
def test_only_sets_that_track_every_searched_arm_dof_search(scene, dof, searched):
    cams, truth, _ = scene
    assert tracks_arms(Tracker(BodyModel(dtype=torch.float32), cams, TrackerConfig(dof=dof), truth[0, :3])) is searched
