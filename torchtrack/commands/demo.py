"""``torchtrack demo``: the whole method end to end with nothing downloaded.

Synthesizes a short MoBo-like walking sequence from the built-in gait (four views,
background-subtraction artefacts of level 1), tracks it with automatic initialization,
evaluates it (``torchtrack.metrics``) and draws the pictures of the paper: per-view overlays (Figure 3), a
video of them and the feet plot (Figure 6). Files in ``out_dir``::

    sequence/            the synthetic sequence (masks, calibration, groundtruth.json)
    track.json track.bvh metrics.json
    overlay_<view>.png   track.mp4 (or track.avi)   feet_x.png
    track.rrd            the track in 3D, a Rerun recording (with the extra torchtrack[rerun])
"""
from __future__ import annotations

import logging
import time
from pathlib import Path

from torchtrack.checks import InputError
from torchtrack.io.outputs import output_folder
from torchtrack.io.sequence import DEFAULT_VIEWS

log = logging.getLogger(__name__)


def format_summary(summary: dict) -> str:
    """The demo's summary as a plain-text table (one metric per line)."""
    def num(key, fmt):
        v = summary.get(key)
        return "n/a" if v is None else fmt.format(v)

    rows = [
        ("frames", str(summary["frames"])),
        ("views", ",".join(summary["views"])),
        ("E_S (all views)", num("es_percent", "{:.1f} %")),
        ("ankle error mean", num("ankle_px_mean", "{:.1f} px")),
        ("ankle error RMS", num("ankle_px_rms", "{:.1f} px")),
        ("MPJPE", num("mpjpe_mm", "{:.0f} mm")),
        ("elbow / wrist error", "n/a" if summary.get("elbow_mm_mean") is None
         else f"{summary['elbow_mm_mean']:.0f} / {summary['wrist_mm_mean']:.0f} mm"),
        ("leg swaps", num("leg_swaps", "{:d}")),
        ("failures (> 40 px)", num("failures", "{:d}")),
        ("tracking", num("ms_per_frame", "{:.1f} ms/frame")),
        ("total time", num("seconds", "{:.1f} s")),
    ]
    width = max(len(k) for k, _ in rows)
    line = "-" * (width + 2 + max(len(v) for _, v in rows))
    return "\n".join([line] + [f"{k:<{width}}  {v}" for k, v in rows] + [line])


def format_files(summary: dict) -> str:
    """Where the demo's files are, one ``name: path`` per line."""
    files = summary["files"]
    lines = []
    for key, value in files.items():
        for p in value if isinstance(value, list) else [value]:
            lines.append(f"{key:<9} {p}")
    return "\n".join(lines)


def run_demo(out_dir: str | Path = "demo_out", frames: int = 120, views=DEFAULT_VIEWS, seed: int = 0,
             report: bool = True) -> dict:
    """Synthesize, track (automatic initialization), evaluate and draw; returns the summary:
    frames, views, es_percent, ankle_px_mean, ankle_px_rms, mpjpe_mm, leg_swaps, failures,
    ms_per_frame, seconds (the whole run), stage_seconds, metrics (all of ``metrics.json``)
    and files (name -> path, or list of paths). With ``report`` the table and the file
    locations are logged (INFO). PyTorch's thread count is the caller's (the CLI sets 1)."""
    from torchtrack.commands import viz, viz_3d
    from torchtrack.fit.tracker import TrackerConfig
    from torchtrack.io.sequence import Sequence
    from torchtrack.io.track import write_json_atomic
    from torchtrack.metrics import evaluate
    from torchtrack.pipeline import Progress, track_sequence
    from torchtrack.synth.synthesize import synthesize

    if frames < 2:
        raise InputError(f"--frames: the demo needs at least 2 frames, got {frames}")
    views = list(views)
    t_start = time.perf_counter()
    stages = {}
    out = output_folder(out_dir)

    t = time.perf_counter()
    seq_dir = synthesize(out / "sequence", motion="gait", views=views, frames=frames, noise=1.0, seed=seed)
    seq = Sequence.open(seq_dir)
    stages["synthesize"] = time.perf_counter() - t

    t = time.perf_counter()
    track = track_sequence(seq, views, TrackerConfig(), init="auto", out_dir=out)
    stages["track"] = time.perf_counter() - t

    t = time.perf_counter()
    metrics = evaluate(seq, track, None, Progress("evaluating", track.num_frames))
    write_json_atomic(out / "metrics.json", metrics)
    stages["evaluate"] = time.perf_counter() - t

    t = time.perf_counter()
    files = {"sequence": seq_dir, "track": out / "track.json", "bvh": out / "track.bvh",
             "metrics": out / "metrics.json"}
    files["overlays"] = viz.write_overlays(seq, track, out, views=views)
    files["video"] = viz.write_video(seq, track, out / "track.mp4", views=views)
    try:
        files["plot"] = viz.plot_feet_x(seq, track, out / "feet_x.png")
    except ImportError as e:
        log.warning("%s; skipping feet_x.png", e)
    try:
        viz_3d.require_rerun()                 # an optional extra (torchtrack[rerun])
    except InputError as e:
        log.warning("%s; skipping track.rrd", e)
    else:
        files["rerun"] = viz_3d.write_recording(seq, track, out / "track.rrd", views=views)
    stages["draw"] = time.perf_counter() - t

    summary = {
        "frames": track.num_frames, "views": views,
        "es_percent": metrics.get("es_percent"),
        "ankle_px_mean": metrics.get("ankle_px_mean"), "ankle_px_rms": metrics.get("ankle_px_rms"),
        "mpjpe_mm": metrics.get("mpjpe_mm"),
        "elbow_mm_mean": metrics.get("elbow_mm_mean"), "wrist_mm_mean": metrics.get("wrist_mm_mean"),
        "leg_swaps": metrics.get("leg_swaps"), "failures": metrics.get("failures"),
        "ms_per_frame": 1000 * track.seconds_per_frame,
        "seconds": time.perf_counter() - t_start,
        "stage_seconds": {k: round(v, 2) for k, v in stages.items()},
        "metrics": metrics,
        "files": {k: [str(p) for p in v] if isinstance(v, list) else str(v) for k, v in files.items()},
    }
    if report:
        log.info("demo summary (%s):\n%s\n%s", ", ".join(f"{k} {v:.1f} s" for k, v in stages.items()),
                 format_summary(summary), format_files(summary))
    return summary
