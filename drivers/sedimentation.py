#!/usr/bin/env python3
"""Mean sedimentation velocity <U>/U0 of random hard-sphere suspensions, far field or full SD.

physics.md §7, thesis ch. 3 (eqs. 3.77-3.102): for each volume fraction phi, random
equilibrium hard-sphere configurations of N unit spheres in a periodic cube
(`fb.random_hard_spheres`), every sphere pulled by F = -e_z, and

    <U>/U0 = -(1/N) sum_a V_a,z

with V from either

* ``--hydrodynamics farfield`` (default, the original table): the periodic Ewald-summed RPY
  mobility, V = M_inf F (`fb.apply_mobility`, fast path), or
* ``--hydrodynamics full``: the thesis's resistance R = M_inf^-1 + R_lub (far field plus
  pairwise Jeffrey-Onishi lubrication within the centre distance ``--lub-cutoff``), R V = F,
  solved by exactly the solver of the bed runs (`fb.terminal_velocity`, u_inf = 0, no fixed
  spheres, hydrodynamics "full").  Several cut-offs may be given: each configuration is solved
  at each, and the last two give the 1/cut-off extrapolation (the pair correction R_lub decays
  like 21/(4 r^4), so the neglected tail beyond r_c lowers <U> by ~ phi <U>^2 21/(4 r_c)):
      U(r_c -> inf) = (r2 U(r2) - r1 U(r1)) / (r2 - r1).
  The far-field mean over the same configurations is recorded beside it.

Frame (both modes): M_inf excludes k = 0, so the volume-averaged velocity of the box is zero,
the zero-volume-flux (lab) frame of a closed container, in which the net weight is carried by
the mean pressure gradient (the backflow).  The full solve uses the same M_inf with u_inf = 0,
so the same frame; R_lub then acts on the sphere velocities in that frame, as <R_lub> does in
the thesis's (3.85).

Printed beside the measurements:
    (3.83) Batchelor, dilute:          1 - 6.55 phi
    (3.84) Brady & Durlofsky:          (1 - phi)^3 / (1 + 2 phi)
    (3.101) Hayakawa & Ichiki ("Ours"): (1 - phi)^3 / (1 + 2 phi + 1.49 phi (1 - phi)^3)
    Richardson-Zaki (experiment):      (1 - phi)^5.1
    "PY mean":  1 - 5 phi + 3 phi int_2^inf r (g_PY(r) - 1) dr  (mean of M_inf over P-Y g(r),
                (3.79) without its fourth term), and "PY N": minus Hasimoto's 1/L term
                2.837297/L S_PY(0) = 1.7601 (phi/N)^(1/3) S_PY(0) (docs/sedimentation.md §2)
and in full mode (`pair_integrals`, `full_theory`; docs/sedimentation.md §4):
    "P-Y (3.79)": (3.79) with g_PY and the two-sphere mobilities of the thesis's model
                (translation only, `two_sphere_mobility`; Batchelor's torque-free functions,
                which (3.79) means, are not in the code);
    "Ours P-Y": (3.100) = <M>/(1 + <R_lub><M>) with <M> = (3.84) and <R_lub> = (3.97) over g_PY
                (the thesis's curve "Ours with P-Y" of Fig. 3.1);
    "MF r_c":   the same mean-field form with <M> = "PY mean" and <R_lub> over g_PY truncated at
                the solve's cut-off (what the solve would give if (3.100) were exact).

``--packed-bed``: the thesis's closing estimate (sec. 5.2): the full-SD sedimentation velocity of
the packed bed itself (the settled thesis cell, the settled 3D bed, a dense periodic random
packing) and the inflow u* at which the mean velocity of the mobile spheres of the settled bed,
held by its fixed layer, vanishes (`packed_bed`).

Run:  mpirun -n 2 .venv/bin/python drivers/sedimentation.py [--n 300 1000 --samples 8 4 --tol 1e-4]
      .venv/bin/python drivers/sedimentation.py --hydrodynamics full --lub-cutoff 6 12 ...
Writes a JSON table (default out/sedimentation.json) on rank 0, and a CSV with --csv.
"""
from __future__ import annotations

import argparse
import csv
import functools
import json
import os
import sys
import time

import numpy as np
from petsc4py import PETSc

import fluidbed_mpi as fb
from fluidbed_mpi.dynamics import packing
from fluidbed_mpi.errors import InputError
from fluidbed_mpi.nearfield.two_sphere import lubrication_pair_sum_functions, two_sphere_mobility

HYDRODYNAMICS = ("farfield", "full")
#: Hasimoto (1959): a single sphere in a periodic cube of side L settles at 1 - HASIMOTO/L + ...
HASIMOTO = 2.837297
#: large-r limit of r^4 (X + 2Y)_lub (pair sum of R_lub, 15/4 + 2 * 3/4) and of -r^4 f4
#: (the (3.79) fourth-term integrand of the model); used for the tails of the pair integrals
TAIL_R4 = 21.0 / 4.0
#: cut-offs of the packed-bed mode by default (10: the thesis scenes'; 6, 12: the table's pair)
PACKED_LUB_CUTOFFS = (6.0, 10.0, 12.0)


