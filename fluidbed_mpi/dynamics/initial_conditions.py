"""The starting state of a run: placement (`placement`), then the settling stage (`settling`)
where the scene asks for it (``particles.init = "settled"``).

`initial_positions(scene, comm)` returns ``(positions, fixed)``: positions ``(N_total, 3)``
float64 in a, inside the box, mobile spheres first (``0..n_mobile-1``) then the fixed layer,
and the ``(N_total,)`` bool mask of the fixed spheres; `initial_state` the `State` a
`Simulation` starts from, with the settling record.  Identical on every rank.

Layering (no import cycle): ``placement`` <- ``simulation`` <- ``settling`` <- this module.
"""
from __future__ import annotations

import numpy as np

from ..config import Scene
from .placement import LATTICE_SPACING, fixed_layer_positions, placed_mobile_positions, placed_positions
from .settling import (SETTLE_DT, SETTLE_MAX_DISPLACEMENT, SETTLE_MAX_STEPS, SETTLE_TOL,
                       SettleResult, cached_settled_bed, settle, settle_bed, settle_cache_dir,
                       settle_key)
from .simulation import State

__all__ = ["initial_positions", "initial_state", "fixed_layer_positions", "mobile_positions",
           "settle", "settle_bed", "cached_settled_bed", "SettleResult", "settle_cache_dir", "settle_key",
           "LATTICE_SPACING", "SETTLE_TOL", "SETTLE_MAX_STEPS", "SETTLE_DT",
           "SETTLE_MAX_DISPLACEMENT"]


def mobile_positions(scene: Scene, comm=None, *, progress=None, settle_record=None
                     ) -> np.ndarray:
    """Initial centres of the mobile spheres, ``(n_mobile, 3)`` float64 (see module doc).

    ``init = "settled"``: ``progress`` is passed to `settle_bed`; ``settle_record`` (a dict),
    if given, receives `SettleResult.record`.
    """
    if scene.particles.init == "settled" and scene.particles.n_mobile:
        # (the random placement the settling starts from is made only on a cache miss)
        res = settle_bed(scene, None, fixed_layer_positions(scene), comm,
                         max_steps=scene.particles.settle_steps, progress=progress)
        if settle_record is not None:
            settle_record.update(res.record())
        return res.positions
    return placed_mobile_positions(scene)


def initial_positions(scene: Scene, comm=None, *, progress=None, settle_record=None
                      ) -> tuple[np.ndarray, np.ndarray]:
    """``(positions (N_total, 3) float64, fixed (N_total,) bool)``: mobile first, then fixed.

    Identical on every rank; ``comm`` is only used (collectively) by ``init = "settled"``
    (``progress`` and ``settle_record`` as in `mobile_positions`).
    Raises `InputError` naming the field when the placement is impossible or overlaps.
    """
    return placed_positions(scene, mobile_positions(scene, comm, progress=progress,
                                                    settle_record=settle_record))


def initial_state(scene: Scene, comm=None, *, progress=None) -> tuple[State, dict]:
    """``(State at step 0 with U = 0 and V unknown, record)``: what `Simulation` starts from;
    ``record`` holds the settling outcome (`SettleResult.record`) under ``"settle"`` when the
    scene settles (collective over ``comm`` then)."""
    rec: dict = {}
    x, fixed = initial_positions(scene, comm, progress=progress, settle_record=rec)
    nm = int((~fixed).sum())
    return State(0, 0.0, x, np.zeros((nm, 3)), None, fixed), ({"settle": rec} if rec else {})


