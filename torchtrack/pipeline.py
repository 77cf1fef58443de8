"""Tracking a whole sequence: initialization (and the body's dimensions), the per-frame loop
with multi-hypothesis selection or hypotheses carried through time and the written frame decided
later (``torchtrack.search.hypotheses``), frame health and recovery (``torchtrack.search.recovery``),
progress on stderr and progressive, atomic saving of ``track.json``."""
from __future__ import annotations

import logging
import statistics
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np
import torch

from torchtrack import kernels
from torchtrack.body.kinematics import forward_kinematics
from torchtrack.body.model import DOF_NAMES, LEG_JOINTS, NUM_DOFS, BodyModel, DofSet
from torchtrack.checks import InputError
from torchtrack.fit.render import silhouette_error_at
from torchtrack.fit.tracker import Tracker, TrackerConfig
from torchtrack.geometry.camera import Cameras
from torchtrack.io.sequence import Sequence
from torchtrack.io.track import Autosave, Track, write_track
from torchtrack.search.hypotheses import Decided, PathWindow, distinct, leg_points, proposals
from torchtrack.search.init import Initialization, automatic, fit_bodies, from_groundtruth
from torchtrack.search.limbs import folded_candidate, refit_ends, tracks
from torchtrack.search.posture import replaced_limbs
from torchtrack.search.recovery import HealthMonitor, bounds, recover, replaced, seen, unexplained

log = logging.getLogger(__name__)

LIMB_SEARCH_EVERY = 10    # frames: limbs (or, carrying hypotheses, the whole body) searched again at most this often
#: E_S fraction by which the whole body searched again must explain a frame better to restart the path:
#: bodies lost and found again gained 10-13 points on dev sequences, swapped legs at a crossing 2-3
RESTART_GAIN = 0.05
#: Carried hypotheses' pull on their legs at the coarse levels, a fraction of the data's stiffness
#: (``solver.prior_pull``); measured over two-view runs of both development sequences (tracks_through_time.md)
MOTION_PRIOR = 0.2


@dataclass(frozen=True)
class PipelineConfig:
    """Settings of the sequence loop around each frame's fit (``TrackerConfig`` holds the fit's).

    body_fit: with automatic initialization, fit the body's dimensions to the first frames'
    silhouettes (``search.init.fit_body``) instead of keeping the anthropometric body;
    arm_search, leg_search: after each frame's fit, re-search folded forearms and calves
    (``search.limbs``), with DOF sets that track them;  end_hypotheses: starts from which a staged
    set's last stage (``body``: head, arms, feet) is refitted after each frame's fit, the tracked
    pose and random perturbations of it (``search.limbs.refit_ends``); 1: not searched;
    seed: of each sequence's random generator (the fit's perturbed hypotheses, the end stage's starts);
    tracks: hypotheses carried from frame to frame (``search.hypotheses``), the written pose
    decided ``delay`` frames later over the path of the frames between; 1: the best of each
    frame is written at once; 0: by the views (``FEW_VIEWS_TRACKS`` with two views, else 1);
    motion_prior: carrying several, the weight of each start's pull on its own legs while it is
    fitted (``Tracker.fit``'s ``motion``), so that the readings the path chooses among stay apart.
    """
    body_fit: bool = True
    arm_search: bool = True
    leg_search: bool = True
    end_hypotheses: int = 1
    seed: int = 0
    tracks: int = 0
    delay: int = 15
    motion_prior: float = MOTION_PRIOR

    def tracks_for(self, views: int) -> int:
        """``tracks`` with 0 resolved for ``views`` tracking views."""
        return self.tracks or (FEW_VIEWS_TRACKS if views <= 2 else 1)

    def asked(self, config: TrackerConfig, views: int) -> TrackerConfig:
        """The fit's settings as asked for, with ``dof`` "auto" made ``CARRIED_DOF`` where
        hypotheses are carried through time (``TrackerConfig.resolved`` then does the rest)."""
        carried = config.dof == "auto" and self.tracks_for(views) > 1
        return replace(config, dof=CARRIED_DOF) if carried else config


