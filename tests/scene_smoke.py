"""Run every shipped scene for a few steps in ONE MPI job (used by test_runs.py).

    mpirun -n 2 python tests/scene_smoke.py OUTDIR [STEPS]

Each scene goes through the real command line (`fluidbed_mpi.cli.main`), with the settling
stage shortened (``particles.settle_steps = 2``) and output every step; the exit status of each
is written to OUTDIR/status.json on rank 0.  One process for all scenes saves the start-up
(imports, compiled kernels) that eight `fluidbed` processes would pay.
"""
import json
import os
import sys

from fluidbed_mpi.cli import main
from fluidbed_mpi.config import list_scenes


def run_all(outdir: str, steps: int) -> dict:
    status = {}
    for name in list_scenes():
        status[name] = main(["run", name, "--steps", str(steps), "--overwrite",
                             "--output", os.path.join(outdir, f"{name}.h5"),
                             "--set", "particles.settle_steps=2", "--set", "output.every=1",
                             "--set", "output.plots=false", "--set", "output.xdmf=false"])
    return status


if __name__ == "__main__":
    out = sys.argv[1]
    st = run_all(out, int(sys.argv[2]) if len(sys.argv) > 2 else 2)
    from mpi4py import MPI
    if MPI.COMM_WORLD.Get_rank() == 0:
        with open(os.path.join(out, "status.json"), "w") as fh:
            json.dump(st, fh)
