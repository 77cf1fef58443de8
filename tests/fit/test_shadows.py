"""The feet's shadows (torchtrack.fit.shadows): which samples face the floor, and that a shadow
blob under the feet does not pull the legs down."""
import cv2
import numpy as np
import pytest
import torch

from torchtrack.body.kinematics import forward_kinematics
from torchtrack.body.model import DOF_INDEX, JOINT_INDEX, PART_INDEX, BodyModel
from torchtrack.fit.contour import occluding_contours
from torchtrack.fit.render import render_silhouettes
from torchtrack.fit.shadows import FLOOR_REACH, SHADOW_PARTS, floor_facing, shadowed
from torchtrack.fit.tracker import Tracker, TrackerConfig
from torchtrack.synth.synthesize import _floor_shadows


def _facing(c, parts, lift=0.0):
    """floor_facing of contours c (points raised by ``lift`` metres) -> (B, V, N)"""
    down = -(c.normals[..., None, :] @ c.jac)[..., 0, 2]
    return floor_facing(c.points[..., 2] + lift, down, shadowed(parts))


@pytest.fixture(scope="module")
def stride(make_cameras):
    """A default body mid-stride, feet on the floor, seen slightly from above by four cameras
    (side, front oblique, front, rear oblique) -- one of them rolled by 90 deg."""
    cams = make_cameras(azimuths_deg=(-90.0, -45.0, 0.0, -135.0), distance=5.0, focal=1000.0, size=(486, 640),
                        height=1.4, dtype=torch.float64)
    model = BodyModel(dtype=torch.float64)
    pose = model.rest_pose(1)
    for name, value in (("l_hip_flex", 0.3), ("r_hip_flex", -0.25), ("l_knee_flex", 0.1), ("r_knee_flex", 0.3)):
        pose[0, DOF_INDEX[name]] = value
    return cams, model, pose


def test_only_the_lower_legs_undersides_face_the_floor(stride):
    cams, model, pose = stride
    tracker = Tracker(model, cams, TrackerConfig(dof="legs"), pose[0, :3])
    level = tracker.levels[-1]
    kin = forward_kinematics(model, pose)
    c = occluding_contours(model, kin, level.cams, level.samples)
    parts = level.samples.part
    facing = _facing(c, parts)[0]                       # (V, N)
    z = c.points[0, ..., 2]
    lower = torch.isin(parts, torch.tensor([PART_INDEX[p] for p in SHADOW_PARTS]))
    for v in range(len(cams)):
        ok = c.valid[0, v]
        assert int((facing[v] & ok).sum()) >= 5, v
        assert bool(lower[facing[v]].all())                   # never the torso, head or thighs
        assert float(z[v][facing[v] & ok].max()) < FLOOR_REACH
        # every valid foot sample within 1 cm of the floor faces it
        assert bool(facing[v][ok & lower & (z[v] < 0.01)].all()), v
    # the right shank, tilted back, faces the floor in the side view well above it: kept
    # (the same samples lowered by a metre are dropped)
    tilted = _facing(c, parts, lift=-1.0)[0, 0] & ~facing[0] & c.valid[0, 0]
    assert int((tilted & (parts == PART_INDEX["r_calf"]) & (z[0] > FLOOR_REACH + 0.05)).sum()) >= 5
    # the torso's lower end faces the floor as well, but is kept
    torso = ((parts == PART_INDEX["pelvis"]) | (parts == PART_INDEX["chest"])) & c.valid[0, 0]
    assert bool((~facing[0][torso]).all())


def _ankles(model, pose) -> torch.Tensor:
    j = forward_kinematics(model, pose).joints[0]
    return j[[JOINT_INDEX["l_ankle"], JOINT_INDEX["r_ankle"]]]


def test_a_shadow_under_the_feet_does_not_pull_the_legs_down(stride):
    cams, model, pose = stride
    tracker = Tracker(model, cams, TrackerConfig(dof="legs"), pose[0, :3])
    masks = render_silhouettes(model, pose, cams, tracker.parts)[0].numpy().copy()
    joints = forward_kinematics(model, pose).joints
    outlines = _floor_shadows(model, pose, joints, cams, 1.0)[0]               # (V, 2, M, 2)
    for v in range(len(cams)):
        for poly in outlines[v]:
            if not np.isnan(poly).any():
                cv2.fillPoly(masks[v], [np.round(poly).astype(np.int32)], 1)
    masks = torch.from_numpy(masks).float()
    truth = _ankles(model, pose)
    drift = {}
    for shadows in (True, False):
        t = Tracker(model, cams, TrackerConfig(dof="legs", shadows=shadows), pose[0, :3])
        fitted, _ = t.fit(pose.clone(), masks)
        drift[shadows] = float((_ankles(model, fitted) - truth).norm(dim=-1).max())
    assert drift[True] < 0.01, drift
    assert drift[False] > 5 * drift[True] and drift[False] > 0.006, drift   # the blob did pull


def test_shadows_are_dropped_by_default_from_three_views_on_or_where_the_feet_are_fitted():
    cfg = TrackerConfig()
    assert cfg.resolved(2).dof == "gait_feet" and cfg.resolved(2).shadows is True
    assert cfg.resolved(3).shadows is True
    assert TrackerConfig(dof="gait").resolved(2).shadows is False      # no feet: the calves keep the legs apart
    assert TrackerConfig(dof="gait").resolved(3).shadows is True
    assert TrackerConfig(shadows=False).resolved(4).shadows is False
    assert TrackerConfig(dof="gait", shadows=True).resolved(2).shadows is True


def test_the_body_fit_drops_the_shadows_with_two_views_too(tmp_path, monkeypatch):
    """track_sequence resolves the config for tracking (two views, ``gait``: shadows kept) but
    hands the body fit the config as asked, so that it still drops them; --keep-soles reaches it."""
    from torchtrack import pipeline
    from torchtrack.io.sequence import Sequence
    from torchtrack.search.init import from_groundtruth
    from torchtrack.synth.synthesize import synthesize
    seq = Sequence.open(synthesize(tmp_path / "s", frames=2, views=["vr03", "vr13"], noise=0.0, seed=1))
    seen = []
    monkeypatch.setattr(pipeline, "automatic", lambda cams, first, config, dtype, device, **kw:
                        from_groundtruth(seq.groundtruth[0], dtype, device))

    def fit_bodies(start, cams, frame_masks, n, config, track=None):
        seen.append(config.shadows)
        return start
    monkeypatch.setattr(pipeline, "fit_bodies", fit_bodies)
    for asked in (None, False):
        track = pipeline.track_sequence(seq, ["vr03", "vr13"], TrackerConfig(dof="gait", shadows=asked), init="auto",
                                        frames=range(1))
        assert track.config["shadows"] is False                 # tracking with two views keeps them
    assert seen == [None, False]                                # fit_body: None -> dropped, False -> kept