FEW_VIEWS_TRACKS = 6   # hypotheses carried with two views, where the legs are ambiguous (README, Method)
#: The DOF set tracked by default where hypotheses are carried: the whole body, whose hip rotation and
#: torso orientation let one pose swap the legs with two views (``body.model.default_dof_set``)
CARRIED_DOF = "body"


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
               settings: PipelineConfig | None = None) -> Initialization:
    """The sized model and first pose of a sequence tracked over ``frames``: ``init`` is
    "groundtruth" (the paper's protocol) or "auto", which also fits the body's segment lengths
    to the first frames' silhouettes unless ``settings.body_fit`` is off (``search.init.fit_body``);
    where hypotheses are carried (few views) those frames are tracked as the sequence will be
    (``first_frames``) and the init's rival bodies fitted too (``fit_bodies``); the legs' DOFs that
    ``config``'s set does not track at rest (``legs_at_rest``). first_masks: (V, H, W) of ``frames[0]``;
    settings: the loop's (default ``PipelineConfig()``)."""
    settings = settings or PipelineConfig()
    if init == "groundtruth":
        if seq.groundtruth is None:
            raise InputError(f"{seq.path}: --init groundtruth needs a groundtruth.json")
        start = from_groundtruth(seq.groundtruth[frames[0]], dtype, device)
    elif init != "auto":
        raise InputError(f"--init {init!r}: expected 'auto' or 'groundtruth'")
    else:
        cams = seq.cameras.select(views)
        frame_masks = _read_once(seq, views, frames, first_masks)
        start = automatic(cams, first_masks, config, dtype, device, frame_masks=frame_masks, num_frames=len(frames))
        if settings.body_fit:                # hypotheses carried: the first frames tracked so, rival bodies fitted
            carried = settings.tracks_for(len(views)) > 1
            track = first_frames(settings, seq.fps, config.resolved(len(views))) if carried else None
            start = fit_bodies(start if carried else replace(start, rivals=[]), cams, frame_masks, len(frames),
                               config, track)
    return replace(start, pose=legs_at_rest(start.pose, config.resolved(len(views)).dof))


def _read_once(seq: Sequence, views: list[str], frames: range, first_masks: torch.Tensor):
    """The initialization's ``frame_masks(i)``: the masks of ``frames[i]`` (V, H, W) uint8 {0, 1},
    each read from disk once and kept bit-packed (1/8 of their size): the body fit's starts and the
    rival starts read the same first 30-45 frames several times, a 1080p PNG ~4 ms a view."""
    packed: dict[int, np.ndarray] = {}

    def frame_masks(i: int) -> torch.Tensor:
        if i == 0:
            return first_masks
        if i not in packed:
            packed[i] = np.packbits(seq.masks(frames[i], views).numpy(), axis=-1)
        return torch.from_numpy(np.unpackbits(packed[i], axis=-1, count=first_masks.shape[-1]))
    return frame_masks


def first_frames(settings: PipelineConfig, fps: float, config: TrackerConfig):
    """How the body fit tracks its first frames where hypotheses are carried (``fit_body``'s
    ``track``): ``track_paths`` with the fit's body and cameras, the tracking's ``config`` and a
    state of its own, ``settings.delay`` frames further where there are (so that the last ones
    are decided as the sequence's will be, not as a path's undecided end), the best path's poses
    of the first ``count`` frames.
    -> track(tracker, pose (1, 36), frame_masks, count, num_frames) -> (count, 36)"""
    def track(tracker: Tracker, pose: torch.Tensor, frame_masks, count: int, num_frames: int) -> torch.Tensor:
        states = [TrackState(torch.Generator().manual_seed(settings.seed), fps=fps)]
        tracker = Tracker(tracker.model, tracker.cams, config, pose[0, :3].detach().cpu())
        for i in range(min(count + settings.delay, num_frames)):
            track_paths(tracker, tracker.cams, pose, frame_masks(i).to(pose.device), states, settings)
        return torch.stack([d.pose for d in states[0].finish()[:count]])
    return track


#: The legs' DOFs (hips, knees, ankles of both sides)
LEG_DOFS = [i for i, n in enumerate(DOF_NAMES) if n[:2] in ("l_", "r_") and n[2:].split("_")[0] in LEG_JOINTS]


