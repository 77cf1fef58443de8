"""Many sequences of one camera rig tracked in lockstep: one tensor batch per frame
(B = sequences x hypotheses), each sequence's track and metrics stored as it finishes.

Sequences are batched when they share the rig (the same calibration of the same views) and,
after initialization, the same body (segment dimensions within ``BODY_TOLERANCE``; the
first one's model is used for all); others go to separate batches. The per-frame logic is
``pipeline.track_frame``. The contour sample spacing is set from the rig (pixels per metre at
the point nearest to every optical axis), not from the first sequence's start, so a
sequence's result does not depend on which others share its batch: tracked alone
(``batch=1``) or with fifteen others it gives the same poses.
"""
from __future__ import annotations

import json
import logging
import time
from dataclasses import asdict
from pathlib import Path

import numpy as np
import torch

from torchtrack.fit.tracker import Tracker, TrackerConfig
from torchtrack.geometry.camera import Cameras
from torchtrack.io.sequence import Sequence
from torchtrack.io.track import Autosave, write_json_atomic, write_track
from torchtrack.metrics import evaluate
from torchtrack.pipeline import PipelineConfig, Progress, TrackLog, TrackState, initialize, track_frame

log = logging.getLogger(__name__)


def rig_key(seq: Sequence, views: list[str]) -> tuple:
    """What sequences must share to be batched: the views and their calibration."""
    c = seq.cameras.select(views)
    arr = torch.cat([c.K.flatten(), c.dist.flatten(), c.R.flatten(), c.T.flatten(), c.sizes.flatten().double()])
    return tuple(views), tuple(np.round(arr.double().numpy(), 6).tolist())


def rig_centre(cams: Cameras) -> torch.Tensor:
    """The world point nearest (least squares) to every camera's optical axis: (3,)."""
    C = cams.centers.double()
    d = cams.R.double()[:, 2, :]                                          # optical axes in world coordinates
    P = torch.eye(3, dtype=torch.float64) - d[:, :, None] * d[:, None, :]  # (V, 3, 3) projectors off each axis
    return torch.linalg.solve(P.sum(0), (P @ C[..., None]).sum(0)[:, 0])


BODY_TOLERANCE = 1e-4  # metres: bodies this close share one model (0.06 px at 600 px/m)


def _same_body(a: dict, b: dict) -> bool:
    return a.keys() == b.keys() and all(abs(float(a[k]) - float(b[k])) <= BODY_TOLERANCE for k in a)


def track_together(paths: list[str], out_dirs: list[str], config: TrackerConfig | None = None, device: str = "cpu",
                   save_every: int = 25, settings: PipelineConfig = PipelineConfig()) -> list[dict]:
    """Track and evaluate sequences of one rig (the same default views) in lockstep.

    Sequences whose ``out_dir/metrics.json`` exists are finished and not redone. Each
    sequence's ``track.json`` is saved every ``save_every`` frames (``io.track.Autosave``) and,
    with ``track.bvh`` and ``metrics.json``, when it ends. -> the metrics of every sequence, in order."""
    config = config or TrackerConfig()
    torch.set_num_threads(1)
    results: dict[int, dict] = {}
    todo = []
    for i, (p, o) in enumerate(zip(paths, out_dirs)):
        done = Path(o) / "metrics.json"
        if done.is_file():
            results[i] = json.loads(done.read_text())
        else:
            todo.append(i)
    if todo:
        seqs = {i: Sequence.open(paths[i]) for i in todo}
        views = seqs[todo[0]].default_views()
        asked = settings.asked(config, len(views))
        config = asked.resolved(len(views))                  # initialize resolves for itself
        dtype = torch.float32
        starts, inits = {}, {}
        for i in todo:
            inits[i] = "groundtruth" if seqs[i].groundtruth is not None else "auto"
            starts[i] = initialize(seqs[i], views, asked, inits[i], range(seqs[i].num_frames),
                                   seqs[i].masks(0, views), dtype, device, settings)
        groups: list[list[int]] = []
        for i in todo:
            g = next((g for g in groups if _same_body(starts[g[0]].model.shape, starts[i].model.shape)), None)
            (g.append(i) if g is not None else groups.append([i]))
        for members in groups:
            results.update(_lockstep([seqs[i] for i in members], [starts[i] for i in members],
                                     [inits[i] for i in members], [out_dirs[i] for i in members], views, config,
                                     settings, device, save_every, members))
    return [results[i] for i in range(len(paths))]