def theory(phi: float) -> dict:
    """The closed-form curves of the thesis's Fig. 3.1 at volume fraction phi (<U>/U0)."""
    return {
        "batchelor_3.83": 1 - 6.55 * phi,
        "brady_durlofsky_3.84": (1 - phi) ** 3 / (1 + 2 * phi),
        "hayakawa_ichiki_3.101": (1 - phi) ** 3 / (1 + 2 * phi + 1.49 * phi * (1 - phi) ** 3),
        "richardson_zaki_5.1": (1 - phi) ** 5.1,
    }


def box_side(n: int, phi: float) -> float:
    """Side L (a) of the periodic cube holding n unit spheres at volume fraction phi."""
    return (n * 4 * np.pi / 3 / phi) ** (1 / 3)


def structure_factor_py(phi: float) -> float:
    """Percus-Yevick S(k -> 0) = (1 - phi)^4 / (1 + 2 phi)^2 of hard spheres."""
    return (1 - phi) ** 4 / (1 + 2 * phi) ** 2


def hasimoto_correction(phi: float, n: int) -> float:
    """Finite-box lowering of the far-field <U>/U0: 2.837297 / L times the P-Y S(0) (module doc)."""
    return HASIMOTO / box_side(n, phi) * structure_factor_py(phi)


# ---------------------------------------------------------------------------------------
# pair integrals of the thesis's dilute theory: (3.79) and (3.97)
# ---------------------------------------------------------------------------------------
#: radius (a) beyond which g_PY - 1 is dropped (|h| < 1e-6 there) and the far end of the
#: g = 1 integrals, whose remainder beyond is TAIL_R4 / R (next term ~ 13 / (2 R^2) < 1e-6)
_R_PY = 60.0
_R_FAR = 4000.0


@functools.lru_cache(maxsize=None)
def _pair_integrands():
    """Grid r (a), from contact to _R_FAR, and the two pair functions of the model on it.

    f4(r) = x11 + 2 y11 + x12 + 2 y12 - 3 (1 + 1/r): the fourth-term integrand of (3.79), the
            two-sphere mobility beyond RPY (zero for RPY: x12 + 2 y12 = 3/r, x11 = y11 = 1);
    fl(r) = (X11 + X12) + 2 (Y11 + Y12) of R_lub = R_2B - (M_2B^inf)^-1, the integrand of (3.97)
            (equal to (3.97)'s X11 + X12 + 2 Y11 + 2 Y12 - 6 r^3 (...) / (...)).
    The two-sphere functions are the thesis model's (translation only, `two_sphere_mobility`,
    `lubrication_pair_sum_functions`): exactly what R = M_inf^-1 + R_lub gives for one pair.
    Geometric spacing near contact (f4 has a log-singular slope there), 5e-3 a to r = 62,
    geometric beyond."""
    xi = np.concatenate([np.geomspace(1e-10, 1e-2, 400, endpoint=False),
                         np.linspace(1e-2, _R_PY, 12000, endpoint=False),
                         np.geomspace(_R_PY, _R_FAR - 2.0, 1200)])
    r = 2.0 + xi
    x11, x12, y11, y12 = two_sphere_mobility(r)
    f4 = x11 + 2 * y11 + x12 + 2 * y12 - 3.0 * (1.0 + 1.0 / r)
    XL, YL = lubrication_pair_sum_functions(r)
    return r, f4, XL + 2 * YL


@functools.lru_cache(maxsize=None)
def _g_on_grid(phi: float, uniform: bool) -> np.ndarray:
    r = _pair_integrands()[0]
    g = np.ones_like(r)
    if not uniform and phi > 0:
        near = r <= _R_PY
        g[near] = packing.percus_yevick_rdf(r[near], phi)
    return g


def _cumulative(r, y):
    return np.concatenate([[0.0], np.cumsum(0.5 * (y[1:] + y[:-1]) * np.diff(r))])


def pair_integrals(phi: float, lub_cutoff: float = np.inf, *, uniform: bool = False) -> dict:
    """The pair integrals of the thesis's dilute theory over g(r) (g_PY, or g = 1 for r >= 2).

    Returns a dict (dimensionless):
      "I3": 3 int_2^inf r (g - 1) dr             (third term of (3.79), / phi)
      "K4": int_2^r_c r^2 g f4 dr                (fourth term of (3.79), / phi)
      "RL": int_2^r_c r^2 g fl dr                (<R_lub> / phi, (3.97); g = 1: (3.98)'s 1.49)
    with r_c = ``lub_cutoff`` (inf: the whole range, with the analytic tail TAIL_R4 / R; a
    finite r_c is what a solve with that lubrication cut-off contains: beyond it the pair is
    pure RPY).  See `_pair_integrands` for f4 and fl.
    """
    if not (lub_cutoff > 2.0):
        raise InputError(f"lub_cutoff = {lub_cutoff}: must be > 2 (centre distance, a)")
    if not 0.0 <= phi < 0.6:
        raise InputError(f"phi = {phi}: must be in [0, 0.6)")
    r, f4, fl = _pair_integrands()
    g = _g_on_grid(float(phi), bool(uniform))
    near = r <= _R_PY
    i3 = 3.0 * np.trapz(r[near] * (g[near] - 1.0), r[near])
    out = {"I3": float(i3)}
    for key, f, sign in (("K4", f4, -1.0), ("RL", fl, 1.0)):
        cum = _cumulative(r, r * r * g * f)
        if np.isinf(lub_cutoff):
            val = cum[-1] + sign * TAIL_R4 / r[-1]
        elif lub_cutoff >= r[-1]:
            val = cum[-1] + sign * TAIL_R4 * (1.0 / r[-1] - 1.0 / lub_cutoff)
        else:
            val = np.interp(lub_cutoff, r, cum)
        out[key] = float(val)
    return out


