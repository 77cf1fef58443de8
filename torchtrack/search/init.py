"""Initialization: the paper's protocol (§4.6, model sized and posed from ground truth) and
automatic initialization by hypothesis testing ("multiple different poses can be
hypothesized and tested"), batched.

Automatic: the silhouette centroids of all views are triangulated to place the body; then,
coarse stage, for each body height and heading (the direction the subject faces) of a grid a
few leg poses are rendered at the coarsest tracking level and scored by E_S; for the best
``KEEP`` (height, walking axis) pairs, each facing both ways along the axis, the full grid of
leg poses (hip and knee flexion of both legs, so either leg may be in front) is scored, and
its best hypotheses are refined by the tracker itself, each at a few forward torso leans; the
refined pose with the lowest E_S wins. A posture other than standing or walking (seated, on one
leg, leaning, arms raised) is then searched part by part (``any_posture``, ``search.posture``)
and replaces it where it explains the frame clearly better and tracks the first frames better.
The body's dimensions are then fitted to several frames (``fit_body``).
"""
from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field, replace

import numpy as np
import torch

from torchtrack.body.fit import pose_from_joints, shape_from_joints
from torchtrack.body.model import DOF_INDEX, BodyModel, DofSet, default_shape, initialization_model
from torchtrack.body.shape import ARM_DETAIL_MODELS, drop_shoulders, parameters_for, split_legs
from torchtrack.checks import InputError
from torchtrack.fit.tracker import Tracker, TrackerConfig
from torchtrack.geometry.camera import Cameras
from torchtrack.geometry.triangulation import silhouette_top, triangulate_centroid
from torchtrack.search.posture import PostureSearch
from torchtrack.search.scoring import CoarseScorer, leg_hypotheses
from torchtrack.search.shapefit import fit_shape, select_frames

log = logging.getLogger(__name__)

HEIGHTS = tuple(np.round(np.arange(1.50, 2.01, 0.05), 2))
HEADINGS = tuple(np.round(np.arange(8) * np.pi / 4, 4))   # the subject's heading (rz), searched
COARSE_HIP_FLEX, COARSE_KNEE_FLEX = (-0.3, 0.0, 0.3), (0.3,)   # the first, coarse stage
LEAN = (0.0, 0.08, 0.16)  # torso pitch forwards (rad) tried when refining
FIT_DOF = "full"
HEIGHT_SPREAD = 0.06      # heights searched around the one the silhouettes' top implies (m)
FIT_WORSE = 0.05          # E_S fraction by which a body fit may explain frame 0 worse before it is rejected
KEEP = 3                  # (height, heading) pairs of the coarse stage searched in full
AXIS_RIVAL = 0.03         # E_S fraction within which another axis's start is tracked against the best (``steadier``)
POSTURE_HEIGHTS = (1.55, 1.70, 1.85)   # body heights (m) of the posture search
POSTURE_GAIN = 0.05       # E_S fraction by which another posture must explain frame 0 better (any_posture)
RIVAL = 0.01              # E_S fraction within which a refined start of another height rivals the best one
#: The legs' length factors of the bodies the body fit also starts from (``fit_bodies``,
#: ``body.shape.split_legs``: the head's top kept, the trunk shorter or longer by as much).
LEG_SPLITS = (0.96, 1.04)
#: The shoulder joints' drop below the neck joint (of the height) of the body the body fit also
#: starts from (``fit_bodies``): in people they lie a few centimetres below the base of the neck;
#: mocap skeletons put their neck joint between them, as the anthropometric body has it (0).
SHOULDER_DROP = 0.03


@dataclass
class Initialization:
    """A sized model and its first pose (1, 36), with the E_S (mean over views) it scored and,
    when the body was fitted to the silhouettes, the factors applied ({name: factor}) and the
    mean E_S of the fitted frames' poses with the fitted body (``frames_es``; NaN when not
    fitted);  rivals: refined starts of the automatic search with bodies of other heights that
    explain frame 0 within ``RIVAL`` as well (``automatic``), which one frame cannot tell apart."""
    model: BodyModel
    pose: torch.Tensor
    es: float
    body_factors: dict | None = None
    frames_es: float = float("nan")
    rivals: list[Initialization] = field(default_factory=list)


