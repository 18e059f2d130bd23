"""The set-up command's warm-up (fluidbed_mpi/warmup.py): what it precomputes is used, and it
changes no number.

* The ES aliasing tables read from the file are bit-identical to the computed ones, and the
  Ewald parameter choice is identical with and without them.
* After the warm-up a fresh process runs the thesis cell's solve and a step with every numba
  kernel loaded from its on-disk cache (no compilation: `Dispatcher.stats.cache_misses` empty)
  and every aliasing table read from the file (no quadrature).
Timings are in bench/bench_cold_start.py, not here.
"""
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from fluidbed_mpi.farfield import parameters as ep
from fluidbed_mpi.farfield import windows

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture
def fresh_table_caches():
    """Forget the tables read or computed so far, before and after the test (the test may
    point FLUIDBED_ES_TABLES elsewhere)."""
    def clear():
        windows._precomputed_tables.cache_clear()
        windows.es_alias_table.cache_clear()
        ep._choose_cached.cache_clear()
    clear()
    yield
    clear()


def test_es_tables_from_file_are_the_computed_ones(tmp_path, monkeypatch, fresh_table_caches):
    shapes = ep.es_scan_shapes()
    # a few of the scanned shapes: small and large support, each beta factor
    some = [shapes[0], shapes[1], shapes[2], shapes[len(shapes) // 2], shapes[-1]]
    path = windows.write_es_tables(some, tmp_path / "tables.npz")
    monkeypatch.setenv("FLUIDBED_ES_TABLES", str(path))
    windows._precomputed_tables.cache_clear()
    assert windows.es_tables_complete(some)
    assert not windows.es_tables_complete(shapes)
    stored = windows._precomputed_tables()
    for P, beta in some:
        got = windows.es_alias_table(P, beta)
        assert got is stored[(P, beta)]              # served from the file ...
        ref = windows._alias_table(P, beta, 257, 8)
        for a, b in zip(got, ref):                   # ... with the same bits
            assert np.array_equal(a, b)
    # a file written by other code (another key) is ignored
    with np.load(path) as f:
        data = dict(f)
    data["key"] = np.array("other")
    np.savez(tmp_path / "stale.npz", **data)
    monkeypatch.setenv("FLUIDBED_ES_TABLES", str(tmp_path / "stale.npz"))
    windows._precomputed_tables.cache_clear()
    assert windows._precomputed_tables() == {}


def test_choice_is_the_same_with_and_without_tables(tmp_path, monkeypatch, fresh_table_caches):
    """The thesis cell's far field at the solve's tolerance (tol 1e-4 -> far field 1e-5) and a
    hand-set support: identical parameters and estimates whether the aliasing tables are
    computed or come from the file (its numbers are the computed ones, and the error estimate
    does the same floating-point operations as before it was hoisted out of the scan)."""
    cases = [((34.0, 2.0, 100.0), 266, 1e-5, {}), ((16.0, 4.0, 48.0), 50, 1e-6, {"support": 12})]
    computed_shapes = []
    orig = windows._alias_table

    def recording(P, beta, n_u, images):
        computed_shapes.append((P, beta))
        return orig(P, beta, n_u, images)
    monkeypatch.setattr(windows, "_alias_table", recording)
    monkeypatch.setenv("FLUIDBED_ES_TABLES", str(tmp_path / "none.npz"))
    computed = [ep.choose_parameters(L, n, tol, **kw).to_dict() for L, n, tol, kw in cases]
    assert len(computed_shapes) > 100            # the scan needs many shapes
    path = windows.write_es_tables(computed_shapes, tmp_path / "tables.npz")
    monkeypatch.setenv("FLUIDBED_ES_TABLES", str(path))
    windows._precomputed_tables.cache_clear()
    ep._choose_cached.cache_clear()
    computed_shapes.clear()
    with_tables = [ep.choose_parameters(L, n, tol, **kw).to_dict() for L, n, tol, kw in cases]
    assert computed_shapes == []                  # every table came from the file
    assert with_tables == computed
    # and the vectorised estimate against the function of the module docstring
    P, beta = ep.es_scan_shapes()[40]
    w = ep._es_error_weights(2.1, 0.7, 0.55)
    assert ep._es_window_error(P, beta, w, 0.03) == ep.es_window_error(P, beta, 2.1, 0.7, 0.55, 0.03)


FRESH = r"""
import json
import pkgutil, importlib
import numpy as np
from numba.core.registry import CPUDispatcher
import fluidbed_mpi as fb
from fluidbed_mpi.farfield import windows
from fluidbed_mpi.config import apply_overrides
computed = []
_orig = windows._alias_table
windows._alias_table = lambda *a: computed.append(a) or _orig(*a)
sc = apply_overrides(fb.load_scene("thesis_cell"), ["particles.init=random"])
sim = fb.Simulation(sc, log_steps=False)      # the first solve
sim.run(n_steps=1)                            # a step: integrator, collisions
sim.close()
kernels = {}
for m in pkgutil.walk_packages(fb.__path__, "fluidbed_mpi."):   # the subpackages too
    mod = importlib.import_module(m.name)
    for name, f in vars(mod).items():
        if isinstance(f, CPUDispatcher) and f.__module__ == mod.__name__ and f.signatures:
            kernels[m.name.partition(".")[2] + "." + name] = [sum(f.stats.cache_hits.values()),
                                            sum(f.stats.cache_misses.values())]
print("RESULT " + json.dumps({"kernels": kernels, "computed_tables": len(computed),
                              "file_tables": len(windows._precomputed_tables())}))
"""


def test_after_warmup_a_fresh_process_loads_everything(tmp_path):
    env = dict(os.environ, OMP_NUM_THREADS="1", FLUIDBED_CACHE_DIR="off")
    env.pop("FLUIDBED_ES_TABLES", None)
    env["PYTHONPATH"] = str(ROOT) + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    # the set-up command's step (quick when its stamp is up to date)
    subprocess.run([sys.executable, "-m", "fluidbed_mpi.warmup"], env=env, cwd=tmp_path,
                   check=True, capture_output=True)
    out = subprocess.run([sys.executable, "-c", FRESH], env=env, cwd=tmp_path, check=True,
                         capture_output=True, text=True).stdout
    res = json.loads(out.split("RESULT ", 1)[1])
    kernels = res["kernels"]
    # the thesis cell's path reaches at least the pair search, the planar far field, the
    # lubrication kernels, the block assembly (up to 2000 spheres: the short-range pass) and the
    # collision loop
    for k in ("geometry._pair_search", "farfield.reciprocal_planar._spread_plane",
              "nearfield.two_sphere._lubrication_block_kernel", "solver.short_range._search",
              "solver.short_range._assemble_rows", "dynamics.collisions._event_loop",
              "dynamics.packing._mc_sweeps"):
        assert k in kernels, (k, sorted(kernels))
    compiled = {k: v for k, v in kernels.items() if v[1] > 0 or v[0] == 0}
    assert compiled == {}, f"compiled instead of loaded from the cache: {compiled}"
    assert res["file_tables"] == len(set(ep.es_scan_shapes()))
    assert res["computed_tables"] == 0
