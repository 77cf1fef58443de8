"""Command line: ``torchtrack demo | synth | track | evaluate | view | experiment | bench | masks | calib | export``
(README, Commands).

Exit codes: 0 success, 2 bad input (one line on stderr naming the file or option),
1 internal error, 130 interrupted (what was computed is saved first).
"""
from __future__ import annotations

import argparse
import errno
import json
import logging
import math
import os
import signal
import sys
import threading
from dataclasses import replace
from pathlib import Path

from torchtrack.body.model import DOF_SETS, MODELS
from torchtrack.checks import InputError
from torchtrack.fit.tracker import TrackerConfig
from torchtrack.geometry.pyramid import PERSON_PX, finest_level
from torchtrack.geometry.hull import DEFAULT_FRAMES
from torchtrack.io.outputs import WriteError, claim_folder, file_target
from torchtrack.io.sequence import DEFAULT_VIEWS
from torchtrack.pipeline import PipelineConfig
from torchtrack.search.limbs import LIMBS
from torchtrack.synth.gait import PRESETS as GAIT_PRESETS
from torchtrack.synth.synthesize import BUILDS

log = logging.getLogger("torchtrack")


def _add_tracker_options(p: argparse.ArgumentParser) -> None:
    """The fit's (``TrackerConfig``) and the loop's (``PipelineConfig``) options; their defaults are
    the dataclasses' (``_tracker_config`` and ``_pipeline_config`` build them back)."""
    fit, loop = TrackerConfig, PipelineConfig
    p.add_argument("--views", help=f"comma-separated views (default {','.join(DEFAULT_VIEWS)} when present, else all)")
    p.add_argument("--init", default="auto", choices=["auto", "groundtruth"],
                   help="auto: hypothesize and test poses; groundtruth: size and pose from frame A (paper's protocol)")
    for flag, kind, default, text in (
            ("--scales", int, fit.scales, "pyramid levels, a factor 2 apart"),
            ("--iterations", int, fit.iterations, "Gauss-Newton iterations per level"),
            ("--window", int, fit.window, "half-length in pixels of the edge search along each normal"),
            ("--spacing", float, fit.spacing, "pixels between contour samples at every level"),
            ("--seed", int, loop.seed, "seed of the random hypotheses and perturbations")):
        p.add_argument(flag, type=kind, default=default, help=f"{text} (default {default})")
    p.add_argument("--finest", default="auto",
                   help="resolution of the finest level relative to the images: 1, 0.5, 0.25 or 0.125; auto "
                        f"(default): the lowest at which the person stays {PERSON_PX} px tall in every view (1 for "
                        "people of that size or smaller)")
    p.add_argument("--no-ambiguity", action="store_true", help="switch off ambiguous-edge de-weighting")
    p.add_argument("--keep-soles", action="store_true",
                   help="also fit the lower legs' edges that face the floor (dropped by default: background "
                        "subtraction keeps the feet's shadows there); for masks without shadows")
    p.add_argument("--dof", default=fit.dof, choices=("auto",) + DOF_SETS,
                   help="walk: the paper's 7 DOFs; gait: walk + hip ab/adduction; gait_feet: gait + ankles and "
                        "feet; gait_rot: gait + hip rotation; legs: gait_rot + ankles and feet; body: the whole body "
                        "(torso orientation, head, shoulders, elbows, ankles besides the legs; trunk and legs solved "
                        "first, then the rest given them); full: every DOF the --model moves, 15 parts; auto "
                        "(default): body, but gait_feet with two views and --tracks 1")
    p.add_argument("--model", default=fit.body_model, choices=MODELS,
                   help="the body: paper: the paper's rigid torso; bending: a trunk that bends at the lumbar joint "
                        "(freed with the trunk in body and full); articulated: bending, with shoulders that move "
                        "(clavicles, freed with the arms) and forearms and hands of their own in the body fit "
                        "(default %(default)s)")
    p.add_argument("--residual", default=fit.residual, choices=["line", "point"],
                   help="line: distance along the normal (default); point: the paper's two rows per edgel")
    p.add_argument("--hypotheses", type=int, default=fit.hypotheses,
                   help="poses fitted in parallel per frame, the best E_S kept: 1 (default) the previous pose; "
                        "2 adds the constant-velocity prediction (from the second frame on; the legs swapped in "
                        "the first); 3 adds the legs swapped; each more adds a random perturbation of it")
    p.add_argument("--end-spacing", type=float, default=fit.end_spacing,
                   help="pixels between the contour samples of a staged DOF set's last stage (body: head, arms, "
                        "hands, feet) at the finest level (default %(default)s; 3 is faster, a little less "
                        "accurate)")
    for limb, grid in (("arm", "the forearm over shoulder rotation x elbow flexion, else the whole arm"),
                       ("leg", "the calf over knee flexion, else hip x knee flexion")):
        joint = LIMBS[limb].joint.replace("_flex", "")
        p.add_argument(f"--no-{limb}-search", action="store_true",
                       help=f"switch off re-searching a folded {limb} ({joint} flexed {LIMBS[limb].folded} rad or "
                            f"more) by E_S after each frame's fit: {grid}")
    p.add_argument("--end-hypotheses", type=int, default=loop.end_hypotheses,
                   help="with a staged DOF set (body): K starts for the head, arms and feet after each frame's "
                        "fit, the tracked pose and K-1 random perturbations of it refitted at the coarsest level; "
                        "the best E_S is kept; 1 (default): no search")
    p.add_argument("--tracks", type=int, default=loop.tracks,
                   help="pose hypotheses carried from frame to frame (each also tried with its legs swapped), the "
                        "written pose decided --delay frames later by the best path; 1: the best of each frame; 0 "
                        "(default): 6 with two views (--dof auto then tracks body), else 1")
    p.add_argument("--delay", type=int, default=loop.delay,
                   help="frames the decision among --tracks hypotheses waits for (default %(default)s)")
    p.add_argument("--motion-prior", type=float, default=loop.motion_prior,
                   help="with --tracks above 1: each hypothesis' legs pulled towards its start at the coarse levels, "
                        "a fraction of the data's stiffness, so that a start keeps its reading of the legs "
                        "(default %(default)s; 0: the paper's free fit)")
    p.add_argument("--no-body-fit", action="store_true",
                   help="with --init auto: keep the anthropometric body of the best height instead of fitting "
                        "its dimensions to the first frames' silhouettes")
    p.add_argument("--device", default="cpu", help="cpu (default) or cuda")
    p.add_argument("--frames", help="A:B, the frames to track, Python-style: A or B may be empty or negative "
                                    "(-30: the last 30); one frame A alone (default all)")


