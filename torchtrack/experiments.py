"""Batched offline evaluation over many sequences: the paper's tables (§6) as experiments.

``torchtrack experiment NAME --data ROOT --out DIR [--workers N] [--ray ADDRESS]`` finds
every sequence under ROOT (native folders and MoBo condition folders), runs each
configuration of the experiment on each, and writes ``DIR/runs/<sequence>/<config>/``
(track.json, metrics.json) and ``DIR/<NAME>.md`` with the table averaged over sequences.
Runs whose metrics.json exists are skipped, so an interrupted experiment resumes where it
stopped. Each worker is a separate process with one PyTorch thread.
"""
from __future__ import annotations

import json
import logging
import os
from dataclasses import dataclass
from pathlib import Path

from .checks import InputError
from .tracker import TrackerConfig

log = logging.getLogger(__name__)

_2V, _3V, _4V = ("vr03", "vr13"), ("vr03", "vr13", "vr05"), ("vr03", "vr13", "vr05", "vr07")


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
    """Native sequence folders (with masks/) and MoBo condition folders (with <view>_7/)."""
    found = []
    for dirpath, dirnames, _ in os.walk(root):
        d = Path(dirpath)
        if "masks" in dirnames or any(n.endswith("_7") for n in dirnames):
            found.append(d)
            dirnames[:] = []
        dirnames.sort()
    return sorted(found)


def run_one(seq_path: str, run: Run, out_dir: str) -> dict:
    """Track and evaluate one sequence with one configuration (in a worker process)."""
    import torch
    from .data.sequence import Sequence
    from .export import write_json_atomic
    from .metrics import evaluate
    from .heap import steady_heap
    from .pipeline import track_sequence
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
    metrics = dict(evaluate(seq, track), run=run.name, init=init)
    write_json_atomic(done, metrics)
    return metrics


def _mean(rows: list[dict], key: str):
    vals = [r[key] for r in rows if r.get(key) is not None]
    return sum(vals) / len(vals) if vals else None


def write_table(name: str, runs: list[Run], results: dict, path: Path) -> str:
    """Markdown table: one row per run, metrics averaged over the sequences."""
    head = ("| run | views | scales | iterations | ambiguity | DOFs | E_S (%) | ankle mean (px) | ankle RMS (px) "
            "| MPJPE (mm) | swaps | failures | ms/frame | sequences |")
    lines = [f"# {name}", "", head, "|" + "---|" * 14]
    fmt = lambda v, n=1: "—" if v is None else f"{v:.{n}f}"
    for run in runs:
        rows = results.get(run.name, [])
        c = run.config
        lines.append(f"| {run.name} | {'+'.join(run.views)} | {c.scales} | {c.iterations} | "
                     f"{'on' if c.ambiguity else 'off'} | {c.dof} | {fmt(_mean(rows, 'es_percent'))} | "
                     f"{fmt(_mean(rows, 'ankle_px_mean'))} | {fmt(_mean(rows, 'ankle_px_rms'))} | "
                     f"{fmt(_mean(rows, 'mpjpe_mm'), 0)} | {sum(r.get('leg_swaps', 0) for r in rows)} | "
                     f"{sum(r.get('failures', 0) for r in rows)} | "
                     f"{fmt(None if _mean(rows, 'seconds_per_frame') is None else 1000 * _mean(rows, 'seconds_per_frame'))}"
                     f" | {len(rows)} |")
    text = "\n".join(lines) + "\n"
    path.write_text(text)
    return text


def _run_job(job: tuple) -> dict:
    return run_one(*job)


def run_experiment(name: str, data: str | Path, out: str | Path, workers: int = 1,
                   ray_address: str | None = None) -> str:
    """Run every configuration of experiment ``name`` on every sequence under ``data``."""
    if name not in EXPERIMENTS:
        raise InputError(f"unknown experiment {name!r} (known: {', '.join(EXPERIMENTS)})")
    data, out = Path(data), Path(out)
    if not data.is_dir():
        raise InputError(f"{data}: data folder not found")
    seqs = find_sequences(data)
    if not seqs:
        raise InputError(f"{data}: no sequences found (native folders with masks/ or MoBo <view>_7/ folders)")
    runs = EXPERIMENTS[name]()
    jobs = [(str(s), r, str(out / "runs" / s.relative_to(data).as_posix().replace("/", "_") / r.name))
            for s in seqs for r in runs]
    log.info("%s: %d sequences x %d configurations = %d runs, %d worker(s)", name, len(seqs), len(runs), len(jobs),
             workers)
    results: dict[str, list] = {}
    if ray_address:
        try:
            import ray
        except ImportError:
            raise InputError("--ray: the ray package is not installed (pip install ray)") from None
        ray.init(address=ray_address)
        remote = ray.remote(num_cpus=1)(_run_job)
        outs = iter(ray.get([remote.remote(j) for j in jobs]))
    elif workers > 1:
        import multiprocessing as mp
        pool = mp.get_context("spawn").Pool(workers)
        outs = pool.imap(_run_job, jobs)
    else:
        pool, outs = None, map(_run_job, jobs)
    try:
        for i, ((_, run, path), m) in enumerate(zip(jobs, outs)):
            results.setdefault(run.name, []).append(m)
            log.info("run %d/%d %s: E_S %.1f%%, ankle %s px", i + 1, len(jobs), path, m.get("es_percent") or 0,
                     m.get("ankle_px_mean", "—"))
    finally:
        if workers > 1 and not ray_address:
            pool.terminate()
    out.mkdir(parents=True, exist_ok=True)
    return write_table(name, runs, results, out / f"{name}.md")
