"""The folded limbs' re-search (``torchtrack.search.limbs``) on model-rendered masks: a forearm
(a calf) left folded onto its upper arm (thigh) while the real one is out stays folded under
the plain fit and is found by the search, through ``pipeline.track_frame`` as tracking runs
it; an arm lost with its forearm is found by the whole arm's grid; a limb that is not folded
is not searched. The end stage's refit from several starts (``refit_ends``) moves only that stage's
DOFs, recovers an arm that is off, keeps a pose it cannot better, and batches sequences as
each alone."""
import math

import pytest
import torch

from torchtrack.body.kinematics import forward_kinematics
from torchtrack.body.model import DOF_INDEX, JOINT_INDEX, PART_NAMES, BodyModel, NUM_DOFS
from torchtrack.fit.render import render_silhouettes, silhouette_error_at
from torchtrack.fit.tracker import Tracker, TrackerConfig
from torchtrack.pipeline import PipelineConfig, TrackState, track_frame
from torchtrack.search.limbs import FOLDED, FOLDED_KNEE, folded_candidate, refit_ends, tracks

ARM = ("r_shoulder_flex", "r_shoulder_abd", "r_shoulder_rot", "r_elbow_flex")


def _scene(cams, **arm):
    """A default body mid-stride, the right arm forwards with the elbow bent 0.7 rad unless
    ``arm`` says otherwise; its silhouettes rendered with all 15 parts."""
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
    candidate = folded_candidate(tracker, fitted, masks)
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
    assert folded_candidate(tracker, fitted, masks, whole=False) is None
    refitted, _ = tracker.fit(folded_candidate(tracker, fitted, masks), masks)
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
    assert folded_candidate(tracker, truth, masks) is None
    start = truth.clone()
    start[0, DOF_INDEX["r_elbow_flex"]] = FOLDED - 0.05                # bent, wrongly, but not folded
    assert folded_candidate(tracker, start, masks) is None


@pytest.mark.parametrize("search", [False, True])
def test_track_frame_runs_the_search_as_configured(scene, search):
    cams, truth, masks = scene
    tracker = _tracker(scene)
    state = TrackState(torch.Generator().manual_seed(0))
    pose, es, _, lost = track_frame(tracker, cams, _folded(truth), masks, [state], PipelineConfig(arm_search=search))
    elbow = _degrees(pose, truth, ("r_elbow_flex",))[0]
    if search:
        assert elbow < 3.0 and not lost[0]
    else:
        assert elbow > math.degrees(FOLDED - 0.7)


def _folded_knee(truth):
    start = truth.clone()
    start[0, DOF_INDEX["r_knee_flex"]] = 2.6                           # at its limit, along the thigh
    return start


@pytest.mark.parametrize("dof", ["body", "gait"])
def test_a_folded_calf_is_found_where_the_fit_leaves_it(scene, dof):
    cams, truth, masks = scene
    tracker = Tracker(BodyModel(dtype=torch.float32), cams, TrackerConfig(dof=dof), truth[0, :3])
    fitted, _ = tracker.fit(_folded_knee(truth), masks)
    assert float(fitted[0, DOF_INDEX["r_knee_flex"]]) > FOLDED_KNEE     # the fit alone keeps it folded
    assert folded_candidate(tracker, fitted, masks) is None              # the arms' search leaves the legs
    candidate = folded_candidate(tracker, fitted, masks, ("arm", "leg"))
    assert candidate is not None
    refitted, _ = tracker.fit(candidate, masks)
    assert max(_degrees(refitted, truth, ("r_hip_flex", "r_knee_flex"))) < 3.0
    es = tracker.score(torch.cat([fitted, refitted]), masks)
    assert float(es[0] - es[1]) > 0.05                                  # (gait's E_S includes the arms it lacks)


def test_a_leg_that_is_not_folded_is_not_searched(cameras):
    """The truth's knee raised and bent 2.4 rad (past ``FOLDED_KNEE``, as a knee raise bends
    it): searched, but no grid pose explains more; a knee bent wrongly but not folded: not searched."""
    scene = _scene(cameras, r_hip_flex=1.6, r_knee_flex=2.4)
    _, truth, masks = scene
    tracker = _tracker(scene)
    assert folded_candidate(tracker, truth, masks, ("leg",)) is None
    _, truth, masks = _scene(cameras)
    start = truth.clone()
    start[0, DOF_INDEX["r_knee_flex"]] = FOLDED_KNEE - 0.05
    assert folded_candidate(tracker, start, masks, ("leg",)) is None


@pytest.mark.parametrize("search", [False, True])
def test_track_frame_runs_the_leg_search_as_configured(scene, search):
    cams, truth, masks = scene
    tracker = _tracker(scene)
    state = TrackState(torch.Generator().manual_seed(0))
    pose, *_ = track_frame(tracker, cams, _folded_knee(truth), masks, [state], PipelineConfig(leg_search=search))
    knee = _degrees(pose, truth, ("r_knee_flex",))[0]
    if search:
        assert knee < 3.0
    else:
        assert knee > math.degrees(FOLDED_KNEE - 0.6)


@pytest.mark.parametrize("dof, searched", [("body", True), ("full", True), ("gait", False), ("gait_feet", False),
                                           ("legs", False)])
def test_only_sets_that_track_every_searched_arm_dof_search(scene, dof, searched):
    cams, truth, _ = scene
    tracker = Tracker(BodyModel(dtype=torch.float32), cams, TrackerConfig(dof=dof), truth[0, :3])
    assert tracks(tracker, "arm") is searched and tracks(tracker, "leg")          # every set tracks the legs


