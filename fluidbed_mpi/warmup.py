"""The set-up command's warm-up: build what a fresh process would otherwise compute first.

``python -m fluidbed_mpi.warmup [--force]`` (run by scripts/setup_env.sh, so by both README
commands) builds, next to the sources (the ``__pycache__`` folders of ``fluidbed_mpi/`` and its
subpackages):

1. the ES window's aliasing tables of every shape the automatic Ewald choice scans
   (`farfield.windows.write_es_tables` of `farfield.parameters.es_scan_shapes`: 378 shapes,
   ~15 s, into ``fluidbed_mpi/farfield/__pycache__/es_alias_tables.npz``);
   without them the first parameter choice of a (box, N, tol) computes ~170 of them (~4 s);
2. the numba kernels' on-disk caches (every kernel is ``cache=True``): small problems are run
   through the code paths of a run, so each kernel is compiled for the argument types a run
   passes it (~1 min with an empty cache).  A fresh process then loads them (~10 ms each)
   instead of compiling (~0.5-2 s each).

Idempotent and quick when done: a stamp (`STAMP_FILE`) records what the caches were built for:
the Python, NumPy and numba versions and the modification time and size of every module (what
numba's cache index checks), and the table key.  When it matches nothing is run (~0.1 s).
Nothing here is built at first use: a process without the tables computes them in memory (the
same numbers, slower), and numba compiles what its cache lacks, as it would without a cache.

What is not covered: the warm-up runs on one rank (every kernel a one-rank run reaches,
ghost-plane exchange included, had its signature then; a kernel reached only on several ranks
would be compiled by the first multi-rank run: none is known, not checked under mpirun); FFTW
plans of the 3-D far field are measured per machine and kept in the wisdom file (`farfield.fft`;
the quasi-2D cell's planar operator plans with FFTW_ESTIMATE, no measuring).
``FLUIDBED_ES_TABLES`` points `windows` at another table file (tests).
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

PACKAGE = Path(__file__).resolve().parent
STAMP_FILE = PACKAGE / "__pycache__" / "warmup_stamp.json"


def _stamp() -> dict:
    """What the caches depend on: interpreter and library versions, each module's (mtime, size)."""
    import numba
    import numpy as np

    from .farfield.windows import es_table_key
    mods = {}
    for p in sorted(PACKAGE.rglob("*.py")):          # every module, the subpackages' too
        st = p.stat()
        mods[p.relative_to(PACKAGE).as_posix()] = [st.st_mtime_ns, st.st_size]
    return {"python": sys.version, "numpy": np.__version__, "numba": numba.__version__,
            "es_table_key": es_table_key(), "modules": mods}


def up_to_date() -> bool:
    """Whether the stamp matches the current sources and the ES tables are complete."""
    from .farfield.parameters import es_scan_shapes
    from .farfield.windows import es_tables_complete
    try:
        old = json.loads(STAMP_FILE.read_text())
    except (OSError, ValueError):
        return False
    return old == _stamp() and es_tables_complete(es_scan_shapes())


def _es_tables(say) -> None:
    from .farfield.parameters import es_scan_shapes
    from .farfield.windows import es_tables_complete, write_es_tables
    shapes = es_scan_shapes()
    if es_tables_complete(shapes):
        say("ES aliasing tables: present")
        return
    t0 = time.perf_counter()
    path = write_es_tables(shapes)
    say(f"ES aliasing tables: {len(set(shapes))} shapes -> {path} ({time.perf_counter() - t0:.1f} s)")


