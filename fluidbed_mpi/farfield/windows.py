"""Spreading windows of the spectral Ewald method and their Fourier transforms.

Two windows spread the point forces onto the FFT grid and interpolate the
velocities back (`farfield.reciprocal`):

* ``"gaussian"`` (Lindbo & Tornberg 2010): g(r) = (2 xi^2/(pi eta))^{3/2}
  exp(-2 xi^2 r^2 / eta), isotropic, truncated to P points per axis; its
  transform exp(-eta k^2 / 8 xi^2) is known in closed form and part of the
  Ewald factor exp(-k^2/4xi^2) is carried by the window.
* ``"es"``, "exponential of semicircle" (Barnett, Magland & af Klinteberg 2019,
  FINUFFT; for spectral Ewald: Saffar Shamshirgar, Bagge & Tornberg 2021):
  per axis psi(x) = exp(beta (sqrt(1 - (x/w)^2) - 1)) for |x| <= w, 0 outside,
  with half-width w = P h / 2 (P grid points, spacing h).  It has compact
  support (no truncation error) and, for the same accuracy, needs fewer points
  than the Gaussian, but its Fourier transform has no closed form: it is
  computed here by Gauss-Legendre quadrature.  The full Ewald factor m(k) is
  then applied on the grid, which must resolve |k| <= k_max with an
  upsampling factor sigma = (pi / h) / k_max > 1.

Units: lengths in a, wave numbers in 1/a; in the error helpers, grid units
(h = 1).
"""
from __future__ import annotations

import functools
import hashlib
import os
from pathlib import Path

import numpy as np

WINDOWS = ("es", "gaussian")

#: the ES aliasing tables of the shapes `farfield.parameters` scans, precomputed by the set-up
#: command (``python -m fluidbed_mpi.warmup``, run by scripts/setup_env.sh) next to the numba
#: cache; each takes 10-40 ms to compute and one parameter choice needs ~170 of them
ES_TABLE_FILE = Path(__file__).with_name("__pycache__") / "es_alias_tables.npz"

#: Gauss-Legendre nodes for the ES transform.  After the substitution
#: x = w sin(theta) the integrand is analytic and periodic-like, so the rule
#: converges exponentially; 256 nodes resolve cos(k w sin theta) up to
#: k w ~ 300 (checked against adaptive quadrature in tests/test_farfield.py).
ES_QUAD_NODES = 256


@functools.lru_cache(maxsize=8)
def _theta_rule(n: int):
    """Gauss-Legendre nodes and weights on theta in [-pi/2, pi/2], (n,) each."""
    t, wt = np.polynomial.legendre.leggauss(n)
    return 0.5 * np.pi * t, 0.5 * np.pi * wt


def es_kernel(z: np.ndarray, beta: float) -> np.ndarray:
    """ES kernel exp(beta (sqrt(1 - z^2) - 1)) for |z| <= 1, else 0; array of z's shape."""
    z = np.asarray(z, dtype=float)
    inside = np.abs(z) <= 1.0
    return np.where(inside, np.exp(beta * (np.sqrt(np.clip(1.0 - z * z, 0.0, None)) - 1.0)), 0.0)


def es_fourier(k: np.ndarray, half_width: float, beta: float, nodes: int = ES_QUAD_NODES) -> np.ndarray:
    """Fourier transform psi_hat(k) = int psi(x) exp(-i k x) dx of the 1D ES window.

    Parameters
    ----------
    k : wave numbers (1/a), any shape
    half_width : w (a), the window is exp(beta (sqrt(1 - (x/w)^2) - 1)) on |x| <= w
    beta : shape parameter

    Returns psi_hat (a) of k's shape (real: the window is even).  With
    x = w sin(theta): psi_hat = w int_{-pi/2}^{pi/2} exp(beta (cos theta - 1))
    cos(k w sin theta) cos theta dtheta, whose integrand is smooth (the
    square-root edge of the kernel is gone), so Gauss-Legendre converges fast.
    """
    k = np.asarray(k, dtype=float)
    th, wt = _theta_rule(int(nodes))
    c = np.cos(th)
    amp = wt * np.exp(beta * (c - 1.0)) * c                 # (n,)
    s = half_width * np.sin(th)                             # (n,)
    flat = k.reshape(-1)
    out = np.empty(flat.shape)
    # chunks keep the (chunk, n) cosine table small for large k arrays
    step = 4096
    for a in range(0, flat.size, step):
        out[a:a + step] = np.cos(np.outer(flat[a:a + step], s)) @ amp
    return half_width * out.reshape(k.shape)


