"""Batched offline evaluation over many sequences: the paper's tables (§6) as experiments.

``torchtrack experiment NAME --data ROOT --out DIR [--workers N] [--ray ADDRESS]`` finds
every sequence under ROOT (native folders and MoBo condition folders), runs each
configuration of the experiment on each, and writes ``DIR/runs/<sequence>/<config>/``
(track.json, metrics.json) and ``DIR/<NAME>.md`` with the table averaged over sequences.
Runs whose metrics.json exists are skipped, so an interrupted experiment resumes where it
stopped. Each worker is a separate process with one PyTorch thread.

``experiment track`` instead tracks every sequence once with the default settings, those
sharing a camera rig in lockstep batches (``torchtrack.lockstep``), and writes one row per
sequence to ``DIR/summary.md`` and ``DIR/summary.csv``.
"""
from __future__ import annotations

import csv
import io
import json
import logging
import os
import time
from dataclasses import dataclass
from pathlib import Path

from torchtrack.checks import InputError
from torchtrack.fit.tracker import TrackerConfig
from torchtrack.io.outputs import write_bytes

log = logging.getLogger(__name__)

_2V, _3V, _4V = ("vr03", "vr13"), ("vr03", "vr13", "vr05"), ("vr03", "vr13", "vr05", "vr07")
#: The views the table's ankle errors are measured in, whatever the views tracked: the paper's Table 1
#: averages over all four of them "regardless of the number of views being used for tracking" (a row
#: measured in its own views would compare two side views with four that include frontal ones)
MEASURED = _4V


@dataclass(frozen=True)
class Run:
    """One configuration: views, tracker settings and a short name for folders and tables."""
    name: str
    views: tuple
    config: TrackerConfig


def _table1() -> list[Run]:
    """The paper's Table 1 grid: views x ambiguity on/off x 1 or 2 scales (one scale with
    6 iterations, the same total as 2 x 3, as the paper's row marked †), plus its iteration
    rows with 4 views and the paper's 7-DOF model."""
    runs = []
    for views in (_2V, _3V, _4V):
        for amb in (True, False):
            for scales, its in ((2, 3), (1, 6)):
                cfg = TrackerConfig(scales=scales, iterations=its, ambiguity=amb)
                runs.append(Run(f"v{len(views)}-s{scales}-i{its}-{'amb' if amb else 'noamb'}", views, cfg))
    for its in (2, 5):
        runs.append(Run(f"v4-s2-i{its}-amb", _4V, TrackerConfig(iterations=its)))
    for views in (_2V, _4V):
        runs.append(Run(f"v{len(views)}-s2-i3-amb-walk", views, TrackerConfig(dof="walk")))
    return runs


EXPERIMENTS = {"table1": _table1}


def find_sequences(root: Path) -> list[Path]:
    """Native sequence folders (with masks/) and MoBo condition folders (with <view>_7/).
    Symbolic links to folders are followed (a data root of links to recordings elsewhere),
    each real folder visited once, so a link back up the tree does not loop."""
    found, seen = [], set()
    for dirpath, dirnames, _ in os.walk(root, followlinks=True):
        real = os.path.realpath(dirpath)
        if real in seen:
            dirnames[:] = []
            continue
        seen.add(real)
        d = Path(dirpath)
        if "masks" in dirnames or any(n.endswith("_7") for n in dirnames):
            found.append(d)
            dirnames[:] = []
        dirnames.sort()
    return sorted(found)


def run_one(seq_path: str, run: Run, out_dir: str) -> dict:
    """Track and evaluate one sequence with one configuration (in a worker process)."""
    import torch

    from torchtrack.commands.heap import steady_heap
    from torchtrack.io.sequence import Sequence
    from torchtrack.io.track import write_json_atomic
    from torchtrack.metrics import evaluate
    from torchtrack.pipeline import track_sequence
    torch.set_num_threads(1)
    steady_heap()
    out = Path(out_dir)
    done = out / "metrics.json"
    if done.is_file():
        return json.loads(done.read_text())
    out.mkdir(parents=True, exist_ok=True)
    seq = Sequence.open(seq_path)
    views = [v for v in run.views if v in seq.views]
    if len(views) != len(run.views):
        raise InputError(f"{seq_path}: lacks views {sorted(set(run.views) - set(views))} of run {run.name}")
    init = "groundtruth" if seq.groundtruth is not None else "auto"
    track = track_sequence(seq, views, run.config, init=init, out_dir=out)
    metrics = dict(evaluate(seq, track, tracked=True), run=run.name, init=init)
    if seq.groundtruth is not None:
        metrics.update(measured_ankles(seq, track.joints, track.first_frame))
    write_json_atomic(done, metrics)
    return metrics


