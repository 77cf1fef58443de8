"""The measurements of ``body_proportions.md`` that are not plain ``torchtrack`` commands.

    .venv/bin/python experiments/body_proportions.py reference TRACK_DIR ... [--reference FILE.trc]
    .venv/bin/python experiments/body_proportions.py synthetic SEQ TRACK_DIR

reference: a track of p2s_balance against its keypoints (``torchtrack.io.trc.read_reference``: row k is
sequence frame k): the hook's metric (the median 3D distance of knees, ankles, shoulders, elbows, wrists), per
joint the median and 90th percentile (mm), the median offset model - reference in the tracked chest's frame
(along the mid-hip -> neck axis, to the left, forwards), and the segment lengths of the fitted body against the
reference's (medians over frames).
synthetic: the fitted body of a track of a synthetic sequence against its ground truth (``shape_from_joints``):
the shoulders' drop below the neck, upper arm, forearm, torso, height, and the shoulders' median error and
offset along the true trunk (mm).
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch

from torchtrack.body.fit import shape_from_joints
from torchtrack.body.model import JOINT_INDEX
from torchtrack.io.sequence import Sequence
from torchtrack.io.trc import read_reference

REFERENCE = Path(__file__).resolve().parents[1] / ".." / "shared" / "recordings" / "p2s_balance" / "reference"
HOOK_JOINTS = ("knee", "ankle", "shoulder", "elbow", "wrist")
OFFSET_JOINTS = ("l_shoulder", "r_shoulder", "neck", "l_elbow", "r_elbow", "l_wrist", "r_wrist", "l_hip", "r_hip")


def _track_joints(track_dir: str) -> tuple[dict, np.ndarray]:
    t = json.loads((Path(track_dir) / "track.json").read_text())
    return t, np.array([[[np.nan] * 3 if q is None else q for q in f] for f in t["joints3d"]], float)


def _at(joints: np.ndarray, name: str) -> np.ndarray:
    return joints[:, JOINT_INDEX[name]]


def _length(joints: np.ndarray, a: str, b: str) -> float:
    return float(np.nanmedian(np.linalg.norm(_at(joints, a) - _at(joints, b), axis=1)))


def _chest_frame(joints: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Unit axes (F, 3) of a body's chest: up along mid-hip -> neck, left towards the left shoulder, forwards."""
    up = _at(joints, "neck") - 0.5 * (_at(joints, "l_hip") + _at(joints, "r_hip"))
    up /= np.linalg.norm(up, axis=1, keepdims=True)
    left = _at(joints, "l_shoulder") - _at(joints, "r_shoulder")
    left -= (left * up).sum(1, keepdims=True) * up
    left /= np.linalg.norm(left, axis=1, keepdims=True)
    return up, left, np.cross(left, up)


