"""Silhouettes from synthetic colour video, then tracking (issue 10's end-to-end check, larger).

    .venv/bin/python experiments/masks_from_video.py [--frames 40] [--out /tmp/masks_from_video]

A `torchtrack synth` sequence (noise 0: its masks are the truth) is rendered as colour videos
(torchtrack.synth.recording: textured background, textured clothing, foot shadows, lighting
flicker, sensor noise, MJPG), `torchtrack masks` runs with each selection (`--keep subject`, the
default, and `largest`), and every mask set is tracked (`--init groundtruth`, and `--init auto` for
the default) and evaluated. Writes experiments/masks_from_video.md.
"""
from __future__ import annotations

import argparse
import shutil
import sys
import time
from pathlib import Path

from torchtrack.commands.cli import main
from torchtrack.io.sequence import Sequence
from torchtrack.io.track import read_track
from torchtrack.metrics import evaluate, mask_errors
from torchtrack.synth.recording import write_recording
from torchtrack.synth.synthesize import synthesize


def run(argv):
    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", type=int, default=40)
    ap.add_argument("--out", default="/tmp/masks_from_video")
    args = ap.parse_args(argv)
    out = Path(args.out)
    shutil.rmtree(out, ignore_errors=True)
    views = ["vr03", "vr05", "vr07", "vr13"]
    true_dir = synthesize(out / "true", frames=args.frames, views=views, noise=0, seed=11)
    rec = write_recording(true_dir, out / "rec", seed=11)
    truth = Sequence.open(true_dir)
    rows = []

    def track(seq_dir, init):
        t = out / f"track_{seq_dir.name}_{init}"
        assert main(["track", str(seq_dir), "--out", str(t), "--init", init, "--quiet"]) == 0
        m = evaluate(Sequence.open(seq_dir), read_track(t))
        return m["ankle_px_mean"], m["es_percent"]

    base = {init: track(true_dir, init) for init in ("groundtruth", "auto")}
    rows.append(("true masks", "-", "-", *base["groundtruth"], *base["auto"]))
    for keep in ("subject", "largest"):
        seq_dir = out / keep
        t0 = time.perf_counter()
        assert main(["masks", str(rec), "--out", str(seq_dir), "--keep", keep, "--quiet"]) == 0
        ms = 1000 * (time.perf_counter() - t0) / (args.frames * len(views))
        shutil.copy(true_dir / "groundtruth.json", seq_dir)
        found = Sequence.open(seq_dir)
        es = float(mask_errors(truth, found).mean())
        gt = track(seq_dir, "groundtruth")
        auto = track(seq_dir, "auto") if keep == "subject" else ("", "")
        rows.append((f"--keep {keep}", f"{100 * es:.2f}", f"{ms:.0f}", *gt, *auto))
    lines = [f"# Masks from synthetic colour video ({args.frames} frames, views {','.join(views)})", "",
             "`.venv/bin/python experiments/masks_from_video.py --frames " + str(args.frames) + "`", "",
             "| masks | E_S vs true masks % | ms per view-frame | ankle px (init gt) | E_S % (init gt) "
             "| ankle px (init auto) | E_S % (init auto) |", "|---|---|---|---|---|---|---|"]
    lines += ["| " + " | ".join(str(c) for c in r) + " |" for r in rows]
    text = "\n".join(lines) + "\n"
    (Path(__file__).parent / "masks_from_video.md").write_text(text)
    print(text)


if __name__ == "__main__":
    run(sys.argv[1:])
