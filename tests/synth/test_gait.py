"""The built-in normal gait: published curve shapes, bilateral timing, treadmill poses."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from torchtrack.body.model import DOF_INDEX, BodyModel, NUM_DOFS
from torchtrack.synth.gait import PRESETS, foot_heights, gait_angles, gait_poses

PHASE = np.linspace(0, 1, 401)[:-1]


def test_knee_peaks_near_60_degrees_in_swing():
    knee = gait_angles(PHASE)["knee_flex"]
    peak = int(np.argmax(knee))
    assert 55 <= knee[peak] <= 68
    assert 0.65 <= PHASE[peak] <= 0.80             # swing (toe-off at ~60 %)
    stance = knee[(PHASE > 0.05) & (PHASE < 0.25)]
    assert 12 <= stance.max() <= 25                # loading-response flexion
    assert knee.min() >= 0


def test_hip_range_about_40_degrees_and_grows_with_speed():
    hip = gait_angles(PHASE)["hip_flex"]
    assert 36 <= hip.max() - hip.min() <= 46
    assert 0.8 <= PHASE[np.argmax(hip)] <= 0.95    # max flexion late in swing
    assert 0.4 <= PHASE[np.argmin(hip)] <= 0.6     # max extension at the end of stance
    slow = gait_angles(PHASE, PRESETS["slow"].speed)["hip_flex"]
    fast = gait_angles(PHASE, PRESETS["fast"].speed)["hip_flex"]
    assert np.ptp(slow) < np.ptp(hip) < np.ptp(fast)
    ankle = gait_angles(PHASE)["ankle_flex"]
    assert ankle.min() < -12 and 0.55 <= PHASE[np.argmin(ankle)] <= 0.7   # push-off plantarflexion


def test_legs_and_arms_half_a_cycle_apart():
    # slow: 96 steps/min -> 1.25 s per stride -> 50 frames at 40 fps, half a cycle = 25 frames
    p = gait_poses(100, fps=40, preset="slow", dtype=torch.float64).numpy()
    for dof in ("hip_flex", "knee_flex", "ankle_flex"):
        left, right = p[:, DOF_INDEX[f"l_{dof}"]], p[:, DOF_INDEX[f"r_{dof}"]]
        np.testing.assert_allclose(right[:-25], left[25:], atol=1e-9)
        np.testing.assert_allclose(left[:-50], left[50:], atol=1e-9)        # periodic
    # each arm swings forward with the opposite leg
    corr = np.corrcoef(p[:, DOF_INDEX["l_shoulder_flex"]], p[:, DOF_INDEX["r_hip_flex"]])[0, 1]
    assert corr > 0.8


@pytest.mark.parametrize("preset", ["slow", "fast"])
def test_treadmill_poses(preset):
    model = BodyModel(dtype=torch.float64)
    p = gait_poses(90, fps=30, preset=preset, model=model, dtype=torch.float64)
    assert p.shape == (90, NUM_DOFS)
    assert torch.equal(model.clamp_to_limits(p)[:, 6:], p[:, 6:])          # inside the joint limits
    assert p[:, DOF_INDEX["tx"]].abs().max() < 1e-9                          # treadmill: no progression
    assert p[:, DOF_INDEX["ty"]].abs().max() < 0.05
    assert p[:, DOF_INDEX["rz"]].abs().max() < math.radians(5)               # facing +x
    bob = p[:, DOF_INDEX["tz"]]
    assert 0.01 < float(bob.max() - bob.min()) < 0.07
    low = foot_heights(model, p).min(-1).values
    assert low.abs().max() < 1e-9                                            # a foot on the floor
    assert PRESETS["fast"].steps_per_minute > PRESETS["slow"].steps_per_minute


def test_speed_and_cadence_override_and_errors():
    a = gait_poses(40, preset=None, speed=1.2)
    b = gait_poses(40, preset="slow", cadence=120.0)
    assert a.dtype == torch.float32 and torch.isfinite(a).all() and torch.isfinite(b).all()
    with pytest.raises(ValueError, match="preset"):
        gait_poses(10, preset="jog")


def test_crouch_gait_keeps_the_knees_bent_the_feet_on_the_floor_and_leans():
    """The crouch preset: knees never straighter than ~30 deg, the pelvis lower than a normal
    walk's (the feet still touch the floor), the trunk leaning forwards, thighs' swing kept."""
    model = BodyModel(dtype=torch.float64)
    crouch = gait_poses(90, preset="crouch", model=model, dtype=torch.float64)
    normal = gait_poses(90, preset="slow", model=model, dtype=torch.float64)
    assert torch.equal(model.clamp_to_limits(crouch)[:, 6:], crouch[:, 6:])   # inside the joint limits
    knee = crouch[:, DOF_INDEX["l_knee_flex"]]
    assert float(knee.min()) > math.radians(28) > float(normal[:, DOF_INDEX["l_knee_flex"]].min())
    tz = lambda p: p[:, DOF_INDEX["tz"]]
    assert float(tz(crouch).max()) < float(tz(normal).min()) and float(tz(normal).mean() - tz(crouch).mean()) > 0.03
    assert foot_heights(model, crouch).min(-1).values.abs().max() < 1e-9
    assert float(crouch[0, DOF_INDEX["ry"]]) > math.radians(10)
    swing = lambda p: float(np.ptp(p[:, DOF_INDEX["l_hip_flex"]].numpy()))
    assert abs(swing(crouch) - swing(gait_poses(90, preset=None, speed=0.9, cadence=100.0, model=model,
                                                 dtype=torch.float64))) < 1e-9
