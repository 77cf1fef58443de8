"""Run the mutants that mutmut's forked workers cannot see: those of functions that run while
torchtrack is imported (``body.model``'s joint table: ``JOINTS = _build_joints()``). mutmut forks
its workers from a process that has imported the package already, so such a mutant never runs
and is reported as surviving. Here each one runs in a fresh interpreter in ``mutants/`` with
``MUTANT_UNDER_TEST`` set, against the body tests. Run after ``mutmut run`` (``make mutation``).

    python scripts/mutation_import_time.py [--workers 2]

Prints one line per mutant as it finishes, then the score; exit code 0.
"""
from __future__ import annotations

import argparse
import concurrent.futures
import os
import subprocess
import sys
from pathlib import Path

PREFIXES = ("torchtrack.body.model.x__build_joints__mutmut_", "torchtrack.body.model.x__side__mutmut_")
TESTS = ["tests/body", "-x", "-q", "-p", "no:cacheprovider"]


def mutant_names(mutmut: str) -> list[str]:
    """Every mutant of PREFIXES that ``mutmut results --all true`` lists."""
    out = subprocess.run([mutmut, "results", "--all", "true"], capture_output=True, text=True, check=True).stdout
    names = [line.split(":")[0].strip() for line in out.splitlines()]
    return [n for n in names if n.startswith(PREFIXES)]


def killed(name: str) -> bool:
    """Whether the body tests fail (or the import does) with this mutant active."""
    env = dict(os.environ, MUTANT_UNDER_TEST=name)
    r = subprocess.run([sys.executable, "-m", "pytest", *TESTS], cwd="mutants", env=env, capture_output=True,
                       timeout=600)
    return r.returncode != 0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--workers", type=int, default=2)
    args = ap.parse_args()
    if not Path("mutants").is_dir():
        print("no mutants/ folder: run `mutmut run` first", file=sys.stderr)
        return 2
    names = mutant_names(str(Path(sys.executable).with_name("mutmut")))
    survivors = []
    with concurrent.futures.ThreadPoolExecutor(args.workers) as pool:
        for i, (name, k) in enumerate(zip(names, pool.map(killed, names)), 1):
            print(f"{i}/{len(names)} {'killed' if k else 'survived'}: {name}", flush=True)
            if not k:
                survivors.append(name)
    print(f"import-time mutants: {len(names) - len(survivors)}/{len(names)} killed")
    return 0


if __name__ == "__main__":
    sys.exit(main())