def legs_at_rest(pose: torch.Tensor, dof: str) -> torch.Tensor:
    """``pose`` with the legs' DOFs that the set ``dof`` does not track at 0 (hip ab/adduction and
    rotation: each leg in its sagittal plane; the ankle square). Held through the whole track, the
    start's values would be one moment's: a swing leg's rotation at the first frame turns every
    later knee bend sideways, which views from the front see (the paper's 7-DOF ``walk`` flexes
    legs in their sagittal planes). Sets that track every leg DOF keep the start as it is.
    pose: (B, 36) -> (B, 36)"""
    tracked = set(DofSet.named(dof).indices)
    held = [i for i in LEG_DOFS if i not in tracked]
    if not held:
        return pose
    out = pose.clone()
    out[:, held] = 0.0
    return out


@dataclass
class TrackState:
    """What the loop keeps of one sequence between frames: its frame-health reference, the pose
    before the current one (for the constant-velocity prediction) and, carrying several
    hypotheses (``PipelineConfig.tracks``), the M <= K kept ones (M, 36), the kept poses of the
    frame before they were fitted from (M, 36) and the undecided frames
    (``search.hypotheses.PathWindow``);  decided: the frames decided and not yet taken
    (``take``), in order;  fps: the sequence's frame rate."""
    generator: torch.Generator
    monitor: HealthMonitor = field(default_factory=HealthMonitor)
    previous: torch.Tensor | None = None
    fps: float = 30.0
    kept: torch.Tensor | None = None
    parents: torch.Tensor | None = None
    window: PathWindow | None = None
    decided: list[Decided] = field(default_factory=list)
    since_limbs: int = 10 ** 9            # frames since its limbs were last searched again (``LIMB_SEARCH_EVERY``)
    restarted: bool = False               # the frame's pose is the body searched anew (``recovery.replaced``)

    def take(self) -> list[Decided]:
        """The frames decided since the last call, oldest first."""
        out, self.decided = self.decided, []
        return out

    def finish(self) -> list[Decided]:
        """``take`` and then the undecided frames as the best path's (a sequence's end or an
        interruption: nothing tracked is left out)."""
        return self.take() + (self.window.flush() if self.window is not None else [])


def _limbs(tracker: Tracker, settings: PipelineConfig) -> tuple[str, ...]:
    """The folded limbs re-searched after each frame's fit."""
    searched = (("arm", settings.arm_search and tracks(tracker, "arm")),
                ("leg", settings.leg_search and tracks(tracker, "leg")))
    return tuple(k for k, on in searched if on)


