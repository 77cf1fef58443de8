"""``torchtrack bench``: the speed of the fit, in one process.

Every figure is a median over frames of one run, set against the plain per-hypothesis loop
(each hypothesis fitted alone, B = 1) as a ratio of hypotheses per second; the batched poses
are checked equal to the loop's (the reference path) within ``TOLERANCE``.

- fit: views 2/3/4 x iterations per scale 2/3/5 x hypotheses 1/16/64/256/1024, 2 scales,
  masks already read (what the paper timed); ms per frame and hypotheses/s (256 and 1024 at
  4 views x 3 iterations only unless ``--full``).
- sequences: S = 1/4/16 clips of the sequence with one hypothesis each, fitted in lockstep as
  one batch (``Tracker.fit`` with (S, V, H, W) masks), against fitting them one after another.
- init: E_S of 1..1024 poses at the coarsest level (what automatic initialization scores).
- select: choosing the best of K fitted hypotheses by coarse ranking with only the best
  ``FEW`` at full size (``Tracker.best(few=FEW)``) against full-size E_S of all K.
- frame: a whole tracking frame as ``torchtrack track`` runs it (``pipeline.track_frame``:
  hypotheses, fit, E_S, frame health, the folded-limb searches and the end-stage refit), 4
  views, the tracking defaults, for ``gait`` and the default DOF set (``auto``) of the paper's
  body, of the bending and of the articulated one (``--model``), each against ``gait``, in ``FRAME_ROUNDS``
  alternated rounds (``frame_rows``).

DOF set: ``gait`` unless asked (``--dof``), the legs' model. The whole body's (``body``)
batched and looped poses can differ by more than ``TOLERANCE``: a random
hypothesis clamped onto a joint limit (an ankle at 0.7 rad, a straight elbow) or along a
direction the silhouettes barely see (shoulder rotation of a straight arm) takes another path
on float32 rounding, so its check fails there although nothing is coupled across the batch.

Data: SEQ if given (the model sized and posed from its ground truth, the paper's protocol),
else a synthetic 4-view walk written to a temporary folder. The predictions of each frame
are the poses tracked with one hypothesis, so every configuration fits the same problems.
"""
from __future__ import annotations

import logging
import platform
import statistics
import tempfile
import time
from pathlib import Path

import torch

from torchtrack import pipeline
from torchtrack.checks import InputError
from torchtrack.fit.render import silhouette_error_at
from torchtrack.fit.tracker import Tracker, TrackerConfig
from torchtrack.io.sequence import Sequence
from torchtrack.search.init import from_groundtruth

log = logging.getLogger(__name__)

VIEW_ORDER = ("vr03", "vr13", "vr05", "vr07")   # the paper's Table 2 adds views in this order
VIEWS, ITERATIONS, HYPOTHESES, SEQUENCES = (2, 3, 4), (2, 3, 5), (1, 16, 64, 256, 1024), (1, 4, 16)
QUICK = dict(views=(4,), iterations=(3,), hypotheses=(1, 16, 64), sequences=(1, 4))
LARGE = 256   # by default batches this large are timed at 4 views x 3 iterations only (full: everywhere)
TOLERANCE = 1e-4
FEW = 4
CHECKED = 2                                      # hypotheses of each batch refitted alone
FRAME_ROUNDS = 3                                 # the frame table's alternated rounds


def _timed(fn):
    t0 = time.perf_counter()
    out = fn()
    return out, time.perf_counter() - t0


