#!/usr/bin/env python3
"""Far-field error for equal (sedimentation) forces, per force and per velocity, on the new
equilibrium configurations and the old push-apart ones (docs/sedimentation.md §3). Asserts nothing.

N = 60 spheres in the phi = 0.3 cube of bench/accuracy_scan.py, ES window, against the dense
direct Ewald sum; one rank, ~20 s.

    PYTHONPATH=$PWD .venv/bin/python bench/accuracy_equal_forces.py
"""
import os
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import fluidbed_mpi as fb                                   # noqa: E402
from accuracy_scan import cube, fast_apply                  # noqa: E402
from fluidbed_mpi.farfield.direct import ewald_mobility_matrix   # noqa: E402
from fluidbed_mpi.geometry import Box                       # noqa: E402


def main():
    N = 60
    L = cube(N)
    print("| generator | seed | tol | norm(U_ref) / norm(F) | error / norm(F) / tol | "
          "error / norm(U_ref) / tol |")
    print("|---|---|---|---|---|---|")
    for gen, kw in (("new default", {}), ("old (push-apart only)", dict(start="random", mc_sweeps=0))):
        for seed in (2, 14):
            x = fb.random_hard_spheres(N, L, seed=seed, **kw)
            M = ewald_mobility_matrix(x, Box(L))
            F = np.tile([0.0, 0.0, -1.0], (N, 1))
            Ur = (M @ F.reshape(-1)).reshape(-1, 3)
            for tol in (1e-4, 1e-7):
                p = fb.choose_parameters(L, N, tol, window="es")
                e = np.linalg.norm(fast_apply(x, L, p, F) - Ur)
                print(f"| {gen} | {seed} | {tol:.0e} | {np.linalg.norm(Ur) / np.linalg.norm(F):.3f} | "
                      f"{e / np.linalg.norm(F) / tol:.3f} | {e / np.linalg.norm(Ur) / tol:.3f} |")


if __name__ == "__main__":
    main()
