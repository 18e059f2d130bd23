"""Run every shipped scene for a few steps in ONE MPI job (used by test_runs.py).

    mpirun -n 2 python tests/scene_smoke.py OUTDIR [STEPS]

Each scene goes through the real command line (`fluidbed_mpi.cli.main`), with the settling
stage shortened (``particles.settle_steps = 2``) and output every step; the exit status of each
is written to OUTDIR/status.json on rank 0.  One process for all scenes saves the start-up
(imports, compiled kernels) that eight `fluidbed` processes would pay.

Every shipped scene runs at its own size except those in `SHRUNK`, which run with the
explicit overrides listed there (never skipped): bed3d_1e5 (110000 spheres: its placement,
first solve and steps take minutes and ~GBs on 2 ranks) runs as the same bed on a smaller base,
2500 mobile spheres over a 20 x 20 lattice in (40, 40, 60) -- the same areal density, depth,
physics and the same settling path (particles.settle_hydrodynamics = "stokes_drag", from the
scene itself).  Its full size is measured by bench/bench_bed3d_family.py.
"""
import json
import os
import sys

from fluidbed_mpi.cli import main
from fluidbed_mpi.config import list_scenes


#: scenes run shrunk (explicit overrides, see the module doc); the test checks they were
SHRUNK = {"bed3d_1e5": ["box.size=[40.0, 40.0, 60.0]", "particles.n_mobile=2500",
                        "fixed_layer.count=[20, 20]"]}


def run_all(outdir: str, steps: int) -> dict:
    status = {}
    for name in list_scenes():
        extra = [a for o in SHRUNK.get(name, []) for a in ("--set", o)]
        status[name] = main(["run", name, "--steps", str(steps), "--overwrite",
                             "--output", os.path.join(outdir, f"{name}.h5"),
                             "--set", "particles.settle_steps=2", "--set", "output.every=1",
                             "--set", "output.plots=false", "--set", "output.xdmf=false",
                             *extra])
    return status


if __name__ == "__main__":
    out = sys.argv[1]
    st = run_all(out, int(sys.argv[2]) if len(sys.argv) > 2 else 2)
    from mpi4py import MPI
    if MPI.COMM_WORLD.Get_rank() == 0:
        with open(os.path.join(out, "status.json"), "w") as fh:
            json.dump(st, fh)
