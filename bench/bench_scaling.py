#!/usr/bin/env python3
"""Scaling study: strong and weak scaling of one solve and one dynamics step, with the
communication per operator apply counted. Prints Markdown tables; asserts nothing.

    .venv/bin/python bench/bench_scaling.py                    # 1 and 2 ranks, the default cases
    .venv/bin/python bench/bench_scaling.py --ranks 1 2 4 8 --cases thesis_cell wide4 3d10000
    .venv/bin/python bench/bench_scaling.py --cases 3d100000 --no-step     # the N = 1e5 solve
    .venv/bin/python bench/bench_scaling.py --predict-only --alpha 1.5e-6 --beta 12e9

The driver starts one ``mpirun -n R`` process per (case, R) (``--mpirun`` names the launcher,
e.g. "srun" on a cluster), so every row's peak memory is that case's alone; each worker prints
one JSON record; the driver prints the tables and the cost model's predictions
(docs/scaling.md).

Cases (``--cases``):
* ``thesis_cell``, ``thesis_wide``, ``thesis_tall`` ...: the shipped quasi-2D scenes, with
  ``particles.init = random`` (no settling);
* ``wideK`` (K = 2, 4, 8 ...): the thesis cell K times as wide, Lx = 34 K a, 256 K mobile + 10 K
  fixed spheres (weak scaling: wideK on K ranks against thesis_cell on 1);
* ``3dN``: the solve of bench/bench_solve.py table 1 (random suspension, phi 0.3, 30 % of
  the spheres moved to gaps 1e-4..1e-1, tol 1e-4, the solver's defaults), and as the dynamics
  step the bed3d scene scaled to N mobile spheres (box (20 s, 20 s, 60 s), s = (N/1000)^(1/3),
  fixed lattice 10 s x 10 s, random placement).

Per case and rank count: solve set-up (TerminalVelocitySolver construction, max over ranks),
first solve, GMRES iterations (outer (inner)), peak RSS per rank (max over ranks) and the
PETSc matrices' own memory (MatGetInfo: R_lub, K, M_real, max over ranks); the step: seconds
per step over ``--steps`` steps after ``--spin-up`` steps.  Communication per apply of the
mobility-form operator A (R_lub, M_real, reciprocal part) on the slowest rank: counted three
ways (fluidbed_mpi.comm_volume): structural (pair lists, FFT decomposition, ghost planes),
PETSc's log (messages, bytes) and the counting communicator (mpi4py collectives); reductions
per Krylov iteration from PETSc's log.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import resource
import subprocess
import sys
import tempfile
import time

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)

DEFAULT_CASES = ["thesis_cell", "thesis_wide", "wide2", "3d1000", "3d2000", "3d10000"]

# the cost model (docs/scaling.md): network defaults, overridable on the command line
ALPHA = 1.5e-6          # s per message (latency), InfiniBand HDR/EDR-class
BETA = 12e9             # bytes/s per rank (effective bandwidth)


# ------------------------------------------------------------------------------- worker side
def _scene_for(case: str):
    import fluidbed_mpi as fb
    from fluidbed_mpi.config import apply_overrides
    if case.startswith("wide"):
        k = int(case[4:])
        sets = [f"box.size=[{34.0 * k},2.0,100.0]", f"particles.n_mobile={256 * k}",
                f"fixed_layer.count=[{10 * k},1]"]
        base = "thesis_cell"
    elif case.startswith("3d"):
        n = int(case[2:])
        s = (n / 1000.0) ** (1.0 / 3.0)
        nf = max(1, int(round(10 * s)))
        L = 2.0 * nf                       # lattice spacing 2 a, as bed3d (a closed distributor)
        H = 60.0 * s
        sets = [f"box.size=[{L},{L},{H}]", f"particles.n_mobile={n}", f"fixed_layer.count=[{nf},{nf}]",
                f"particles.region_z=[2.0,{H - 2.0}]"]
        base = "bed3d"
    else:
        base, sets = case, []
    return apply_overrides(fb.load_scene(base), ["particles.init=random", "time.t_end=100000",
                                                 "output.every=1000000"] + sets)


def _solve_configuration(case: str):
    """(positions, box, fixed, settings kwargs, forces, u_inf) of the solve of ``case``."""
    import numpy as np
    from fluidbed_mpi.dynamics.placement import placed_positions
    from fluidbed_mpi.geometry import Box
    from fluidbed_mpi.solver.settings import SolverSettings
    if case.startswith("3d"):
        sys.path.insert(0, HERE)
        from bench_solve import cubic_box, near_contact_configuration   # table 1's set-up
        n = int(case[2:])
        box = cubic_box(n, 0.3)
        x, _ = near_contact_configuration(n, box, seed=11, fraction=0.3)
        return x, box, None, SolverSettings(tol=1e-4), np.tile([0.0, 0.0, -1.0], (n, 1)), np.zeros(3)
    sc = _scene_for(case)
    x, fixed = placed_positions(sc)
    F = np.tile(np.asarray(sc.physics.gravity, float), (int((~fixed).sum()), 1))
    return (x, Box(sc.box.size), fixed, SolverSettings.from_scene(sc), F,
            np.array([0.0, 0.0, sc.physics.u_inf]))


def _mat_memory(*mats) -> float:
    """Bytes of these matrices on this rank from PETSc's own count of allocated nonzeros
    (MatGetInfo ``nz_allocated``: 8 bytes a value plus a 4-byte column index per 3x3 block;
    MatGetInfo's ``memory`` field is not filled in by the (S)BAIJ types of PETSc 3.18)."""
    from petsc4py import PETSc
    tot = 0.0
    for m in mats:
        if m is None:
            continue
        if m.getType() == "python":
            inner = getattr(m.getPythonContext(), "inner", None)
            if inner is None:
                continue
            m = inner
        tot += float(m.getInfo(PETSc.Mat.InfoType.LOCAL)["nz_allocated"]) * (8.0 + 4.0 / 9.0)
    return tot


def _comm_per_apply(s, comm):
    """Counts of one apply of the mobility-form operator A (outer, accurate far field)."""
    from mpi4py import MPI
    from fluidbed_mpi import comm_volume as cv
    mpi = comm.tompi4py()
    z = s.layout.create_vec()
    y = z.duplicate()
    z.setRandom()
    s.op.mult(z, y)                                   # warm: scatters set up
    with cv.counting_far_field(s.far) as cc:
        _, petsc = cv.petsc_counts(s.op.mult, z, y)
    tot = cc.totals() if cc is not None else dict(calls=0, sent=0, received=0)
    z.destroy()
    y.destroy()
    rec = dict(petsc_bytes=petsc["bytes"], petsc_messages=petsc["messages"],
               mpi4py_bytes=tot["sent"] + tot["received"], mpi4py_calls=tot["calls"])
    return {k: mpi.allreduce(v, op=MPI.MAX) for k, v in rec.items()}


def _structural(x, box, fixed, s, P):
    """Structural per-apply counts of A on P ranks (max over ranks): R_lub, M_real, reciprocal."""
    import numpy as np
    from fluidbed_mpi import comm_volume as cv
    from fluidbed_mpi.solver.terminal import SHARED_PAIRS_MAX_N
    N = x.shape[0]
    out = {}
    tot = np.zeros(P)
    msgs = np.zeros(P)
    if s.rlub is not None:
        g = cv.ghost_partners(x, box, s.lub_cutoff, P, fixed=fixed)
        out["rlub_ghost_blocks"] = int(g["ghost_blocks"].max())
        tot += g["bytes_sent"] + g["bytes_received"]
        msgs += 2 * g["neighbours"]
    p = s.params
    g = cv.ghost_partners(x, box, p.real_cutoff, P, symmetric=N > SHARED_PAIRS_MAX_N)
    out["mreal_ghost_blocks"] = int(g["ghost_blocks"].max())
    tot += g["bytes_sent"] + g["bytes_received"]
    msgs += 2 * g["neighbours"]
    planar = type(s.far.recip).__name__.startswith("Planar")
    if planar:
        b = cv.planar_allreduce_bytes(p.grid, P)
        out["recip_bytes"] = 2 * b
        tot += 2 * b
        msgs += 2 * math.ceil(math.log2(P)) if P > 1 else 0
    else:
        dtype = np.float32 if p.precision == "single" else np.float64
        f = cv.slab_fft_bytes(p.grid, P, dtype)
        h = cv.halo_plane_bytes(x, box, p.grid, p.support_axes, P, dtype)
        out["recip_bytes"] = int((f["bytes_sent"] + f["bytes_received"] + h["bytes_sent"]
                                  + h["bytes_received"]).max())
        tot += f["bytes_sent"] + f["bytes_received"] + h["bytes_sent"] + h["bytes_received"]
        msgs += 2 * f["messages_sent"] + 4 * h["neighbours"]
        out["fft_slab"] = f["slab"]
    out["planar"] = planar
    out["struct_bytes"] = int(tot.max())
    out["struct_messages"] = int(msgs.max())
    return out


def worker(args):
    import numpy as np
    import petsc4py
    petsc4py.init([sys.argv[0]] + args.petsc)
    from mpi4py import MPI
    from petsc4py import PETSc
    PETSc.Log.begin()
    import fluidbed_mpi as fb
    from fluidbed_mpi.profiling import event_info
    from fluidbed_mpi.solver.terminal import TerminalVelocitySolver
    comm = PETSc.COMM_WORLD
    mpi = comm.tompi4py()
    P = comm.getSize()
    mx = lambda v: mpi.allreduce(v, op=MPI.MAX)
    case = args.case
    rec = dict(case=case, ranks=P, load=os.getloadavg()[0])
    x, box, fixed, settings, F, u = _solve_configuration(case)
    rec["N"] = int(x.shape[0])
    # warm-up (numba kernels, FFT plans) on the same problem, then the timed one; skipped for
    # large N (--warm-max-n), where it would double a minutes-long run: the kernels are in
    # numba's cache and the plans in the FFTW wisdom file after the first run on a machine
    if rec["N"] <= args.warm_max_n:
        s = TerminalVelocitySolver(comm, x, box, fixed, settings)
        s.solve(F, u)
        s.destroy()
    mpi.Barrier()
    s = TerminalVelocitySolver(comm, x, box, fixed, settings)
    rec["setup_s"] = mx(s.setup_time)
    mpi.Barrier()
    k0 = event_info(["KSPSolve"])["KSPSolve"]
    t0 = time.perf_counter()
    _, info = s.solve(F, u)
    rec["solve_s"] = mx(time.perf_counter() - t0)
    k1 = event_info(["KSPSolve"])["KSPSolve"]
    rec["its"] = int(info["iterations"])
    rec["inner_its"] = int(info.get("inner_iterations", 0))
    rec["two_level"] = info["preconditioner"] == "two_level"
    rec["reductions_per_it"] = mx(k1["numReductions"] - k0["numReductions"]) / max(rec["its"], 1)
    rec["petsc_mat_mb"] = mx(_mat_memory(s.rlub, s.pcmat, s.far.m_real) / 2 ** 20)
    counted = _comm_per_apply(s, comm)
    rec.update(counted)
    # per-apply compute on this rank count: the mean time of a few applies of A
    z = s.layout.create_vec()
    yv = z.duplicate()
    z.setRandom()
    mpi.Barrier()
    t0 = time.perf_counter()
    for _ in range(args.applies):
        s.op.mult(z, yv)
    rec["apply_s"] = mx((time.perf_counter() - t0) / args.applies)
    z.destroy()
    yv.destroy()
    if comm.getRank() == 0:
        st = _structural(x, box, fixed, s, P)
        rec.update(st)
    s.destroy()
    rec["rss_mb"] = mx(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0)
    if args.steps > 0:
        sc = _scene_for(case)
        sim = fb.Simulation(sc, comm, log_steps=False)
        sim.run(args.spin_up)
        stats = []
        mpi.Barrier()
        t0 = time.perf_counter()
        sim.run(args.steps, callback=lambda st, x_: stats.append(x_))
        rec["step_s"] = mx((time.perf_counter() - t0) / args.steps)
        solves = sum(x_.solves for x_ in stats)
        rec["step_solves"] = solves / args.steps
        rec["step_its"] = sum(x_.iterations for x_ in stats) / max(solves, 1)
        rec["step_N"] = int(sim.state.positions.shape[0])
        sim.close()
        rec["rss_mb_step"] = mx(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0)
    if comm.getRank() == 0:
        with open(args.json, "w") as fh:
            json.dump(rec, fh)


# ------------------------------------------------------------------------------- the cost model
def predict(rec1: dict, P: int, alpha: float, beta: float, counts: dict) -> dict:
    """Model time per apply of A and per solve on P ranks from the 1-rank record and counts.

    t_apply(P) = t_apply(1) / P + alpha m(P) + B(P) / beta
    t_iter(P)  = (t_solve(1) / its) / P + [m(P) alpha + B(P) / beta] a + r alpha ceil(log2 P)
    with m, B the messages and bytes of one apply (``counts``, max over ranks), a the applies
    per iteration (1, or 1 + inner iterations / outer for two-level), r the reductions per
    iteration (each an Allreduce: log2 P latencies).
    """
    comm_apply = counts["struct_messages"] * alpha + counts["struct_bytes"] / beta
    t_apply = rec1["apply_s"] / P + comm_apply
    its = max(rec1["its"], 1)
    per_it_applies = 1.0 + (rec1["inner_its"] / its if rec1["two_level"] else 0.0)
    red = rec1["reductions_per_it"] * alpha * (math.ceil(math.log2(P)) if P > 1 else 0)
    t_solve = rec1["solve_s"] / P + its * (per_it_applies * comm_apply + red)
    return dict(apply_s=t_apply, solve_s=t_solve, setup_s=rec1["setup_s"] / P)


def _ghost_thickness(rho: float, rc: float) -> float:
    """Effective thickness (a) of the ghost layer on one side of a slab face: a sphere at distance
    d < rc beyond the face is a ghost if an owned sphere lies within rc of it, i.e. in the ball
    cap of volume pi (rc - d)^2 (2 rc + d) / 3 (Poisson placement at density rho, excluded volume
    ignored): integral over d of 1 - exp(-rho V_cap(d))."""
    import numpy as np
    d = np.linspace(0.0, rc, 401)
    cap = np.pi * (rc - d) ** 2 * (2 * rc + d) / 3.0
    f = 1.0 - np.exp(-rho * cap)
    return float(np.sum(0.5 * (f[1:] + f[:-1]) * np.diff(d)))


def analytic_counts(N: int, L, rc_lub: float, rc_real: float, grid, support: int, P: int,
                    itemsize: int = 8) -> dict:
    """Per-apply counts of A on P ranks for a homogeneous 3-D system (no positions needed):
    the slab rules of `comm_volume` in closed form (max over ranks ~ the mean for a uniform bed).

    Pair operators (R_lub to rc_lub, M_real to rc_real): a slab of width w = Lx / P needs the
    spheres in a layer of effective thickness t(rc) (`_ghost_thickness`) on each side, rho Ly Lz
    min(2 t, Lx - w), from min(P - 1, 2 ceil(rc / w)) ranks, and sends as many (24 B a block).
    Slab FFT: 2 x 3 components x 2 itemsize x Mh x 2 (M0 M1 / P)(1 - 1/P) per rank (sent +
    received; needs P <= min(M0, M1)).  Ghost planes: P0 + 1 planes of the window range beyond
    the rank's own, M1 M2 x 3 values each, out in the fold and back in the unfold, for its own
    range and its neighbours': 4 (P0 + 1) planes sent + received.
    """
    Lx, Ly, Lz = (float(v) for v in L)
    rho = N / (Lx * Ly * Lz)
    w = Lx / P
    B = 0.0
    m = 0.0
    if P > 1:
        for rc in (rc_lub, rc_real):
            blocks = rho * Ly * Lz * min(2 * _ghost_thickness(rho, rc), Lx - w)
            B += 2 * 24 * blocks
            m += 2 * min(P - 1, 2 * math.ceil(rc / w))
        M0, M1, M2 = (int(v) for v in grid)
        Mh = M2 // 2 + 1
        B += 2 * 3 * 2 * itemsize * Mh * 2 * (M0 * M1 / P) * (1 - 1 / P)
        m += 2 * 6 * min(P - 1, M1)
        planes = min(support + 1, M0 * (1 - 1 / P))
        B += 4 * planes * M1 * M2 * 3 * itemsize
        m += 4 * min(P - 1, 2 * math.ceil((support + 1) / 2 / max(M0 / P, 1e-9)))
    return dict(struct_bytes=B, struct_messages=m, fft_slab=bool(P <= min(grid[0], grid[1])))


def _params_3d(N: int):
    """Box (3,) and the far-field parameters the solver takes for the phi = 0.3 suspension."""
    from fluidbed_mpi.farfield.parameters import choose_parameters
    from fluidbed_mpi.solver.terminal import derived_tolerances
    L = (N * 4 * math.pi / 3 / 0.3) ** (1 / 3)
    p = choose_parameters((L, L, L), N, derived_tolerances(1e-4)[0])
    return (L, L, L), p


def _counts_3d(N: int, P: int) -> dict:
    from fluidbed_mpi.solver.settings import DEFAULT_LUB_CUTOFF
    L, p = _params_3d(N)
    return analytic_counts(N, L, DEFAULT_LUB_CUTOFF, p.real_cutoff, p.grid, int(max(p.support_axes)), P,
                           4 if p.precision == "single" else 8)


def print_predictions(recs, args):
    """Model predictions for 64-1024 ranks from the largest measured 3-D case's 1-rank record."""
    base = [r for r in recs if r["case"].startswith("3d") and r["ranks"] == 1]
    if not base:
        return
    b = max(base, key=lambda r: r["N"])
    print(f"\n### PREDICTIONS (cost model, not measured): random suspension phi 0.3, from the 1-rank "
          f"record of {b['case']} (per-sphere compute scaled by N/N_ref, same iterations), "
          f"alpha = {args.alpha:g} s, beta = {args.beta:g} B/s\n")
    print("| N | ranks | spheres/rank | comm bytes / msgs per apply | apply ms (compute + comm) | "
          "solve s | set-up s | parallel eff. (solve) | slab FFT possible? |")
    print("|---|---|---|---|---|---|---|---|---|")
    for N in (100000, 1000000):
        scale = N / b["N"]
        r1 = dict(b, apply_s=b["apply_s"] * scale, solve_s=b["solve_s"] * scale,
                  setup_s=b["setup_s"] * scale)
        for P in args.predict_ranks:
            c = _counts_3d(N, P)
            m = predict(r1, P, args.alpha, args.beta, c)
            ideal = r1["solve_s"] / P
            comm_ms = 1e3 * (c["struct_messages"] * args.alpha + c["struct_bytes"] / args.beta)
            print(f"| {N:.0e} | {P} | {N // P} | {c['struct_bytes'] / 1e6:.2f} MB / {c['struct_messages']:.0f} | "
                  f"{1e3 * m['apply_s']:.1f} ({1e3 * r1['apply_s'] / P:.1f} + {comm_ms:.1f}) | "
                  f"{m['solve_s']:.2f} | {m['setup_s']:.2f} | {ideal / m['solve_s']:.2f} | "
                  f"{'yes' if c['fft_slab'] else 'no: P > grid planes'} |")


def print_count_check(recs):
    """The closed-form counts against the structural ones of the measured configurations."""
    rows = [r for r in recs if r["ranks"] > 1 and r["case"].startswith("3d")]
    if not rows:
        return
    print("\n### Closed-form counts (used for the predictions) against the structural counts\n")
    print("| case | ranks | structural bytes | closed form bytes | ratio |")
    print("|---|---|---|---|---|")
    for r in rows:
        c = _counts_3d(int(r["case"][2:]), r["ranks"])
        print(f"| {r['case']} | {r['ranks']} | {r['struct_bytes']} | {c['struct_bytes']:.0f} | "
              f"{c['struct_bytes'] / max(r['struct_bytes'], 1):.2f} |")


# ------------------------------------------------------------------------------- driver side
def run_worker(case, ranks, args, petsc):
    fd, path = tempfile.mkstemp(suffix=".json", prefix="scaling_")
    os.close(fd)
    launcher = args.mpirun.split() + ["-n", str(ranks)]
    cmd = launcher + [sys.executable, os.path.abspath(__file__), "--worker", "--case", case,
                      "--json", path, "--steps", str(0 if args.no_step else args.steps),
                      "--spin-up", str(args.spin_up), "--applies", str(args.applies),
                      "--warm-max-n", str(args.warm_max_n)] + petsc
    env = dict(os.environ, OMP_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1",
               PYTHONPATH=ROOT + os.pathsep + os.environ.get("PYTHONPATH", ""))
    t0 = time.perf_counter()
    r = subprocess.run(cmd, env=env, capture_output=True, text=True)
    try:
        with open(path) as fh:
            rec = json.load(fh) if r.returncode == 0 else None
    except (OSError, json.JSONDecodeError):
        rec = None
    os.unlink(path)
    if rec is None:
        print(f"<!-- {case} on {ranks} ranks failed (exit {r.returncode}): "
              f"{r.stderr.strip().splitlines()[-1:] if r.stderr else ''} -->", flush=True)
    else:
        rec["wall_s"] = time.perf_counter() - t0
    return rec


def fmt(v, spec=".3f"):
    return "-" if v is None else format(v, spec)


def print_tables(recs, args):
    by = {(r["case"], r["ranks"]): r for r in recs}
    print("\n### Solve: strong scaling (fixed N)\n")
    print("| case | N | ranks | set-up s | solve s | GMRES its (inner) | eff. (set-up+solve) | "
          "peak RSS MB/rank | PETSc Mat MB/rank | load |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for r in recs:
        base = by.get((r["case"], 1))
        eff = None
        if base:
            eff = (base["setup_s"] + base["solve_s"]) / (r["ranks"] * (r["setup_s"] + r["solve_s"]))
        its = f"{r['its']}" + (f" ({r['inner_its']})" if r["two_level"] else "")
        print(f"| {r['case']} | {r['N']} | {r['ranks']} | {r['setup_s']:.3f} | {r['solve_s']:.3f} | {its} | "
              f"{fmt(eff, '.2f')} | {r['rss_mb']:.0f} | {r['petsc_mat_mb']:.1f} | {r['load']:.1f} |")
    print("\n### Communication per apply of A (slowest rank; bytes sent + received)\n")
    print("| case | N | ranks | R_lub ghost blocks | M_real ghost blocks | reciprocal bytes | "
          "structural bytes / msgs | counted: PETSc log bytes / msgs | counted: mpi4py bytes / calls | "
          "reductions / iteration | apply ms |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for r in recs:
        recip = "planar Allreduce " if r.get("planar") else ("slab FFT + halo " if r.get("fft_slab", True)
                                                             else "pencil FFT (not slab) ")
        print(f"| {r['case']} | {r['N']} | {r['ranks']} | {r.get('rlub_ghost_blocks', '-')} | "
              f"{r['mreal_ghost_blocks']} | {recip}{r['recip_bytes']} | {r['struct_bytes']} / "
              f"{r['struct_messages']} | {r['petsc_bytes']:.0f} / {r['petsc_messages']:.0f} | "
              f"{r['mpi4py_bytes']:.0f} / {r['mpi4py_calls']:.0f} | {r['reductions_per_it']:.2f} | "
              f"{1e3 * r['apply_s']:.2f} |")
    steps = [r for r in recs if "step_s" in r]
    if steps:
        print("\n### Dynamics step (scene with random placement; exp2ab)\n")
        print("| case | N | ranks | s/step | solves/step | its/solve (outer) | eff. | peak RSS MB/rank |")
        print("|---|---|---|---|---|---|---|---|")
        for r in steps:
            base = by.get((r["case"], 1))
            eff = base["step_s"] / (r["ranks"] * r["step_s"]) if base and "step_s" in base else None
            print(f"| {r['case']} | {r['step_N']} | {r['ranks']} | {r['step_s']:.3f} | "
                  f"{r['step_solves']:.2f} | {r['step_its']:.1f} | {fmt(eff, '.2f')} | {r['rss_mb_step']:.0f} |")
    # weak scaling: N per rank fixed (wideK on K ranks against thesis_cell; 3dN on R against 3d(N/R))
    pairs = []
    for r in recs:
        c, P = r["case"], r["ranks"]
        if P == 1:
            continue
        if c == f"wide{P}":
            pairs.append((by.get(("thesis_cell", 1)), r))
        elif c.startswith("3d") and int(c[2:]) % P == 0:
            pairs.append((by.get((f"3d{int(c[2:]) // P}", 1)), r))
    pairs = [(a, b) for a, b in pairs if a]
    if pairs:
        print("\n### Weak scaling (N per rank fixed): efficiency t(1 rank, N/P) / t(P ranks, N)\n")
        print("| case on 1 rank | case on P ranks | P | solve eff. (set-up+solve) | step eff. |")
        print("|---|---|---|---|---|")
        for a, b in pairs:
            es = (a["setup_s"] + a["solve_s"]) / (b["setup_s"] + b["solve_s"])
            et = a["step_s"] / b["step_s"] if "step_s" in a and "step_s" in b else None
            print(f"| {a['case']} (N={a['N']}) | {b['case']} (N={b['N']}) | {b['ranks']} | {es:.2f} | "
                  f"{fmt(et, '.2f')} |")
    # model against the measurements (P > 1 only, from the 1-rank record and the structural counts)
    rows = [(by.get((r["case"], 1)), r) for r in recs if r["ranks"] > 1]
    rows = [(a, b) for a, b in rows if a]
    if rows:
        print(f"\n### Cost model against the measurements (alpha = {args.alpha:g} s, beta = {args.beta:g} B/s)\n")
        print("| case | ranks | apply ms: model / measured / error | solve s: model / measured / error |")
        print("|---|---|---|---|")
        for a, b in rows:
            m = predict(a, b["ranks"], args.alpha, args.beta, b)
            ea = m["apply_s"] / b["apply_s"] - 1
            es = m["solve_s"] / b["solve_s"] - 1
            print(f"| {b['case']} | {b['ranks']} | {1e3 * m['apply_s']:.2f} / {1e3 * b['apply_s']:.2f} / "
                  f"{100 * ea:+.0f} % | {m['solve_s']:.3f} / {b['solve_s']:.3f} / {100 * es:+.0f} % |")


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--ranks", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--cases", nargs="+", default=DEFAULT_CASES)
    ap.add_argument("--steps", type=int, default=5, help="timed dynamics steps per case")
    ap.add_argument("--spin-up", type=int, default=2, help="untimed steps before them")
    ap.add_argument("--no-step", action="store_true", help="solve only")
    ap.add_argument("--applies", type=int, default=5, help="timed applies of A")
    ap.add_argument("--warm-max-n", type=int, default=20000,
                    help="largest N whose solve is warmed up by an untimed one first")
    ap.add_argument("--mpirun", default="mpirun --oversubscribe" + (" --allow-run-as-root"
                                                                    if os.geteuid() == 0 else ""))
    ap.add_argument("--alpha", type=float, default=ALPHA, help="model latency (s per message)")
    ap.add_argument("--beta", type=float, default=BETA, help="model bandwidth (bytes/s per rank)")
    ap.add_argument("--predict-ranks", type=int, nargs="+", default=[64, 128, 256, 512, 1024])
    ap.add_argument("--json-out", default="", help="also write all records to this JSON file")
    ap.add_argument("--json-in", default="", help="print the tables of records written before")
    # worker mode (internal)
    ap.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--case", default="", help=argparse.SUPPRESS)
    ap.add_argument("--json", default="", help=argparse.SUPPRESS)
    args, petsc = ap.parse_known_args()
    args.petsc = petsc
    if args.worker:
        worker(args)
        return
    if args.json_in:
        with open(args.json_in) as fh:
            recs = json.load(fh)
    else:
        print(f"load average {os.getloadavg()} on {os.cpu_count()} cores; cases {args.cases}, "
              f"ranks {args.ranks}", flush=True)
        recs = []
        for case in args.cases:
            for R in args.ranks:
                rec = run_worker(case, R, args, petsc)
                if rec:
                    recs.append(rec)
                    print(f"<!-- {case} R={R}: {rec['wall_s']:.0f} s wall -->", flush=True)
        if args.json_out:
            with open(args.json_out, "w") as fh:
                json.dump(recs, fh, indent=1)
    print_tables(recs, args)
    print_count_check(recs)
    print_predictions(recs, args)


if __name__ == "__main__":
    main()