def from_groundtruth(joints: torch.Tensor, dtype=torch.float32, device="cpu") -> Initialization:
    """Size the model from frame-0 joints and fit its pose to them. joints: (17, 3)"""
    if not torch.isfinite(joints).all(-1).sum() >= 10:
        raise InputError("groundtruth.json: frame 0 has too few known joints to size the model")
    try:
        shape = shape_from_joints(joints)
    except ValueError as e:
        raise InputError(f"groundtruth.json: cannot size the model from frame 0 ({e})") from None
    model = BodyModel(shape, dtype=dtype, device=device)
    return Initialization(model, pose_from_joints(model, joints[None].to(dtype)), float("nan"))


def _head_top(shape: dict[str, float]) -> float:
    """Top of the head above the floor when standing upright."""
    return shape["pelvis_height"] + shape["torso_length"] + shape["neck_to_head"] + shape["head_c"]


HEAD_TOP = _head_top(default_shape(1.0))   # of the body height


def standing_start(model: BodyModel, cams: Cameras, masks: torch.Tensor, config: TrackerConfig,
                   score: CoarseScorer, centre: torch.Tensor, heading: float, starts: int = 8) -> Initialization:
    """The best pose facing ``heading`` at ``centre``: the full leg grid scored at the coarse
    level, its ``starts`` best fitted by the tracker, each also at the forward leans of ``LEAN``
    (walkers lean forwards; the grid is upright), the lowest E_S at the finest level kept."""
    poses = leg_hypotheses(model, centre, heading)
    best = poses[torch.argsort(score.legs(model, centre, heading).to(poses.device))[:starts]]
    n = len(best)
    best = best.repeat(len(LEAN), 1)
    best[:, DOF_INDEX["ry"]] = torch.tensor(LEAN, dtype=best.dtype, device=best.device).repeat_interleave(n)
    tracker = Tracker(model, cams, config, centre.to(model.dtype))
    fitted, _ = tracker.fit(best, masks)
    es = tracker.score(fitted, masks)
    i = int(torch.argmin(es))
    return Initialization(model, fitted[i:i + 1], float(es[i]))


