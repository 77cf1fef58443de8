"""The measurements of ``bending_trunk.md`` that are not plain ``torchtrack`` commands.

    .venv/bin/python experiments/bending_trunk.py true-es [--models paper,bending] SEQ ...
    .venv/bin/python experiments/bending_trunk.py lean TRACK_DIR [--reference FILE.trc]
    .venv/bin/python experiments/bending_trunk.py frames SEQ [--frames 16] [--rounds 3]

true-es: E_S of the body at the ground-truth poses: sized from all frames' joints (``shape_from_joints``),
posed by ``pose_from_joints`` of each body model (the paper's keeps the lumbar angles at 0, the bending one fits
them too), every part drawn, views vr03, vr05, vr07, vr13; the mean over frames and views, and the median over
frames of the views' mean.
lean: the mid-hip -> neck axis of a track against the reference's (p2s_balance's Pose2Sim keypoints, TRC
X, Y, Z = world y, z, x): the median angle between them, both leans from the vertical, the median error of
knees, ankles, shoulders, elbows and wrists, mean E_S and the lumbar flexion.
frames: the bench's frame table (``commands.bench.frame_rows``: ``gait``, ``body`` of the paper's and of the
bending body, alternated rounds) on a sequence with ground truth, one thread.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch

from torchtrack.body.fit import pose_from_joints, shape_from_joints
from torchtrack.body.model import MODELS, PART_NAMES, BodyModel
from torchtrack.commands.bench import Bench, frame_rows
from torchtrack.fit.render import render_silhouettes, silhouette_error
from torchtrack.io.sequence import Sequence

VIEWS = ["vr03", "vr05", "vr07", "vr13"]
REFERENCE = Path(__file__).resolve().parents[1] / ".." / "shared" / "recordings" / "p2s_balance" / "reference"


def true_es(seq_dir: str, models: list[str]) -> None:
    seq = Sequence.open(seq_dir, dtype=torch.float64)
    joints = seq.groundtruth.double()
    model = BodyModel(shape_from_joints(joints), dtype=torch.float64)
    cams = seq.cameras.select(VIEWS).to(dtype=torch.float64)
    parts = list(range(len(PART_NAMES)))
    for name in models:
        poses = pose_from_joints(model, joints, body_model=name)
        es = []
        for f, masks in enumerate(seq.stream(range(len(joints)), VIEWS)):
            drawn = render_silhouettes(model, poses[f:f + 1], cams, parts, masks.shape[-2:])
            es.append(silhouette_error(drawn, (masks > 0).to(torch.uint8))[0])
        es = torch.stack(es)
        print(f"{seq_dir} {name}: E_S at the true poses {100 * float(es.mean()):.3f} % (median over frames "
              f"{100 * float(es.mean(1).median()):.3f} %), {len(joints)} frames")


def _angle(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    cos = (a * b).sum(-1) / np.linalg.norm(a, axis=-1) / np.linalg.norm(b, axis=-1)
    return np.degrees(np.arccos(np.clip(cos, -1, 1)))


def lean(track_dir: str, reference: Path) -> None:
    t = json.loads((Path(track_dir) / "track.json").read_text())
    lines = reference.read_text().splitlines()
    names = [n for n in lines[3].split("\t")[2:] if n.strip()]
    ref = np.array([[float(x) if x.strip() else np.nan for x in row.split("\t")[2:2 + 3 * len(names)]]
                    for row in lines[5:] if row.strip()]).reshape(-1, len(names), 3)[..., [2, 0, 1]]
    J = np.array([[[np.nan] * 3 if q is None else q for q in f] for f in t["joints3d"]], float)
    ref = ref[t.get("first_frame", 0):][:len(J)]
    J, jn = J[:len(ref)], t["joint_names"]
    ours = J[:, jn.index("neck")] - 0.5 * (J[:, jn.index("l_hip")] + J[:, jn.index("r_hip")])
    theirs = ref[:, names.index("Neck")] - 0.5 * (ref[:, names.index("LHip")] + ref[:, names.index("RHip")])
    up = np.array([0.0, 0.0, 1.0])
    errors = [np.linalg.norm(J[:, jn.index(f"{s}_{j}")] - ref[:, names.index(S + k)], axis=1) * 1000
              for s, S in (("l", "L"), ("r", "R"))
              for j, k in (("knee", "Knee"), ("ankle", "Ankle"), ("shoulder", "Shoulder"), ("elbow", "Elbow"),
                           ("wrist", "Wrist"))]
    poses, dofs = np.array(t["poses"]), t["dof_names"]
    flex = np.degrees(poses[:, dofs.index("lumbar_flex")]) if "lumbar_flex" in dofs else np.zeros(len(poses))
    d = _angle(ours, theirs)
    print(f"{track_dir}: axis vs reference median {np.nanmedian(d):.1f} deg (max {np.nanmax(d):.1f}); lean "
          f"{np.nanmedian(_angle(ours, up)):.1f} vs {np.nanmedian(_angle(theirs, up)):.1f} deg; joints "
          f"{np.nanmedian(np.concatenate(errors)):.0f} mm median; E_S {np.nanmean(np.array(t['es'], float)):.1f} %; "
          f"lumbar flexion median {np.median(flex):.1f}, max {flex.max():.1f} deg")


def frames(seq_dir: str, count: int, rounds: int) -> None:
    torch.set_num_threads(1)
    for row in frame_rows(Bench(Sequence.open(seq_dir), count), rounds):
        print(f"{row['dof']} ({row['model']} body): {row['ms_per_frame']:.2f} ms/frame, x{row['x_gait']:.2f} gait's "
              f"(rounds {row['x_gait_range'][0]:.2f}-{row['x_gait_range'][1]:.2f})")


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    sub = parser.add_subparsers(dest="what", required=True)
    p = sub.add_parser("true-es")
    p.add_argument("seqs", nargs="+")
    p.add_argument("--models", default=",".join(MODELS))
    p = sub.add_parser("lean")
    p.add_argument("track_dir")
    p.add_argument("--reference", type=Path, default=REFERENCE / "balancing.trc")
    p = sub.add_parser("frames")
    p.add_argument("seq")
    p.add_argument("--frames", type=int, default=16)
    p.add_argument("--rounds", type=int, default=3)
    args = parser.parse_args()
    if args.what == "true-es":
        for s in args.seqs:
            true_es(s, args.models.split(","))
    elif args.what == "lean":
        lean(args.track_dir, args.reference)
    else:
        frames(args.seq, args.frames, args.rounds)
