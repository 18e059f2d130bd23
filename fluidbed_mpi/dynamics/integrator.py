"""Time integration of the renormalised-inertia equation of motion (physics.md §2).

    dx/dt = U,        St dU/dt = V(x) - U          (thesis 3.129)

``V(x)`` is the terminal (Stokesian) velocity of the mobile spheres: it depends on the positions
only and costs one resistance solve to evaluate.  Units: lengths in a, velocities in U0, time in
a/U0; ``x``, ``U``, ``V`` are ``(N_mobile, 3)`` float64 arrays of the mobile spheres.

Exponential update (exact for fixed V)
--------------------------------------
With ``z = h/St``, ``e = exp(-z)``, ``phi1(z) = (1 - e^-z)/z`` (``= 0`` for St = 0),

    U(t+h) = V + (U - V) e
    x(t+h) = x + V h + (U - V) h phi1(z)            [= (U - V) St (1 - e^-z)]

``phi1`` is evaluated with ``expm1`` so that tiny ``z`` (large St) loses no digits and huge ``z``
(tiny St) neither overflows nor produces NaN; St = 0 is the exact limit U = V, x += V h.

Schemes (each takes ``velocity_field(x) -> V`` of the mobile spheres and returns
``(x_new, U_new, n_solves)``; ``V0 = V(x)`` may be passed in when the caller already has it,
"first same as last": the terminal velocity at the end of one step is the start of the next)

* ``"exp1"``: exponential Euler, V frozen at V(x_n): one solve per step, first order.
* ``"exp2"``: exponential trapezoidal predictor-corrector (ETD2RK, Cox & Matthews 2002):
  predict with exp1, ``(x*, U*) = exp1(x_n, U_n; V0 = V(x_n))``, solve ``V1 = V(x*)``, and
  integrate the equation exactly with V interpolated linearly in time,
  ``V(t_n + s) ~ V0 + s (V1 - V0)/h``:

      U_{n+1} = V1 + (U_n - V0) e - (V1 - V0) phi1(z)
      x_{n+1} = x_n + h (V0 + V1)/2 + (U_n - V0) h phi1(z) - (V1 - V0) h psi(z)

  with ``psi(z) = (z - 1 + e^-z)/z^2`` (``psi(0) = 1/2``, ``psi -> 0`` as St -> 0, series near 0).
  Derivation: the particular solution for the linear forcing ``V0 + D s`` (``D = (V1 - V0)/h``)
  is ``V0 + D s - St D``; adding the homogeneous part fitted to ``U_n`` and integrating once more
  gives the two lines above.  Since ``V1 - V(x(t_n + h)) = O(h^2)`` (predictor) and the
  interpolation error is ``O(h^2)``, the local error is ``O(h^3)`` and the scheme is second order
  for every St, uniformly: at St = 0 it is Heun's method on ``dx/dt = V(x)``, at large St the
  velocity relaxation is still exact.  Two solves per step (``V(x*)`` and the next ``V0``).
* ``"exp2ab"``: exponential Adams-Bashforth (the multistep ETD2 of Cox & Matthews 2002): the
  same exact integration with V linear in time as exp2, but with the end value extrapolated
  from the last two terminal velocities instead of solved for at a predicted position,
  ``V1 = V0 + (h/h_prev)(V0 - V_prev)``.  One solve per step (the next ``V0``), second order
  (the extrapolation error is O(h^2), so the local error is O(h^3)); the first step, without
  history, is exp1 (one O(h^2) local error, which leaves the global order 2).  Its error
  constant is larger than exp2's (extrapolated rather than interpolated V) at half the solves.
* ``"rk4"``: classical Runge-Kutta on the first-order system (x, U) (as in the thesis); for
  St = 0 it is RK4 on ``dx/dt = V(x)``.  Four solves per step.  Explicit: stable only for
  ``h/St <= 2.78``, so `substeps` adds sub-steps to keep ``h/St <= RK4_MAX_H_OVER_ST``.

Time-step limit
---------------
`substeps` returns the number ``n`` of equal sub-steps ``h = dt/n`` such that no sphere moves
more than ``max_displacement`` (a) in a sub-step: with V fixed over the sub-step, U(s) is a
convex combination of U and V, so ``h max_a max(|U_a|, |V_a|) <= max_displacement`` bounds
every path.  Lubrication stays resolved and the ballistic collision pass sees short paths; the
output clock is still ``dt``.
"""
from __future__ import annotations