def automatic(cams: Cameras, masks: torch.Tensor, config: TrackerConfig, dtype=torch.float32, device="cpu",
              starts: int = 8, frame_masks=None, num_frames: int = 1) -> Initialization:
    """Hypothesize and test (see the module docstring). masks: (V, H, W) of the first frame.
    With ``frame_masks(i)`` (masks of the i-th frame) the heading is checked against the
    opposite one over the first frames (``steadier``), and so is a posture other than standing
    found by ``any_posture`` that explains the frame better (and, where that is taken, the
    search's best facing the other way within ``AXIS_RIVAL``), and then the best start along another
    walking axis where it explains the frame within ``AXIS_RIVAL`` as well (``_other_axis``), its
    posture searched alike. The search runs as the body
    ``body.model.initialization_model`` of ``config.body_model`` (the articulated body's
    clavicles at rest)."""
    config = replace(config, body_model=initialization_model(config.body_model))
    centre = triangulate_centroid(cams, masks)
    score = CoarseScorer(cams, masks, config, dtype, device)
    # the silhouettes' top gives the height; E_S alone confuses height with girth (a body whose
    # silhouette is wider than the average's was taken for a taller one)
    stature = silhouette_top(cams, masks, centre) / HEAD_TOP
    heights = ([h for h in HEIGHTS if abs(h - stature) <= HEIGHT_SPREAD]
               or [min(HEIGHTS, key=lambda h: abs(h - stature))])
    log.debug("init: silhouette top implies %.2f m; heights searched %s", stature, heights)
    coarse = []                                                   # (E_S, height, heading)
    for height in heights:
        model = BodyModel(default_shape(float(height)), dtype=dtype, device=device)
        es = [float(score.legs(model, centre, h, COARSE_HIP_FLEX, COARSE_KNEE_FLEX).min()) for h in HEADINGS]
        coarse += [(e, float(height), h) for e, h in zip(es, HEADINGS)]
    refined, kept = [], _kept_axes(coarse)
    for height, heading in kept:
        model = BodyModel(default_shape(height), dtype=dtype, device=device)
        refined.append(standing_start(model, cams, masks, config, score, centre, heading, starts))
        log.debug("init: height %.2f m, heading %.0f deg: E_S %.1f%% after refining", height,
                  np.degrees(heading), 100 * refined[-1].es)
    best = min(refined, key=lambda found: found.es)                 # the first of equals
    rivals = {}                                                     # height -> its best refined start
    for found in sorted(refined, key=lambda found: found.es):
        height = found.model.shape["height"]
        if found.es <= best.es + RIVAL and height != best.model.shape["height"] and height not in rivals:
            rivals[height] = found
    standing, other = best, _other_axis(refined, [heading for _, heading in kept])
    tracked = frame_masks is not None and num_frames > 1                   # the next frames can tell starts apart
    steadiest = lambda a, b: steadier(a, b, cams, frame_masks, num_frames, config)
    if tracked:
        heading = float(best.pose[0, DOF_INDEX["rz"]]) + np.pi
        best = steadiest(best, standing_start(best.model, cams, masks, config, score, centre, heading, starts))
    posed, backwards = any_posture(best, cams, masks, config, centre)
    if posed.es < best.es - POSTURE_GAIN:
        best = steadiest(best, posed) if tracked else posed
        if tracked and backwards is not None and backwards.es <= posed.es + AXIS_RIVAL:
            best = steadiest(best, backwards)
    if tracked and other is not None:
        posed, _ = any_posture(other, cams, masks, config, centre)
        best = steadiest(best, posed if posed.es < other.es - POSTURE_GAIN else other)
    if best is standing and rivals:
        best = replace(best, rivals=list(rivals.values()))
        log.info("init: bodies of %s m explain the frame within %.0f point(s) as well", ", ".join(
            f"{h:.2f}" for h in rivals), 100 * RIVAL)
    log.info("automatic initialization: height %.2f m, heading %.0f deg, E_S %.1f%%", best.model.shape["height"],
             np.degrees(float(best.pose[0, DOF_INDEX["rz"]])), 100 * best.es)
    return best


def any_posture(standing: Initialization, cams: Cameras, masks: torch.Tensor, config: TrackerConfig,
                centre: torch.Tensor) -> tuple[Initialization, Initialization | None]:
    """The posture search (``search.posture``) from a standing initialization: for its body,
    the standing pose among the search's starts (the search may refine it), and for bodies of
    each height of ``POSTURE_HEIGHTS`` more than 5 cm from it (the standing search's height comes from the
    silhouettes' top, which arms raised, a seat or a lean move); each body's poses fitted
    by the tracker, the lowest E_S kept (at the search's coarse level the limbs' placement
    varies more between heights than the height's own effect), and the lowest facing away from
    ``standing`` (a body facing backwards outlines much the same: two views of a real recording
    took it, and the next frames told). masks: (V, H, W) of the frame  ->  the best and the best
    facing the other way (None if no fit did).
    The caller keeps the result only where it explains the frame ``POSTURE_GAIN`` better than
    standing: the postures standing cannot reach gain 10 points or more on synthetic frames
    (experiments/init_any_pose.md), while on a real recording's masks a gain of 3 came with
    an arm taken into the torso's outline that the tracking then never found again."""
    best, facing = None, float(standing.pose[0, DOF_INDEX["rz"]])
    backwards = None                                              # the best facing the other way
    bodies = [standing.model] + [BodyModel(default_shape(h), dtype=standing.model.dtype, device=standing.model.device)
                                 for h in POSTURE_HEIGHTS if abs(h - standing.model.shape["height"]) > 0.05]
    for model in bodies:
        search = PostureSearch(model, cams, masks, config, centre)
        poses, es = search.fit(search.place(standing.pose.to(model.dtype), keep=model is standing.model))
        height = model.shape["height"]
        log.debug("init: posture search at %.2f m: E_S %.1f%%", height, 100 * float(es[0]))
        if best is None or float(es[0]) < best.es:
            best = Initialization(model, poses[:1], float(es[0]))
        away = (torch.cos(poses[:, DOF_INDEX["rz"]] - facing) < 0).nonzero()[:, 0]
        if len(away) and (backwards is None or float(es[away[0]]) < backwards.es):
            backwards = Initialization(model, poses[away[0]:away[0] + 1], float(es[away[0]]))
    return best, backwards