def measured_ankles(seq, joints, first_frame: int) -> dict:
    """The ankle error (mean and RMS px) in the ``MEASURED`` views the sequence has (else all of
    its views), JSON-ready: ``table_ankle_px_mean``, ``table_ankle_px_rms``, ``table_ankle_views``.
    joints: (F, 17, 3) the track's, from sequence frame ``first_frame``"""
    import torch

    from torchtrack.metrics import ankle_errors
    views = [v for v in MEASURED if v in seq.views] or list(seq.views)
    truth = seq.groundtruth[first_frame:first_frame + len(joints)].double()
    ank = ankle_errors(seq.cameras.select(views).to(dtype=torch.float64), joints.double(), truth)
    valid = torch.isfinite(ank)
    return {"table_ankle_px_mean": round(float(ank[valid].mean()), 3),
            "table_ankle_px_rms": round(float(ank[valid].pow(2).mean().sqrt()), 3), "table_ankle_views": views}


def _mean(rows: list[dict], key: str):
    vals = [r.get(key, r.get(key.removeprefix("table_"))) for r in rows]   # runs measured before: their own views
    vals = [v for v in vals if v is not None]
    return sum(vals) / len(vals) if vals else None


def write_table(name: str, runs: list[Run], results: dict, path: Path) -> str:
    """Markdown table: one row per run, metrics averaged over the sequences (the ankles as
    ``measured_ankles``)."""
    head = ("| run | views | scales | iterations | ambiguity | DOFs | E_S (%) | ankle mean (px) | ankle RMS (px) "
            "| MPJPE (mm) | swaps | failures | ms/frame | sequences |")
    lines = [f"# {name}", "", head, "|" + "---|" * 14]
    fmt = lambda v, n=1: "—" if v is None else f"{v:.{n}f}"
    for run in runs:
        rows = results.get(run.name, [])
        c, seconds = run.config, _mean(rows, "seconds_per_frame")
        lines.append(f"| {run.name} | {'+'.join(run.views)} | {c.scales} | {c.iterations} | "
                     f"{'on' if c.ambiguity else 'off'} | {c.dof} | {fmt(_mean(rows, 'es_percent'))} | "
                     f"{fmt(_mean(rows, 'table_ankle_px_mean'))} | {fmt(_mean(rows, 'table_ankle_px_rms'))} | "
                     f"{fmt(_mean(rows, 'mpjpe_mm'), 0)} | {sum(r.get('leg_swaps', 0) for r in rows)} | "
                     f"{sum(r.get('failures', 0) for r in rows)} | "
                     f"{fmt(None if seconds is None else 1000 * seconds)}"
                     f" | {len(rows)} |")
    text = "\n".join(lines) + "\n"
    write_bytes(path, text)
    return text


def _run_job(job: tuple) -> dict:
    return run_one(*job)


def _track_job(job: tuple) -> list[dict]:
    from torchtrack.lockstep import track_together
    return track_together(*job)


WORKER_BYTES = 600 * 2 ** 20   # what one worker process may peak at (with a margin)


def available_memory() -> int | None:
    """Bytes the system can still give (Linux's MemAvailable), None where unknown."""
    try:
        with open("/proc/meminfo") as f:
            return next(int(line.split()[1]) * 1024 for line in f if line.startswith("MemAvailable:"))
    except (OSError, StopIteration, ValueError, IndexError):
        return None