def _checked(tracker: Tracker, cams: Cameras, start: torch.Tensor, previous: torch.Tensor | None,
             fitted: torch.Tensor, es: torch.Tensor, masks: torch.Tensor, crops: list, s: int,
             state: TrackState, limbs: tuple[str, ...], anew: bool = False
             ) -> tuple[torch.Tensor, torch.Tensor, bool, bool]:
    """One sequence's frame health on its fitted pose (``state.monitor``), and recovery where it
    failed (with ``anew``, where that fails too, the whole body searched again at most every
    ``LIMB_SEARCH_EVERY`` frames: ``recovery.replaced``, a restart of the path), else the folded
    limbs' re-search; then, for a frame the body cannot explain, its
    limbs searched again (``search.posture.replaced_limbs``, at most every ``LIMB_SEARCH_EVERY``
    frames); another pose is kept where its full-size E_S is lower. A blank frame keeps ``start``.

    start, previous: (1, 36) the pose the fit started from and the one before;  fitted: (1, 36);
    es: (V,) its E_S;  masks: (V, H, W);  crops: the frame fit's (``Tracker.crops``), sequence
    ``s``'s rows  ->  pose (36,), E_S (V,), judged lost, blank"""
    views_seen, state.restarted = seen(masks), False
    if sum(views_seen) < 2:                                              # blank: no one to fit
        return start[0], silhouette_error_at(tracker.model, start, cams, tracker.parts, masks)[0], True, True
    pose, monitor, limits = fitted[0], state.monitor, bounds(tracker.parts)
    health = monitor.judge(float(es.mean()))

    def take(candidate: torch.Tensor, restart: bool = False) -> None:
        """``candidate`` (1, 36) for the frame where its full-size E_S is lower (health judged again);
        ``restart``: it is the body searched anew (``TrackState.restarted``), kept only where its
        E_S is ``RESTART_GAIN`` lower."""
        nonlocal pose, es, health
        candidate_es = silhouette_error_at(tracker.model, candidate, cams, tracker.parts, masks)[0]
        log.debug("another pose for the frame: E_S %.1f -> %.1f %%", 100 * float(es.mean()),
                  100 * float(candidate_es.mean()))
        if float(candidate_es.mean()) < float(es.mean()) - (RESTART_GAIN if restart else 0.0):
            pose, es = candidate[0], candidate_es
            health = monitor.judge(float(candidate_es.mean()))
            state.restarted = restart

    if not health.healthy:
        take(recover(tracker, start, previous, masks)[0])
        log.debug("E_S jumped x%.2f; recovery %s", health.ratio, "held" if health.healthy else "failed")
        if anew and not health.healthy and state.since_limbs > LIMB_SEARCH_EVERY:
            state.since_limbs = 0
            before = float(es.mean())
            take(replaced(tracker, pose[None], masks), restart=True)
            log.debug("whole body searched again: E_S %.1f -> %.1f %% %s", 100 * before, 100 * float(es.mean()),
                      "(a restart)" if state.restarted else "(not kept)")
    elif limbs:
        candidate = folded_candidate(tracker, fitted, masks, limbs)
        if candidate is not None:
            V = len(cams)                                      # the frame fit's crops, this sequence's rows
            mine = [(m[s * V:(s + 1) * V], o[s * V:(s + 1) * V]) for m, o in crops]
            take(tracker.fit(candidate, masks, mine)[0])
    state.since_limbs += 1
    if unexplained(es, views_seen, limits) and state.since_limbs > LIMB_SEARCH_EVERY:
        state.since_limbs = 0
        take(replaced_limbs(tracker, pose[None], masks))
    lost = unexplained(es, views_seen, limits)
    monitor.accept(health)
    return pose, es, lost, False


def track_frame(tracker: Tracker, cams: Cameras, pose: torch.Tensor, masks: torch.Tensor,
                states: list[TrackState], settings: PipelineConfig = PipelineConfig()
                ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, list[bool]]:
    """One frame of S sequences of one rig and body, in lockstep (S = 1: one sequence):
    each sequence's hypotheses around its prediction (its own generator, so a sequence draws
    the same hypotheses alone or batched), one batched fit, the best of each by E_S; then each
    sequence's frame health, and recovery where it failed (``torchtrack.search.recovery``), else the
    folded limbs' re-search (``torchtrack.search.limbs``). A blank frame keeps the pose. A frame is
    lost when blank or when the body does not explain it (``recovery.unexplained``, the absolute
    judgement; the relative one only starts recovery). With several hypotheses carried through
    time (``settings.tracks_for(V)`` > 1) the frame goes to ``track_paths``. The frames decided
    are appended to each state's ``decided`` (here: this frame, at once).

    pose: (S, 36) predictions;  masks: (S, V, H, W), or (V, H, W) when S = 1;  cams: the
    tracking views at full size  ->  poses (S, 36), E_S (S, V) at full size, joints (S, 17, 3),
    lost (S,) whether each frame was judged lost"""
    if settings.tracks_for(len(cams)) > 1:
        return track_paths(tracker, cams, pose, masks, states, settings)
    per_seq = masks if masks.dim() == 4 else masks[None]
    hyps = torch.cat([tracker.hypotheses(p[None], st.generator, st.previous) for p, st in zip(pose, states)])
    crops = tracker.crops(masks)
    fitted, _ = tracker.fit(hyps, masks, crops)
    new = fitted[tracker.best(fitted, masks)] if len(hyps) > len(pose) else fitted
    es = silhouette_error_at(tracker.model, new, cams, tracker.parts, masks)
    if settings.end_hypotheses > 1 and tracker.dofset.stages and tracks(tracker, "arm"):
        new, es = refit_ends(tracker, new, es, per_seq, [st.generator for st in states], settings.end_hypotheses,
                             crops[:1])
    lost, limbs = [], _limbs(tracker, settings)
    for s, st in enumerate(states):
        new[s], es[s], lost_s, blank = _checked(tracker, cams, pose[s:s + 1], st.previous, new[s:s + 1], es[s],
                                                per_seq[s], crops, s, st, limbs)
        if not blank:
            st.previous = pose[s:s + 1].clone()
        lost.append(lost_s)
    joints = forward_kinematics(tracker.model, new).joints
    for s, st in enumerate(states):
        st.decided.append(Decided(new[s], es[s], joints[s], lost[s]))
    return new, es, joints, lost