def _kept_axes(coarse: list[tuple[float, float, float]]) -> list[tuple[float, float]]:
    """The (height, heading) pairs refined: the ``KEEP`` best (height, walking axis) pairs of the
    coarse stage, then the best pairs of further axes until ``KEEP`` axes are among them, each
    facing both ways along its axis. coarse: (E_S, height, heading) triples. Facing and its
    opposite outline alike (the coarse grid tells them apart by noise), so the best pairs of
    headings alone are often twins, which can leave out the true heading's axis; and the
    searched heights' best pairs often share their axes (two views of a body leaning on one leg:
    two heights on one axis 110 deg from the true one, which was never refined)."""
    axis = lambda height, heading: (height, round(heading % np.pi, 3))
    ranked = sorted(coarse)
    pairs = list(dict.fromkeys(axis(h, d) for _, h, d in ranked))
    kept = pairs[:KEEP]
    axes = {a for _, a in kept}
    for pair in pairs[KEEP:]:
        if len(axes) >= KEEP:
            break
        if pair[1] not in axes:
            kept.append(pair)
            axes.add(pair[1])
    return [(h, d) for a in kept for _, h, d in ranked if axis(h, d) == a]


def _other_axis(refined: list[Initialization], headings: list[float]) -> Initialization | None:
    """The best refined start along another walking axis of the grid than the best start's, where
    it explains the first frame within ``AXIS_RIVAL`` as well: with two views a body balancing on
    one leg outlined better standing 90 deg away from its true heading (2 points), which the next
    frames told apart. refined: the starts refined from ``headings`` (grid values), in order
    ->  None where no other axis is that close."""
    axis = [round(h % np.pi, 3) for h in headings]
    first = min(range(len(refined)), key=lambda i: refined[i].es)             # the best, the first of equals
    others = [found for found, a in zip(refined, axis)
              if a != axis[first] and found.es <= refined[first].es + AXIS_RIVAL]
    return min(others, key=lambda found: found.es, default=None)


def steadier(a: Initialization, b: Initialization, cams: Cameras, frame_masks, num_frames: int,
             config: TrackerConfig, frames: int = 15) -> Initialization:
    """Of two initializations of frame 0, the one that tracks the first ``frames`` frames with
    the lower mean E_S. From one frame a body facing backwards with its legs exchanged outlines
    much the same; over a few frames the knees, which bend one way only, tell. On real masks a
    posture that explains frame 0 a little better may be one the next frames do not follow (an
    arm taken into the torso's outline). Initializations sharing a body model are tracked in
    one batch, others each alone."""
    count = min(frames, num_frames)
    groups = [[a, b]] if b.model is a.model else [[a], [b]]
    totals = []
    for group in groups:
        tracker = Tracker(group[0].model, cams, config, group[0].pose[0, :3].detach().cpu())
        p, total = torch.cat([x.pose for x in group]), 0.0
        for i in range(count):
            m = frame_masks(i).to(p.device)
            p, _ = tracker.fit(p, m)
            total = total + tracker.score(p, m)
        totals += (total / count).tolist()
    log.debug("over the first %d frames: mean E_S %.1f%% (heading %.0f deg) against %.1f%% (heading %.0f deg)", count,
              100 * totals[0], np.degrees(float(a.pose[0, DOF_INDEX["rz"]])), 100 * totals[1],
              np.degrees(float(b.pose[0, DOF_INDEX["rz"]])))
    return a if totals[0] <= totals[1] else b