import math
from typing import Callable

import numpy as np

from ..errors import InputError

__all__ = [
    "SCHEMES", "SOLVES_PER_STEP", "RK4_MAX_H_OVER_ST", "relaxation_factors", "psi",
    "exponential_update", "linear_forcing_update", "exp1_step", "exp2_step", "exp2ab_step",
    "rk4_step", "step", "substeps",
    "predicted_displacement",
]

VelocityField = Callable[[np.ndarray], np.ndarray]

#: the scheme names accepted by `step` (and by ``time.scheme`` in a scene)
SCHEMES = ("exp1", "exp2", "exp2ab", "rk4")
#: resistance solves per (sub)step, counting the final V(x_{n+1}) reused by the next step
SOLVES_PER_STEP = {"exp1": 1, "exp2": 2, "exp2ab": 1, "rk4": 4}
#: classical RK4 is stable on dU/dt = -U/St for h/St < 2.785; keep a margin
RK4_MAX_H_OVER_ST = 2.5


def _check(h: float, stokes: float) -> None:
    if not (math.isfinite(h) and h > 0.0):
        raise InputError(f"dt = {h!r}: the time step must be finite and > 0 (a/U0)")
    if not (math.isfinite(stokes) and stokes >= 0.0):
        raise InputError(f"stokes = {stokes!r}: the Stokes number must be finite and >= 0")


def relaxation_factors(h: float, stokes: float) -> tuple[float, float]:
    """``(e, phi1)`` = ``(exp(-h/St), (1 - exp(-h/St)) / (h/St))``; ``(0, 0)`` for St = 0.

    ``x`` moves by ``(U - V) h phi1`` relative to ``V h``; both factors lie in [0, 1].
    """
    _check(h, stokes)
    if stokes == 0.0:
        return 0.0, 0.0
    z = h / stokes
    if math.isinf(z):                       # St so small that h/St overflows: the St = 0 limit
        return 0.0, 0.0
    em1 = math.expm1(-z)                    # e^-z - 1 without cancellation for small z
    return em1 + 1.0, -em1 / z


def psi(z: float) -> float:
    """``(z - 1 + e^-z) / z^2`` for ``z = h/St >= 0`` (``1/2`` at 0, ``-> 1/z`` at infinity).

    The weight of ``V1 - V0`` in the exp2 position update.  Below ``z = 0.1`` the alternating
    series ``sum_k (-z)^k / (k + 2)!`` (10 terms, truncation < 1e-17) replaces the formula,
    which cancels catastrophically there.
    """
    if math.isinf(z):
        return 0.0
    if z < 0.1:
        term, total = 0.5, 0.5
        for k in range(1, 10):
            term *= -z / (k + 2)
            total += term
        return total
    if z > 1e8:
        return (1.0 - 1.0 / z) / z
    return (z + math.expm1(-z)) / (z * z)


def exponential_update(x: np.ndarray, U: np.ndarray, V: np.ndarray, h: float,
                       stokes: float) -> tuple[np.ndarray, np.ndarray]:
    """Exact update over ``h`` for fixed V: ``(x(t+h), U(t+h))``, both ``(N, 3)`` float64.

    ``U(t+h) = V + (U - V) e^{-h/St}``, ``x(t+h) = x + V h + (U - V) St (1 - e^{-h/St})``;
    St = 0 gives ``U = V``, ``x + V h``.  Positions are not wrapped into the box.
    """
    e, p1 = relaxation_factors(h, stokes)
    W = U - V
    return x + V * h + W * (h * p1), V + W * e


