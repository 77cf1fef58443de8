"""Tracking a whole sequence: initialization, the per-frame loop with multi-hypothesis
selection, progress on stderr and progressive, atomic saving of ``track.json``."""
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
from .init import automatic, from_groundtruth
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
    """``A:B`` (either side may be empty or negative, Python-style) or one frame ``A`` -> range;
    InputError if invalid. A step (``A:B:S``) is refused: the tracker follows consecutive frames
    (each frame starts from the previous pose) and a track holds a contiguous range."""
    if not text:
        return range(num_frames)
    parts = text.split(":")
    if len(parts) == 3 and parts[2].strip() not in ("", "1"):
        raise InputError(f"--frames {text!r}: a step is not supported (tracking follows consecutive frames); "
                         f"use A:B")
    try:
        if len(parts) == 1:
            a = int(text)
            r = range(num_frames)[slice(a, a + 1 if a != -1 else None)]
        elif len(parts) <= 3:
            r = range(num_frames)[slice(*(int(x) if x.strip() else None for x in parts[:2]))]
        else:
            raise ValueError
    except ValueError:
        raise InputError(f"--frames {text!r}: expected A:B with integer frame numbers") from None
    if len(r) == 0:
        raise InputError(f"--frames {text!r}: selects no frame of the {num_frames}")
    return r


def track_sequence(seq: Sequence, views: list[str], config: TrackerConfig, init: str = "auto",
                   frames: range | None = None, device: str = "cpu", out_dir: str | Path | None = None,
                   save_every: int = 25) -> Track:
    """Track ``frames`` of the sequence in ``views``; with ``out_dir``, ``track.json`` is
    rewritten every ``save_every`` frames and on any exit (Ctrl-C included), ``track.bvh``
    at the end."""
    frames = frames if frames is not None else range(seq.num_frames)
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
    model, pose = start.model, start.pose
    tracker = Tracker(model, cams, config, pose[0, :3].detach().cpu())
    cams_full = cams.to(dtype=dtype, device=device)
    gen = torch.Generator().manual_seed(config.seed)
    cfg = dict(asdict(config), init=init, device=device, views=list(views),
               pixels_per_metre=tracker.pixels_per_metre)  # so that viz draws the tracker's own samples
    poses, joints, es, times = [], [], [], []
    progress = Progress(f"tracking {seq.name}", len(frames))

    def snapshot() -> Track:
        sec = statistics.mean(times) if times else 0.0
        if not poses:
            empty = torch.zeros(0, 29)
            return Track(seq.name, list(views), seq.fps, model.shape, empty, torch.zeros(0, 17, 3),
                         torch.zeros(0, len(views)), frames[0], sec, cfg)
        return Track(seq.name, list(views), seq.fps, model.shape, torch.cat(poses).double(),
                     torch.cat(joints).double(), torch.stack(es), frames[0], sec, cfg)

    try:
        for n, f in enumerate(frames):
            t0 = time.perf_counter()
            masks = (first if n == 0 else seq.masks(f, views)).to(device)
            hyps = tracker.hypotheses(pose, gen)
            fitted, _ = tracker.fit(hyps, masks)
            best = int(torch.argmin(tracker.score(fitted, masks))) if len(fitted) > 1 else 0
            pose = fitted[best:best + 1]
            sil = render_silhouettes(model, pose, cams_full, tracker.parts)
            es.append(silhouette_error(sil, masks)[0].cpu())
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