def full_theory(phi: float, lub_cutoffs=()) -> dict:
    """The lubrication-aware theory columns at phi (docs/sedimentation.md §4):

    model_dilute_inf / _rc<r>: 1 + phi (-5 + K4), the exact O(phi) result of the thesis's
        model R = M_inf^-1 + R_lub (translation only) for the whole lubrication range / the
        cut-off r_c (the dilute limit the full solve must approach);
    py_3.79_model: (3.79) with g_PY, all orders of g kept but only pairs ("P-Y" of Fig. 3.1,
        with the model's two-sphere functions);
    ours_py_3.100: (3.100) <M>/(1 + <R_lub><M>), <M> = (3.84), <R_lub> = phi RL over g_PY
        ("Ours with P-Y" of Fig. 3.1);
    mf_py_inf / _rc<r>: (3.100) with <M> = the P-Y far-field mean and <R_lub> over g_PY over the
        whole range / truncated at r_c;
    rlub_uniform: RL over g = 1 (the thesis's 1.49 of (3.98)).
    """
    bd = (1 - phi) ** 3 / (1 + 2 * phi)
    m_py = packing.percus_yevick_far_field_mean(phi) if phi > 0 else 1.0
    py = pair_integrals(phi)
    un = pair_integrals(phi, uniform=True)
    out = {
        "model_dilute_inf": 1.0 + phi * (-5.0 + un["K4"]),
        "py_3.79_model": 1.0 - 5.0 * phi + phi * py["I3"] + phi * py["K4"],
        "ours_py_3.100": bd / (1.0 + phi * py["RL"] * bd),
        "mf_py_inf": m_py / (1.0 + phi * py["RL"] * m_py),
        "rlub_uniform": un["RL"],
    }
    for rc in lub_cutoffs:
        out[f"model_dilute_rc{rc:g}"] = 1.0 + phi * (-5.0 + pair_integrals(phi, rc, uniform=True)["K4"])
        out[f"mf_py_rc{rc:g}"] = m_py / (1.0 + phi * pair_integrals(phi, rc)["RL"] * m_py)
    return out


# ---------------------------------------------------------------------------------------
# the measurement
# ---------------------------------------------------------------------------------------
def mean_settling_velocity(x, box, *, hydrodynamics: str = "farfield", tol: float = 1e-4,
                           lub_cutoff: float | None = None, fixed=None, forces=None,
                           u_inf=(0.0, 0.0, 0.0), method: str = "fast", comm=None,
                           return_velocities: bool = False):
    """<U>/U0 = -(mean over the mobile spheres of V_z) (float), by far field or full SD.

    Parameters
    ----------
    x : (N, 3) float64 centres (a), non-overlapping, inside the box
    box : side or (Lx, Ly, Lz) (a), periodic
    hydrodynamics : "farfield" (V = M_inf F, `fb.apply_mobility`) or "full"
        (R V = F + R u_inf, R = M_inf^-1 + R_lub, `fb.terminal_velocity`, the bed's solve)
    tol : relative accuracy of the solve (far field and Krylov), as in the scenes
    lub_cutoff : lubrication cut-off, centre distance (a) > 2 ("full" only; None: the
        solver's default)
    fixed : (N,) bool, spheres held at rest ("full" only); their forces are not counted
    forces : (N_mobile, 3) forces (6 pi mu a U0), default gravity -e_z on every mobile sphere
    u_inf : (3,) uniform inflow (U0), "full" only (0: the zero-volume-flux frame)
    method : "fast" (distributed Krylov / FFT Ewald) or "direct" (the dense oracle)
    comm : communicator (default PETSc.COMM_WORLD); inputs identical on every rank, the
        result is identical on every rank
    return_velocities : also return V (N_mobile, 3)
    """
    if hydrodynamics not in HYDRODYNAMICS:
        raise InputError(f"hydrodynamics = {hydrodynamics!r}: allowed values are {HYDRODYNAMICS}")
    if method not in ("fast", "direct"):
        raise InputError(f"method = {method!r}: allowed values are ('fast', 'direct')")
    x = np.asarray(x, float)
    if hydrodynamics == "farfield":
        if fixed is not None and np.any(fixed):
            raise InputError("fixed: far-field mode has no fixed spheres (use hydrodynamics='full')")
        if np.any(np.asarray(u_inf, float) != 0):
            raise InputError("u_inf: far-field mode is the zero-volume-flux frame only (u_inf = 0)")
        F = np.tile([0.0, 0.0, -1.0], (x.shape[0], 1)) if forces is None else forces
        V = fb.apply_mobility(x, box, F, tol=tol, method="ewald" if method == "direct" else "fast",
                              comm=comm)
    else:
        V = fb.terminal_velocity(x, box, forces=forces, fixed=fixed, u_inf=u_inf,
                                 lubrication=True, lub_cutoff=lub_cutoff, tol=tol, method=method,
                                 comm=comm, hydrodynamics="full")
    u = float(-V[:, 2].mean())
    return (u, V) if return_velocities else u