def predicted_displacement(U: np.ndarray, V: np.ndarray, h: float, stokes: float) -> np.ndarray:
    """``|x(t+h) - x(t)|`` per sphere for fixed V, shape (N,)."""
    e, p1 = relaxation_factors(h, stokes)
    d = V * h + (U - V) * (h * p1)
    return np.sqrt(np.einsum("ij,ij->i", d, d))


def substeps(U: np.ndarray, V: np.ndarray, dt: float, stokes: float, max_displacement: float,
             scheme: str = "exp1", max_substeps: int = 100000) -> int:
    """Number n >= 1 of equal sub-steps of ``dt`` so that no sphere moves more than
    ``max_displacement`` (a) per sub-step.

    For fixed V the velocity ``U(s) = V + (U - V) e^{-s/St}`` is a convex combination of U and
    V, so the path length over ``h`` is at most ``h max(|U|, |V|)``: the bound used here (the
    chord ``predicted_displacement`` can be much shorter when U points against V, which would
    let the path jump over a neighbour).  For ``scheme = "rk4"`` n also keeps
    ``(dt/n)/St <= RK4_MAX_H_OVER_ST`` (stability).  The sub-steps are equal so the step ends
    exactly on the output clock ``t + dt``.
    """
    if not (max_displacement > 0.0):
        raise InputError(f"max_displacement = {max_displacement!r}: must be > 0 (a)")
    n, speed = 1, 0.0
    if U.shape[0]:
        speed = max(float(np.sqrt(np.einsum("ij,ij->i", U, U)).max()),
                    float(np.sqrt(np.einsum("ij,ij->i", V, V)).max()))
        n = max(1, math.ceil(speed * dt / max_displacement * (1.0 - 1e-12)))
    if scheme == "rk4" and stokes > 0.0:
        n = max(n, math.ceil(dt / (RK4_MAX_H_OVER_ST * stokes)))
    if n > max_substeps:
        raise InputError(f"time.dt = {dt!r}: needs {n} sub-steps (> {max_substeps}) to keep moves "
                         f"below time.max_displacement = {max_displacement!r}; the velocities "
                         f"are too large (max speed {speed:.3g} U0)")
    return n


def exp1_step(x: np.ndarray, U: np.ndarray, dt: float, stokes: float,
              velocity_field: VelocityField, V0: np.ndarray | None = None):
    """Exponential Euler: V frozen at V(x). Returns ``(x_new, U_new, n_solves)``."""
    solves = 0
    if V0 is None:
        V0, solves = velocity_field(x), 1
    x1, U1 = exponential_update(x, U, V0, dt, stokes)
    return x1, U1, solves


def exp2_step(x: np.ndarray, U: np.ndarray, dt: float, stokes: float,
              velocity_field: VelocityField, V0: np.ndarray | None = None):
    """Second-order exponential predictor-corrector (ETD2RK). Returns ``(x_new, U_new, n)``.

    See the module docstring for the formula; one solve (two if ``V0`` is not given).
    """
    solves = 0
    if V0 is None:
        V0, solves = velocity_field(x), 1
    e, p1 = relaxation_factors(dt, stokes)
    xp = x + V0 * dt + (U - V0) * (dt * p1)         # exp1 predictor of the position
    V1 = velocity_field(xp)
    solves += 1
    x1, U1 = linear_forcing_update(x, U, V0, V1, dt, stokes)
    return x1, U1, solves


def linear_forcing_update(x: np.ndarray, U: np.ndarray, V0: np.ndarray, V1: np.ndarray,
                          dt: float, stokes: float) -> tuple[np.ndarray, np.ndarray]:
    """Exact ``(x(t+dt), U(t+dt))`` for V varying linearly in time from V0 to V1 over dt.

    The update of exp2 and exp2ab (module docstring); all arrays ``(N, 3)`` float64.
    """
    e, p1 = relaxation_factors(dt, stokes)
    W = U - V0
    ps = 0.0 if stokes == 0.0 else psi(dt / stokes)
    D = V1 - V0
    x1 = x + (0.5 * dt) * (V0 + V1) + W * (dt * p1) - D * (dt * ps)
    U1 = V1 + W * e - D * p1
    return x1, U1