def reference(track_dirs: list[str], path: Path) -> None:
    ref_all = read_reference(path).joints.numpy()
    for track_dir in track_dirs:
        t, J = _track_joints(track_dir)
        ref = ref_all[t.get("first_frame", 0):][:len(J)]
        J = J[:len(ref)]
        err = {n: np.linalg.norm(_at(J, n) - _at(ref, n), axis=1) * 1000 for n in JOINT_INDEX}
        hook = np.concatenate([err[f"{s}_{j}"] for s in "lr" for j in HOOK_JOINTS])
        es = np.nanmean(np.array(t["es"], float))
        print(f"{track_dir}: joints {np.nanmedian(hook):.1f} mm (median), E_S {es:.2f} %")
        print("  per joint median/p90 mm: " + "  ".join(
            f"{s}_{j} {np.nanmedian(err[f'{s}_{j}']):.0f}/{np.nanpercentile(err[f'{s}_{j}'], 90):.0f}"
            for j in ("hip",) + HOOK_JOINTS for s in "lr"))
        axes = _chest_frame(J)
        print("  offset model - reference in the tracked chest's frame (up, left, forwards; mm, medians):")
        for n in OFFSET_JOINTS:
            o = _at(J, n) - _at(ref, n)
            print(f"    {n:11s} " + " ".join(f"{np.nanmedian((o * a).sum(1)) * 1000:+5.0f}" for a in axes))
        mid = lambda x, j: 0.5 * (_at(x, f"l_{j}") + _at(x, f"r_{j}"))
        neck = _at(ref, "neck") - mid(ref, "shoulder")
        along, forwards = (np.nanmedian((neck * a).sum(1)) * 100 for a in (axes[0], axes[2]))
        print(f"  reference neck above its mid-shoulder: {along:.1f} cm along the trunk, {forwards:.1f} cm forwards")
        pairs = (("l_shoulder", "l_elbow"), ("r_shoulder", "r_elbow"), ("l_elbow", "l_wrist"), ("r_elbow", "r_wrist"),
                 ("l_hip", "l_knee"), ("l_knee", "l_ankle"))
        print("  lengths track / reference (m): " + "  ".join(
            f"{a}-{b.split('_')[1]} {_length(J, a, b):.3f}/{_length(ref, a, b):.3f}" for a, b in pairs)
              + f"  mid-hip-neck {np.nanmedian(np.linalg.norm(_at(J, 'neck') - mid(J, 'hip'), axis=1)):.3f}"
              f"/{np.nanmedian(np.linalg.norm(_at(ref, 'neck') - mid(ref, 'hip'), axis=1)):.3f}"
              f"  mid-hip-mid-shoulder {np.nanmedian(np.linalg.norm(mid(J, 'shoulder') - mid(J, 'hip'), axis=1)):.3f}"
              f"/{np.nanmedian(np.linalg.norm(mid(ref, 'shoulder') - mid(ref, 'hip'), axis=1)):.3f}")
        b = t["body"]
        print(f"  fitted body: height {b['height']:.3f} m, torso {b['torso_length']:.3f}, shoulder drop "
              f"{b['shoulder_drop']:.3f}, upper arm {b['upper_arm_length']:.3f}, "
              f"forearm {b['lower_arm_length']:.3f}, "
              f"thigh {b['thigh_length']:.3f}, calf {b['calf_length']:.3f}; factors {t['config'].get('body_factors')}")


def synthetic(seq_dir: str, track_dir: str) -> None:
    t, J = _track_joints(track_dir)
    G = Sequence.open(seq_dir).groundtruth.numpy()[t.get("first_frame", 0):][:len(J)]
    truth, b = shape_from_joints(torch.tensor(G)), t["body"]
    up = _chest_frame(G)[0]
    along = [np.nanmedian(((_at(J, n) - _at(G, n)) * up).sum(1)) * 1000 for n in ("l_shoulder", "r_shoulder")]
    error = [np.nanmedian(np.linalg.norm(_at(J, n) - _at(G, n), axis=1)) * 1000 for n in ("l_shoulder", "r_shoulder")]
    cm = lambda k: f"{b[k] * 100:.1f} ({truth[k] * 100:.1f})"
    print(f"{Path(seq_dir).name}: shoulders {np.mean(error):.0f} mm off, "
          f"along the trunk {along[0]:+.0f}/{along[1]:+.0f} mm; "
          f"fitted (true) cm: drop {cm('shoulder_drop')}, upper arm {cm('upper_arm_length')}, forearm "
          f"{cm('lower_arm_length')}, torso {cm('torso_length')}, height {cm('height')}")


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    sub = parser.add_subparsers(dest="what", required=True)
    p = sub.add_parser("reference")
    p.add_argument("track_dirs", nargs="+")
    p.add_argument("--reference", type=Path, default=REFERENCE / "balancing.trc")
    p = sub.add_parser("synthetic")
    p.add_argument("seq")
    p.add_argument("track_dir")
    args = parser.parse_args()
    if args.what == "reference":
        reference(args.track_dirs, args.reference)
    else:
        synthetic(args.seq, args.track_dir)
