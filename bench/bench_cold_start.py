#!/usr/bin/env python3
"""Cold start: a fresh process's first thesis-cell solve and `fluidbed run` to its first step.
Prints a table; asserts nothing.

    .venv/bin/python bench/bench_cold_start.py [--checkouts new=. old=/path/to/other] [--repeat 3]
                                               [--ranks 1]

For each checkout (its package is put first on PYTHONPATH) and each of ``--repeat`` fresh
processes: (1) a process that imports ``fluidbed_mpi`` (timed: import), places the thesis
cell's spheres at random (positions), and solves for the terminal velocity twice (tol 1e-4,
lub_cutoff 10, u_inf 0.3: first solve, second solve); (2) ``fluidbed run thesis_cell --steps 1``
(the default scene, its settled bed read from the cache; ``--ranks`` > 1 runs it under mpirun),
timed from the process start to the progress line of step 1 ("run to step 1") and to its exit.
The rows give the min and the median over the repeats.

Before the timed processes every checkout runs each command once untimed, so that what a
user's first run leaves behind exists: the numba caches (compiled at the first use, or by
the set-up command's warm-up, ``python -m fluidbed_mpi.warmup``, where the checkout has one)
and the settled bed of the scene (settled once, ~2 min, if that checkout's settling code has
no cached bed yet).
"""
import argparse
import os
import re
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

SOLVE = r"""
import time; t0 = time.perf_counter()
import fluidbed_mpi as fb
from fluidbed_mpi.dynamics.initial_conditions import initial_positions
from fluidbed_mpi.config import apply_overrides
t1 = time.perf_counter()
sc = apply_overrides(fb.load_scene("thesis_cell"), ["particles.init=random"])
x, fixed = initial_positions(sc)[:2]
t2 = time.perf_counter()
V = fb.terminal_velocity(x, (34, 2, 100), fixed=fixed, lub_cutoff=10, tol=1e-4, u_inf=(0, 0, 0.3))
t3 = time.perf_counter()
V = fb.terminal_velocity(x, (34, 2, 100), fixed=fixed, lub_cutoff=10, tol=1e-4, u_inf=(0, 0, 0.3))
t4 = time.perf_counter()
print(f"TIMES {t1 - t0:.4f} {t2 - t1:.4f} {t3 - t2:.4f} {t4 - t3:.4f}")
"""
COLUMNS = ("import", "positions", "first solve", "second solve", "run to step 1", "run total")


def _env(root: Path) -> dict:
    env = dict(os.environ, OMP_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1")
    env["PYTHONPATH"] = str(root) + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    return env


def solve_times(root: Path, workdir: str) -> list:
    # (run from an empty folder: python -c puts the current folder first on sys.path)
    out = subprocess.run([sys.executable, "-c", SOLVE], env=_env(root), cwd=workdir,
                         capture_output=True, text=True, check=True).stdout
    return [float(v) for v in re.search(r"TIMES (.*)", out).group(1).split()]


def run_times(root: Path, ranks: int, workdir: str) -> list:
    """(seconds to the step-1 progress line, seconds to the exit) of `fluidbed run`."""
    cmd = [sys.executable, "-m", "fluidbed_mpi.cli", "run", "thesis_cell", "--steps", "1",
           "--output", os.path.join(workdir, "run.h5"), "--overwrite"]
    if ranks > 1:
        cmd = ["mpirun", "-n", str(ranks), "--oversubscribe", "--allow-run-as-root",
               "-x", "PYTHONPATH", "-x", "OMP_NUM_THREADS", "-x", "OPENBLAS_NUM_THREADS"] + cmd
    t0 = time.perf_counter()
    p = subprocess.Popen(cmd, env=_env(root), cwd=workdir, stdout=subprocess.PIPE,
                         stderr=subprocess.STDOUT, text=True)
    first = float("nan")
    lines = []
    for line in p.stdout:
        lines.append(line)
        if first != first and re.search(r"step 1/1\b", line):
            first = time.perf_counter() - t0
    if p.wait() != 0:
        raise RuntimeError(f"{' '.join(cmd)} failed:\n{''.join(lines)}")
    return [first, time.perf_counter() - t0]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--checkouts", nargs="+", default=[f"new={Path(__file__).resolve().parents[1]}"],
                    metavar="NAME=PATH", help="source trees to compare (default: this one)")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--ranks", type=int, default=1, help="ranks of the `fluidbed run` process")
    args = ap.parse_args()
    trees = [(c.split("=", 1)[0], Path(c.split("=", 1)[1]).resolve()) for c in args.checkouts]
    rows = {name: [] for name, _ in trees}
    with tempfile.TemporaryDirectory() as wd:
        for name, root in trees:
            print(f"[{name}] {root}: priming (numba caches, settled bed)", flush=True)
            if (root / "fluidbed_mpi" / "warmup.py").exists():      # the set-up command's step
                subprocess.run([sys.executable, "-m", "fluidbed_mpi.warmup"], env=_env(root),
                               cwd=wd, check=True)
            solve_times(root, wd)
            run_times(root, args.ranks, wd)
        for i in range(args.repeat):          # interleaved, so that a load change hits all trees
            for name, root in trees:
                rows[name].append(solve_times(root, wd) + run_times(root, args.ranks, wd))
                print(f"[{name}] repeat {i + 1}: " + "  ".join(
                    f"{c} {v:.2f}" for c, v in zip(COLUMNS, rows[name][-1])), flush=True)
    print(f"\nfresh processes, thesis cell, {args.repeat} repeats, `fluidbed run` on "
          f"{args.ranks} rank(s); seconds, min / median\n")
    print("| checkout | " + " | ".join(COLUMNS) + " |")
    print("|---" * (len(COLUMNS) + 1) + "|")
    for name, _ in trees:
        cols = list(zip(*rows[name]))
        print(f"| {name} | " + " | ".join(f"{min(c):.2f} / {statistics.median(c):.2f}"
                                          for c in cols) + " |")


if __name__ == "__main__":
    main()
