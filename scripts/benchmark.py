"""Speed per frame of the fit (the paper's Table 2): median milliseconds over frames for
2, 3 and 4 views and 2, 3, 5 iterations per scale, at 1 and 2 PyTorch threads, in one run.

    .venv/bin/python scripts/benchmark.py [SEQ] [--frames 120] [--out experiments/table2.md]

SEQ defaults to ../shared/sequences/dev_walk1; the model is sized and posed from its ground
truth (the paper's protocol). Timed: one ``Tracker.fit`` per frame (pyramid, contours, edge
search, ambiguity, Gauss-Newton), masks already read, as the paper excluded background
subtraction; "frame" adds reading the masks and scoring E_S for track.json.
"""
from __future__ import annotations

import argparse
import platform
import statistics
import time
from pathlib import Path

import torch

from torchtrack.body.kinematics import forward_kinematics
from torchtrack.fit.render import render_silhouettes, silhouette_error
from torchtrack.fit.tracker import Tracker, TrackerConfig
from torchtrack.io.sequence import Sequence
from torchtrack.search.init import from_groundtruth

ROOT = Path(__file__).resolve().parents[1]
ROWS = [(("vr03", "vr13"), 3), (("vr03", "vr13", "vr05"), 3), (("vr03", "vr13", "vr05", "vr07"), 2),
        (("vr03", "vr13", "vr05", "vr07"), 3), (("vr03", "vr13", "vr05", "vr07"), 5)]
PAPER_MS = {(2, 3): 31, (3, 3): 38, (4, 2): 33, (4, 3): 44, (4, 5): 62}


def time_row(seq: Sequence, views, iterations: int, frames: int) -> tuple[float, float]:
    """Median ms of the fit alone and of the whole frame (read masks + fit + E_S)."""
    start = from_groundtruth(seq.groundtruth[0])
    cams = seq.cameras.select(list(views))
    tracker = Tracker(start.model, cams, TrackerConfig(iterations=iterations), start.pose[0, :3])
    pose = start.pose
    fit_t, frame_t = [], []
    for f in range(frames):
        t0 = time.perf_counter()
        masks = seq.masks(f, list(views))
        t1 = time.perf_counter()
        pose, _ = tracker.fit(pose, masks)
        t2 = time.perf_counter()
        silhouette_error(render_silhouettes(start.model, pose, cams, tracker.parts), masks)
        forward_kinematics(start.model, pose)
        t3 = time.perf_counter()
        fit_t.append(t2 - t1)
        frame_t.append(t3 - t0)
    return 1000 * statistics.median(fit_t[2:]), 1000 * statistics.median(frame_t[2:])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("seq", nargs="?", default=str(ROOT.parent / "shared" / "sequences" / "dev_walk1"))
    ap.add_argument("--frames", type=int, default=120)
    ap.add_argument("--out", default=str(ROOT / "experiments" / "table2.md"))
    args = ap.parse_args()
    seq = Sequence.open(args.seq)
    lines = ["# Table 2: time per frame", "",
             f"`python scripts/benchmark.py --frames {args.frames}` on {seq.name}, "
             f"{platform.processor() or platform.machine()},"
             f" {torch.get_num_threads()} default threads, torch {torch.__version__}; medians over frames, "
             "one run.", "",
             "| views | iterations | fit, 1 thread (ms) | frame, 1 thread (ms) | fit, 2 threads (ms) | paper (ms) |",
             "|---|---|---|---|---|---|"]
    for views, its in ROWS:
        torch.set_num_threads(1)
        fit1, frame1 = time_row(seq, views, its, args.frames)
        torch.set_num_threads(2)
        fit2, _ = time_row(seq, views, its, args.frames)
        row = (f"| {'+'.join(views)} | {its} | {fit1:.1f} | {frame1:.1f} | {fit2:.1f} | "
               f"{PAPER_MS.get((len(views), its), '—')} |")
        print(row, flush=True)
        lines.append(row)
    Path(args.out).write_text("\n".join(lines) + "\n")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
