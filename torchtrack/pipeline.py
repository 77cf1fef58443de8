"""Tracking a whole sequence: initialization (and the body's dimensions), the per-frame loop
with multi-hypothesis selection, frame health and recovery (``torchtrack.search.recovery``),
progress on stderr and progressive, atomic saving of ``track.json``."""
from __future__ import annotations

import logging
import statistics
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import torch

from torchtrack import kernels
from torchtrack.body.kinematics import forward_kinematics
from torchtrack.body.model import BodyModel
from torchtrack.checks import InputError
from torchtrack.fit.render import silhouette_error_at
from torchtrack.fit.tracker import Tracker, TrackerConfig
from torchtrack.geometry.camera import Cameras
from torchtrack.io.sequence import Sequence
from torchtrack.io.track import Autosave, Track, write_track
from torchtrack.search.init import Initialization, automatic, fit_body, from_groundtruth
from torchtrack.search.limbs import folded_candidate, refit_ends, tracks
from torchtrack.search.posture import replaced_limbs
from torchtrack.search.recovery import HealthMonitor, bounds, recover, seen, unexplained

log = logging.getLogger(__name__)

LIMB_SEARCH_EVERY = 10    # frames: a frame the body cannot explain has its limbs searched again at most this often


@dataclass(frozen=True)
class PipelineConfig:
    """Settings of the sequence loop around each frame's fit (``TrackerConfig`` holds the fit's).

    body_fit: with automatic initialization, fit the body's dimensions to the first frames'
    silhouettes (``search.init.fit_body``) instead of keeping the anthropometric body;
    arm_search, leg_search: after each frame's fit, re-search folded forearms and calves
    (``search.limbs``), with DOF sets that track them;  end_hypotheses: starts from which a staged
    set's last stage (``body``: head, arms, feet) is refitted after each frame's fit, the tracked
    pose and random perturbations of it (``search.limbs.refit_ends``); 1: not searched;
    seed: of each sequence's random generator (the fit's perturbed hypotheses, the end stage's starts).
    """
    body_fit: bool = True
    arm_search: bool = True
    leg_search: bool = True
    end_hypotheses: int = 1
    seed: int = 0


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


def initialize(seq: Sequence, views: list[str], config: TrackerConfig, init: str, frames: range,
               first_masks: torch.Tensor, dtype=torch.float32, device: str = "cpu",
               body_fit: bool = True) -> Initialization:
    """The sized model and first pose of a sequence tracked over ``frames``: ``init`` is
    "groundtruth" (the paper's protocol) or "auto", which also fits the body's segment lengths
    to the first frames' silhouettes unless ``body_fit`` is off (``search.init.fit_body``).
    first_masks: (V, H, W) of ``frames[0]``."""
    if init == "groundtruth":
        if seq.groundtruth is None:
            raise InputError(f"{seq.path}: --init groundtruth needs a groundtruth.json")
        return from_groundtruth(seq.groundtruth[frames[0]], dtype, device)
    if init != "auto":
        raise InputError(f"--init {init!r}: expected 'auto' or 'groundtruth'")
    cams = seq.cameras.select(views)
    frame_masks = lambda i: first_masks if i == 0 else seq.masks(frames[i], views)
    start = automatic(cams, first_masks, config, dtype, device, frame_masks=frame_masks, num_frames=len(frames))
    if body_fit:
        start = fit_body(start, cams, frame_masks, len(frames), config)
    return start


@dataclass
class TrackState:
    """What the loop keeps of one sequence between frames: its frame-health reference and the
    pose before the current one (for the constant-velocity prediction)."""
    generator: torch.Generator
    monitor: HealthMonitor = field(default_factory=HealthMonitor)
    previous: torch.Tensor | None = None
    since_limbs: int = 10 ** 9            # frames since its limbs were last searched again (``LIMB_SEARCH_EVERY``)