def es_beta(support: int, upsampling: float) -> float:
    """ES shape parameter for P points and upsampling sigma (FINUFFT's rule).

    beta = 0.97 pi (1 - 1/(2 sigma)) P places the kernel's spectral cut-off
    just beyond the aliasing images' reach (Barnett et al. 2019, eq. 4.5 with
    gamma = 0.97); sigma = 2 gives beta ~ 2.29 P.
    """
    return 0.97 * np.pi * (1.0 - 0.5 / upsampling) * support


def es_table_key() -> str:
    """Identity of the code the tables are computed with: this module's source and NumPy's
    version (`es_fourier` sums with a matrix product, whose last bits depend on the BLAS);
    a table file with another key is ignored."""
    h = hashlib.sha256(Path(__file__).read_bytes())
    h.update(np.__version__.encode())
    return h.hexdigest()[:24]


@functools.lru_cache(maxsize=1)
def _precomputed_tables() -> dict:
    """{(support, beta): (u, e2, e2_mean)} from ES_TABLE_FILE, or {} without a valid file."""
    path = Path(os.environ.get("FLUIDBED_ES_TABLES", ES_TABLE_FILE))
    try:
        with np.load(path) as f:
            if str(f["key"]) != es_table_key():
                return {}
            u = f["u"]
            return {(int(P), float(b)): (u, e2, m)
                    for P, b, e2, m in zip(f["support"], f["beta"], f["e2"], f["e2_mean"])}
    except (OSError, KeyError, ValueError):
        return {}


def write_es_tables(shapes, path=None) -> Path:
    """Compute `es_alias_table` (default n_u and images) for every (support, beta) in
    ``shapes`` and store them, keyed by `es_table_key`, in ``path`` (default ES_TABLE_FILE;
    written atomically).  Returns the path."""
    path = Path(path if path is not None else ES_TABLE_FILE)
    shapes = sorted({(int(P), float(b)) for P, b in shapes})
    rows = [_alias_table(P, b, 257, 8) for P, b in shapes]
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.npz")
    np.savez(tmp, key=np.array(es_table_key()), u=rows[0][0],
             support=np.array([P for P, _ in shapes], dtype=np.int64),
             beta=np.array([b for _, b in shapes]), e2=np.array([r[1] for r in rows]),
             e2_mean=np.array([r[2] for r in rows]))
    os.replace(tmp, path)
    _precomputed_tables.cache_clear()
    es_alias_table.cache_clear()
    return path


def es_tables_complete(shapes) -> bool:
    """Whether the precomputed tables (valid key) hold every (support, beta) in ``shapes``."""
    have = _precomputed_tables()
    return all((int(P), float(b)) in have for P, b in shapes)


@functools.lru_cache(maxsize=512)
def es_alias_table(support: int, beta: float, n_u: int = 257, images: int = 8):
    """Squared relative aliasing error of the ES window on a unit grid, and its running mean.

    For a mode of wave number u / h (|u| <= pi), spreading with the window and
    deconvolving by psi_hat(u) leaves the aliased images u + 2 pi j (j != 0)
    with relative weight psi_hat(u + 2 pi j) / psi_hat(u).  Returns
    (u (n_u,), e2 (n_u,), e2_mean (n_u,)) on u in [0, pi], with
    e2(u) = sum_{0 < |j| <= images} (psi_hat(u + 2 pi j) / psi_hat(u))^2 and
    e2_mean(u) = (1/u) int_0^u e2, the mean over a uniformly distributed axis
    component of k in [0, u] (used for the average over directions).
    The image sum is cut at ``images``: psi_hat decays like exp(-beta)/k
    beyond the main lobe, so the omitted tail is a few per cent of the sum.
    Read from the precomputed tables (ES_TABLE_FILE, the same numbers) when they hold it.
    """
    if n_u == 257 and images == 8:
        hit = _precomputed_tables().get((int(support), float(beta)))
        if hit is not None:
            return hit
    return _alias_table(int(support), float(beta), int(n_u), int(images))


def _alias_table(support: int, beta: float, n_u: int, images: int):
    """`es_alias_table` computed (the quadrature behind it)."""
    u = np.linspace(0.0, np.pi, n_u)
    w = 0.5 * support
    j = np.concatenate([np.arange(-images, 0), np.arange(1, images + 1)])
    # more nodes than the default: the images reach k w ~ 2 pi images w
    nodes = int(max(ES_QUAD_NODES, 2.5 * np.pi * (images + 1) * w))
    main = es_fourier(u, w, beta, nodes)
    alias = es_fourier(u[:, None] + 2 * np.pi * j[None, :], w, beta, nodes)
    e2 = np.sum(alias * alias, axis=1) / (main * main)
    cum = np.concatenate([[0.0], np.cumsum(0.5 * (e2[1:] + e2[:-1]) * np.diff(u))])
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = np.where(u > 0, cum / np.where(u > 0, u, 1.0), e2[0])
    return u, e2, mean