def fit_body(start: Initialization, cams: Cameras, frame_masks, num_frames: int, config: TrackerConfig,
             girths: bool = True, first: int = 30, frames: int = 6, track=None) -> Initialization:
    """Fit the body's dimensions to the first frames; return the fitted body, or ``start`` when
    the fit explains frame 0 worse.

    start: an initialization of frame 0 (``automatic`` or ``from_groundtruth``);  frame_masks(i)
    -> (V, H, W) masks of the i-th frame to track (0 = the start's frame);  num_frames: frames
    available;  config: the tracking config as asked for, not ``resolved`` (which may turn a
    None ``shadows`` into False with two views);  girths: fit them too (else they follow the
    height the legs imply);  first, frames: the first ``first`` frames are tracked with the
    current body and shape and poses fitted jointly to ``frames`` of them (``select_frames``,
    ``torchtrack.search.shapefit``; one round: a second barely changes the lengths); a body
    model that gives forearms and hands their own factors (``body.shape.ARM_DETAIL_MODELS``)
    fits them too, on the same frames (frames added where the arms were clearest of the trunk
    moved the legs' fit and cost the ankles: experiments/shoulders_forearms.md). The fit runs as
    ``body.model.initialization_model`` of ``config``'s body (as ``automatic``);  track:
    how those frames are tracked, ``track(tracker, pose, frame_masks, count, num_frames)`` ->
    (count, 36) poses (the pipeline's hypotheses carried through time where the views are few,
    decided with the frames after them: one pose per frame swaps and strays with the legs there,
    and a shape fitted to such poses loses the body later), None: one pose fitted frame to frame.
    -> Initialization with the fitted body, its pose of frame 0, that pose's E_S and the factors
    applied. Rejected: ``start`` itself, when frame 0's E_S with the fitted body (``config``'s
    tracking) exceeds ``start.es`` by more than ``FIT_WORSE`` (a NaN ``start.es`` never rejects).

    The fit frees every DOF of all 14 parts (``FIT_DOF``): without arms the torso's length
    takes the arms' outline, without feet the calves grow to cover the shoes. The DOFs that
    ``config`` does not track stay frozen while tracking, so the pose handed on holds their mean
    over the fitted frames (a posture: neither one frame's values nor the initialization's
    upright ones), the tracked DOFs of frame 0, and is refitted with the tracked ones. The fit
    refines the heading between the 45 deg steps of the search where three views or more
    constrain it; with two it drifts, so there the searched heading is kept. The lower legs'
    floor-facing edges are dropped here whatever the views (``torchtrack.fit.shadows``) unless
    ``config.shadows`` is False. The rejection catches a fit that tips the torso over with two
    views, which the tracking, keeping the torso's pitch there, would not recover from."""
    arms = config.body_model in ARM_DETAIL_MODELS
    tracking = config = replace(config, body_model=initialization_model(config.body_model))
    config = replace(config, dof=FIT_DOF, hypotheses=1, shadows=config.shadows is not False)
    model, pose = start.model, start.pose
    reference = pose[0, :3].detach().cpu()
    indices = parameters_for(DofSet.named(config.dof).part_indices, girths, arms)
    count = min(first, num_frames)
    tracker = Tracker(model, cams, config, reference)
    if track is not None:
        poses = track(tracker, pose, frame_masks, count, num_frames)
    else:
        poses, p = [], pose
        for i in range(count):
            p, _ = tracker.fit(p, frame_masks(i).to(model.device))
            poses.append(p)
        poses = torch.cat(poses)
    chosen = select_frames(count, frames)
    chosen_masks = [frame_masks(i) for i in chosen]
    fit = fit_shape(model.shape, cams, chosen_masks, poses[chosen], config, indices,
                    reference, dtype=model.dtype, device=model.device)
    model = BodyModel(fit.shape, dtype=model.dtype, device=model.device)
    pose = fit.poses[:1]                                          # chosen[0] is frame 0
    log.info("body fitted to frames %s: %s", chosen, ", ".join(f"{k} x{v:.3f}" for k, v in fit.factors.items()))
    tracker = Tracker(model, cams, tracking, reference)
    frames_es = float(tracker.score(fit.poses, torch.stack(chosen_masks)).mean())
    first_pose = fit.poses.mean(0, keepdim=True)
    if len(cams) < 3:                     # two views: the fitted heading drifts, keep the searched one
        first_pose[:, DOF_INDEX["rz"]] = start.pose[:, DOF_INDEX["rz"]]
    first_pose[:, tracker.dofs] = pose[:, tracker.dofs]
    masks0 = frame_masks(0).to(model.device)
    first_pose, _ = tracker.fit(first_pose, masks0)
    es = float(tracker.score(first_pose, masks0)[0])
    log.debug("body fit: frame 0's E_S %.1f%% against %.1f%% before it", 100 * es, 100 * start.es)
    if es > start.es + FIT_WORSE:        # NaN start.es (no score to compare with): the fit is kept
        log.warning("body fit rejected: it explains frame 0 worse than the body it started from (E_S %.1f%% "
                    "against %.1f%%); tracking with that one", 100 * es, 100 * start.es)
        return start
    return Initialization(model, first_pose, es, fit.factors, frames_es)


