"""Tracking through postures other than walking: a synthetic sequence that goes from standing to
each posture of ``init_any_pose.POSTURES`` and back, and starts in one of them.

    .venv/bin/python experiments/track_postures.py [--out /tmp/track_postures] [--start seated]

The body (1.68 m, perturbed as in ``init_any_pose``) moves between keyframes in 20 frames
(smooth steps of every DOF, feet on the floor), holds each for 5, at 30 fps: the start posture,
standing, then each posture in turn and back to standing. Rendered with all 14 parts into
four synthetic views with noise level 1, tracked by ``torchtrack track`` with the default
settings (automatic initialization) and scored by ``torchtrack evaluate``; prints its metrics
and the frames judged lost.
"""
from __future__ import annotations

import argparse
import json
import math
import shutil
import sys
from pathlib import Path

import cv2
import numpy as np
import torch

from init_any_pose import POSTURES, posed
from torchtrack.body.kinematics import forward_kinematics
from torchtrack.body.model import DOF_NAMES, JOINT_NAMES, BodyModel
from torchtrack.commands.cli import main
from torchtrack.fit.render import render_silhouettes
from torchtrack.io.easymocap import write_easymocap
from torchtrack.synth.gait import foot_heights
from torchtrack.synth.synthesize import add_noise, mobo_rig, perturbed_shape

VIEWS = ["vr03", "vr05", "vr07", "vr13"]
MOVE, HOLD = 20, 5


def keyframes(body: BodyModel, start: str) -> list[torch.Tensor]:
    """The sequence's keyframe poses (1, 29) each, all facing the start posture's way."""
    heading = math.radians(POSTURES[start][0])
    names = [start, "standing"]
    for name in POSTURES:
        if name not in ("standing", start):
            names += [name, "standing"]
    return [posed(body, heading, POSTURES[n][1]) for n in names]


def sequence(keys: list[torch.Tensor], body: BodyModel) -> torch.Tensor:
    """Poses (F, 29): each keyframe held ``HOLD`` frames, smooth steps of ``MOVE`` frames between
    them, the pelvis height of standing keyframes set so that the lowest foot touches the floor."""
    out = []
    for a, b in zip(keys, keys[1:]):
        out += [a] * HOLD
        for i in range(1, MOVE + 1):
            s = 0.5 - 0.5 * math.cos(math.pi * i / MOVE)
            out.append(a + s * (b - a))
    out += [keys[-1]] * HOLD
    poses = torch.cat(out)
    lift = foot_heights(body, poses).min(-1).values
    seated = poses[:, 2] < 0.7                       # a seated keyframe's pelvis rests on its seat
    poses[~seated, 2] -= lift[~seated]
    return poses


def run(argv) -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", default="/tmp/track_postures")
    ap.add_argument("--start", default="seated", choices=list(POSTURES))
    ap.add_argument("--seed", type=int, default=3)
    args = ap.parse_args(argv)
    out = Path(args.out)
    shutil.rmtree(out, ignore_errors=True)
    rng = np.random.default_rng(args.seed)
    body = BodyModel(perturbed_shape(rng, lengths=0.04, girths=0.08), dtype=torch.float64)
    poses = sequence(keyframes(body, args.start), body)
    cams = mobo_rig(VIEWS)
    seq = out / "seq"
    for v in VIEWS:
        (seq / "masks" / v).mkdir(parents=True)
    for f in range(len(poses)):
        masks = render_silhouettes(body, poses[f:f + 1], cams, list(range(14)))[0].numpy()
        for v, m in zip(VIEWS, masks):
            cv2.imwrite(str(seq / "masks" / v / f"{f:06d}.png"), add_noise(m, 1.0, rng) * 255)
    write_easymocap(cams, seq / "intri.yml", seq / "extri.yml")
    gt = {"fps": 30, "joint_names": JOINT_NAMES, "joints3d": forward_kinematics(body, poses).joints.tolist(),
          "dof_names": DOF_NAMES, "poses": poses.tolist(), "body": body.shape}
    (seq / "groundtruth.json").write_text(json.dumps(gt))
    print(f"{len(poses)} frames, starting {args.start}")
    if main(["track", str(seq), "--out", str(out / "track"), "--quiet"]) != 0:
        return 1
    main(["evaluate", str(seq), str(out / "track"), "--quiet"])
    metrics = json.loads((out / "track" / "metrics.json").read_text())
    print({k: v for k, v in metrics.items() if not isinstance(v, (dict, list))})
    print("lost:", json.loads((out / "track" / "track.json").read_text())["lost"])
    return 0


if __name__ == "__main__":
    sys.exit(run(sys.argv[1:]))