def _stats(vals) -> dict:
    v = [float(a) for a in vals]
    err = float(np.std(v, ddof=1) / np.sqrt(len(v))) if len(v) > 1 else float("nan")
    return dict(samples=v, mean=float(np.mean(v)), stderr=err)


def extrapolate_cutoff(u1, u2, r1: float, r2: float):
    """U(r_c -> inf) from U at two cut-offs r1 < r2, assuming U = U_inf + b / r_c (the R_lub
    tail r^-4 summed over r^2 dr neighbours).  Arrays or floats."""
    return (r2 * np.asarray(u2) - r1 * np.asarray(u1)) / (r2 - r1)


def finite_size_fit(n, phi: float, u, err, c: float | None = None) -> dict:
    """Weighted least squares of U_N = U_inf - c h, h = (phi/N)^(1/3) (Hasimoto's 1/L:
    2.837297 / L = 1.7601 h).  ``c`` given: only U_inf is fitted; None: c too (needs >= 2 N).
    Returns dict(u_inf, u_inf_err, c, c_err, chi2, dof); errors from the given standard errors
    (not rescaled by chi2)."""
    h = (phi / np.asarray(n, float)) ** (1 / 3)
    u = np.asarray(u, float)
    w = 1.0 / np.asarray(err, float) ** 2
    if c is not None:
        y = u + c * h
        ui = float(np.sum(w * y) / np.sum(w))
        chi2 = float(np.sum(w * (y - ui) ** 2))
        return dict(u_inf=ui, u_inf_err=float(1 / np.sqrt(np.sum(w))), c=float(c), c_err=0.0,
                    chi2=chi2, dof=len(u) - 1)
    if len(u) < 2:
        raise InputError("finite_size_fit: c free needs at least 2 values of N")
    A = np.column_stack([np.ones_like(h), -h])
    cov = np.linalg.inv(A.T @ (w[:, None] * A))
    p = cov @ (A.T @ (w * u))
    chi2 = float(np.sum(w * (u - A @ p) ** 2))
    return dict(u_inf=float(p[0]), u_inf_err=float(np.sqrt(cov[0, 0])), c=float(p[1]),
                c_err=float(np.sqrt(cov[1, 1])), chi2=chi2, dof=len(u) - 2)


# ---------------------------------------------------------------------------------------
# the packed bed (thesis sec. 5.2)
# ---------------------------------------------------------------------------------------
def bed_volume_fraction(x, box, fixed, margin: float = 4.0) -> dict:
    """Volume fraction of a settled bed away from its ends: the spheres with centres in
    z_lo <= z < z_hi, z_lo = (highest fixed centre, or lowest mobile one) + margin, z_hi =
    (highest mobile centre) - margin, times 4 pi / 3 over Lx Ly (z_hi - z_lo).  Also the
    area fraction of the disks (pi per sphere over Lx (z_hi - z_lo)) for a quasi-2D bed."""
    b = fb.geometry.as_box(box)
    z = x[:, 2]
    mob = ~np.asarray(fixed, bool)
    z_lo = (z[~mob].max() if (~mob).any() else z[mob].min()) + margin
    z_hi = z[mob].max() - margin
    n = int(np.count_nonzero((z >= z_lo) & (z < z_hi)))
    Lx, Ly = b.L[0], b.L[1]
    return dict(phi=float(n * 4 * np.pi / 3 / (Lx * Ly * (z_hi - z_lo))),
                area_fraction=float(n * np.pi / (Lx * (z_hi - z_lo))), z_lo=float(z_lo),
                z_hi=float(z_hi), n_counted=n)


