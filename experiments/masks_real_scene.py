"""Silhouettes of a real recording scored against its keypoint reference, and their speed.

    .venv/bin/python experiments/masks_real_scene.py [--rec ../shared/recordings/p2s_balance] [--out /tmp/masks_real]

Runs `torchtrack masks` with the default settings on the recording folder and scores each view's
masks against the reference keypoints (a Pose2Sim TRC, Y up: TRC (X, Y, Z) = world (y, z, x)),
projected with the sequence's calibration: *inside*, the share of the limb keypoints (hips, knees,
ankles, shoulders, elbows, wrists, neck) within 5 px of the silhouette; *stray*, the share of the
silhouette farther than 25 cm, at the subject's depth, from the reference skeleton (bones between
the keypoints, the head and the feet). In the same run, OpenCV's plain decode of the same videos
is timed, one thread, one video after the other, and the CPU time of both (less sensitive to
other work on the machine than the wall-clock ratio). Writes experiments/masks_real_scene.md.
"""
from __future__ import annotations

import argparse
import os
import shutil
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import torch

from torchtrack.commands.cli import main
from torchtrack.io.easymocap import read_easymocap

LIMB = [s + j for s in "RL" for j in ("Hip", "Knee", "Ankle", "Shoulder", "Elbow", "Wrist")] + ["Neck"]
BONES = [(s + a, s + b) for s in "RL" for a, b in (("Hip", "Knee"), ("Knee", "Ankle"), ("Ankle", "Heel"),
                                                   ("Ankle", "BigToe"), ("Ankle", "SmallToe"), ("Heel", "BigToe"),
                                                   ("Shoulder", "Elbow"), ("Elbow", "Wrist"), ("Shoulder", "Hip"))]
BONES += [("LHip", "RHip"), ("Neck", "LShoulder"), ("Neck", "RShoulder"), ("Neck", "Head"), ("Head", "Nose"),
          ("Neck", "Nose")]
TOLERANCE_PX, STRAY_M = 5, 0.25
HISTORY = "## History"       # from this line on, masks_real_scene.md is written by hand and kept


def read_trc(path: Path) -> tuple[dict[str, int], np.ndarray]:
    """A Pose2Sim TRC -> (marker name -> index, (F, M, 3) world metres, z up)."""
    lines = path.read_text().splitlines()
    names = [n for n in lines[3].split("\t")[2:] if n.strip()]
    rows = [[float(x) if x.strip() else np.nan for x in line.split("\t")[2:2 + 3 * len(names)]]
            for line in lines[5:] if line.strip()]
    return {n: i for i, n in enumerate(names)}, np.array(rows).reshape(-1, len(names), 3)[..., [2, 0, 1]]


def score(seq: Path, trc: Path) -> dict[str, dict]:
    idx, ref = read_trc(trc)
    cams = read_easymocap(seq / "intri.yml", seq / "extri.yml", dtype=torch.float64)
    out = {}
    for k, view in enumerate(cams.names):
        K, R, T, D = (x[k].numpy() for x in (cams.K, cams.R, cams.T, cams.dist))
        rvec = cv2.Rodrigues(R)[0]
        inside = total = stray = area = 0
        for f, path in enumerate(sorted((seq / "masks" / view).glob("*.png"))):
            m = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE) > 127
            H, W = m.shape
            uv = cv2.projectPoints(ref[f].reshape(-1, 1, 3), rvec, T, K, D)[0].reshape(-1, 2)
            near = cv2.dilate(m.astype(np.uint8), cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (11, 11))) > 0
            for name in LIMB:
                u, v = np.rint(uv[idx[name]]).astype(int)
                total += 1
                inside += bool(0 <= u < W and 0 <= v < H and near[v, u])
            ppm = K[0, 0] / float((R @ np.nanmean(ref[f], 0) + T)[2])
            skeleton = np.zeros((H, W), np.uint8)
            for a, b in BONES:
                cv2.line(skeleton, tuple(int(x) for x in uv[idx[a]]), tuple(int(x) for x in uv[idx[b]]), 1, 2)
            far = cv2.distanceTransform(1 - skeleton, cv2.DIST_L2, 5) > STRAY_M * ppm
            stray += int((m & far).sum())
            area += int(m.sum())
        out[view] = dict(inside=100 * inside / max(total, 1), stray=100 * stray / max(area, 1))
    return out


def cpu_seconds() -> float:
    t = os.times()
    return t.user + t.system


def decode_seconds(videos: Path) -> tuple[float, int]:
    cv2.setNumThreads(1)
    t0, n = time.perf_counter(), 0
    for path in sorted(videos.iterdir()):
        cap = cv2.VideoCapture(str(path))
        while cap.read()[0]:
            n += 1
    return time.perf_counter() - t0, n


def run(argv):
    ap = argparse.ArgumentParser()
    ap.add_argument("--rec", default=str(Path(__file__).resolve().parents[2] / "shared/recordings/p2s_balance"))
    ap.add_argument("--out", default="/tmp/masks_real")
    args = ap.parse_args(argv)
    rec, out = Path(args.rec), Path(args.out)
    shutil.rmtree(out, ignore_errors=True)
    load = os.getloadavg()[0]
    c0 = cpu_seconds()
    decode, frames = decode_seconds(rec / "videos")
    c1 = cpu_seconds()
    t0 = time.perf_counter()
    assert main(["masks", str(rec), "--out", str(out), "--quiet"]) == 0
    masks = time.perf_counter() - t0
    c2 = cpu_seconds()
    scores = score(out, rec / "reference" / "balancing.trc")
    lines = [f"# Masks of a real recording against its keypoint reference ({rec.name})", "",
             "`.venv/bin/python experiments/masks_real_scene.py`", "",
             f"`torchtrack masks` with the default settings: {masks:.1f} s for {frames} view-frames "
             f"({1000 * masks / frames:.0f} ms each); OpenCV's plain decode of the same videos in the same run "
             f"{decode:.1f} s ({1000 * decode / frames:.1f} ms each): {masks / decode:.1f}x. CPU time (all "
             f"threads): masks {c2 - c1:.1f} s, decode {c1 - c0:.1f} s ({(c2 - c1) / (c1 - c0):.1f}x); the "
             f"machine's load average at the start {load:.1f} on {os.cpu_count()} cores.", "",
             "| view | keypoints inside (5 px) % | silhouette stray (> 25 cm) % |", "|---|---|---|"]
    lines += [f"| {v} | {s['inside']:.1f} | {s['stray']:.1f} |" for v, s in scores.items()]
    md = Path(__file__).parent / "masks_real_scene.md"
    old = md.read_text() if md.exists() else ""
    text = "\n".join(lines) + "\n" + ("\n" + old[old.index(HISTORY):] if HISTORY in old else "")
    md.write_text(text)
    print(text)


if __name__ == "__main__":
    run(sys.argv[1:])