def track_paths(tracker: Tracker, cams: Cameras, pose: torch.Tensor, masks: torch.Tensor,
                states: list[TrackState], settings: PipelineConfig
                ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, list[bool]]:
    """``track_frame`` carrying K = ``settings.tracks_for(V)`` hypotheses per sequence
    (``search.hypotheses``): each kept one and it with its legs swapped, S x 2K starts fitted in
    one batch, each start's legs pulled towards it at the coarse levels (``motion_prior``); frame
    health, recovery (and the whole body searched again where it fails) and the limbs' searches on
    each sequence's lowest-E_S fit; the K cheapest distinct by path cost kept (a body searched anew
    always, as a restart of the path) and pushed to the sequence's ``PathWindow``, which appends
    the frames it decides to ``decided``. A blank frame keeps the hypotheses.

    The arguments as ``track_frame`` (``pose`` starts a sequence's hypotheses on its first
    frame)  ->  per sequence its cheapest kept hypothesis now: poses (S, 36), E_S (S, V),
    joints (S, 17, 3), lost (S,)"""
    K = settings.tracks_for(len(cams))
    N = 2 * K
    per_seq = masks if masks.dim() == 4 else masks[None]
    for s, st in enumerate(states):
        if st.kept is None:
            st.kept, st.parents, st.window = pose[s:s + 1], pose[s:s + 1], PathWindow(settings.delay, st.fps)
    starts, origins = zip(*(proposals(tracker, st.kept, st.parents, N, st.generator) for st in states))
    starts = torch.cat(starts)                                                     # (S N, 36)
    crops = tracker.crops(masks)
    fitted, _ = tracker.fit(starts, masks, crops, settings.motion_prior)
    es = silhouette_error_at(tracker.model, fitted, cams, tracker.parts, masks)    # (S N, V)
    best = [s * N + int(es[s * N:(s + 1) * N].mean(-1).argmin()) for s in range(len(states))]
    if settings.end_hypotheses > 1 and tracker.dofset.stages and tracks(tracker, "arm"):
        fitted[best], es[best] = refit_ends(tracker, fitted[best], es[best], per_seq, [st.generator for st in states],
                                            settings.end_hypotheses, crops[:1])
    limbs, limits = _limbs(tracker, settings), bounds(tracker.parts)
    blank, lost = [], [False] * len(fitted)
    for s, (st, b) in enumerate(zip(states, best)):
        k = origins[s][b - s * N]                                  # the kept hypothesis it was fitted from
        parent = st.parents[k:k + 1]
        fitted[b], es[b], lost[b], is_blank = _checked(tracker, cams, starts[b:b + 1], parent, fitted[b:b + 1],
                                                       es[b], per_seq[s], crops, s, st, limbs, anew=True)
        blank.append(is_blank)
    joints = forward_kinematics(tracker.model, fitted).joints
    out = []
    for s, st in enumerate(states):
        rows = slice(s * N, (s + 1) * N)
        if blank[s]:                                  # the kept hypotheses stay, each judged lost
            es_kept = silhouette_error_at(tracker.model, st.kept, cams, tracker.parts, per_seq[s])
            j_kept = forward_kinematics(tracker.model, st.kept).joints
            nodes = [Decided(st.kept[k], es_kept[k], j_kept[k], True) for k in range(len(st.kept))]
            st.decided += st.window.push(es_kept.mean(-1).double().cpu().numpy(), leg_points(j_kept), nodes)
            out.append(nodes[0])
            continue
        seen_s = seen(per_seq[s])
        for n in range(rows.start, rows.stop):
            if n != best[s]:
                lost[n] = unexplained(es[n], seen_s, limits)
        points = leg_points(joints[rows])
        es_mean = es[rows].mean(-1).double().cpu().numpy()
        restart = np.zeros(N, bool)
        restart[best[s] - rows.start] = st.restarted
        keep = distinct(st.window.costs(es_mean, points, restart), points, K)
        if st.restarted and best[s] - rows.start not in keep:       # the body searched anew: kept
            keep = keep[:K - 1] + [best[s] - rows.start]
        nodes = [Decided(fitted[rows.start + k], es[rows.start + k], joints[rows.start + k], lost[rows.start + k])
                 for k in keep]
        st.decided += st.window.push(es_mean[keep], points[keep], nodes, restart[keep])
        st.kept, st.parents = fitted[rows][keep].clone(), st.kept[[origins[s][k] for k in keep]]
        out.append(nodes[0])
    return (torch.stack([d.pose for d in out]), torch.stack([d.es for d in out]), torch.stack([d.joints for d in out]),
            [d.lost for d in out])


