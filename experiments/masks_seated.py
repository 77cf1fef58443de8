"""The held-back recording's case, synthesized: a seated person, 4 cameras, empty-scene
background videos, one OpenCV XML per camera in millimetres with a z-down floor frame.

    .venv/bin/python experiments/masks_seated.py [--out /tmp/masks_seated]

The seated body (hips and knees at about 90 degrees, pelvis at chair height, one arm moving)
is rendered with all 14 parts into true masks, turned into a colour recording
(torchtrack.synth.recording), and run through `torchtrack masks` (the hull's selection, the
plates kept as they are, each view alone) and `torchtrack calib check`. Prints the masks' E_S
against the true masks per view.
"""
from __future__ import annotations

import argparse
import json
import shutil
import sys
from pathlib import Path

import cv2
import torch

from torchtrack.body.kinematics import forward_kinematics
from torchtrack.body.model import (
    DOF_INDEX,
    DOF_NAMES,
    JOINT_NAMES,
    BodyModel,
    default_shape,
)
from torchtrack.commands.cli import main
from torchtrack.fit.render import render_silhouettes
from torchtrack.geometry.camera import Cameras
from torchtrack.io.easymocap import write_easymocap
from torchtrack.io.opencv_xml import write_camera_files
from torchtrack.io.sequence import Sequence
from torchtrack.io.world import up_rotation
from torchtrack.metrics import mask_errors
from torchtrack.synth.recording import write_recording
from torchtrack.synth.synthesize import mobo_rig

VIEWS = ["vr03", "vr05", "vr07", "vr13"]


def seated_sequence(out: Path, frames: int = 6) -> Path:
    cams = mobo_rig(VIEWS)
    body = BodyModel(default_shape(1.75), dtype=torch.float64)
    pose = body.rest_pose(frames)
    pose[:, DOF_INDEX["tz"]] = 0.50
    for s in "lr":
        pose[:, DOF_INDEX[f"{s}_hip_flex"]] = 1.5
        pose[:, DOF_INDEX[f"{s}_knee_flex"]] = 1.5
        pose[:, DOF_INDEX[f"{s}_elbow_flex"]] = 1.0
    pose[:, DOF_INDEX["l_shoulder_flex"]] = torch.linspace(0.2, 0.8, frames, dtype=torch.float64)
    masks = render_silhouettes(body, pose, cams, list(range(14))).numpy()
    for v, name in enumerate(VIEWS):
        (out / "masks" / name).mkdir(parents=True)
        for f in range(frames):
            cv2.imwrite(str(out / "masks" / name / f"{f:06d}.png"), masks[f, v] * 255)
    write_easymocap(cams, out / "intri.yml", out / "extri.yml")
    gt = {"fps": 30, "joint_names": JOINT_NAMES, "joints3d": forward_kinematics(body, pose).joints.tolist(),
          "dof_names": DOF_NAMES, "poses": pose.tolist(), "body": body.shape}
    (out / "groundtruth.json").write_text(json.dumps(gt))
    return out


def run(argv):
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", default="/tmp/masks_seated")
    out = Path(ap.parse_args(argv).out)
    shutil.rmtree(out, ignore_errors=True)
    seq = seated_sequence(out / "true")
    rec = write_recording(seq, out / "rec", seed=1)
    (rec / "calib.toml").unlink()
    cams = Sequence.open(seq, dtype=torch.float64).cameras
    zdown = Cameras(cams.names, cams.K, cams.dist, cams.R @ torch.tensor(up_rotation("-z")), cams.T, cams.sizes)
    for f in write_camera_files(zdown, rec / "calib", scale=1000.0):      # as such files come: no image size
        f.write_text("\n".join(line for line in f.read_text().splitlines() if "image_" not in line))
    truth = Sequence.open(seq)
    for name, flags in (("subject", []), ("keep-plates", ["--keep-plates"]), ("largest", ["--keep", "largest"])):
        assert main(["masks", str(rec), "--out", str(out / name), "--quiet", *flags]) == 0
        es = 100 * mask_errors(truth, Sequence.open(out / name)).mean(0)
        print(f"{name}: E_S {float(es.mean()):.2f} % (" + ", ".join(f"{v} {float(e):.2f}" for v, e in
                                                                   zip(VIEWS, es)) + ")")
    print("calib check exit code", main(["calib", "check", str(out / "subject"), "--quiet"]))


if __name__ == "__main__":
    run(sys.argv[1:])
