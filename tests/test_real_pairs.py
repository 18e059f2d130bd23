"""The compact pair-list M_real (`farfield.real_pairs`) against the assembled matrix it replaces.

Both sum the same F(r) I + G(r) e e over the same pairs (physics.md §3.2) plus the self term, so
they agree to round-off (only the summation order differs): asserted at 1e-13 relative, with the
matrix path itself checked against the direct Ewald sum in tests/test_farfield.py.  Run on 1 and
2 ranks (the pair list stores ghost pairs from each side; the matrix stores each pair once).
"""
import numpy as np
import pytest
from mpi4py import MPI
from petsc4py import PETSc

from fluidbed_mpi.distribution import ParticleLayout
from fluidbed_mpi.errors import InputError
from fluidbed_mpi.farfield.parameters import choose_parameters
from fluidbed_mpi.farfield.real import assemble_real_space_spatial, assemble_real_operator, real_storage
from fluidbed_mpi.farfield.real_pairs import RealSpacePairs, pair_list_fits, real_space_pair_operator
from fluidbed_mpi.geometry import Box, image_pairs
from fluidbed_mpi.solver.terminal import TerminalVelocitySolver

from conftest import rel_err, rsa_positions


def _apply(A, lay, f):
    x = lay.create_vec()
    y = lay.create_vec()
    x.getArray()[:] = lay.local_from_global(f).reshape(-1)
    A.mult(x, y)
    out = lay.global_from_vec(y)
    x.destroy()
    y.destroy()
    return out


CASES = {
    # (box lengths, N, far-field tolerance)
    "cube": ((22.0, 22.0, 22.0), 600, 1e-5),
    "slab": ((40.0, 40.0, 30.0), 900, 1e-6),
    "loose": ((30.0, 30.0, 30.0), 400, 1e-3),
}


@pytest.mark.mpi
@pytest.mark.parametrize("name", list(CASES))
def test_pair_list_matches_the_matrix(name):
    L, n, tol = CASES[name]
    box = Box(np.array(L))
    x = rsa_positions(n, np.array(L), seed=4)
    p = choose_parameters(box.L, n, tol)
    assert pair_list_fits(box, p)
    f = np.random.default_rng(3).standard_normal((n, 3))
    comm = PETSc.COMM_WORLD
    lay = ParticleLayout.from_positions(comm, x, box.L)
    A = assemble_real_space_spatial(lay, x, box, p)
    B = real_space_pair_operator(lay, x, box, p)
    ua, ub = _apply(A, lay, f), _apply(B, lay, f)
    assert rel_err(ub, ua) < 1e-13
    # the same on one rank: the answer does not depend on the decomposition
    lay1 = ParticleLayout.from_positions(PETSc.COMM_SELF, x, box.L)
    C = real_space_pair_operator(lay1, x, box, p)
    assert rel_err(_apply(C, lay1, f), ua) < 1e-13
    # 20 bytes a stored pair (int32 partner + F, G), and each pair stored once per rank that
    # owns one of its spheres
    ctx = B.getPythonContext()
    stored = MPI.COMM_WORLD.allreduce(int(ctx.col.size))
    ghost_pairs = MPI.COMM_WORLD.allreduce(int(np.count_nonzero(ctx.col >= ctx.n_local)))
    pairs_total = image_pairs(x, box, p.real_cutoff)[0].size // 2
    assert stored - ghost_pairs // 2 == pairs_total
    for M in (A, B, C):
        M.destroy()


def test_pair_list_only_where_each_pair_has_one_image():
    # the thesis cell (Ly = 2) is far thinner than twice any real-space cut-off
    box = Box(np.array([34.0, 2.0, 100.0]))
    p = choose_parameters(box.L, 266, 1e-5)
    assert not pair_list_fits(box, p)
    assert real_storage("fb_test_minf_real_", box, p) == "matrix"
    x = np.column_stack([np.linspace(1, 33, 10), np.ones(10), np.linspace(1, 90, 10)])
    lay = ParticleLayout.from_positions(PETSc.COMM_SELF, x, box.L)
    with pytest.raises(ValueError, match="one image a pair"):
        RealSpacePairs(lay, x, box, p)
    opts = PETSc.Options()
    opts["fb_test_minf_real_storage"] = "pairs"
    try:
        with pytest.raises(InputError, match="below half of every box length"):
            real_storage("fb_test_minf_real_", box, p)
        opts["fb_test_minf_real_storage"] = "sparse"
        with pytest.raises(InputError, match="allowed values"):
            real_storage("fb_test_minf_real_", box, p)
    finally:
        del opts["fb_test_minf_real_storage"]


@pytest.mark.mpi
def test_storage_option_chooses_and_the_solve_agrees():
    """A terminal-velocity solve above SHARED_PAIRS_MAX_N (where M_real is built on its own)
    with -fb_minf_real_storage matrix and pairs: the same V to the solver tolerance."""
    n = 2400
    L = np.full(3, (n * 4.0 / 3.0 * np.pi / 0.2) ** (1.0 / 3.0))
    x = rsa_positions(n, L, seed=8, min_gap=0.01)
    F = np.tile([0.0, 0.0, -1.0], (n, 1))
    opts = PETSc.Options()
    out = {}
    for storage in ("matrix", "pairs"):
        opts["fb_minf_real_storage"] = storage
        try:
            s = TerminalVelocitySolver(PETSc.COMM_WORLD, x, Box(L), None, tol=1e-4)
            m = s.far.m_real
            is_pairs = m.getType() == "python" and isinstance(m.getPythonContext(), RealSpacePairs)
            assert is_pairs == (storage == "pairs")
            assert s.describe()["real_storage"] == storage
            V, info = s.solve(F, np.zeros(3))
            out[storage] = V
            s.destroy()
        finally:
            del opts["fb_minf_real_storage"]
    assert rel_err(out["pairs"], out["matrix"]) < 1e-4