class TrackLog:
    """The frames tracked so far of one sequence, as a ``Track`` at any time."""

    def __init__(self, seq: Sequence, views: list[str], model: BodyModel, first_frame: int, config: dict):
        self.seq, self.views, self.model, self.first_frame, self.config = seq, list(views), model, first_frame, config
        self.kernels = kernels.backend() if str(config.get("device", "cpu")).startswith("cpu") else "torch"
        self.poses, self.joints, self.es, self.times, self.lost = [], [], [], [], []

    def add(self, pose: torch.Tensor, es: torch.Tensor, joints: torch.Tensor, seconds: float,
            lost: bool = False) -> None:
        """pose: (36,);  es: (V,);  joints: (17, 3) of the next frame; ``lost``: judged lost."""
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
        return Track(self.seq.name, self.views, self.seq.fps, self.model.shape, stack(self.poses, (NUM_DOFS,)),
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
    asked = settings.asked(config, len(views))
    config = asked.resolved(len(views))                      # initialize resolves for itself
    dtype = torch.float32
    cams = seq.cameras.select(views)
    first = seq.masks(frames[0], views)
    start = initialize(seq, views, asked, init, frames, first, dtype, device, settings)
    model, pose = start.model, start.pose
    tracker = Tracker(model, cams, config, pose[0, :3].detach().cpu())
    cams_full = cams.to(dtype=dtype, device=device)
    states = [TrackState(torch.Generator().manual_seed(settings.seed), fps=seq.fps)]
    log_ = TrackLog(seq, views, model, frames[0], dict(asdict(config), **asdict(settings), init=init, device=device,
                                                       views=list(views),
                                                       body_factors=start.body_factors,
                                                       pixels_per_metre=tracker.pixels_per_metre))
    progress = Progress(f"tracking {seq.name}", len(frames))
    autosave = Autosave(save_every)
    rest = seq.stream(frames[1:], views)  # read ahead on a thread, a few frames held at a time
    times = []                            # seconds of the frames tracked and not yet written
    add = lambda d: log_.add(d.pose, d.es, d.joints, times.pop(0) if times else 0.0, d.lost)
    try:
        for n, f in enumerate(frames):
            t0 = time.perf_counter()
            masks = (first if n == 0 else next(rest)).to(device)
            pose, *_ = track_frame(tracker, cams_full, pose, masks, states, settings)
            times.append(time.perf_counter() - t0)
            for d in states[0].take():
                add(d)
            progress(n + 1)
            if out_dir:
                autosave(lambda: write_track(out_dir, log_.track(), bvh=False))
    finally:
        rest.close()
        for d in states[0].finish():      # the undecided frames as their best path's
            add(d)
        track = log_.track()
        if out_dir:
            write_track(out_dir, track, bvh=True)
    return track