def auto_workers(ray_address: str | None = None) -> int:
    """How many worker processes ``--workers auto`` means: one per CPU this process may use
    (one PyTorch thread each), no more than the available memory holds at ``WORKER_BYTES``
    each; 1 with Ray, which spreads the batches there are over its cluster."""
    if ray_address:
        return 1
    cpus = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1
    memory = available_memory()
    return max(1, min(cpus, int(memory // WORKER_BYTES) if memory is not None else cpus))


def _spread(fn, jobs: list, workers: int = 1, ray_address: str | None = None):
    """fn over jobs, in order: in this process, a pool of ``workers`` spawned processes, or
    the Ray cluster at ``ray_address`` ("local" starts one here, "auto" finds a running one).
    A generator; its pool is terminated when it is closed. No more processes than jobs start."""
    workers = min(workers, len(jobs))
    if ray_address:
        try:
            import ray
        except ImportError:
            raise InputError("--ray: the ray package is not installed (pip install 'torchtrack[ray]')") from None
        try:
            ray.init(address=None if ray_address == "local" else ray_address, ignore_reinit_error=True,
                     log_to_driver=False)
        except (ConnectionError, RuntimeError, ValueError) as e:
            raise InputError(f"--ray {ray_address}: no Ray cluster to connect to ({type(e).__name__}: "
                             f"{str(e).splitlines()[0] if str(e) else ''}); start one with `ray start --head` "
                             f"(README: cluster recipe) or use --ray local") from None
        remote = ray.remote(num_cpus=1)(fn)
        yield from ray.get([remote.remote(j) for j in jobs])
    elif workers > 1:
        import multiprocessing as mp
        pool = mp.get_context("spawn").Pool(workers)
        try:
            yield from pool.imap(fn, jobs)
        finally:
            pool.terminate()
    else:
        yield from map(fn, jobs)


def run_experiment(name: str, data: str | Path, out: str | Path, workers: int = 1,
                   ray_address: str | None = None, batch: int = 16, body_model: str = "paper") -> str:
    """Run every configuration of experiment ``name`` on every sequence under ``data``
    (``track``: see ``run_track``, with the body ``body_model``; the tables are the paper's
    experiments, of the paper's body)."""
    if name != "track" and name not in EXPERIMENTS:
        raise InputError(f"unknown experiment {name!r} (known: track, {', '.join(EXPERIMENTS)})")
    if name != "track" and body_model != "paper":
        raise InputError(f"--model {body_model}: {name} is the paper's experiment, of the paper's body (--model paper)")
    data, out = Path(data), Path(out)
    if not data.is_dir():
        raise InputError(f"{data}: data folder not found")
    seqs = find_sequences(data)
    if not seqs:
        raise InputError(f"{data}: no sequences found (native folders with masks/ or MoBo <view>_7/ folders)")
    if name == "track":
        return run_track(data, seqs, out, workers, ray_address, batch, body_model)
    runs = EXPERIMENTS[name]()
    jobs = [(str(s), r, str(out / "runs" / _folder(data, s) / r.name)) for s in seqs for r in runs]
    log.info("%s: %d sequences x %d configurations = %d runs, %d worker(s)", name, len(seqs), len(runs), len(jobs),
             workers)
    results: dict[str, list] = {}
    outs = _spread(_run_job, jobs, workers, ray_address)
    try:
        for i, ((_, run, path), m) in enumerate(zip(jobs, outs)):
            results.setdefault(run.name, []).append(m)
            log.info("run %d/%d %s: E_S %.1f%%, ankle %s px", i + 1, len(jobs), path, m.get("es_percent") or 0,
                     m.get("ankle_px_mean", "—"))
    finally:
        outs.close()
    out.mkdir(parents=True, exist_ok=True)
    return write_table(name, runs, results, out / f"{name}.md")


def _folder(data: Path, seq: Path) -> str:
    return seq.relative_to(data).as_posix().replace("/", "_") or seq.name


SUMMARY_COLUMNS = ("sequence", "frames", "tracking_views", "init", "es_percent", "ankle_px_mean", "ankle_px_rms",
                   "mpjpe_mm", "leg_swaps", "failures", "ms_per_frame")


def lockstep_batches(rigs: list[list], batch: int, workers: int = 1) -> list[list]:
    """Each rig's sequences in lockstep batches of at most ``batch``, nearly equal in size; with
    fewer batches than ``workers``, the largest are split further (down to one sequence each)
    so that every worker has one: 16 sequences of one rig and two workers give 8 + 8, not one
    batch of 16 and an idle worker."""
    counts = [-(-len(members) // batch) for members in rigs]                # batches per rig
    largest = lambda r: -(-len(rigs[r]) // counts[r])
    while sum(counts) < workers:
        r = max(range(len(rigs)), key=largest)
        if largest(r) <= 1:
            break
        counts[r] += 1
    out = []
    for members, k in zip(rigs, counts):
        size, extra = divmod(len(members), k)
        starts = [i * size + min(i, extra) for i in range(k + 1)]
        out += [members[a:b] for a, b in zip(starts, starts[1:])]
    return out


def run_track(data: Path, seqs: list[Path], out: Path, workers: int = 1, ray_address: str | None = None,
              batch: int = 16, body_model: str = "paper") -> str:
    """``experiment track``: every sequence with the default settings (the body ``body_model``), tracked and evaluated;
    sequences sharing a rig in lockstep batches of at most ``batch`` (``lockstep``), the
    batches spread over ``workers`` processes or Ray tasks (``lockstep_batches``: at least
    ``workers`` batches where the sequences allow, with Ray too). Results in ``out/runs/<sequence>/``
    (finished ones are skipped on a rerun); ``out/summary.md`` and ``.csv``, one row each."""
    from torchtrack.io.sequence import Sequence
    from torchtrack.lockstep import rig_key
    rigs: dict[tuple, list[Path]] = {}
    unread = {}                             # a sequence that cannot be opened is left out, not the whole run
    for s in seqs:
        try:
            seq = Sequence.open(s)
        except InputError as e:
            unread[_folder(data, s)] = e
            continue
        rigs.setdefault(rig_key(seq, seq.default_views()), []).append(s)
    if not rigs:
        first = next(iter(unread.values()))
        raise InputError(first if len(seqs) == 1 else f"none of the {len(seqs)} sequences under {data} can be "
                                                      f"read; the first: {first}")
    for e in unread.values():
        log.warning("skipping a sequence (its row stays empty): %s", e)
    config = TrackerConfig(body_model=body_model)
    jobs = [([str(s) for s in chunk], [str(out / "runs" / _folder(data, s)) for s in chunk], config)
            for chunk in lockstep_batches(list(rigs.values()), batch, workers)]
    log.info("track: %d sequences, %d rig(s), %d batch(es) of at most %d, %s", len(seqs), len(rigs), len(jobs), batch,
             f"Ray at {ray_address}" if ray_address else f"{workers} worker(s)")
    rows = []
    t0 = time.perf_counter()
    outs = _spread(_track_job, jobs, workers, ray_address)
    try:
        for (paths, *_), metrics in zip(jobs, outs):
            rows += [dict(m, sequence=_folder(data, Path(p))) for p, m in zip(paths, metrics)]
    finally:
        outs.close()
    log.info("track: %d sequences in %.1f s", len(rows), time.perf_counter() - t0)
    rows = sorted(rows + [dict(sequence=name) for name in unread], key=lambda r: r["sequence"])
    return write_summary(rows, out)


def write_summary(rows: list[dict], out: Path) -> str:
    """``out/summary.csv`` (machine-readable) and ``out/summary.md``; returns the Markdown."""
    out.mkdir(parents=True, exist_ok=True)
    get = lambda r, k: ("+".join(r.get(k) or []) if k == "tracking_views" else
                        None if k == "ms_per_frame" and r.get("seconds_per_frame") is None else
                        round(1000 * r["seconds_per_frame"], 2) if k == "ms_per_frame" else r.get(k))
    table = io.StringIO(newline="")
    w = csv.writer(table)
    w.writerow(SUMMARY_COLUMNS)
    w.writerows([["" if get(r, k) is None else get(r, k) for k in SUMMARY_COLUMNS] for r in rows])
    write_bytes(out / "summary.csv", table.getvalue())
    lines = ["# track", "", "| " + " | ".join(SUMMARY_COLUMNS) + " |", "|" + "---|" * len(SUMMARY_COLUMNS)]
    lines += ["| " + " | ".join("—" if get(r, k) is None else str(get(r, k)) for k in SUMMARY_COLUMNS) + " |"
              for r in rows]
    text = "\n".join(lines) + "\n"
    write_bytes(out / "summary.md", text)
    return text