class Bench:
    """The shared setup: sequence, sized model, masks and predictions of ``frames`` frames."""

    def __init__(self, seq: Sequence, frames: int, device: str = "cpu", dof: str = "gait"):
        if seq.groundtruth is None:
            raise InputError(f"{seq.path}: bench needs a groundtruth.json (the model is sized from frame 0)")
        missing = [v for v in VIEW_ORDER if v not in seq.views]
        if missing:
            raise InputError(f"{seq.path}: bench needs views {', '.join(VIEW_ORDER)} (lacks {', '.join(missing)})")
        if seq.num_frames < frames:
            raise InputError(f"{seq.path}: has {seq.num_frames} frames, --frames asks for {frames}")
        self.seq, self.frames, self.device, self.dof = seq, frames, device, dof
        start = from_groundtruth(seq.groundtruth[0], device=device)
        self.model, self.start = start.model, start.pose
        self.masks = torch.stack(list(seq.stream(range(frames), list(VIEW_ORDER)))).to(device)  # (F, 4, H, W)
        self.gen = torch.Generator().manual_seed(0)
        # predictions: the poses tracked with one hypothesis, 4 views, 2 x 3
        tracker = self.tracker(4, 3)
        preds, pose = [], self.start
        for f in range(frames):
            preds.append(pose)
            pose, _ = tracker.fit(pose, self.masks[f])
        self.preds = torch.cat(preds)                                      # (F, 36)

    def tracker(self, views: int, iterations: int, hypotheses: int = 1) -> Tracker:
        cams = self.seq.cameras.select(list(VIEW_ORDER[:views]))
        return Tracker(self.model, cams, TrackerConfig(iterations=iterations, hypotheses=hypotheses, dof=self.dof),
                       self.start[0, :3].cpu())

    def fit_row(self, views: int, iterations: int, K: int) -> dict:
        """Batched fit of K hypotheses per frame against fitting each alone."""
        tr = self.tracker(views, iterations, K)
        n = max(1, min(self.frames, round(self.frames * 16 / max(K, 16))))
        batched, single, err = [], [], 0.0
        if K <= 64:
            tr.fit(tr.hypotheses(self.preds[:1], self.gen), self.masks[0, :views])  # warm-up
        for f in range(n):
            hyps = tr.hypotheses(self.preds[f:f + 1], self.gen)
            m = self.masks[f, :views]
            fitted, dt = _timed(lambda: tr.fit(hyps, m)[0])
            batched.append(dt)
            for i in sorted({0, K - 1})[:CHECKED]:                           # the reference path
                alone, dt1 = _timed(lambda: tr.fit(hyps[i:i + 1], m)[0])
                single.append(dt1)
                err = max(err, float((alone - fitted[i:i + 1]).abs().max()))
        ms, ms1 = 1000 * statistics.median(batched), 1000 * statistics.median(single)
        return dict(views=views, iterations=iterations, hypotheses=K, frames=n, ms_per_frame=round(ms, 2),
                    hypotheses_per_s=round(1000 * K / ms, 1), loop_ms_per_hypothesis=round(ms1, 2),
                    ratio=round(ms1 * K / ms, 2), max_pose_diff=err, equal=err <= TOLERANCE)

    def sequences_row(self, S: int) -> dict:
        """S clips (clip s starts s frames later) fitted in lockstep, one hypothesis each,
        against one after another; 4 views, 2 x 3."""
        tr = self.tracker(4, 3)
        n = min(4, self.frames)
        clip = lambda f: [(f + s) % self.frames for s in range(S)]
        tr.fit(self.preds[clip(0)], self.masks[clip(0)])                    # warm-up
        lock, loop, err = [], [], 0.0
        for f in range(n):
            idx = clip(f)
            fitted, dt = _timed(lambda: tr.fit(self.preds[idx], self.masks[idx])[0])
            lock.append(dt)
            t = 0.0
            for s, g in enumerate(idx):
                alone, dt1 = _timed(lambda: tr.fit(self.preds[g:g + 1], self.masks[g])[0])
                t += dt1
                err = max(err, float((alone - fitted[s:s + 1]).abs().max()))
            loop.append(t)
        ms, ms_loop = 1000 * statistics.median(lock), 1000 * statistics.median(loop)
        return dict(sequences=S, frames=n, ms_per_frame=round(ms, 2), sequence_frames_per_s=round(1000 * S / ms, 1),
                    one_after_another_ms=round(ms_loop, 2), ratio=round(ms_loop / ms, 2), max_pose_diff=err,
                    equal=err <= TOLERANCE)

    def init_row(self, K: int) -> dict:
        """E_S of K poses at the coarsest level, batched against one pose at a time."""
        tr = self.tracker(4, 3, K)
        factor = tr.levels[0].factor
        poses = tr.hypotheses(self.preds[:1], self.gen) if K > 1 else self.preds[:1]
        m = self.masks[0]
        score = lambda p: silhouette_error_at(self.model, p, tr.cams, tr.parts, m, factor)
        score(poses[:1])
        es, dt = _timed(lambda: score(poses))
        L = min(K, 16)
        singles, dt1 = _timed(lambda: torch.cat([score(poses[i:i + 1]) for i in range(L)]))
        err = float((singles - es[:L]).abs().max())
        return dict(hypotheses=K, ms=round(1000 * dt, 2), hypotheses_per_s=round(K / dt, 1),
                    loop_hypotheses_per_s=round(L / dt1, 1), ratio=round((K / dt) / (L / dt1), 2),
                    max_es_diff=err, equal=err <= TOLERANCE)

    def select_row(self, K: int) -> dict:
        """Choosing the best of K fitted hypotheses: coarse ranking (the best ``FEW`` at full
        size) against full-size E_S of all (what tracking uses)."""
        tr = self.tracker(4, 3, K)
        hyps = tr.hypotheses(self.preds[:1], self.gen)
        fitted, _ = tr.fit(hyps, self.masks[0])
        tr.best(fitted[:8], self.masks[0], FEW), tr.score(fitted[:8], self.masks[0])   # warm-up
        best, dt = _timed(lambda: int(tr.best(fitted, self.masks[0], FEW)[0]))
        full, dt_full = _timed(lambda: tr.score(fitted, self.masks[0]))
        return dict(hypotheses=K, ms=round(1000 * dt, 2), all_full_size_ms=round(1000 * dt_full, 2),
                    ratio=round(dt_full / dt, 2), same_choice=best == int(full.argmin()),
                    es_gap_percent=round(100 * float(full[best] - full.min()), 4))

    def frame_row(self, dof: str, body_model: str = "paper") -> dict:
        """``pipeline.track_frame`` with the tracking defaults, DOF set ``dof`` and the body
        ``body_model``, 4 views, each frame from the pose of the one before (as ``torchtrack
        track``), the first untimed."""
        cams = self.seq.cameras.select(list(VIEW_ORDER))
        config = TrackerConfig(dof=dof, body_model=body_model).resolved(len(cams))
        tracker = Tracker(self.model, cams, config, self.start[0, :3].cpu())
        cams = cams.to(dtype=self.model.dtype, device=self.device)
        settings = pipeline.PipelineConfig()
        states = [pipeline.TrackState(torch.Generator().manual_seed(settings.seed))]
        pose, times = self.start, []
        for f in range(self.frames):
            (pose, *_), dt = _timed(lambda: pipeline.track_frame(tracker, cams, pose, self.masks[f], states))
            times.append(dt)
        return dict(dof=config.dof, model=body_model, end_hypotheses=settings.end_hypotheses,
                    frames=self.frames - 1, ms_per_frame=round(1000 * statistics.median(times[1:]), 2))