def track_frame(tracker: Tracker, cams: Cameras, pose: torch.Tensor, masks: torch.Tensor,
                states: list[TrackState], settings: PipelineConfig = PipelineConfig()
                ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, list[bool]]:
    """One frame of S sequences of one rig and body, in lockstep (S = 1: one sequence):
    each sequence's hypotheses around its prediction (its own generator, so a sequence draws
    the same hypotheses alone or batched), one batched fit, the best of each by E_S; then each
    sequence's frame health, and recovery where it failed (``torchtrack.search.recovery``), else the
    folded limbs' re-search (``torchtrack.search.limbs``). A blank frame keeps the pose. A frame is
    lost when blank or when the body does not explain it (``recovery.unexplained``, the absolute
    judgement; the relative one only starts recovery).

    pose: (S, 29) predictions;  masks: (S, V, H, W), or (V, H, W) when S = 1;  cams: the
    tracking views at full size  ->  poses (S, 29), E_S (S, V) at full size, joints (S, 17, 3),
    lost (S,) whether each frame was judged lost"""
    per_seq = masks if masks.dim() == 4 else masks[None]
    hyps = torch.cat([tracker.hypotheses(p[None], st.generator, st.previous) for p, st in zip(pose, states)])
    crops = tracker.crops(masks)
    fitted, _ = tracker.fit(hyps, masks, crops)
    new = fitted[tracker.best(fitted, masks)] if len(hyps) > len(pose) else fitted
    es = silhouette_error_at(tracker.model, new, cams, tracker.parts, masks)
    arms = tracks(tracker, "arm")
    searched = (("arm", settings.arm_search and arms), ("leg", settings.leg_search and tracks(tracker, "leg")))
    limbs = tuple(k for k, on in searched if on)
    if settings.end_hypotheses > 1 and tracker.dofset.stages and arms:
        new, es = refit_ends(tracker, new, es, per_seq, [st.generator for st in states], settings.end_hypotheses,
                             crops[:1])
    lost, limits = [], bounds(tracker.parts)
    for s, st in enumerate(states):
        views_seen = seen(per_seq[s])
        if sum(views_seen) < 2:                                          # blank: no one to fit
            new[s], es[s] = pose[s], silhouette_error_at(tracker.model, pose[s:s + 1], cams, tracker.parts,
                                                         per_seq[s])[0]
            lost.append(True)
            continue
        health = st.monitor.judge(float(es[s].mean()))
        candidate, recovering = None, not health.healthy   # another pose for the frame, kept if E_S is lower
        if recovering:
            candidate, _ = recover(tracker, pose[s:s + 1], st.previous, per_seq[s])
        elif limbs:
            candidate = folded_candidate(tracker, new[s:s + 1], per_seq[s], limbs)
            if candidate is not None:
                V = len(cams)                                  # the frame fit's crops, this sequence's rows
                mine = [(m[s * V:(s + 1) * V], o[s * V:(s + 1) * V]) for m, o in crops]
                candidate, _ = tracker.fit(candidate, per_seq[s], mine)
        if candidate is not None:
            candidate_es = silhouette_error_at(tracker.model, candidate, cams, tracker.parts, per_seq[s])[0]
            if float(candidate_es.mean()) < float(es[s].mean()):
                new[s], es[s] = candidate[0], candidate_es
                health = st.monitor.judge(float(candidate_es.mean()))
        if recovering:
            log.debug("E_S jumped x%.2f; recovery %s", health.ratio, "held" if health.healthy else "failed")
        unexplained_now = unexplained(es[s], views_seen, limits)
        st.since_limbs += 1
        if unexplained_now and st.since_limbs > LIMB_SEARCH_EVERY:     # its limbs searched again, now and then
            st.since_limbs = 0
            candidate = replaced_limbs(tracker, new[s:s + 1], per_seq[s])
            candidate_es = silhouette_error_at(tracker.model, candidate, cams, tracker.parts, per_seq[s])[0]
            log.debug("frame not explained: limbs searched again, E_S %.1f -> %.1f %%", 100 * float(es[s].mean()),
                      100 * float(candidate_es.mean()))
            if float(candidate_es.mean()) < float(es[s].mean()):
                new[s], es[s] = candidate[0], candidate_es
                health = st.monitor.judge(float(candidate_es.mean()))
                unexplained_now = unexplained(es[s], views_seen, limits)
        st.monitor.accept(health)
        st.previous = pose[s:s + 1].clone()
        lost.append(unexplained_now)
    return new, es, forward_kinematics(tracker.model, new).joints, lost