def _lockstep(seqs, starts, inits, out_dirs, views, config, settings, device, save_every, ids) -> dict[int, dict]:
    """One batch: sequences of one rig and one body, frame by frame until each ends."""
    model = starts[0].model
    cams = seqs[0].cameras.select(views)
    tracker = Tracker(model, cams, config, rig_centre(cams).to(model.dtype))
    cams_full = cams.to(dtype=model.dtype, device=device)
    S = len(seqs)
    pose = torch.cat([s.pose for s in starts])                              # (S, 36)
    states = [TrackState(torch.Generator().manual_seed(settings.seed), fps=seq.fps) for seq in seqs]
    for o in out_dirs:
        Path(o).mkdir(parents=True, exist_ok=True)
    logs = [TrackLog(seq, views, model, 0, dict(asdict(config), **asdict(settings), init=init, device=device,
                                                views=list(views), lockstep=S,
                                                pixels_per_metre=tracker.pixels_per_metre))
            for seq, init in zip(seqs, inits)]
    streams = [seq.stream(range(seq.num_frames), views) for seq in seqs]
    saves = [Autosave(save_every) for _ in seqs]
    length = max(seq.num_frames for seq in seqs)
    progress = Progress(f"tracking {S} sequence(s) in lockstep ({', '.join(s.name for s in seqs[:3])}"
                        f"{', ...' if S > 3 else ''})", length)
    out: dict[int, dict] = {}
    active = list(range(S))
    times = [[] for _ in seqs]                       # per sequence: seconds of its frames not yet written
    add = lambda s, d: logs[s].add(d.pose, d.es, d.joints, times[s].pop(0) if times[s] else 0.0, d.lost)
    try:
        for n in range(length):
            t0 = time.perf_counter()
            masks = torch.stack([next(streams[s]) for s in active]).to(device)   # (S', V, H, W)
            pose[active], *_ = track_frame(tracker, cams_full, pose[active], masks, [states[s] for s in active],
                                           settings)
            dt = (time.perf_counter() - t0) / len(active)                        # per sequence-frame
            for s in active:
                times[s].append(dt)
                for d in states[s].take():
                    add(s, d)
                saves[s](lambda: write_track(out_dirs[s], logs[s].track(), bvh=False))
            progress(n + 1)
            for s in [s for s in active if n + 1 == seqs[s].num_frames]:
                for d in states[s].finish():
                    add(s, d)
                out[ids[s]] = _finish(seqs[s], logs[s], out_dirs[s], inits[s])
            active = [s for s in active if n + 1 < seqs[s].num_frames]
    finally:
        for s in active:                                  # interrupted: keep what was tracked
            for d in states[s].finish():                  # the undecided frames as their best path's
                add(s, d)
            write_track(out_dirs[s], logs[s].track(), bvh=False)
        for st in streams:
            st.close()
    return out


def _finish(seq: Sequence, tlog: TrackLog, out_dir: str, init: str) -> dict:
    track = tlog.track()
    write_track(out_dir, track, bvh=True)
    metrics = dict(evaluate(seq, track, tracked=True), init=init)
    write_json_atomic(Path(out_dir) / "metrics.json", metrics)
    log.info("%s: %d frames, E_S %.1f%%, ankle %s px", seq.name, track.num_frames, metrics.get("es_percent") or 0,
             metrics.get("ankle_px_mean", "—"))
    return metrics