#: The frame table's rows: (DOF set, body model).
FRAME_CONFIGS = (("gait", "paper"), ("auto", "paper"), ("auto", "bending"), ("auto", "articulated"))


def frame_rows(bench: Bench, rounds: int = FRAME_ROUNDS) -> list[dict]:
    """The frame table: ``Bench.frame_row`` of each of ``FRAME_CONFIGS``, alternated for
    ``rounds`` rounds (on a shared machine one round's ratio varies between runs); each
    row's ms/frame is the median of its rounds', ``x_gait`` the median of the rounds' ratios to
    ``gait``'s of the same round, ``x_gait_range`` their (min, max)."""
    runs = [[bench.frame_row(*c) for c in FRAME_CONFIGS] for _ in range(rounds)]      # (rounds, configs)
    rows = []
    for i in range(len(FRAME_CONFIGS)):
        mine = [run[i] for run in runs]
        ratios = [run[i]["ms_per_frame"] / run[0]["ms_per_frame"] for run in runs]
        rows.append(dict(mine[0], rounds=rounds,
                         ms_per_frame=round(statistics.median(r["ms_per_frame"] for r in mine), 2),
                         x_gait=round(statistics.median(ratios), 2), x_gait_range=(round(min(ratios), 2),
                                                                                   round(max(ratios), 2))))
    return rows