def _thesis_cell_paths(comm) -> None:
    """The default run's kernels: random placement (packing), the quasi-2D far field (planar
    reciprocal), lubrication with fixed spheres, elastic collisions (St > 0) and the settling
    stage's non-overlap constraint (St = 0)."""
    from .config import apply_overrides, load_scene
    from .dynamics.initial_conditions import fixed_layer_positions, mobile_positions, settle_bed
    from .dynamics.simulation import Simulation
    scene = apply_overrides(load_scene("thesis_cell"), ["particles.init=random"])
    Simulation(scene, comm, log_steps=False).run(n_steps=3).positions
    xf = fixed_layer_positions(scene)
    settle_bed(scene, mobile_positions(scene), xf, comm, max_steps=2, cache=False)


def _bed3d_paths(comm) -> None:
    """The 3-D far field in single (tol >= 1e-5) and double precision, the two-level
    preconditioner with the long-wave correction, 3-D collisions, the far field's own chunked
    real-space assembly (large systems, `farfield.mobility.apply_mobility`): a small random bed."""
    import numpy as np

    from .config import apply_overrides, load_scene
    from .farfield.mobility import apply_mobility
    from .geometry import Box
    from .solver.terminal import TerminalVelocitySolver
    from .dynamics.simulation import Simulation
    scene = apply_overrides(load_scene("bed3d"), [
        "particles.n_mobile=120", "box.size=[12.0, 12.0, 30.0]", "fixed_layer.count=[4, 4]",
        "particles.region_z=[2.0, 20.0]", "particles.init=random"])
    sim = Simulation(scene, comm, log_steps=False)
    sim.run(n_steps=2)
    x = sim.state.positions
    fixed = sim.fixed
    F = np.tile([0.0, 0.0, -1.0], (int((~fixed).sum()), 1))
    for kw in (dict(tol=1e-4, preconditioner="two_level", long_wave_modes=3),
               dict(tol=1e-7)):
        s = TerminalVelocitySolver(comm, x, Box(scene.box.size), fixed,
                                   lub_cutoff=scene.accuracy.lub_cutoff or 4.0, **kw)
        try:
            s.solve(F, np.zeros(3))
        finally:
            s.destroy()
    sim.close()
    apply_mobility(x, scene.box.size, np.ones_like(x), tol=1e-4, method="fast", comm=comm)


def _resistance_api() -> None:
    """The public two-sphere functions' kernels (the lubrication ones run in every solve)."""
    import numpy as np

    from .nearfield.two_sphere import (resistance_functions, rpy_two_body_resistance,
                                       two_sphere_mobility)
    s = np.array([2.0, 2.5, 9.0])
    resistance_functions(s[1:])
    two_sphere_mobility(s)                 # also the pair sums
    rpy_two_body_resistance(s)


def warm_up(force: bool = False, say=print) -> bool:
    """Build the ES tables and the numba caches unless `up_to_date`; returns whether it ran."""
    if not force and up_to_date():
        say("up to date")
        return False
    # the stamp is written only after a complete warm-up (a failure leaves the old one, or none)
    STAMP_FILE.unlink(missing_ok=True)
    _es_tables(say)
    from petsc4py import PETSc
    comm = PETSc.COMM_SELF
    t0 = time.perf_counter()
    _thesis_cell_paths(comm)
    _bed3d_paths(comm)
    _resistance_api()
    say(f"numba kernels compiled or loaded from their caches ({time.perf_counter() - t0:.1f} s)")
    STAMP_FILE.parent.mkdir(parents=True, exist_ok=True)
    tmp = STAMP_FILE.with_name(f".{STAMP_FILE.name}.{os.getpid()}")
    tmp.write_text(json.dumps(_stamp(), indent=1))
    os.replace(tmp, STAMP_FILE)
    return True


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m fluidbed_mpi.warmup", description=__doc__.split(
        "\n\n")[0])
    ap.add_argument("--force", action="store_true", help="run even if the stamp is up to date")
    args = ap.parse_args(argv)
    import logging
    logging.basicConfig(level=logging.ERROR)   # the short settling run's budget warning
    warm_up(args.force, say=lambda m: print(f"[warmup] {m}", flush=True))
    return 0


if __name__ == "__main__":
    sys.exit(main())
