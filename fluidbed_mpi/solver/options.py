"""PETSc option defaults that hold for one set-up only.

Some defaults of the solve depend on N or on the rank count (an exact LU of the subdomains below
EXACT_PC_MAX_N spheres, the recovery KSP's overlap, ...).  They are set through PETSc's options
database so that ``setFromOptions``/``setUp`` read them like any other option -- and a user's
``-<prefix>...`` on the command line still wins -- but they must not stay there: the next solver
(another N, another run in the same process) would inherit them.  `option_defaults` puts them in
for a ``with`` block and takes them out again.
"""
from __future__ import annotations

from contextlib import contextmanager
from typing import Iterator, Mapping

from petsc4py import PETSc

__all__ = ["option_defaults"]


@contextmanager
def option_defaults(defaults: Mapping[str, object], *,
                    factor_levels_keeps_ilu: bool = False) -> Iterator[list[str]]:
    """Set each ``name: value`` of ``defaults`` in the global options database unless the name is
    already there (given by the user), for the duration of the block; yields the names added.

    ``factor_levels_keeps_ilu``: a default ``...sub_pc_type`` is not set either when the user
    gave ``...sub_pc_factor_levels`` (asking for ILU(k) means keeping ILU, not the LU default).
    """
    opts = PETSc.Options()
    added: list[str] = []
    for k, v in defaults.items():
        if opts.hasName(k):
            continue
        if (factor_levels_keeps_ilu and k.endswith("sub_pc_type")
                and opts.hasName(k[:-len("type")] + "factor_levels")):
            continue
        opts.setValue(k, v)
        added.append(k)
    try:
        yield added
    finally:
        for k in added:
            opts.delValue(k)