def run_bench(seq_path: str | Path | None = None, frames: int = 8, quick: bool = False, device: str = "cpu",
              full: bool = False, dof: str = "gait") -> dict:
    """All the rows (see the module docstring) as a JSON-ready dict, the fit of DOF set ``dof``
    (``auto``: the tracking default of each view count). By default hypotheses
    >= ``LARGE`` are timed at 4 views x 3 iterations only (a 1024-hypothesis fit is slow on
    a CPU core); ``full``: at every views x iterations cell."""
    grid = dict(views=VIEWS, iterations=ITERATIONS, hypotheses=HYPOTHESES, sequences=SEQUENCES)
    if quick:
        grid, frames = QUICK, min(frames, 4)
    with tempfile.TemporaryDirectory(prefix="torchtrack-bench-") as tmp:
        if seq_path is None:
            from torchtrack.synth.synthesize import synthesize
            log.info("bench: synthesizing a %d-frame 4-view walk", frames)
            seq_path = synthesize(Path(tmp) / "walk", frames=frames, views=list(VIEW_ORDER))
        seq = Sequence.open(seq_path)
        bench = Bench(seq, frames, device, dof)
    result = dict(sequence=str(seq_path), frames=frames, device=device, dof=dof, torch=torch.__version__,
                  threads=torch.get_num_threads(), machine=platform.machine(), processor=platform.processor(),
                  tolerance=TOLERANCE, fit=[], sequences=[], init=[], select=[])
    for v in grid["views"]:
        for it in grid["iterations"]:
            for K in grid["hypotheses"]:
                if K >= LARGE and not full and (v, it) != (4, 3):
                    continue
                result["fit"].append(row := bench.fit_row(v, it, K))
                log.info("fit: %d views, %d iterations, %d hypotheses: %.1f ms/frame, x%.1f the loop", v, it, K,
                         row["ms_per_frame"], row["ratio"])
    for S in grid["sequences"]:
        result["sequences"].append(row := bench.sequences_row(S))
        log.info("sequences: %d in lockstep: %.1f ms/frame, x%.1f one after another", S, row["ms_per_frame"],
                 row["ratio"])
    for K in grid["hypotheses"]:
        result["init"].append(bench.init_row(K))
        if K > 1:
            result["select"].append(bench.select_row(K))
    result["frame"] = frame_rows(bench)
    for row in result["frame"]:
        log.info("frame: %s (%s body): %.1f ms, x%.2f gait's (rounds %.2f-%.2f)", row["dof"], row["model"],
                 row["ms_per_frame"], row["x_gait"], *row["x_gait_range"])
    result["all_equal"] = all(r["equal"] for k in ("fit", "sequences", "init") for r in result[k])
    return result


def format_tables(r: dict) -> str:
    """The rows as Markdown tables."""
    ok = lambda row: ("yes" if row["equal"]
                      else f"NO ({row['max_pose_diff' if 'max_pose_diff' in row else 'max_es_diff']:.1e})")
    out = [f"torch {r['torch']}, {r['threads']} thread(s), {r['machine']}, device {r['device']}, "
           f"{r['frames']} frames of {Path(r['sequence']).name}; medians of one run", "",
           "| views | iterations | hypotheses | ms/frame | hypotheses/s | x loop | poses equal |",
           "|---|---|---|---|---|---|---|"]
    out += [f"| {x['views']} | {x['iterations']} | {x['hypotheses']} | {x['ms_per_frame']:.1f} | "
            f"{x['hypotheses_per_s']:.0f} | {x['ratio']:.1f} | {ok(x)} |" for x in r["fit"]]
    out += ["", "| sequences in one batch | ms/frame | sequence-frames/s | x one after another | poses equal |",
            "|---|---|---|---|---|"]
    out += [f"| {x['sequences']} | {x['ms_per_frame']:.1f} | {x['sequence_frames_per_s']:.0f} | {x['ratio']:.1f} | "
            f"{ok(x)} |" for x in r["sequences"]]
    out += ["", "| init: poses scored (coarse E_S) | ms | hypotheses/s | x loop | E_S equal |", "|---|---|---|---|---|"]
    out += [f"| {x['hypotheses']} | {x['ms']:.1f} | {x['hypotheses_per_s']:.0f} | {x['ratio']:.1f} | {ok(x)} |"
            for x in r["init"]]
    out += ["", "| select: best of K, coarse-ranked | ms | full-size E_S of all (ms) | x faster | same choice | "
            "E_S above the best (%) |",
            "|---|---|---|---|---|---|"]
    out += [f"| {x['hypotheses']} | {x['ms']:.1f} | {x['all_full_size_ms']:.1f} | {x['ratio']:.1f} | "
            f"{'yes' if x['same_choice'] else 'no'} | {x['es_gap_percent']:.3f} |" for x in r["select"]]
    out += ["", "| frame (track_frame, 4 views, defaults; medians of alternated rounds) | body | end-stage starts | "
            "ms/frame | x gait | x gait, rounds |", "|---|---|---|---|---|---|"]
    out += [f"| {x['dof']} | {x.get('model', 'paper')} | {x['end_hypotheses']} | {x['ms_per_frame']:.1f} | "
            f"{x['x_gait']:.2f} | {x['x_gait_range'][0]:.2f}-{x['x_gait_range'][1]:.2f} |" for x in r.get("frame", [])]
    return "\n".join(out) + "\n"