def exp2ab_step(x: np.ndarray, U: np.ndarray, dt: float, stokes: float,
                velocity_field: VelocityField, V0: np.ndarray | None = None,
                V_prev: np.ndarray | None = None, h_prev: float = 0.0):
    """Exponential Adams-Bashforth 2. Returns ``(x_new, U_new, n_solves)``.

    ``V_prev`` is the terminal velocity at the start of the previous step, ``h_prev`` (> 0)
    that step's length; without them the step is exp1.  No solve here when ``V0`` is given.
    """
    solves = 0
    if V0 is None:
        V0, solves = velocity_field(x), 1
    if V_prev is None or not h_prev > 0.0:
        x1, U1 = exponential_update(x, U, V0, dt, stokes)
        return x1, U1, solves
    V1 = V0 + (dt / h_prev) * (V0 - V_prev)
    x1, U1 = linear_forcing_update(x, U, V0, V1, dt, stokes)
    return x1, U1, solves


def rk4_step(x: np.ndarray, U: np.ndarray, dt: float, stokes: float,
             velocity_field: VelocityField, V0: np.ndarray | None = None):
    """Classical RK4 on ``dx/dt = U, dU/dt = (V(x) - U)/St`` (on ``dx/dt = V(x)`` at St = 0).

    Returns ``(x_new, U_new, n_solves)``; three solves (four if ``V0`` is not given).  At
    St = 0 the returned U is ``V(x)`` of the last stage; the caller replaces it by the
    terminal velocity at the new positions.
    """
    solves = 0
    if V0 is None:
        V0, solves = velocity_field(x), 1
    h = dt
    if stokes == 0.0:
        k1 = V0
        k2 = velocity_field(x + 0.5 * h * k1)
        k3 = velocity_field(x + 0.5 * h * k2)
        k4 = velocity_field(x + h * k3)
        x1 = x + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
        return x1, k4, solves + 3
    inv = 1.0 / stokes
    a1 = (V0 - U) * inv
    U2 = U + 0.5 * h * a1
    x2 = x + 0.5 * h * U
    a2 = (velocity_field(x2) - U2) * inv
    U3 = U + 0.5 * h * a2
    x3 = x + 0.5 * h * U2
    a3 = (velocity_field(x3) - U3) * inv
    U4 = U + h * a3
    x4 = x + h * U3
    a4 = (velocity_field(x4) - U4) * inv
    x1 = x + (h / 6.0) * (U + 2.0 * U2 + 2.0 * U3 + U4)
    U1 = U + (h / 6.0) * (a1 + 2.0 * a2 + 2.0 * a3 + a4)
    return x1, U1, solves + 3


_STEPPERS = {"exp1": exp1_step, "exp2": exp2_step, "exp2ab": exp2ab_step, "rk4": rk4_step}


def step(scheme: str, x: np.ndarray, U: np.ndarray, dt: float, stokes: float,
         velocity_field: VelocityField, V0: np.ndarray | None = None,
         V_prev: np.ndarray | None = None, h_prev: float = 0.0):
    """One step of ``scheme`` (one of `SCHEMES`): ``(x_new, U_new, n_solves)``.

    Arrays are ``(N_mobile, 3)`` float64; positions are not wrapped (the caller wraps them).
    ``V_prev``, ``h_prev``: the terminal velocity at the start of the previous step and its
    length, used by the multistep "exp2ab" only.
    """
    try:
        stepper = _STEPPERS[scheme]
    except KeyError:
        raise InputError(f"time.scheme = {scheme!r}: allowed values are {SCHEMES}") from None
    _check(dt, stokes)
    if scheme == "exp2ab":
        return stepper(np.asarray(x, np.float64), np.asarray(U, np.float64), dt, stokes,
                       velocity_field, V0, V_prev, h_prev)
    return stepper(np.asarray(x, np.float64), np.asarray(U, np.float64), dt, stokes,
                   velocity_field, V0)