def packed_bed(x, box, fixed, *, lub_cutoffs=PACKED_LUB_CUTOFFS, tol: float = 1e-4, comm=None,
               say=lambda *a, **k: None) -> list:
    """Full-SD estimates for one settled configuration, per lubrication cut-off (list of dicts):

    free:   <U>/U0 of the mobile spheres alone (the fixed layer removed; bed3d's touching
            sheet would put pairs at contact) with F = -e_z, no inflow: the hindered settling
            velocity of the packed configuration (zero-volume-flux frame)
    v0, w:  with the fixed layer held at rest, -<V_z> of the mobile spheres under gravity
            (u_inf = 0), and <V_z> under a unit inflow u_inf = e_z without gravity (F = 0);
    u_star: v0 / w, the inflow at which the mean velocity of the mobile spheres vanishes
            (V is linear in F and u_inf): the model's hydrodynamic fluidization onset of that bed.
    """
    fixed = np.asarray(fixed, bool)
    out = []
    for rc in lub_cutoffs:
        t0 = time.perf_counter()
        row = dict(lub_cutoff=float(rc), tol=tol)
        row["free"] = mean_settling_velocity(x[~fixed], box, hydrodynamics="full", tol=tol,
                                             lub_cutoff=rc, comm=comm)
        if fixed.any():
            nm = int((~fixed).sum())
            row["v0"] = mean_settling_velocity(x, box, hydrodynamics="full", tol=tol,
                                               lub_cutoff=rc, fixed=fixed, comm=comm)
            row["w"] = -mean_settling_velocity(x, box, hydrodynamics="full", tol=tol,
                                               lub_cutoff=rc, fixed=fixed, comm=comm,
                                               forces=np.zeros((nm, 3)), u_inf=(0.0, 0.0, 1.0))
            row["u_star"] = row["v0"] / row["w"]
        row["wall_s"] = time.perf_counter() - t0
        say("   r_c = %5.1f  free <U>/U0 = %.5f%s  (%.1f s)" % (
            rc, row["free"], "" if "v0" not in row else
            "   held layer: v0 = %.5f, w = %.4f, u* = %.4f" % (row["v0"], row["w"], row["u_star"]),
            row["wall_s"]), flush=True)
        out.append(row)
    if len(out) >= 2:
        # the 1/r_c extrapolation from the last two cut-offs, as in the table
        a, b = out[-2], out[-1]
        row = dict(lub_cutoff="inf", tol=tol)
        for k in ("free", "v0", "w"):
            if k in b:
                row[k] = float(extrapolate_cutoff(a[k], b[k], a["lub_cutoff"], b["lub_cutoff"]))
        if "v0" in row:
            row["u_star"] = row["v0"] / row["w"]
        say("   r_c -> inf (from %g, %g): free %.5f%s" % (
            a["lub_cutoff"], b["lub_cutoff"], row["free"],
            "" if "v0" not in row else ", u* = %.4f" % row["u_star"]), flush=True)
        out.append(row)
    return out


def _packed_bed_main(args, comm, say) -> dict:
    from fluidbed_mpi.dynamics.placement import placed_positions
    here = os.path.dirname(os.path.abspath(__file__))
    root = os.path.dirname(here)
    cuts = sorted(args.lub_cutoff) if args.lub_cutoff else list(PACKED_LUB_CUTOFFS)
    res = dict(tol=args.tol, ranks=comm.getSize(), lub_cutoffs=cuts, beds=[])
    # 1. the settled thesis cell (quasi-2D monolayer, Ly = 2: each sphere touches its y-image)
    beds = []
    if "thesis_cell" in args.packed_beds:
        d = np.load(os.path.join(root, "tests", "data", "settled_thesis_cell.npz"))
        box = tuple(fb.load_scene("thesis_cell").box.size)
        beds.append(("thesis_cell", d["x"], box, d["fixed"], "tests/data/settled_thesis_cell.npz"))
    # 1b. the thesis cell as the current code settles it (scene thesis_cell, 500 settling steps:
    #     the start of the u_inf-line runs of docs/results/README.md; mobile centres only)
    if "thesis_cell_settled" in args.packed_beds:
        sc = fb.load_scene("thesis_cell")
        xm = np.load(os.path.join(root, "docs", "results", "sedimentation_thesis_cell_settled.npz"))["positions"]
        xt, ft = placed_positions(sc, xm)
        beds.append(("thesis_cell_settled", xt, tuple(sc.box.size), ft,
                     "docs/results/sedimentation_thesis_cell_settled.npz"))
    # 2. the settled 3D bed (scene bed3d: 1000 mobile above a touching 10 x 10 fixed sheet)
    if "bed3d" in args.packed_beds:
        sc = fb.load_scene("bed3d")
        xm = np.load(os.path.join(root, "docs", "results", "sedimentation_bed3d_settled.npz"))["positions"]
        x3, f3 = placed_positions(sc, xm)
        beds.append(("bed3d", x3, tuple(sc.box.size), f3, "docs/results/sedimentation_bed3d_settled.npz"))
    for name, x, b, fixed, src in beds:
        vf = bed_volume_fraction(x, b, fixed)
        say(f"# {name}: {x.shape[0]} spheres ({int(fixed.sum())} fixed), box {b}, from {src}; "
            f"interior phi = {vf['phi']:.3f}"
            + (f" (area fraction {vf['area_fraction']:.3f})" if b[1] <= 2.0 else "")
            + f", (3.101) there {theory(vf['phi'])['hayakawa_ichiki_3.101']:.4f}", flush=True)
        rows = packed_bed(x, b, fixed, lub_cutoffs=cuts, tol=args.tol, comm=comm, say=say)
        res["beds"].append(dict(name=name, source=src, n=int(x.shape[0]), n_fixed=int(fixed.sum()),
                                box=list(b), volume_fraction=vf,
                                theory=theory(vf["phi"]), rows=rows))
    # 3. dense periodic packings, no fixed spheres: 3D random hard spheres at the generator's
    #    densest working phi (N = --n[0]), and quasi-2D hard disks in the thesis cell's
    #    cross-section (34 x 2, 256 spheres, Lz from the area fraction eta; phi = 2 eta / 3)
    dense = []
    if "random" in args.packed_beds:
        dense += [(f"random_phi{phi:g}", phi, args.n[0], (box_side(args.n[0], phi),) * 3, False)
                  for phi in args.packed_phi]
    if "q2d" in args.packed_beds:
        dense += [(f"quasi2d_eta{eta:g}", 2.0 * eta / 3.0, 256, (34.0, 2.0, 256 * np.pi / (34.0 * eta)),
                   True) for eta in args.packed_eta]
    for name, phi, n, b, q2d in dense:
        say(f"# {name}: periodic, phi = {phi:.4f}, N = {n}, box {tuple(round(v, 3) for v in b)}, "
            f"{args.samples[0]} configurations", flush=True)
        vals = {rc: [] for rc in cuts}
        t0 = time.perf_counter()
        for s in range(args.samples[0]):
            x = fb.random_hard_spheres(n, b, seed=args.seed + 1000 * s + int(phi * 1e4), quasi2d=q2d)
            for rc in cuts:
                vals[rc].append(mean_settling_velocity(x, b, hydrodynamics="full", tol=args.tol,
                                                       lub_cutoff=rc, comm=comm))
        rows = [dict(lub_cutoff=float(rc), **_stats(vals[rc])) for rc in cuts]
        if len(cuts) >= 2:
            rows.append(dict(lub_cutoff="inf", **_stats(extrapolate_cutoff(
                vals[cuts[-2]], vals[cuts[-1]], cuts[-2], cuts[-1]))))
        for r in rows:
            say(f"   r_c = {r['lub_cutoff']!s:>5}  <U>/U0 = {r['mean']:.5f} +- {r['stderr']:.5f}")
        res["beds"].append(dict(name=name, n=n, box=list(b), quasi2d=q2d,
                                volume_fraction=dict(phi=phi), theory=theory(phi), rows=rows,
                                wall_s=time.perf_counter() - t0))
    return res


