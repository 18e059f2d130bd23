#!/usr/bin/env python3
"""What the chapter-4 estimators need of a trajectory: cadence and run length. Asserts nothing.

On one trajectory written with a fine cadence (e.g. every step), it prints

* D_p (4.11) against the Welch segment length (rows) for the frames thinned to every k-th
  (columns): the columns show how coarse the frames may be (aliasing), the rows where the
  zero-frequency limit is reached (the plateau);
* U_bub (4.2.4) and T_bub (4.2.3) for the same thinnings;
* the wall time of ``summarize`` on the file.

    python bench/bench_analysis_cadence.py RUN.h5 [--every 1 10 20 50] [--segments 10 25 50 ...]

RUN.h5 must hold a bubbling steady state of several periods (e.g. the thesis cell to
t = 1000 a/U0 with ``output.every = 1``; docs/analysis.md).
"""
from __future__ import annotations

import argparse
import time

import numpy as np

from fluidbed_mpi.analysis import observables as A
from fluidbed_mpi.errors import InputError
from fluidbed_mpi.io import open_trajectory


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("file")
    p.add_argument("--every", type=int, nargs="+", default=[1, 10, 20, 50])
    p.add_argument("--segments", type=float, nargs="+",
                   default=[10, 25, 50, 100, 150, 200, 300])
    a = p.parse_args()
    with open_trajectory(a.file) as tr:
        scene = tr.scene
        t, U, E = tr.time, tr.read("U"), tr.read("E")
        z = np.mod(tr.read("positions")[:, ~tr.fixed, 2] - scene.fixed_layer.z, scene.box.size[2])
    comps = [0, 2] if scene.physics.motion == "quasi2d" else [0, 1, 2]
    dt = float(np.median(np.diff(t)))
    t0 = A.steady_state_start(t, E)
    print(f"{a.file}: {t.size} frames every {dt:g} a/U0, t = {t[0]:g} .. {t[-1]:g}; "
          f"steady state from t0 = {t0:.1f}")
    print("\nD_p (a U0) +- stderr (segments) against segment length and frame interval")
    print(f"{'segment':>8} " + "".join(f"{f'dt = {k * dt:g}':>24}" for k in a.every)
          + f"{'tau_c':>8}")
    for seg in a.segments:
        row, tau = f"{seg:>8g} ", float("nan")
        for k in a.every:
            try:
                d = A.self_diffusion(t[::k], U[::k], t0, comps, segment_time=seg)
            except InputError:
                row += f"{'-':>24}"
                continue
            row += f"{f'{d.value:.3f} +- {d.stderr:.3f} ({d.n})':>24}"
            if k == a.every[0]:
                tau = d.info["correlation_time"]
        print(row + f"{tau:8.2f}")
    print("\nT_bub and U_bub against the frame interval")
    for k in a.every:
        tk, Ek = t[::k], E[::k]
        try:
            Tb = A.bubble_period(tk, Ek, t0)
            Ub = A.bubble_rise_velocity(tk, z[::k], scene.box.size, t0, block_time=Tb.value)
            print(f"  dt = {k * dt:<5g} T_bub = {Tb}   spectral {Tb.info['spectral_period']:.4g}"
                  f"   U_bub = {Ub}")
        except InputError as exc:
            print(f"  dt = {k * dt:<5g} {exc}")
    t1 = time.perf_counter()
    A.summarize(a.file)
    print(f"\nsummarize({a.file}): {time.perf_counter() - t1:.2f} s")


if __name__ == "__main__":
    main()