def _arm_off(truth, by=0.3):
    """The truth with the right shoulder flexed ``by`` more and the left elbow ``by`` less."""
    start = truth.clone()
    start[0, DOF_INDEX["r_shoulder_flex"]] += by
    start[0, DOF_INDEX["l_elbow_flex"]] -= by
    return start


def test_refit_ends_moves_only_the_last_stage_and_never_raises_es(scene):
    cams, truth, masks = scene
    tracker = _tracker(scene)
    start = _arm_off(truth)
    start[0, DOF_INDEX["l_knee_flex"]] += 0.1                          # a leg off too: not the stage's to fix
    es = silhouette_error_at(tracker.model, start, tracker.cams, tracker.parts, masks)
    pose, new_es = refit_ends(tracker, start, es, masks[None], [torch.Generator().manual_seed(0)], 4)
    ends = set(tracker.dofs[tracker.stage_columns[-1]].tolist())
    others = [i for i in range(NUM_DOFS) if i not in ends]
    assert torch.equal(pose[0, others], start[0, others])
    assert max(_degrees(pose, truth, ("r_shoulder_flex", "l_elbow_flex"))) < 3.0
    assert float(new_es.mean()) < 0.8 * float(es.mean())
    assert torch.allclose(new_es, silhouette_error_at(tracker.model, pose, tracker.cams, tracker.parts, masks))
    # with the frame fit's crops handed on (what track_frame does): the same refit
    again, again_es = refit_ends(tracker, start, es, masks[None], [torch.Generator().manual_seed(0)], 4,
                                 tracker.crops(masks[None])[:1])
    assert torch.equal(again, pose) and torch.equal(again_es, new_es)
    # a pose the refit cannot better is kept as it is, with its E_S
    es_truth = silhouette_error_at(tracker.model, truth, tracker.cams, tracker.parts, masks)
    kept, kept_es = refit_ends(tracker, truth, es_truth, masks[None], [torch.Generator().manual_seed(0)], 4)
    assert float(kept_es.mean()) <= float(es_truth.mean())
    assert max(_degrees(kept, truth, ARM)) < 1.0


def test_refit_ends_of_sequences_in_lockstep_equals_each_alone(cameras, scene):
    """Two sequences batched (B = S x K, sequence-major) refit as each does alone, each with
    its own generator."""
    other = _scene(cameras, r_shoulder_flex=1.2, r_elbow_flex=0.3)
    tracker = _tracker(scene)
    starts = torch.cat([_arm_off(scene[1]), _arm_off(other[1], -0.25)])
    masks = torch.stack([scene[2], other[2]])
    es = silhouette_error_at(tracker.model, starts, tracker.cams, tracker.parts, masks)
    together, together_es = refit_ends(tracker, starts, es, masks, [torch.Generator().manual_seed(s) for s in (1, 2)],
                                       3)
    for s in range(2):
        alone, alone_es = refit_ends(tracker, starts[s:s + 1], es[s:s + 1], masks[s][None],
                                     [torch.Generator().manual_seed(s + 1)], 3)
        assert torch.allclose(together[s], alone[0], atol=1e-5)
        assert torch.allclose(together_es[s], alone_es[0])


def test_track_frame_refits_the_ends_only_when_configured(scene, monkeypatch):
    import torchtrack.pipeline as pipeline
    cams, truth, masks = scene
    calls = []
    monkeypatch.setattr(pipeline, "refit_ends", lambda *a: calls.append(a) or (a[1], a[2]))
    for dof, k, refits in (("body", 1, 0), ("body", 3, 1), ("gait", 3, 0)):
        tracker = Tracker(BodyModel(dtype=torch.float32), cams, TrackerConfig(dof=dof), truth[0, :3])
        track_frame(tracker, cams, truth, masks, [TrackState(torch.Generator().manual_seed(0))],
                    PipelineConfig(end_hypotheses=k))
        assert len(calls) == refits
        calls.clear()



def test_a_forearm_thrown_out_nearly_straight_is_found_by_a_long_forearm(cameras):
    """The arm raised out above the shoulder, the elbow bent 0.3 rad; the tracked body's
    forearm 30 % longer and its arm thicker than the subject's (a fitted body is not the
    subject's) and folded. From the grid's step at 0.6 rad the refit stops 0.2 rad short of
    straight; a step at 0.3 rad is where it unfolds to."""
    scene = _scene(cameras, r_shoulder_flex=0.2, r_shoulder_abd=2.0, r_shoulder_rot=0.9, r_elbow_flex=0.3)
    cams, truth, masks = scene
    shape = dict(BodyModel().shape)
    shape["lower_arm_length"] *= 1.3
    for key, factor in (("lower_arm_a", 1.3), ("lower_arm_b", 1.3), ("upper_arm_a", 1.2), ("upper_arm_b", 1.2)):
        shape[key] *= factor
    tracker = Tracker(BodyModel(shape, dtype=torch.float32), cams, TrackerConfig(dof="body"), truth[0, :3])
    fitted, _ = tracker.fit(_folded(truth), masks)
    assert float(fitted[0, DOF_INDEX["r_elbow_flex"]]) > FOLDED
    refitted, _ = tracker.fit(folded_candidate(tracker, fitted, masks, whole=False), masks)
    assert abs(float(refitted[0, DOF_INDEX["r_elbow_flex"]]) - 0.3) < 0.1
