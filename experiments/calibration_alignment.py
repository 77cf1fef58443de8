"""Views aligned with their silhouettes (``geometry.alignment``): recovered offsets on synthetic rigs
with one view's principal point moved, and what aligning does on a real recording.

    .venv/bin/python experiments/calibration_alignment.py [--seq ../shared/sequences/dev_walk1]
        [--masks /tmp/masks_real]   # a p2s_balance sequence written by `torchtrack masks` (aligned)
        [--real-only]               # part 2 only

Part 1: the sequence (exact calibration) as it is and with one view's principal point moved by
each of a few offsets: the offsets found for every view (the moved view should get the opposite
back, the others ~0), whether the alignment would be applied, the hull agreement before and after.
Part 2, when --masks is a sequence written by `masks` (with `intri.given.yml` beside it): the
masks' keypoints-inside score (masks_real_scene.py's scorer) and a default track's E_S and 3D
errors against the reference, with the given and with the aligned calibration.
"""
from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import sys
import time
from pathlib import Path

import numpy as np
import torch

from torchtrack.commands.cli import main
from torchtrack.geometry.alignment import align_sequence
from torchtrack.io.sequence import Sequence

SHIFTS = [("vr05", 20.0, 12.0), ("vr07", -30.0, 8.0), ("vr13", 6.0, -6.0), ("vr03", 0.0, 40.0)]
SHARED = Path(__file__).resolve().parents[2] / "shared"


def moved_copy(src: Path, out: Path, view: str, dx: float, dy: float) -> Path:
    """src with its masks linked and view's principal point moved by (dx, dy) in intri.yml."""
    shutil.rmtree(out, ignore_errors=True)
    out.mkdir(parents=True)
    for f in src.iterdir():
        if f.name not in ("intri.yml",):
            os.symlink(f.resolve(), out / f.name)
    text = (src / "intri.yml").read_text()
    pat = re.compile(r"(K_%s: !!opencv-matrix\s+rows: 3\s+cols: 3\s+dt: d\s+data: \[\s*)([^\]]*)\]" % view)
    m = pat.search(text)
    vals = [float(x) for x in m.group(2).replace("\n", " ").split(",")]
    vals[2] += dx
    vals[5] += dy
    (out / "intri.yml").write_text(text[:m.start(2)] + ", ".join(repr(x) for x in vals) + text[m.end(2):])
    return out


def synthetic(seq_dir: Path, tmp: Path) -> list[str]:
    rows = ["| moved | offsets found (x, y px) per view | applied | hull agreement before -> after % | s |",
            "|---|---|---|---|---|"]
    for case in [None] + SHIFTS:
        path = seq_dir if case is None else moved_copy(seq_dir, tmp / "moved", *case)
        seq = Sequence.open(path, dtype=torch.float64)
        t0 = time.perf_counter()
        a = align_sequence(seq)
        dt = time.perf_counter() - t0
        found = ", ".join(f"{v} ({x:+.1f}, {y:+.1f})" for v, (x, y) in zip(a.views, a.offsets))
        what = "none" if case is None else f"{case[0]} by ({case[1]:+.0f}, {case[2]:+.0f})"
        rows.append(f"| {what} | {found} | {'yes' if a.worth_it else 'no'} | "
                    f"{100 * a.before.mean():.1f} -> {100 * a.after.mean():.1f} | {dt:.1f} |")
    return rows


def reference_errors(track_dir: Path, trc: Path) -> tuple[float, float]:
    """Median 3D error (mm) of knees, ankles, shoulders, elbows, wrists against a Pose2Sim TRC
    (Y up), and the mean E_S % of the track."""
    t = json.loads((track_dir / "track.json").read_text())
    lines = trc.read_text().splitlines()
    names = [n for n in lines[3].split("\t")[2:] if n.strip()]
    ref = np.array([[float(x) if x.strip() else np.nan for x in row.split("\t")[2:2 + 3 * len(names)]]
                    for row in lines[5:] if row.strip()]).reshape(-1, len(names), 3)[..., [2, 0, 1]]
    J = np.array([[[np.nan] * 3 if q is None else q for q in f] for f in t["joints3d"]], float)
    errors = []
    for side, S in (("l", "L"), ("r", "R")):
        for j, k in (("knee", "Knee"), ("ankle", "Ankle"), ("shoulder", "Shoulder"), ("elbow", "Elbow"),
                     ("wrist", "Wrist")):
            a = J[:, t["joint_names"].index(f"{side}_{j}")]
            b = ref[t["first_frame"]:][: len(a), names.index(S + k)]
            errors += list(np.linalg.norm(a[: len(b)] - b, axis=1) * 1000)
    return float(np.nanmedian(errors)), float(np.nanmean(np.array(t["es"], float)))


def real(masks_dir: Path, tmp: Path) -> list[str]:
    sys.path.insert(0, str(Path(__file__).parent))
    from masks_real_scene import score
    trc = SHARED / "recordings/p2s_balance/reference/balancing.trc"
    given = tmp / "given"
    shutil.rmtree(given, ignore_errors=True)
    given.mkdir(parents=True)
    os.symlink((masks_dir / "masks").resolve(), given / "masks")
    for name in ("intri", "extri"):
        shutil.copyfile(masks_dir / f"{name}.given.yml", given / f"{name}.yml")
    rows = ["| calibration | keypoints inside % per view | E_S % per view (track) | E_S % | joints mm (median) |",
            "|---|---|---|---|---|"]
    for label, seq in (("as given", given), ("aligned (the default)", masks_dir)):
        inside = score(seq, trc)
        out = tmp / f"track_{seq.name}"
        assert main(["track", str(seq), "--out", str(out), "--quiet"]) == 0
        assert main(["evaluate", str(seq), str(out), "--quiet"]) == 0
        per_view = json.loads((out / "metrics.json").read_text())["es_percent_per_view"]
        joints, es = reference_errors(out, trc)
        kept = " / ".join(f"{s['inside']:.1f}" for s in inside.values())
        rows.append(f"| {label} | {kept} | "
                    f"{' / '.join(f'{x:.1f}' for x in per_view.values())} | {es:.1f} | {joints:.1f} |")
    return rows


def run(argv):
    ap = argparse.ArgumentParser()
    ap.add_argument("--seq", default=str(SHARED / "sequences/dev_walk1"))
    ap.add_argument("--masks", help="a p2s_balance sequence written by `torchtrack masks`")
    ap.add_argument("--tmp", default="/tmp/calibration_alignment")
    ap.add_argument("--real-only", action="store_true", help="skip part 1")
    args = ap.parse_args(argv)
    tmp = Path(args.tmp)
    if not args.real_only:
        print("\n".join(synthetic(Path(args.seq), tmp)))
    if args.masks:
        print("\n".join(real(Path(args.masks), tmp)))


if __name__ == "__main__":
    run(sys.argv[1:])