def split_start(start: Initialization, factor: float) -> Initialization:
    """``start`` with the body of ``body.shape.split_legs`` (legs ``factor`` times as long, the
    head's top kept), its pelvis raised by as much as the legs' length grew; no rivals."""
    model = BodyModel(split_legs(start.model.shape, factor), dtype=start.model.dtype, device=start.model.device)
    pose = start.pose.clone()
    pose[:, DOF_INDEX["tz"]] += model.shape["pelvis_height"] - start.model.shape["pelvis_height"]
    return replace(start, model=model, pose=pose, rivals=[])


def fit_bodies(start: Initialization, cams: Cameras, frame_masks, num_frames: int, config: TrackerConfig,
               track=None) -> Initialization:
    """``fit_body`` of ``start``, of ``start`` with its legs longer and shorter and its trunk the
    other way (``LEG_SPLITS``, ``split_start``) and of each of its ``rivals``: the fitted body
    whose poses explain the fitted frames best (the lowest ``frames_es``; ``start``'s where no
    fit was kept); then that body's start is fitted once more with its shoulders ``SHOULDER_DROP``
    below the neck, kept where it explains its frames better still. The searched bodies have the
    anthropometric proportions, and the fit's rows hardly show where the hips lie between the
    knees and the head (inside the pelvis's outline), nor the shoulders' height (the arm's top
    is not outlined: higher shoulders and longer arms reach the same hands), so the fit keeps
    much of the body it starts from (a long-legged synthetic body fitted from the average split:
    its legs 2 cm short); fitted to six frames of a gait cycle, the right split and shoulders, and
    bodies a few centimetres apart in height, which explain one frame alike, tell themselves
    apart by a point of E_S or so. The arguments as ``fit_body``'s."""
    starts = [start] + [split_start(start, f) for f in LEG_SPLITS] + start.rivals
    named = lambda s: f"{s.model.shape['height']:.2f} m"
    names = [named(start)] + [f"{named(start)} with legs x{f}" for f in LEG_SPLITS] + [named(s) for s in start.rivals]
    fitted = [fit_body(replace(s, rivals=[]), cams, frame_masks, num_frames, config, track=track) for s in starts]
    kept = [f for f in fitted if not math.isnan(f.frames_es)] or fitted[:1]       # NaN: the fit rejected
    best = min(kept, key=lambda f: f.frames_es)
    log.info("bodies fitted from %s: the fitted frames' mean E_S %s; kept the one from %s", ", ".join(names),
             ", ".join(f"{100 * f.frames_es:.2f}%" for f in fitted), names[fitted.index(best)])
    chosen = starts[fitted.index(best)]
    model = BodyModel(drop_shoulders(chosen.model.shape, SHOULDER_DROP), dtype=chosen.model.dtype,
                      device=chosen.model.device)
    dropped = fit_body(replace(chosen, model=model, rivals=[]), cams, frame_masks, num_frames, config, track=track)
    better = not math.isnan(dropped.frames_es) and dropped.frames_es < best.frames_es
    log.info("with the shoulders %.2f of the height below the neck: the fitted frames' mean E_S %.2f%% (%s)",
             SHOULDER_DROP, 100 * dropped.frames_es, "kept" if better else "not kept")
    return dropped if better else best