SPACING = (0.5, 64.0)    # pixels between contour samples that --spacing and --end-spacing may ask for
MOST_ITERATIONS = 100    # Gauss-Newton iterations per level that --iterations may ask for


def _tracker_config(args) -> TrackerConfig:
    for name in ("scales", "iterations", "hypotheses", "end_hypotheses", "window"):
        if getattr(args, name) < 1:
            raise InputError(f"--{name.replace('_', '-')}: must be at least 1, got {getattr(args, name)}")
    for name in ("spacing", "end_spacing"):
        if not getattr(args, name) > 0:
            raise InputError(f"--{name.replace('_', '-')}: must be a positive number of pixels, got "
                             f"{getattr(args, name)}")
        if not SPACING[0] <= getattr(args, name) <= SPACING[1]:   # closer samples the same edgels; farther, none
            raise InputError(f"--{name.replace('_', '-')} {getattr(args, name)}: contour samples lie "
                             f"{SPACING[0]:g} to {SPACING[1]:g} pixels apart")
    if args.iterations > MOST_ITERATIONS:
        raise InputError(f"--iterations {args.iterations}: at most {MOST_ITERATIONS} per level (the fit "
                         f"converges within a few; each frame would take minutes)")
    return TrackerConfig(scales=args.scales, iterations=args.iterations, finest=_finest(args.finest),
                         window=args.window, ambiguity=not args.no_ambiguity, dof=args.dof, residual=args.residual,
                         hypotheses=args.hypotheses, spacing=args.spacing, end_spacing=args.end_spacing,
                         shadows=False if args.keep_soles else None, body_model=args.model)


def _finest(text: str) -> float:
    """``--finest``: 1, 0.5, 0.25 or 0.125; "auto" reads 1 here and is resolved by ``cmd_track``
    from the sequence (``_finest_for``)."""
    if text == "auto":
        return 1.0
    try:
        finest = float(text)
    except ValueError:
        finest = None
    if finest not in (1.0, 0.5, 0.25, 0.125):
        raise InputError(f"--finest: must be 1, 0.5, 0.25, 0.125 (the pyramid halves) or auto, got {text}")
    return finest