# ---------------------------------------------------------------------------------------
def _fmt_row(cols):
    return " ".join(f"{c:>9}" if isinstance(c, str) else f"{c:9.4f}" for c in cols)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--n", type=int, nargs="+", default=[2000],
                    help="spheres per configuration, one or several (default 2000)")
    ap.add_argument("--phi", type=float, nargs="+", default=[0.01, 0.05, 0.1, 0.2, 0.3, 0.4],
                    help="volume fractions")
    ap.add_argument("--samples", type=int, nargs="+", default=[4],
                    help="random configurations per phi: one value, or one per --n")
    ap.add_argument("--tol", type=float, default=1e-4, help="solve tolerance (far field and Krylov)")
    ap.add_argument("--hydrodynamics", default="farfield", choices=HYDRODYNAMICS,
                    help="farfield: V = M_inf F (default); full: R = M_inf^-1 + R_lub, the bed's solve")
    ap.add_argument("--lub-cutoff", type=float, nargs="+", default=None,
                    help="full: lubrication cut-off(s), centre distance (a) > 2; with two or more "
                         "the last two give the 1/r_c extrapolation (default: the solver's, 4)")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--mc-sweeps", type=int, default=None,
                    help="hard-sphere Monte Carlo sweeps of random_hard_spheres (default: its "
                         "default, equilibrium configurations; 0: the clustered push-apart placement)")
    ap.add_argument("--start", default="lattice", choices=["lattice", "random"],
                    help="random_hard_spheres start (random + --mc-sweeps 0: the old clustered placement)")
    ap.add_argument("--packed-bed", action="store_true",
                    help="the packed-bed estimates (thesis sec. 5.2) instead of the table; uses "
                         "--lub-cutoff (default 6 10 12; the last two extrapolated), --tol, --packed-phi with --n[0], --samples[0]")
    ap.add_argument("--packed-phi", type=float, nargs="*", default=[0.55, 0.575],
                    help="--packed-bed: volume fractions of the dense periodic random packings")
    ap.add_argument("--packed-eta", type=float, nargs="*", default=[0.80, 0.85],
                    help="--packed-bed: area fractions of the dense quasi-2D disk packings")
    ap.add_argument("--packed-beds", nargs="+",
                    default=["thesis_cell", "thesis_cell_settled", "bed3d", "random", "q2d"],
                    choices=["thesis_cell", "thesis_cell_settled", "bed3d", "random", "q2d"],
                    help="--packed-bed: which configurations")
    ap.add_argument("--out", default="out/sedimentation.json")
    ap.add_argument("--csv", default=None, help="also write the table as CSV (rank 0)")
    ap.add_argument("--fit-csv", default=None,
                    help="also write the finite-size extrapolation (several --n) as CSV")
    args = ap.parse_args(argv)
    if min(args.n) < 1 or min(args.samples) < 1:
        ap.error("--n and --samples must be >= 1")
    if len(args.samples) not in (1, len(args.n)):
        ap.error(f"--samples: give one value or one per --n ({len(args.n)}), got {len(args.samples)}")
    if args.lub_cutoff is not None and min(args.lub_cutoff) <= 2.0:
        ap.error("--lub-cutoff: each must be > 2 (centre distance, a)")
    samples = dict(zip(args.n, args.samples * len(args.n) if len(args.samples) == 1 else args.samples))
    full = args.hydrodynamics == "full"
    cuts = sorted(args.lub_cutoff) if args.lub_cutoff else [4.0]

    comm = PETSc.COMM_WORLD
    rank = comm.getRank()
    say = print if rank == 0 else (lambda *a, **k: None)
    t_start = time.perf_counter()
    if args.packed_bed:
        res = _packed_bed_main(args, comm, say)
        res["wall_s"] = time.perf_counter() - t_start
        _write_json(args.out, res, rank, say)
        return 0

    what = ("full SD, R = M_inf^-1 + R_lub (fb.terminal_velocity), lub_cutoff = "
            + " ".join(f"{c:g}" for c in cuts) if full else "far field only (periodic RPY, Ewald)")
    say(f"# <U>/U0 of random hard-sphere suspensions, {what}, N = {args.n}, configurations "
        f"{[samples[n] for n in args.n]}, tol = {args.tol:g}, {comm.getSize()} MPI rank(s), "
        f"mc_sweeps = {'default' if args.mc_sweeps is None else args.mc_sweeps}, start = {args.start}")
    if full:
        ext = len(cuts) >= 2
        heads = (["phi", "N", "farfield"] + [f"rc={c:g}" for c in cuts] + (["rc->inf", "+-"] if ext else ["+-"])
                 + ["(3.83)", "(3.84)", "(3.101)", "RZ5.1", "PYmean", "P-Y3.79", "OursPY", "MF rc", "s/config"])
    else:
        heads = ["phi", "N", "<U>/U0", "+-", "(3.83)", "(3.84)", "(3.101)", "RZ n=5.1", "PY mean",
                 "PY N", "s/config"]
    say(" ".join(f"{h:>9}" for h in heads), flush=True)
    rows = []
    for n in args.n:
        for phi in args.phi:
            L = box_side(n, phi)
            far, fulls = [], {c: [] for c in cuts}
            t0 = time.perf_counter()
            for s in range(samples[n]):
                x = fb.random_hard_spheres(n, L, seed=args.seed + 1000 * s + int(phi * 1e4),
                                           mc_sweeps=args.mc_sweeps, start=args.start)
                far.append(mean_settling_velocity(x, L, hydrodynamics="farfield", tol=args.tol,
                                                  comm=comm))
                if full:
                    for c in cuts:
                        fulls[c].append(mean_settling_velocity(x, L, hydrodynamics="full",
                                                               tol=args.tol, lub_cutoff=c, comm=comm))
            dt = (time.perf_counter() - t0) / samples[n]
            th = theory(phi)
            th["py_far_field_mean"] = packing.percus_yevick_far_field_mean(phi)
            th["py_finite_box"] = th["py_far_field_mean"] - hasimoto_correction(phi, n)
            st = _stats(far)
            if not full:
                say(_fmt_row([f"{phi:.3f}", f"{n}", st["mean"], st["stderr"], th["batchelor_3.83"],
                              th["brady_durlofsky_3.84"], th["hayakawa_ichiki_3.101"],
                              th["richardson_zaki_5.1"], th["py_far_field_mean"],
                              th["py_finite_box"], dt]), flush=True)
                rows.append(dict(phi=phi, box=L, n=n, s_per_config=dt, **st, **th))
                continue
            th.update(full_theory(phi, cuts))
            row = dict(phi=phi, box=L, n=n, s_per_config=dt, farfield=st,
                       full={f"{c:g}": _stats(fulls[c]) for c in cuts}, **th)
            if ext:
                row["full"]["inf"] = _stats(extrapolate_cutoff(fulls[cuts[-2]], fulls[cuts[-1]],
                                                               cuts[-2], cuts[-1]))
            best = row["full"]["inf" if ext else f"{cuts[-1]:g}"]
            say(_fmt_row([f"{phi:.3f}", f"{n}", st["mean"]] + [row["full"][f"{c:g}"]["mean"] for c in cuts]
                         + ([best["mean"], best["stderr"]] if ext else [best["stderr"]])
                         + [th["batchelor_3.83"], th["brady_durlofsky_3.84"], th["hayakawa_ichiki_3.101"],
                            th["richardson_zaki_5.1"], th["py_far_field_mean"], th["py_3.79_model"],
                            th["ours_py_3.100"], th[f"mf_py_rc{cuts[-1]:g}"], dt]), flush=True)
            rows.append(row)
    fits = _fits(rows, args, full, cuts, say) if len(args.n) >= 2 else []
    res = dict(tol=args.tol, ranks=comm.getSize(), mc_sweeps=args.mc_sweeps, start=args.start,
               hydrodynamics=args.hydrodynamics, lub_cutoffs=cuts if full else None,
               frame="zero volume-averaged velocity (M_inf without k = 0), u_inf = 0",
               wall_s=time.perf_counter() - t_start, rows=rows, fits=fits)
    _write_json(args.out, res, rank, say)
    if rank == 0 and args.csv:
        _write_csv(args.csv, _csv_rows(rows, full))
        say(f"# CSV written to {args.csv}")
    if rank == 0 and args.fit_csv and fits:
        _write_csv(args.fit_csv, fits)
        say(f"# fit CSV written to {args.fit_csv}")
    say(f"# frame: zero volume-averaged velocity (k = 0 excluded from M_inf), as in the thesis; "
        f"wall time {res['wall_s']:.0f} s")
    return 0