class TrackLog:
    """The frames tracked so far of one sequence, as a ``Track`` at any time."""

    def __init__(self, seq: Sequence, views: list[str], model: BodyModel, first_frame: int, config: dict):
        self.seq, self.views, self.model, self.first_frame, self.config = seq, list(views), model, first_frame, config
        self.kernels = kernels.backend() if str(config.get("device", "cpu")).startswith("cpu") else "torch"
        self.poses, self.joints, self.es, self.times, self.lost = [], [], [], [], []

    def add(self, pose: torch.Tensor, es: torch.Tensor, joints: torch.Tensor, seconds: float,
            lost: bool = False) -> None:
        """pose: (29,);  es: (V,);  joints: (17, 3) of the next frame; ``lost``: judged lost."""
        if lost:
            self.lost.append(self.first_frame + len(self.poses))
        self.poses.append(pose.detach().cpu())
        self.es.append(es.detach().cpu())
        self.joints.append(joints.detach().cpu())
        self.times.append(seconds)

    def __len__(self) -> int:
        return len(self.poses)

    def track(self) -> Track:
        sec = statistics.mean(self.times) if self.times else 0.0
        stack = lambda xs, shape: torch.stack(xs).double() if xs else torch.zeros(0, *shape)
        return Track(self.seq.name, self.views, self.seq.fps, self.model.shape, stack(self.poses, (29,)),
                     stack(self.joints, (17, 3)), stack(self.es, (len(self.views),)), self.first_frame, sec,
                     self.config, list(self.lost), self.kernels)


def track_sequence(seq: Sequence, views: list[str], config: TrackerConfig, init: str = "auto",
                   frames: range | None = None, device: str = "cpu", out_dir: str | Path | None = None,
                   save_every: int = 25, settings: PipelineConfig = PipelineConfig()) -> Track:
    """Track ``frames`` of the sequence in ``views`` (``config.dof`` "auto": the set of
    ``default_dof_set`` for that many views); with ``out_dir``, ``track.json`` is rewritten
    every ``save_every`` frames (less often once writing it takes long: ``io.track.Autosave``)
    and on any exit (Ctrl-C included), ``track.bvh`` at the end.
    ``settings``: the loop's (``PipelineConfig``)."""
    frames = frames if frames is not None else range(seq.num_frames)
    asked, config = config, config.resolved(len(views))      # initialize resolves for itself
    dtype = torch.float32
    cams = seq.cameras.select(views)
    first = seq.masks(frames[0], views)
    start = initialize(seq, views, asked, init, frames, first, dtype, device, settings.body_fit)
    model, pose = start.model, start.pose
    tracker = Tracker(model, cams, config, pose[0, :3].detach().cpu())
    cams_full = cams.to(dtype=dtype, device=device)
    states = [TrackState(torch.Generator().manual_seed(settings.seed))]
    log_ = TrackLog(seq, views, model, frames[0], dict(asdict(config), **asdict(settings), init=init, device=device,
                                                       views=list(views),
                                                       body_factors=start.body_factors,
                                                       pixels_per_metre=tracker.pixels_per_metre))
    progress = Progress(f"tracking {seq.name}", len(frames))
    autosave = Autosave(save_every)
    rest = seq.stream(frames[1:], views)  # read ahead on a thread, a few frames held at a time
    try:
        for n, f in enumerate(frames):
            t0 = time.perf_counter()
            masks = (first if n == 0 else next(rest)).to(device)
            pose, es, joints, lost = track_frame(tracker, cams_full, pose, masks, states, settings)
            log_.add(pose[0], es[0], joints[0], time.perf_counter() - t0, lost[0])
            progress(n + 1)
            if out_dir:
                autosave(lambda: write_track(out_dir, log_.track(), bvh=False))
    finally:
        rest.close()
        track = log_.track()
        if out_dir:
            write_track(out_dir, track, bvh=True)
    return track