def _finest_for(seq, views: list[str], frames: range) -> float:
    """``--finest auto``: ``pyramid.finest_level`` of ``LEVEL_FRAMES`` frames spread over ``frames``
    (a mask that cannot be read is left out here and reported where the tracking reaches it)."""
    import torch
    sample = []
    for f in frames[:: max(1, -(-len(frames) // LEVEL_FRAMES))]:
        try:
            sample.append(seq.masks(f, views))
        except InputError:
            pass
    return finest_level(torch.stack(sample), PERSON_PX) if sample else 1.0


COARSEST_PX = 16       # the coarsest pyramid level keeps at least this many pixels on the image's shorter side
LEVEL_FRAMES = 5       # frames spread over the tracked ones that --finest auto reads the person's size from


def _check_scales(config: TrackerConfig, size: tuple[int, int]) -> None:
    """InputError unless the pyramid's coarsest level of an image of ``size`` (H, W) keeps
    ``COARSEST_PX`` pixels on its shorter side (a person there is a few pixels tall already)."""
    short = min(size) * config.levels()[0]
    if short < COARSEST_PX:
        most = max(1, 1 + int(math.floor(math.log2(min(size) * config.finest / COARSEST_PX))))
        raise InputError(f"--scales {config.scales}: the coarsest level of these {size[1]}x{size[0]} images would be "
                         f"{short:.0f} px on its shorter side (at least {COARSEST_PX}); at most --scales {most} "
                         f"with --finest {config.finest:g}")


def _pipeline_config(args) -> PipelineConfig:
    for name in ("tracks", "delay", "motion_prior"):
        if getattr(args, name) < 0:
            raise InputError(f"--{name.replace('_', '-')}: must be at least 0, got {getattr(args, name)}")
    return PipelineConfig(body_fit=not args.no_body_fit, arm_search=not args.no_arm_search,
                          leg_search=not args.no_leg_search, end_hypotheses=args.end_hypotheses, seed=args.seed,
                          tracks=args.tracks, delay=args.delay, motion_prior=args.motion_prior)


def _check_device(name: str) -> str:
    import torch
    try:
        dev = torch.device(name)
    except RuntimeError:
        raise InputError(f"--device {name!r}: expected cpu or cuda[:N]") from None
    if dev.type not in ("cpu", "cuda"):
        raise InputError(f"--device {name!r}: expected cpu or cuda[:N]")
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise InputError(f"--device {name}: CUDA is not available in this PyTorch build or machine")
    if dev.type == "cuda" and (dev.index or 0) >= torch.cuda.device_count():
        raise InputError(f"--device {name}: this machine has {torch.cuda.device_count()} CUDA device(s)")
    return name


def cmd_track(args) -> int:
    from torchtrack.io.sequence import Sequence
    from torchtrack.pipeline import parse_frames, track_sequence
    seq = Sequence.open(args.seq)
    views = seq.parse_views(args.views)
    config = _tracker_config(args)
    frames = parse_frames(args.frames, seq.num_frames)
    if args.finest == "auto":
        config = replace(config, finest=_finest_for(seq, views, frames))
        if config.finest < 1.0:
            log.info("finest level 1/%d (--finest auto): the person is at least %d px tall there in every view",
                     round(1 / config.finest), PERSON_PX)
    _check_scales(config, seq.canvas(views))
    device = _check_device(args.device)
    settings = _pipeline_config(args)
    _check_hypotheses(config, settings, seq.canvas(views), len(views))
    with claim_folder(args.out) as out:   # only once every option is known to be good: no empty folder on bad input
        log.info("tracking %s: frames %d-%d, views %s, %s DOFs", seq.path, frames[0], frames[-1], ",".join(views),
                 config.dof)
        files = [file_target(out / "track.json"), file_target(out / "track.bvh")]   # a folder there: now, not after
        before = [_stamp(f) for f in files]
        try:
            track = track_sequence(seq, views, config, args.init, frames, device, out, settings=settings)
        except KeyboardInterrupt:
            log.warning("interrupted: %s", _written(files, before))
            return 130
        except WriteError:
            raise                                    # it says what was kept
        except InputError as e:                      # e.g. a mask that cannot be read, mid-sequence
            raise InputError(f"{e}; {_written(files, before)}") from None
    log.info("%d frames, %.1f ms/frame, E_S %.1f%% (tracking views); wrote %s and %s", track.num_frames,
             1000 * track.seconds_per_frame, 100 * float(track.es.mean()), out / "track.json", out / "track.bvh")
    from torchtrack.search.recovery import bounds, lost_report
    report = lost_report(track.es, track.lost, track.views, track.first_frame, bounds(track.parts))
    if report:
        log.warning("%s", report)                       # the closing line: lost frames and the likely cause
    return 0


def _stamp(path: Path) -> tuple | None:
    """What identifies one version of a file (every write replaces it: a new inode), None if absent."""
    try:
        st = path.stat()
    except OSError:
        return None
    return st.st_ino, st.st_mtime_ns


def _written(files: list[Path], before: list) -> str:
    """What an interrupted ``track`` wrote: ``files`` (track.json, track.bvh) whose ``_stamp``
    changed since ``before``, with the frames track.json holds, or that nothing was."""
    new = [f for f, b in zip(files, before) if _stamp(f) != b]
    if not new:
        earlier = [str(f) for f, b in zip(files, before) if b is not None]
        return "nothing was written (it stopped before the first frame was tracked)" + (
            f"; {' and '.join(earlier)} {'is' if len(earlier) == 1 else 'are'} from an earlier run" if earlier else "")
    try:
        frames = len(json.loads(files[0].read_text())["poses"]) if files[0] in new else None
    except (OSError, ValueError, KeyError, TypeError):
        frames = None
    where = " and ".join(str(f) for f in new)
    if frames == 0:
        return f"no frame was tracked yet; {where} {'holds' if len(new) == 1 else 'hold'} an empty track"
    done = "what was tracked so far" if frames is None else f"the {frames} frame{'s' * (frames != 1)} tracked so far"
    return f"{done} {'is' if frames == 1 else 'are'} in {where}"


#: Bytes a fit's batch holds per hypothesis and per pixel of each view's pyramid (its levels' H x W
#: summed): peak RSS of ``track --init groundtruth`` with 1, 64, 256 and 1024 hypotheses on 4 views of
#: 640x486 at 2 scales grew 0.13-0.28 bytes per such pixel and hypothesis (experiments/bad_inputs.md); with a margin.
BYTES_PER_PYRAMID_PIXEL = 0.4
MEMORY_SHARE = 0.8      # of the memory available that the hypotheses may take


def _check_hypotheses(config: TrackerConfig, settings: PipelineConfig, size: tuple[int, int], views: int) -> None:
    """InputError if ``--hypotheses`` (or ``--end-hypotheses``) would need more memory than is
    available (``BYTES_PER_PYRAMID_PIXEL`` per hypothesis, view and pyramid pixel)."""
    from torchtrack.commands.experiments import available_memory
    memory = available_memory()
    if memory is None:                    # no MemAvailable: the machine's memory
        try:
            memory = os.sysconf("SC_PHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
        except (ValueError, OSError):
            return
    pixels = views * sum(size[0] * size[1] * level ** 2 for level in config.levels())
    per_hypothesis = BYTES_PER_PYRAMID_PIXEL * pixels
    most = int(MEMORY_SHARE * memory // per_hypothesis)
    for flag, k in (("--hypotheses", config.hypotheses), ("--end-hypotheses", settings.end_hypotheses)):
        if k > most:
            raise InputError(f"{flag} {k}: each hypothesis needs about {per_hypothesis / 2 ** 20:.2f} MB here "
                             f"({views} views of {size[1]}x{size[0]}, {config.scales} scales) and "
                             f"{memory / 2 ** 30:.1f} GB are available: at most {flag} {most}")


def cmd_evaluate(args) -> int:
    from torchtrack.io.sequence import Sequence
    from torchtrack.io.track import read_track, strict_json, write_json_atomic
    from torchtrack.metrics import evaluate
    from torchtrack.pipeline import Progress
    seq = Sequence.open(args.seq)
    track = read_track(args.dir)
    views = seq.parse_views(args.views) if args.views else seq.views
    _check_track_of(track, seq, args.dir)
    reference = _read_reference(args)
    metrics = evaluate(seq, track, views, Progress("evaluating", track.num_frames))
    if reference is not None:
        from torchtrack.metrics import format_reference, reference_errors
        metrics["reference"] = reference_errors(track, reference)
        log.info("%s", format_reference(metrics["reference"]))
    out = Path(args.dir) / "metrics.json" if Path(args.dir).is_dir() else Path(args.dir).with_name("metrics.json")
    with claim_folder(out.parent):
        write_json_atomic(out, metrics)
    print(json.dumps(strict_json(metrics), indent=2))
    return 0


def _read_reference(args):
    """``evaluate --reference FILE.trc [--up AXIS]``: the file read (``io.trc.read_reference``), or None."""
    if args.up and not args.reference:
        raise InputError("--up: the up axis of a --reference FILE.trc; name one")
    if not args.reference:
        return None
    from torchtrack.io.trc import read_reference
    if not Path(args.reference).is_file():
        raise InputError(f"{args.reference}: reference file not found")
    return read_reference(args.reference, args.up)


def _check_track_of(track, seq, where) -> None:
    """InputError unless the track was made from this sequence: its name, views and frame range."""
    if track.sequence != seq.name:
        raise InputError(f"{where}: the track is of sequence {track.sequence!r}, not of {seq.path} ({seq.name!r})")
    missing = [v for v in track.views if v not in seq.views]
    if missing:
        raise InputError(f"{where}: the track's views {', '.join(missing)} are not in {seq.path}")
    track.check_fits(seq.num_frames, seq.path)


def cmd_synth(args) -> int:
    from torchtrack.synth.synthesize import synthesize
    if args.start < 0:
        raise InputError(f"--start: must be >= 0, got {args.start}")
    if not math.isfinite(args.noise):
        raise InputError(f"--noise: must be a number >= 0, got {args.noise}")
    views = [v.strip() for v in args.views.split(",")] if args.views else None
    if views and len(set(views)) < len(views):
        raise InputError(f"--views {args.views}: {', '.join(sorted({v for v in views if views.count(v) > 1}))} "
                         f"named more than once")
    with claim_folder(args.out) as out:
        path = synthesize(out, motion=args.motion, views=views, frames=args.frames, noise=args.noise,
                          seed=args.seed, layout=args.layout, gait=args.gait, unit=args.unit, start=args.start,
                          distortion=not args.no_distortion, build=args.build, body_model=args.model)
    log.info("wrote %s", path)
    print(path)
    return 0


def cmd_demo(args) -> int:
    from torchtrack.commands.demo import format_files, format_summary, run_demo
    views = [v.strip() for v in args.views.split(",") if v.strip()] if args.views else None
    with claim_folder(args.out) as out:
        summary = run_demo(out, frames=args.frames, seed=args.seed, report=False,
                           **({"views": views} if views else {}))
    print(format_summary(summary))
    print(format_files(summary))
    return 0


def cmd_view(args) -> int:
    from torchtrack.commands import viz
    from torchtrack.io.sequence import Sequence
    from torchtrack.io.track import read_track
    if (args.spawn or args.reference) and not args.rerun:
        raise InputError(f"--{'spawn' if args.spawn else 'reference'}: goes with --rerun FILE.rrd; name one")
    if args.rerun:
        from torchtrack.commands import viz_3d
        viz_3d.require_rerun()                     # before any drawing: the missing extra is one line
    seq = Sequence.open(args.seq)
    track = read_track(args.dir)
    views = seq.parse_views(args.views) if args.views else list(track.views)
    with claim_folder(Path(args.dir) if Path(args.dir).is_dir() else Path(args.dir).parent) as out:
        written = viz.write_overlays(seq, track, out, frame=args.frame, views=views)
        if args.rerun:
            reference = _read_reference(args)
            written.append(viz_3d.write_recording(seq, track, args.rerun, views=views,
                                                  reference=None if reference is None else reference.joints))
            if args.spawn:
                viz_3d.open_viewer(args.rerun)
        if not args.no_video:
            written.append(viz.write_video(seq, track, out / "track.mp4", views=views))
        if seq.groundtruth is not None:
            try:
                written.append(viz.plot_feet_x(seq, track, out / "feet_x.png"))
            except ImportError as e:
                log.warning("%s; skipping feet_x.png", e)
        else:
            log.info("%s has no groundtruth.json: no feet plot", seq.path)
    for path in written:
        print(path)
    return 0


def parse_workers(text: str, ray: str | None) -> int:
    """``--workers``: a count >= 1, or "auto" (``experiments.auto_workers``). InputError otherwise."""
    if text == "auto":
        from torchtrack.commands.experiments import auto_workers
        return auto_workers(ray)
    try:
        n = int(text)
    except ValueError:
        n = 0
    if n < 1:
        raise InputError(f"--workers: expected a count of at least 1 or 'auto', got {text!r}")
    return n


def cmd_experiment(args) -> int:
    from torchtrack.commands.experiments import run_experiment
    workers = parse_workers(args.workers, args.ray)
    if args.batch < 1:
        raise InputError(f"--batch: must be at least 1, got {args.batch}")
    with claim_folder(args.out) as out:
        print(run_experiment(args.name, args.data, out, workers, args.ray, args.batch, args.model), end="")
    return 0


def cmd_bench(args) -> int:
    from torchtrack.commands.bench import format_tables, run_bench
    if args.frames < 1:
        raise InputError(f"--frames: must be at least 1, got {args.frames}")
    result = run_bench(args.seq, args.frames, args.quick, _check_device(args.device), args.full, args.dof)
    print(json.dumps(result, indent=2) if args.json else format_tables(result), end="" if not args.json else "\n")
    if not result["all_equal"]:
        log.error("bench: batched poses differ from the per-hypothesis loop by more than %g", result["tolerance"])
        return 1
    return 0


class _Parser(argparse.ArgumentParser):
    """argparse, its errors one line (``torchtrack track: error: ...``, exit 2) without the usage."""

    def error(self, message):
        self.exit(2, f"{self.prog}: error: {message} (--help lists the options)\n")


def build_parser() -> argparse.ArgumentParser:
    common = _Parser(add_help=False)
    common.add_argument("--quiet", action="store_true", default=argparse.SUPPRESS, help="no progress messages")
    common.add_argument("--debug", action="store_true", default=argparse.SUPPRESS,
                        help="debug logging and tracebacks")
    common.add_argument("--threads", type=int, default=argparse.SUPPRESS,
                        help="PyTorch CPU threads (default 1: the per-frame tensors are small, and more threads "
                             "slow it down many times over when other work shares the cores)")
    parser = _Parser(prog="torchtrack", parents=[common],
                     description="Multi-view body tracking from silhouettes (batched, PyTorch).")
    sub = parser.add_subparsers(dest="command", required=True)
    add = lambda name, **kw: sub.add_parser(name, parents=[common], **kw)

    p = add("track", help="track a sequence; writes DIR/track.json and DIR/track.bvh")
    p.add_argument("seq", help="sequence folder (native layout or a MoBo condition folder)")
    p.add_argument("--out", required=True, help="output folder")
    _add_tracker_options(p)
    p.set_defaults(func=cmd_track)

    p = add("evaluate", help="metrics of a track against the sequence: E_S and, with ground truth, joint errors")
    p.add_argument("seq", help="the sequence folder the track was made from")
    p.add_argument("dir", help="folder with track.json")
    p.add_argument("--views", help="views for E_S (default all views of the sequence)")
    p.add_argument("--reference", metavar="FILE.trc", help="another tool's 3D keypoints (Pose2Sim, OpenCap, mocap "
                                                          "markers) to compare with: per-joint errors (mm) under "
                                                          "'reference'; row k is sequence frame k")
    p.add_argument("--up", choices=["+x", "-x", "+y", "-y", "+z", "-z"],
                   help="the --reference file's up axis (default: detected from its head and ankles)")
    p.set_defaults(func=cmd_evaluate)

    p = add("synth", help="write a MoBo-like synthetic sequence with ground truth")
    p.add_argument("--out", required=True)
    p.add_argument("--motion", default="gait", help="gait (built-in) or a BVH file")
    p.add_argument("--gait", default="slow", choices=list(GAIT_PRESETS),
                   help="preset of the built-in gait (crouch: knees 30 deg more bent, trunk leaning forwards)")
    p.add_argument("--build", default="average", choices=list(BUILDS),
                   help="body proportions (girths, leg/torso lengths) after the random perturbation (default average)")
    p.add_argument("--views", help="comma-separated, of vr03 vr05 vr07 vr13 vr16 vr17 (default all)")
    p.add_argument("--frames", type=int, default=120)
    p.add_argument("--start", type=int, default=0, help="first BVH frame used (after resampling to 30 fps)")
    p.add_argument("--noise", type=float, default=1.0, help="background-subtraction artefact level (0 = clean)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--layout", default="native", choices=["native", "mobo"])
    p.add_argument("--unit", choices=["m", "cm", "mm", "in", "cmu"], help="length unit of the BVH (default: detect)")
    p.add_argument("--no-distortion", action="store_true")
    p.add_argument("--model", default="paper", choices=MODELS,
                   help="with a BVH --motion: bending bends the trunk as the BVH's spine; articulated also moves "
                        "the shoulders as its clavicles; paper (default) keeps both rigid")
    p.set_defaults(func=cmd_synth)

    p = add("demo", help="synthesize a walk, track it (automatic init), write track, overlays, plots, metrics")
    p.add_argument("--out", default="demo_out", help="output folder (default demo_out)")
    p.add_argument("--frames", type=int, default=120, help="frames to synthesize and track (default 120)")
    p.add_argument("--views", help=f"comma-separated views of the synthetic rig (default {','.join(DEFAULT_VIEWS)})")
    p.add_argument("--seed", type=int, default=0)
    p.set_defaults(func=cmd_demo)

    p = add("view", help="draw a track: overlays (Figure 3), a video and the feet plot (Figure 6) into DIR")
    p.add_argument("seq", help="the sequence folder the track was made from")
    p.add_argument("dir", help="folder with track.json (the pictures are written there)")
    p.add_argument("--views", help="views to draw (default the tracking views)")
    p.add_argument("--frame", type=int, help="sequence frame of the overlays (default the middle tracked frame)")
    p.add_argument("--no-video", action="store_true", help="skip the video")
    p.add_argument("--rerun", metavar="FILE.rrd", help="also write a Rerun recording: cameras, silhouettes, the "
                                                       "body in 3D and the plots (pip install 'torchtrack[rerun]')")
    p.add_argument("--spawn", action="store_true", help="open the --rerun recording in the Rerun viewer")
    p.add_argument("--reference", metavar="FILE.trc", help="with --rerun: another tool's keypoints (Pose2Sim, "
                                                           "OpenCap TRC) shown beside the track's joints")
    p.add_argument("--up", help="the --reference file's up axis (+y, +z, ...; default: detected)")
    p.set_defaults(func=cmd_view)
    p = add("bench", help="ms/frame and hypotheses/s of the fit: views x iterations x hypotheses x sequences "
                          "in one batch, each against the per-hypothesis loop, poses checked equal")
    p.add_argument("--seq", help="sequence with groundtruth.json and views vr03,vr05,vr07,vr13 "
                                 "(default: a synthetic walk in a temporary folder)")
    p.add_argument("--frames", type=int, default=8, help="frames timed per configuration (default 8; fewer "
                                                         "for large batches)")
    p.add_argument("--quick", action="store_true", help="4 views, 3 iterations, up to 64 hypotheses, 4 frames")
    p.add_argument("--full", action="store_true", help="256 and 1024 hypotheses at every views x iterations cell "
                                                      "too, slow (default: at 4 views x 3 iterations only)")
    p.add_argument("--json", action="store_true", help="print the results as JSON")
    p.add_argument("--device", default="cpu", help="cpu (default) or cuda")
    p.add_argument("--dof", default="gait", choices=("auto",) + DOF_SETS,
                   help="DOF set timed (default gait; auto: the tracking default for each view count)")
    p.set_defaults(func=cmd_bench)
    p = add("experiment", help="batched evaluation over every sequence under a folder (the paper's tables)")
    p.add_argument("name", help="table1: views x ambiguity x scales (+ iterations, 7-DOF rows); track: every "
                                "sequence with the default settings, one row each in DIR/summary.md and .csv")
    p.add_argument("--data", required=True, help="folder holding sequences (native or MoBo layout)")
    p.add_argument("--out", required=True)
    p.add_argument("--workers", default="auto", help="parallel processes, one PyTorch thread each (default auto: "
                                                      "one per CPU; 1 with --ray); track: lockstep batches are split "
                                                      "so each worker (or, with --ray, each of this many tasks) has "
                                                      "one")
    p.add_argument("--ray", metavar="ADDRESS", help="run on a Ray cluster at ADDRESS: auto (a running cluster), "
                                                    "local (start one here), or host:port (needs torchtrack[ray])")
    p.add_argument("--batch", type=int, default=16, help="track: most sequences of one rig tracked in lockstep "
                                                         "(default 16; 1 = one after another)")
    p.add_argument("--model", default="paper", choices=MODELS,
                   help="track: the body (paper, default; bending: a trunk that bends; articulated: shoulders and "
                        "forearms too); table1 is the paper's body's")
    p.set_defaults(func=cmd_experiment)
    _add_recording_commands(add, common)
    return parser


# ---- real recordings: silhouettes from video, other tools' calibrations, exports

def _add_world_options(p: argparse.ArgumentParser) -> None:
    from torchtrack.io.world import AXES, UNITS
    p.add_argument("--unit", choices=list(UNITS), help="length unit of the calibration (default: detected from "
                                                       "the camera distances)")
    p.add_argument("--up", choices=list(AXES), help="the calibration world's up axis (default: detected from the "
                                                    "cameras' up vectors); rotated to +z")


def cmd_masks(args) -> int:
    from torchtrack.pipeline import Progress
    from torchtrack.silhouettes.extract import MaskOptions, write_sequence
    options = MaskOptions(threshold=args.threshold, shadows=not args.no_shadows, open_px=args.open,
                          close_px=args.close, keep=args.keep, samples=args.samples, repair=not args.keep_plates,
                          coarse=args.coarse).check()             # before the output folder is made
    with claim_folder(args.out) as folder:
        out = write_sequence(args.src, folder, options, args.unit, args.up, Progress("masks", 1))
        if not args.no_align:
            _align(out)
    print(out)
    return 0


def _align(folder: Path, views: list[str] | None = None) -> None:
    """Align a sequence's views (all, or ``views``) with its silhouettes (``geometry.alignment``)
    and write the calibration so aligned where that is worth it, saying so in one line."""
    import torch

    from torchtrack.geometry.alignment import align_sequence, write_aligned
    from torchtrack.io.sequence import Sequence
    seq = Sequence.open(folder, dtype=torch.float64)
    try:
        alignment = align_sequence(seq, views)
    except InputError as e:                  # e.g. frames where fewer than two views see the person
        log.warning("%s: the views were not aligned with the silhouettes: %s", folder, e)
        return
    if alignment is None or not alignment.worth_it:
        log.info("%s: the views agree with their silhouettes as calibrated", folder)
        return
    path = write_aligned(seq, alignment)
    log.warning("%s: the calibration disagreed with the silhouettes: %s; the calibration as given is kept as "
                "%s", path, alignment.summary(), path.with_name("intri.given.yml").name)


def cmd_calib_convert(args) -> int:
    import torch

    from torchtrack.io.calibration import read_calibration
    from torchtrack.io.easymocap import write_easymocap
    calib = read_calibration(args.file, unit=args.unit, up=args.up, dtype=torch.float64, detect=True)
    with claim_folder(args.out) as out:
        write_easymocap(calib.cameras, out / "intri.yml", out / "extri.yml")
    log.info("%s (%s, %d cameras: %s) -> %s", calib.source, calib.kind, len(calib.cameras),
             ", ".join(calib.cameras.names), out)
    print(out / "intri.yml")
    print(out / "extri.yml")
    return 0


def cmd_calib_check(args) -> int:
    from torchtrack.geometry.hull import check_calibration
    from torchtrack.io.sequence import Sequence
    from torchtrack.pipeline import Progress
    seq = Sequence.open(args.seq)
    views = seq.parse_views(args.views) if args.views else seq.views
    if args.align:
        _align(seq.path, views)
        seq = Sequence.open(args.seq)
    result = check_calibration(seq, views, args.frames, Progress("calib check", 1))
    print(result.table())
    if result.culprit:
        raise InputError(f"{seq.path}: camera {result.culprit} disagrees with the others (its silhouettes agree "
                         f"{100 * result.agreement[views.index(result.culprit)]:.0f} % with their visual hull; "
                         f"without it the others agree {100 * result.others.max():.0f} %): check its extrinsics")
    if not result.passed:
        raise InputError(f"{seq.path}: the views disagree broadly (median agreement "
                         f"{100 * result.median_agreement:.0f} %): check the calibration's unit, axes "
                         f"and the masks")
    print(f"calibration consistent: every view agrees with the others' visual hull (frames {result.frames})")
    return 0


def cmd_export(args) -> int:
    from torchtrack.io.track import EXPORTS, export_track, read_track
    track = read_track(args.dir)
    folder = Path(args.dir) if Path(args.dir).is_dir() else Path(args.dir).parent
    out = export_track(track, args.format, args.out or folder / EXPORTS[args.format])
    log.info("%d frames of %s written as %s", track.num_frames, track.sequence, args.format)
    print(out)
    return 0


def _add_recording_commands(add, common: argparse.ArgumentParser) -> None:
    from torchtrack.io.track import EXPORTS
    from torchtrack.silhouettes.extract import MaskOptions
    mo = MaskOptions
    p = add("masks", help="silhouettes from videos by background subtraction; writes a native sequence")
    p.add_argument("src", help="recording folder: videos/<view>.<ext> or images/<view>/, optional "
                               "background/<view>.<ext>, and a calibration")
    p.add_argument("--out", required=True, help="sequence folder to write (masks/, intri.yml, extri.yml)")
    p.add_argument("--threshold", type=float, default=mo.threshold,
                   help="colour distance (0-441) above which a pixel is foreground (default 0: automatic per frame)")
    p.add_argument("--no-shadows", action="store_true", help="keep shadows (no shadow suppression)")
    p.add_argument("--open", type=int, default=mo.open_px, help="opening diameter in pixels (default %(default)s)")
    p.add_argument("--close", type=int, default=mo.close_px, help="closing diameter in pixels (default %(default)s)")
    p.add_argument("--keep", default=mo.keep, choices=["subject", "largest", "all"],
                   help="subject (default): the components that the visual hull of all views supports, cut to "
                        "it; largest: the largest component and those near it, each view alone; all: every "
                        "component")
    p.add_argument("--keep-plates", action="store_true",
                   help="use the background plates as they are (by default a region that differs from every "
                        "frame while nothing moves around it is taken from the recording: people or objects "
                        "that were there when the plate was taken)")
    p.add_argument("--samples", type=int, default=mo.samples,
                   help="frames per view, spread over the recording, from which the background is built and "
                        "repaired (default %(default)s)")
    p.add_argument("--no-align", action="store_true", help="keep the calibration as given (default: move the views' "
                                                           "principal points to where the silhouettes agree, if that "
                                                           "gains)")
    p.add_argument("--coarse", type=int, default=mo.coarse,
                   help="decide the foreground and the subject on images reduced by this factor, the outline "
                        "again at full size; 1: full size throughout (slower); 0 (default): automatic, the "
                        "largest that keeps 500 px on the shorter side")
    _add_world_options(p)
    p.set_defaults(func=cmd_masks)

    p = add("calib", help="calibrations: convert another tool's, check one against the silhouettes")
    sub = p.add_subparsers(dest="calib_command", required=True,
                           help="convert: another tool's calibration to intri/extri.yml; check: the cameras against "
                                "the visual hull")
    q = sub.add_parser("convert", parents=[common], help="Pose2Sim/anipose TOML, OpenCV XML/YAML per camera or "
                                                           "EasyMocap yml -> intri.yml/extri.yml")
    q.add_argument("file", help="a .toml, a camera's .xml/.yml, a calib/ folder of them, or a folder holding one")
    q.add_argument("--out", required=True)
    _add_world_options(q)
    q.set_defaults(func=cmd_calib_convert)
    q = sub.add_parser("check", parents=[common], help="carve the visual hull, reproject it, name a camera that "
                                                         "disagrees (exit 2)")
    q.add_argument("seq", help="sequence folder (masks and calibration) to check")
    q.add_argument("--views", help="views to check (default all)")
    q.add_argument("--frames", type=int, help=f"frames spread over the sequence (default {DEFAULT_FRAMES}, or all "
                                              f"of a shorter one)")
    q.add_argument("--align", action="store_true", help="first move the views' principal points to where their "
                                                         "silhouettes agree best, if that gains (intri.yml rewritten, "
                                                         "the given one kept as intri.given.yml), then check")
    q.set_defaults(func=cmd_calib_check)

    p = add("export", help="the track as BVH, OpenSim TRC, C3D or EasyMocap keypoints3d JSON")
    p.add_argument("dir", help="folder with track.json (or the file)")
    p.add_argument("--format", required=True, choices=list(EXPORTS))
    p.add_argument("--out", help="output file (json: folder); default DIR/" + ", DIR/".join(EXPORTS.values()))
    p.set_defaults(func=cmd_export)


#: errno values of a file system refusing (full, read-only, no permission, a path that cannot be): bad input, exit 2.
FILE_SYSTEM_ERRORS = {errno.ENOSPC, errno.EDQUOT, errno.EACCES, errno.EPERM, errno.EROFS, errno.ENOENT, errno.EISDIR,
                      errno.ENOTDIR, errno.EEXIST, errno.ENAMETOOLONG, errno.ELOOP, errno.EXDEV}


def _terminate(signum, frame):
    raise KeyboardInterrupt


#: Options whose value may start with '-' (``--frames -30:``), which argparse would take for an option.
_DASH_VALUE_OPTIONS = ("--frames",)


def _attach_dash_values(argv: list[str]) -> list[str]:
    """``--frames -30:`` -> ``--frames=-30:``; everything else unchanged."""
    out, i = [], 0
    while i < len(argv):
        if argv[i] in _DASH_VALUE_OPTIONS and i + 1 < len(argv) and argv[i + 1].startswith("-"):
            out.append(f"{argv[i]}={argv[i + 1]}")
            i += 2
        else:
            out.append(argv[i])
            i += 1
    return out


def main(argv: list[str] | None = None) -> int:
    """Run the command line. Called from Python, it leaves the process as it found it: PyTorch's
    thread count, the SIGTERM handler and the ``torchtrack`` logger are restored on return."""
    parser = build_parser()
    args = parser.parse_args(_attach_dash_values(list(sys.argv[1:] if argv is None else argv)))
    args.quiet, args.debug = getattr(args, "quiet", False), getattr(args, "debug", False)
    import torch

    from torchtrack.commands.heap import steady_heap
    threads, sigterm = torch.get_num_threads(), signal.getsignal(signal.SIGTERM)
    in_main_thread = threading.current_thread() is threading.main_thread()   # signal.signal works only there
    steady_heap()  # long sequences: memory stays flat (see torchtrack.commands.heap; a process-wide malloc setting)
    level = logging.DEBUG if args.debug else logging.WARNING if args.quiet else logging.INFO
    handler = None
    if not logging.getLogger().handlers:  # as logging.basicConfig would, but undone on return
        handler = logging.StreamHandler(sys.stderr)
        handler.setFormatter(logging.Formatter("%(message)s"))
        log.addHandler(handler)
    log_level = log.level
    log.setLevel(level)
    try:
        n = getattr(args, "threads", 1)
        if n < 1:
            raise InputError(f"--threads: must be at least 1, got {n}")
        if n > (os.cpu_count() or 1):                 # more only slows down (and very many crash PyTorch)
            raise InputError(f"--threads {n}: this machine has {os.cpu_count()} CPUs; at most --threads "
                             f"{os.cpu_count()}")
        if isinstance(getattr(args, "out", None), str) and not args.out.strip():
            raise InputError("--out '': name the output folder or file")
        torch.set_num_threads(n)
        if in_main_thread:
            signal.signal(signal.SIGTERM, _terminate)  # so that a killed run saves its frames like Ctrl-C
        return args.func(args)
    except InputError as e:
        print(f"torchtrack {args.command}: error: {' '.join(str(e).splitlines())}", file=sys.stderr)   # one line
        return 2
    except KeyboardInterrupt:
        print(f"torchtrack {args.command}: interrupted", file=sys.stderr)
        return 130
    except Exception as e:  # an internal error: one line, the traceback with --debug
        if args.debug:
            raise
        if isinstance(e, OSError) and e.errno in FILE_SYSTEM_ERRORS:
            # the file system refused where no writer could say more (those of io.outputs say what was kept)
            print(f"torchtrack {args.command}: error: {e.filename or 'a file'}: {e.strerror}", file=sys.stderr)
            return 2
        print(f"torchtrack {args.command}: internal error: {type(e).__name__}: {e} (rerun with --debug for the "
              f"traceback)", file=sys.stderr)
        return 1
    finally:
        torch.set_num_threads(threads)
        if in_main_thread and sigterm is not None:  # None: a handler not set from Python, left alone
            signal.signal(signal.SIGTERM, sigterm)
        log.setLevel(log_level)
        if handler is not None:
            log.removeHandler(handler)