def _quantities(rows, full):
    """(name, row -> {mean, stderr}) of every measured column."""
    yield "farfield", (lambda r: r["farfield"]) if full else (lambda r: r)
    if full:
        for k in rows[0]["full"]:
            yield f"full_rc{k}", lambda r, k=k: r["full"][k]


def _fits(rows, args, full, cuts, say) -> list:
    """Finite-size fits per phi and quantity: c fixed at 1.7601 S_PY(0) (the far field's
    Hasimoto term), and c free; the c that the mean-field reading predicts for the full solve,
    1.7601 S(0) (U_full / U_far)^2 (docs/sedimentation.md §4), is recorded beside it."""
    out = []
    say("# finite-size extrapolation U_N = U_inf - c (phi/N)^(1/3): quantity, phi, "
        "U_inf (c = 1.76 S0), chi2/dof, U_inf (c free), c free, c pred")
    for phi in args.phi:
        sel = [r for r in rows if r["phi"] == phi]
        if len(sel) < 2:
            continue
        ns = [r["n"] for r in sel]
        c_far = 1.7601 * structure_factor_py(phi)
        uinf_far = None
        for name, get in _quantities(sel, full):
            u = [get(r)["mean"] for r in sel]
            e = [get(r)["stderr"] for r in sel]
            fx = finite_size_fit(ns, phi, u, e, c=c_far)
            fr = finite_size_fit(ns, phi, u, e)
            if name == "farfield":
                uinf_far = fx["u_inf"]
            c_pred = c_far * (fx["u_inf"] / uinf_far) ** 2
            # the mean-field c: iterate once with the fitted U_inf of this quantity
            fp = finite_size_fit(ns, phi, u, e, c=c_pred)
            c_pred = c_far * (fp["u_inf"] / uinf_far) ** 2
            fp = finite_size_fit(ns, phi, u, e, c=c_pred)
            rec = dict(phi=phi, quantity=name, n=" ".join(map(str, ns)),
                       u_inf_cS0=fx["u_inf"], err_cS0=fx["u_inf_err"], chi2_cS0=fx["chi2"], dof_cS0=fx["dof"],
                       u_inf_cpred=fp["u_inf"], err_cpred=fp["u_inf_err"], chi2_cpred=fp["chi2"], c_pred=c_pred,
                       u_inf_cfree=fr["u_inf"], err_cfree=fr["u_inf_err"], c_free=fr["c"], c_free_err=fr["c_err"],
                       chi2_cfree=fr["chi2"], dof_cfree=fr["dof"], c_S0=c_far)
            th = dict(theory(phi), py_far_field_mean=packing.percus_yevick_far_field_mean(phi))
            if full:
                th.update(full_theory(phi, cuts))
            rec.update(th)
            out.append(rec)
            say(f"  {name:>12} {phi:5.2f}  {fx['u_inf']:.4f}+-{fx['u_inf_err']:.4f} "
                f"{fx['chi2']:.1f}/{fx['dof']}   {fr['u_inf']:.4f}+-{fr['u_inf_err']:.4f}   "
                f"{fr['c']:.3f}+-{fr['c_err']:.3f}   {c_pred:.3f} (-> {fp['u_inf']:.4f}, "
                f"chi2 {fp['chi2']:.1f})")
    return out


