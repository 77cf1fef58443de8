"""Tracking a whole sequence: initialization (and the body's dimensions), the per-frame loop
with multi-hypothesis selection, frame health and recovery (``torchtrack.recovery``),
progress on stderr and progressive, atomic saving of ``track.json``."""
from __future__ import annotations

import logging
import statistics
import time
from dataclasses import asdict
from pathlib import Path

import torch

from .body.kinematics import forward_kinematics
from .checks import InputError
from .data.sequence import Sequence
from .export import Track, write_track
from .init import automatic, fit_body, from_groundtruth
from .recovery import HealthMonitor, is_blank, recover
from .render import render_silhouettes, silhouette_error
from .tracker import Tracker, TrackerConfig

log = logging.getLogger(__name__)


class Progress:
    """Logs ``label i/n``, the rate and the time left, at most every ``every`` seconds."""

    def __init__(self, label: str, total: int, every: float = 2.0):
        self.label, self.total, self.every = label, total, every
        self.start = self.last = time.perf_counter()

    def __call__(self, done: int, total: int | None = None) -> None:
        total = total or self.total
        now = time.perf_counter()
        if now - self.last < self.every and done < total:
            return
        self.last = now
        rate = done / max(now - self.start, 1e-9)
        log.info("%s %d/%d (%.0f%%), %.1f frames/s, %.0f s left", self.label, done, total, 100 * done / total,
                 rate, (total - done) / max(rate, 1e-9))


def parse_frames(text: str | None, num_frames: int) -> range:
    """``A:B`` (either side may be empty, Python-style) -> range; InputError if invalid."""
    if not text:
        return range(num_frames)
    try:
        a, b = (text.split(":") + [""])[:2] if ":" in text else (text, str(int(text) + 1))
        r = range(num_frames)[slice(int(a) if a else None, int(b) if b else None)]
    except ValueError:
        raise InputError(f"--frames {text!r}: expected A:B with integer frame numbers") from None
    if len(r) == 0:
        raise InputError(f"--frames {text!r}: selects no frame of the {num_frames}")
    return r


def track_sequence(seq: Sequence, views: list[str], config: TrackerConfig, init: str = "auto",
                   frames: range | None = None, device: str = "cpu", out_dir: str | Path | None = None,
                   save_every: int = 25, fit_body_dimensions: bool = True) -> Track:
    """Track ``frames`` of the sequence in ``views`` (``config.dof`` "auto": the set of
    ``default_dof_set`` for that many views); with ``out_dir``, ``track.json`` is
    rewritten every ``save_every`` frames and on any exit (Ctrl-C included), ``track.bvh``
    at the end. ``fit_body_dimensions``: with ``init="auto"``, fit the body's segment lengths
    to the first frames' silhouettes (``init.fit_body``); ground truth gives them otherwise."""
    frames = frames if frames is not None else range(seq.num_frames)
    config = config.resolved(len(views))
    dtype = torch.float32
    cams = seq.cameras.select(views)
    first = seq.masks(frames[0], views)
    if init == "groundtruth":
        if seq.groundtruth is None:
            raise InputError(f"{seq.path}: --init groundtruth needs a groundtruth.json")
        start = from_groundtruth(seq.groundtruth[frames[0]], dtype, device)
    elif init == "auto":
        start = automatic(cams, first, config, dtype, device)
    else:
        raise InputError(f"--init {init!r}: expected 'auto' or 'groundtruth'")
    if fit_body_dimensions and init == "auto":
        start = fit_body(start, cams, lambda i: first if i == 0 else seq.masks(frames[i], views), len(frames),
                         config)
    model, pose = start.model, start.pose
    tracker = Tracker(model, cams, config, pose[0, :3].detach().cpu())
    cams_full = cams.to(dtype=dtype, device=device)
    gen = torch.Generator().manual_seed(config.seed)
    cfg = dict(asdict(config), init=init, device=device, views=list(views), body_factors=start.body_factors)
    poses, joints, es, times, lost = [], [], [], [], []
    monitor, previous = HealthMonitor(), None
    progress = Progress(f"tracking {seq.name}", len(frames))

    def snapshot() -> Track:
        sec = statistics.mean(times) if times else 0.0
        if not poses:
            empty = torch.zeros(0, 29)
            return Track(seq.name, list(views), seq.fps, model.shape, empty, torch.zeros(0, 17, 3),
                         torch.zeros(0, len(views)), frames[0], sec, cfg, list(lost))
        return Track(seq.name, list(views), seq.fps, model.shape, torch.cat(poses).double(),
                     torch.cat(joints).double(), torch.stack(es), frames[0], sec, cfg, list(lost))

    def silhouette_es(p: torch.Tensor, masks: torch.Tensor) -> torch.Tensor:
        return silhouette_error(render_silhouettes(model, p, cams_full, tracker.parts), masks)[0].cpu()

    try:
        for n, f in enumerate(frames):
            t0 = time.perf_counter()
            masks = (first if n == 0 else seq.masks(f, views)).to(device)
            if is_blank(masks):
                lost.append(f)
                frame_es = silhouette_es(pose, masks)
            else:
                hyps = tracker.hypotheses(pose, gen, previous)
                fitted, _ = tracker.fit(hyps, masks)
                best = int(torch.argmin(tracker.score(fitted, masks))) if len(fitted) > 1 else 0
                new = fitted[best:best + 1]
                frame_es = silhouette_es(new, masks)
                health = monitor.judge(float(frame_es.mean()))
                if not health.healthy:
                    candidate, _ = recover(tracker, pose, previous, masks)
                    candidate_es = silhouette_es(candidate, masks)
                    if float(candidate_es.mean()) < float(frame_es.mean()):
                        new, frame_es = candidate, candidate_es
                        health = monitor.judge(float(frame_es.mean()))
                    log.debug("frame %d: E_S jumped x%.2f; recovery %s", f, health.ratio,
                              "held" if health.healthy else "failed")
                if not health.healthy:
                    lost.append(f)
                monitor.accept(health)
                previous, pose = pose, new
            es.append(frame_es)
            joints.append(forward_kinematics(model, pose).joints.detach().cpu())
            poses.append(pose.detach().cpu())
            times.append(time.perf_counter() - t0)
            progress(n + 1)
            if out_dir and (n + 1) % save_every == 0:
                write_track(out_dir, snapshot(), bvh=False)
    finally:
        track = snapshot()
        if out_dir:
            write_track(out_dir, track, bvh=True)
    return track
