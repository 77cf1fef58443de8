"""Silhouettes of synthetic colour recordings of other kinds of scene than the real one's, at
full size and at half size refined at full size (issue 24's check that nothing is tuned to it).

    .venv/bin/python experiments/masks_synthetic_scenes.py [--frames 24] [--out /tmp/masks_synthetic]

Scenes (`torchtrack.synth.recording.write_recording` from a `torchtrack synth` walk): clean
plates, 4 views; plates with another person in them and a bystander in one view's recording,
3 views; no plates at all, 2 views (the held-back 2-camera walk, synthesized: the treadmill walk
as `synth` makes it, and moved across the scene); clean plates, 4 views, with the white balance
drifting (red and blue 15 % apart by the last frame, as auto white balance). `torchtrack masks`
runs with the default settings (`coarse` automatic: full size for these 640x486 images) and with
`coarse=2`. Scored against the true masks: E_S; *inside*, the share of the true silhouette within
5 px of the mask; *stray*, the share of the mask farther than 10 px from the true silhouette.
Writes experiments/masks_synthetic_scenes.md.
"""
from __future__ import annotations

import argparse
import json
import shutil
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import torch

from torchtrack.body.kinematics import forward_kinematics
from torchtrack.body.model import PART_NAMES, BodyModel
from torchtrack.fit.render import render_silhouettes
from torchtrack.io.sequence import Sequence
from torchtrack.metrics import mask_errors
from torchtrack.silhouettes.extract import MaskOptions, write_sequence
from torchtrack.synth.recording import write_recording
from torchtrack.synth.synthesize import synthesize

SCENES = {
    "clean plates, 4 views": dict(views=["vr03", "vr05", "vr07", "vr13"], kw={}),
    "plate with a person, bystander in vr05, 3 views": dict(views=["vr03", "vr05", "vr13"],
                                                           kw=dict(plate_person=(1.5, -1.0), bystander="vr05")),
    "no plates, 2 views (treadmill: the person never leaves)": dict(views=["vr03", "vr13"], kw=dict(plates=False)),
    "no plates, 2 views, walking 1.6 m across": dict(views=["vr03", "vr13"], kw=dict(plates=False), across=1.6),
    "clean plates, 4 views, white balance drifting 15 %": dict(views=["vr03", "vr05", "vr07", "vr13"],
                                                              kw=dict(white_balance=0.15)),
}


def walk_across(seq_dir: Path, metres: float) -> None:
    """The synthesized treadmill walk moved along x by ``metres`` over its frames (the masks
    rendered again), so that the person leaves every part of the scene at some time."""
    gt = json.loads((seq_dir / "groundtruth.json").read_text())
    seq = Sequence.open(seq_dir)
    poses = torch.tensor(gt["poses"], dtype=torch.float32)
    poses[:, 0] += torch.linspace(-metres / 2, metres / 2, len(poses))
    body = BodyModel(gt["body"])
    masks = render_silhouettes(body, poses, seq.cameras, list(range(len(PART_NAMES)))).numpy()
    for v, view in enumerate(seq.views):
        for f in range(len(poses)):
            cv2.imwrite(str(seq_dir / "masks" / view / f"{f:06d}.png"), masks[f, v] * np.uint8(255))
    gt["poses"] = poses.tolist()
    gt["joints3d"] = forward_kinematics(body, poses).joints.tolist()
    (seq_dir / "groundtruth.json").write_text(json.dumps(gt))


def score(truth: Sequence, found: Sequence) -> tuple[float, float, float]:
    inside = stray = total = area = 0
    for view in truth.views:
        for f in range(truth.num_frames):
            t, m = truth.mask(f, view) > 0, found.mask(f, view) > 0
            near_m = cv2.dilate(m.astype(np.uint8), np.ones((11, 11), np.uint8)) > 0
            far_t = cv2.dilate(t.astype(np.uint8), np.ones((21, 21), np.uint8)) == 0
            inside, total = inside + int((t & near_m).sum()), total + int(t.sum())
            stray, area = stray + int((m & far_t).sum()), area + int(m.sum())
    es = float(mask_errors(truth, found).mean())
    return 100 * es, 100 * inside / max(total, 1), 100 * stray / max(area, 1)


def run(argv):
    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", type=int, default=24)
    ap.add_argument("--out", default="/tmp/masks_synthetic")
    args = ap.parse_args(argv)
    out = Path(args.out)
    shutil.rmtree(out, ignore_errors=True)
    rows = []
    for i, (name, scene) in enumerate(SCENES.items()):
        true_dir = synthesize(out / f"true{i}", frames=args.frames, views=scene["views"], noise=0, seed=20 + i)
        if "across" in scene:
            walk_across(true_dir, scene["across"])
        rec = write_recording(true_dir, out / f"rec{i}", seed=20 + i, **scene["kw"])
        truth = Sequence.open(true_dir)
        for coarse in (0, 2):
            t0 = time.perf_counter()
            seq = write_sequence(rec, out / f"masks{i}_{coarse}", MaskOptions(coarse=coarse))
            seconds = time.perf_counter() - t0
            es, inside, stray = score(truth, Sequence.open(seq))
            rows.append((name, "automatic (1)" if coarse == 0 else str(coarse), es, inside, stray, seconds))
    lines = [f"# Masks of synthetic scenes ({args.frames} frames each)", "",
             f"`.venv/bin/python experiments/masks_synthetic_scenes.py --frames {args.frames}`", "",
             "| scene | coarse | E_S % | inside (5 px) % | stray (> 10 px) % | seconds |", "|---|---|---|---|---|---|"]
    lines += [f"| {r[0]} | {r[1]} | {r[2]:.2f} | {r[3]:.1f} | {r[4]:.1f} | {r[5]:.1f} |" for r in rows]
    text = "\n".join(lines) + "\n"
    (Path(__file__).parent / "masks_synthetic_scenes.md").write_text(text)
    print(text)


if __name__ == "__main__":
    run(sys.argv[1:])
