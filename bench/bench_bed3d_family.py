#!/usr/bin/env python3
"""The 3D bed family (scenes bed3d, bed3d_1e4, bed3d_1e5): settle, then the first fluidized
steps.  Prints a Markdown table; asserts nothing.

For each scene: the settling stage as `fluidbed run` does it (`initial_conditions.initial_state`:
placement, then ``particles.settle_hydrodynamics``: the model for bed3d, free draining for the
larger two), with its steps, wall time, how it ended, the mean height H above the lattice and the
bed's volume fraction ``phi_bed = N_m (4/3) pi / (Lx Ly 2 H)`` (a uniform slab of centres from the
lattice plane to 2H has mean height H); then ``--steps`` fluidized steps of the scene itself
(St 10, u_inf 0.3, full hydrodynamics) from that bed at rest: s/step (after the first solve, which
is timed apart), Krylov iterations per solve (outer), collisions per step, and the peak resident
memory per rank (max over ranks, `resource.getrusage`).

Run (2 ranks; each member on its own, the 1e5 one takes ~10 min):
    FLUIDBED_CACHE_DIR=off OMP_NUM_THREADS=1 mpirun -n 2 .venv/bin/python \\
        bench/bench_bed3d_family.py --scenes bed3d_1e4 --steps 5
Options: --scenes NAME ...  --steps K (per scene: --steps 5 1 with two scenes)
    --set section.key=value (applied to every scene, e.g. particles.settle_steps=10)
"""
from __future__ import annotations

import argparse
import math
import resource
import time

import numpy as np
from mpi4py import MPI

from fluidbed_mpi.config import apply_overrides, load_scene
from fluidbed_mpi.dynamics.initial_conditions import initial_state
from fluidbed_mpi.dynamics.simulation import Simulation


def peak_mb(comm) -> float:
    """Largest peak resident set size over the ranks (MB)."""
    return comm.allreduce(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0,
                          op=MPI.MAX)


def measure(name: str, steps: int, overrides, comm) -> dict:
    scene = apply_overrides(load_scene(name), overrides)
    comm.Barrier()
    t0 = time.perf_counter()
    state, rec = initial_state(scene, comm)
    t_settle = comm.allreduce(time.perf_counter() - t0, op=MPI.MAX)
    st = rec.get("settle", {})
    lx, ly, _ = scene.box.size
    nm = scene.particles.n_mobile
    out = dict(scene=name, n=scene.n_total, nm=nm, how=scene.particles.settle_hydrodynamics,
               settle_steps=st.get("steps", 0), settle_s=t_settle,
               status=st.get("status", "not settled"), H=st.get("height", math.nan),
               phi=nm * 4.0 / 3.0 * math.pi / (lx * ly * 2.0 * st.get("height", math.nan)))
    comm.Barrier()
    t0 = time.perf_counter()
    sim = Simulation(scene, comm, state=state, log_steps=False)
    out["first_solve_s"] = comm.allreduce(time.perf_counter() - t0, op=MPI.MAX)
    solves = its = coll = 0
    walls = []
    try:
        for _ in range(steps):
            comm.Barrier()
            t0 = time.perf_counter()
            s = sim.step()
            walls.append(comm.allreduce(time.perf_counter() - t0, op=MPI.MAX))
            solves += s.solves
            its += s.iterations
            coll += s.collisions
        out.update(steps=steps, s_per_step=float(np.mean(walls)),
                   its_per_solve=its / max(1, solves), coll_per_step=coll / max(1, steps),
                   H_end=sim.height(), min_gap=s.min_gap)
    finally:
        sim.close()
    out["peak_mb"] = peak_mb(comm)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--scenes", nargs="+", default=["bed3d", "bed3d_1e4", "bed3d_1e5"])
    ap.add_argument("--steps", nargs="+", type=int, default=[5])
    ap.add_argument("--set", nargs="*", default=[], dest="overrides")
    a = ap.parse_args()
    comm = MPI.COMM_WORLD
    steps = a.steps + [a.steps[-1]] * (len(a.scenes) - len(a.steps))
    rows = []
    for name, k in zip(a.scenes, steps):
        r = measure(name, k, a.overrides, comm)
        rows.append(r)
        if comm.Get_rank() == 0:
            print(f"# {name}: {r}", flush=True)
    if comm.Get_rank() == 0:
        print(f"\n{comm.Get_size()} rank(s); overrides {a.overrides or 'none'}\n")
        print("| scene | N (mobile) | settle | settle steps | settle s | how it ended | H a | "
              "phi_bed | first solve s | fluidized steps | s/step | its/solve | "
              "collisions/step | peak MB/rank |")
        print("|---" * 14 + "|")
        for r in rows:
            print(f"| {r['scene']} | {r['n']} ({r['nm']}) | {r['how']} | {r['settle_steps']} | "
                  f"{r['settle_s']:.1f} | {r['status']} | {r['H']:.2f} | {r['phi']:.3f} | "
                  f"{r['first_solve_s']:.1f} | {r['steps']} | {r['s_per_step']:.2f} | "
                  f"{r['its_per_solve']:.1f} | {r['coll_per_step']:.1f} | {r['peak_mb']:.0f} |")


if __name__ == "__main__":
    main()
