"""Automatic initialization on one frame of postures other than standing or walking.

    .venv/bin/python experiments/init_any_pose.py [--views vr03,vr05,vr07,vr13] [--only NAME,...]

Each posture (seated, one-leg stance, trunk leaning far forward, arms raised, crouching, a
lunge, reaching sideways, and standing / mid-stride controls) is posed on a body unlike the
default one (1.68 m, segment lengths and girths perturbed), facing a different way each, feet
on the floor, rendered with all 14 parts into the synthetic rig's views with background-
subtraction noise (``synth.synthesize.add_noise``, level 1), and initialized from that one
frame by ``search.init.automatic`` with the default tracking settings. Prints, per posture, the
mean 3D error of the 12 limb joints (hips, knees, ankles, shoulders, elbows, wrists; mm), the
worst of them and the E_S reached, and the time taken.
"""
from __future__ import annotations

import argparse
import math
import sys
import time

import numpy as np
import torch

from torchtrack.body.kinematics import forward_kinematics
from torchtrack.body.model import DOF_INDEX, JOINT_INDEX, LIMB_JOINTS, BodyModel
from torchtrack.fit.render import render_silhouettes
from torchtrack.fit.tracker import TrackerConfig
from torchtrack.search.init import automatic
from torchtrack.synth.gait import foot_heights
from torchtrack.synth.synthesize import add_noise, mobo_rig, perturbed_shape

#: posture -> (heading in degrees, {DOF: value}); the pelvis height is set so that the feet touch the floor.
POSTURES = {
    "standing": (30, {}),
    "mid-stride": (-60, {"l_hip_flex": 0.45, "r_hip_flex": -0.3, "l_knee_flex": 0.2, "r_knee_flex": 0.5,
                         "l_shoulder_flex": -0.3, "r_shoulder_flex": 0.3}),
    "seated": (100, {"l_hip_flex": 1.5, "r_hip_flex": 1.5, "l_knee_flex": 1.5, "r_knee_flex": 1.5,
                     "l_elbow_flex": 1.0, "r_elbow_flex": 1.0, "tz_above_floor": 0.50}),
    "one-leg": (-140, {"l_hip_flex": 0.5, "l_hip_abd": 0.6, "l_knee_flex": 0.9, "l_shoulder_abd": 1.3,
                       "r_shoulder_abd": 1.3, "ry": 0.15, "rx": -0.1}),
    "leaning": (170, {"ry": 0.9, "l_hip_flex": 0.8, "r_hip_flex": 0.8, "l_shoulder_flex": 0.9,
                      "r_shoulder_flex": 0.9, "neck_flex": -0.4}),
    "arms-raised": (-20, {"l_shoulder_flex": 2.7, "r_shoulder_flex": 2.7, "l_elbow_flex": 0.3,
                          "r_elbow_flex": 0.3}),
    "crouching": (60, {"ry": 0.5, "l_hip_flex": 1.9, "r_hip_flex": 1.9, "l_knee_flex": 2.1, "r_knee_flex": 2.1,
                       "l_ankle_flex": 0.5, "r_ankle_flex": 0.5, "l_shoulder_flex": 0.8, "r_shoulder_flex": 0.8}),
    "lunge": (-100, {"r_hip_flex": 1.2, "r_knee_flex": 1.2, "l_hip_flex": -0.4, "l_knee_flex": 0.4,
                     "ry": 0.2, "r_ankle_flex": 0.3}),
    "reaching": (135, {"rx": -0.35, "r_shoulder_abd": 2.0, "r_elbow_flex": 0.2, "l_hip_abd": 0.35,
                       "l_shoulder_flex": 0.6, "l_elbow_flex": 1.4}),
}


def posed(body: BodyModel, heading: float, values: dict) -> torch.Tensor:
    """The posture on ``body`` facing ``heading`` (rad), at (0.1, -0.1), feet on the floor (or the
    pelvis at ``tz_above_floor`` when seated): (1, 29)."""
    pose = body.rest_pose(1)
    pose[0, 0], pose[0, 1], pose[0, DOF_INDEX["rz"]] = 0.1, -0.1, heading
    for k, v in values.items():
        if k != "tz_above_floor":
            pose[0, DOF_INDEX[k]] = v
    pose[0, 2] = 1.0
    if "tz_above_floor" in values:
        pose[0, 2] = values["tz_above_floor"]
    else:
        pose[0, 2] -= float(foot_heights(body, pose).min())
    return pose


def run(argv) -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--views", default="vr03,vr05,vr07,vr13")
    ap.add_argument("--only", default="")
    ap.add_argument("--seed", type=int, default=3)
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    cams = mobo_rig(args.views)
    rng = np.random.default_rng(args.seed)
    shape = perturbed_shape(rng, lengths=0.04, girths=0.08)
    body = BodyModel(shape, dtype=torch.float64)
    limbs = [JOINT_INDEX[j] for j in LIMB_JOINTS]
    names = [n for n in POSTURES if not args.only or n in args.only.split(",")]
    print("| posture | limb joints mean mm | worst mm | E_S % | s |\n|---|---|---|---|---|")
    errors = []
    for name in names:
        heading, values = POSTURES[name]
        pose = posed(body, math.radians(heading), values)
        true = render_silhouettes(body, pose, cams, list(range(14)))[0].numpy()
        masks = torch.from_numpy(np.stack([add_noise(m, 1.0, rng) for m in true])).float()
        t0 = time.perf_counter()
        init = automatic(cams, masks, TrackerConfig())
        seconds = time.perf_counter() - t0
        got = forward_kinematics(init.model, init.pose.to(init.model.dtype)).joints[0, limbs].double()
        want = forward_kinematics(body, pose).joints[0, limbs]
        e = (got - want).norm(dim=-1) * 1000
        errors.append(float(e.mean()))
        print(f"| {name} | {float(e.mean()):.0f} | {float(e.max()):.0f} | {100 * init.es:.1f} | {seconds:.1f} |",
              flush=True)
    print(f"mean over postures: {np.mean(errors):.0f} mm")
    return 0


if __name__ == "__main__":
    sys.exit(run(sys.argv[1:]))
