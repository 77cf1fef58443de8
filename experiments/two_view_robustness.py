"""Two views over seeds and starts: the default runs and the 16 variants of
``tracks_through_time.md`` (``--seed 1`` / ``--seed 2``, ``--frames 3:`` / ``--frames 6:``, each on both
development sequences with automatic and ground-truth init), tracked in this process with the default
settings otherwise (``torchtrack track SEQ --views vr03,vr13 ...``), one after another.

    PYTHONPATH=. .venv/bin/python experiments/two_view_robustness.py --out /tmp/robust [--only cmu131] [--delay N]

Each run's metrics go to ``OUT/<run>.json`` as soon as it ends (a rerun skips the runs already there: an
interrupted measurement resumes); ``OUT/table.md`` holds the table of all of them (ankle px mean, swapped
frames, frames off by more than 40 px, E_S of the tracking views, ms/frame). The torchtrack imported is the
one on PYTHONPATH, so the same script measures another checkout (the code before a change) alike.
"""
from __future__ import annotations

import argparse
import json
import logging
import statistics
import time
from pathlib import Path

import torch

import torchtrack
from torchtrack.fit.tracker import TrackerConfig
from torchtrack.io.sequence import Sequence
from torchtrack.metrics import evaluate
from torchtrack.pipeline import PipelineConfig, parse_frames, track_sequence

SEQUENCES = Path(__file__).resolve().parents[1] / ".." / "shared" / "sequences"
VIEWS = ["vr03", "vr13"]
VARIANTS = [("default", 0, None), ("seed1", 1, None), ("seed2", 2, None), ("from3", 0, "3:"), ("from6", 0, "6:")]


def runs() -> list[tuple[str, str, str, int, str | None]]:
    """(name, sequence, init, seed, frames) of every run, the default ones first."""
    return [(f"{variant}-{seq.removeprefix('dev_')}-{init}", seq, init, seed, frames)
            for variant, seed, frames in VARIANTS for seq in ("dev_walk1", "dev_cmu131")
            for init in ("auto", "groundtruth")]


def measure(name: str, seq_name: str, init: str, seed: int, frames: str | None, delay: int) -> dict:
    seq = Sequence.open(SEQUENCES / seq_name)
    t0 = time.process_time()
    track = track_sequence(seq, VIEWS, TrackerConfig(), init, parse_frames(frames, seq.num_frames),
                           settings=PipelineConfig(seed=seed, delay=delay))
    cpu = time.process_time() - t0
    m = evaluate(seq, track, tracked=True)
    return {"run": name, "ankle_px_mean": m["ankle_px_mean"], "leg_swaps": m["leg_swaps"],
            "failures": m["failures"], "es_percent": m["es_percent"], "lost": m["lost_frames"],
            "ms_per_frame": 1000 * track.seconds_per_frame, "cpu_s": cpu}


def table(results: list[dict]) -> str:
    lines = ["| run | ankle px | swapped | off > 40 px | E_S % | lost | ms/frame |", "|---|---|---|---|---|---|---|"]
    lines += [f"| {r['run']} | {r['ankle_px_mean']:.3f} | {r['leg_swaps']} | {r['failures']} | "
              f"{r['es_percent']:.2f} | {r['lost']} | {r['ms_per_frame']:.1f} |" for r in results]
    variants = [r for r in results if not r["run"].startswith("default")]
    if variants:
        lines.append("")
        lines.append(f"16 variants: median {statistics.median(r['ankle_px_mean'] for r in variants):.2f} px, "
                     f"worst {max(r['ankle_px_mean'] for r in variants):.2f} px, "
                     f"{sum(r['leg_swaps'] > 0 for r in variants)} runs with swapped frames "
                     f"({sum(r['leg_swaps'] for r in variants)} frames), "
                     f"{sum(r['ankle_px_mean'] > 6 for r in variants)} over 6 px")
    return "\n".join(lines) + "\n"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", required=True, type=Path)
    parser.add_argument("--only", default="", help="run only those whose name contains this")
    parser.add_argument("--delay", type=int, default=PipelineConfig.delay, help="frames before a pose is decided")
    args = parser.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s")
    logging.getLogger("torchtrack").setLevel(logging.WARNING)
    torch.set_num_threads(1)
    args.out.mkdir(parents=True, exist_ok=True)
    logging.info("torchtrack from %s", torchtrack.__file__)
    results = []
    todo = [r for r in runs() if args.only in r[0]]
    for i, run in enumerate(todo):
        path = args.out / f"{run[0]}.json"
        if not path.is_file():
            result = measure(*run, args.delay)
            path.write_text(json.dumps(result))
        results.append(json.loads(path.read_text()))
        r = results[-1]
        logging.info("%d/%d %s: %.3f px, %d swapped, %d off, %.1f ms/frame", i + 1, len(todo), r["run"],
                     r["ankle_px_mean"], r["leg_swaps"], r["failures"], r["ms_per_frame"])
    (args.out / "table.md").write_text(table(results))
    print(table(results))


if __name__ == "__main__":
    main()