def _csv_rows(rows, full) -> list:
    out = []
    for r in rows:
        rec = dict(phi=r["phi"], n=r["n"], box=r["box"], s_per_config=r["s_per_config"])
        if full:
            rec["samples"] = len(r["farfield"]["samples"])
            rec["farfield_mean"], rec["farfield_stderr"] = r["farfield"]["mean"], r["farfield"]["stderr"]
            for k, v in r["full"].items():
                rec[f"full_rc{k}_mean"], rec[f"full_rc{k}_stderr"] = v["mean"], v["stderr"]
        else:
            rec["samples"] = len(r["samples"])
            rec["mean"], rec["stderr"] = r["mean"], r["stderr"]
        rec.update({k: v for k, v in r.items() if isinstance(v, float) and k not in rec
                    and k not in ("mean", "stderr")})
        out.append(rec)
    return out


def _write_csv(path, recs):
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    keys = list(recs[0].keys())
    with open(path + ".tmp", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=keys)
        w.writeheader()
        for r in recs:
            w.writerow({k: (f"{v:.6g}" if isinstance(v, float) else v) for k, v in r.items()})
    os.replace(path + ".tmp", path)


def _write_json(path, res, rank, say):
    if rank == 0:
        os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
        tmp = path + ".tmp"
        with open(tmp, "w") as f:
            json.dump(res, f, indent=1)
        os.replace(tmp, path)       # atomic: a killed run never leaves a torn file
        say(f"# written to {path}")


if __name__ == "__main__":
    sys.exit(main())
