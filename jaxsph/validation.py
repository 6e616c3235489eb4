"""Error measures against references: the metrics of the validation report.

Each function takes plain arrays (particle positions and fields from a run, a reference)
and returns numbers, so the tests, ``benchmarks/validate.py`` and the notebooks measure
the same thing the same way.

* :func:`riemann_l1` -- mean |q - q_exact| over particles within ``window`` of the
  initial discontinuity (shock tubes).
* :func:`surge_front` and :func:`front_vs_reference` -- the dam-break front Z = z/a
  against Martin & Moyce (1952) at T = t sqrt(2 g / a), raw and after the single best
  time shift dT (the experiment's gate takes time to lift).
* :func:`shepard` -- SPH interpolation f(x) = sum_j V_j f_j W(x - x_j) / sum_j V_j W
  (Shepard-normalised) at arbitrary points, for profiles and probes.
* :func:`read_reference` -- a reference CSV with '#' header lines and a named header row.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

__all__ = ["nearest_neighbour_spacing", "clumping", "riemann_l1", "surge_front", "front_vs_reference", "shepard", "read_reference",
           "ReferenceError"]


class ReferenceError(ValueError):
    """A reference file that is missing or cannot be read as the expected columns."""


def read_reference(path, columns) -> dict:
    """Columns of a CSV whose '#' lines are its header (source, units) -> {name: array}.

    The first non-comment line names the columns; ``columns`` lists those required.
    """
    p = Path(path)
    if not p.is_file():
        raise ReferenceError(f"{path}: no such reference file")
    lines = [ln.strip() for ln in p.read_text().splitlines()]
    rows = [ln for ln in lines if ln and not ln.startswith("#")]
    if not rows:
        raise ReferenceError(f"{path}: no data (only comments)")
    names = [c.strip() for c in rows[0].split(",")]
    missing = [c for c in columns if c not in names]
    if missing:
        raise ReferenceError(f"{path}: missing column(s) {missing}; header has {names}")
    data = []
    for k, ln in enumerate(rows[1:], start=2):
        parts = [c.strip() for c in ln.split(",")]
        if len(parts) != len(names):
            raise ReferenceError(f"{path}: data row {k - 1} has {len(parts)} values, "
                                 f"expected {len(names)}")
        try:
            data.append([float(c) for c in parts])
        except ValueError:
            raise ReferenceError(f"{path}: data row {k - 1} is not numeric: {ln!r}") from None
    if not data:
        raise ReferenceError(f"{path}: header but no data rows")
    arr = np.asarray(data)
    return {c: arr[:, names.index(c)] for c in columns}


def riemann_l1(x, fields: dict, exact: dict, window: float = 0.35, x0: float = 0.0) -> dict:
    """{name: mean |fields[name] - exact[name]|} over |x - x0| < window.

    ``exact`` holds the exact solution sampled at the same ``x`` (e.g. from
    :func:`jaxsph.exact.sample`).
    """
    sel = np.abs(np.asarray(x) - x0) < window
    return {k: float(np.mean(np.abs(np.asarray(v)[sel] - np.asarray(exact[k])[sel])))
            for k, v in fields.items()}


def surge_front(x_fluid, axis: int = 0) -> float:
    """The front: the largest coordinate of a fluid particle along ``axis``."""
    return float(np.max(np.asarray(x_fluid)[:, axis]))


def front_vs_reference(T, Z, T_ref, Z_ref, t_range=(0.5, 3.0),
                       shifts=np.linspace(0, 0.15, 31)):
    """Compare a simulated front Z(T) with reference points on ``t_range``.

    Returns ``raw`` mean |Z - Z_ref|, ``ahead`` mean (Z - Z_ref), and ``shift``, ``shifted``:
    the dT in ``shifts`` minimising mean |Z(T - dT) - Z_ref| and that minimum.  The
    shifts stop at 0.15 (the 2D and 3D cases' best shifts are 0.07 and 0.03): with up
    to 0.3, a dam break with gravity 20% too strong matched the experiment after a
    shift of 0.255 (0.018, better than the right gravity's 0.057).
    """
    T, Z = np.asarray(T), np.asarray(Z)
    sel = (np.asarray(T_ref) >= t_range[0]) & (np.asarray(T_ref) <= t_range[1])
    tr, zr = np.asarray(T_ref)[sel], np.asarray(Z_ref)[sel]
    if tr.max() > T.max() + 1e-12:
        raise ValueError(f"the run ends at T = {T.max():.3g}, before the reference's "
                         f"T = {tr.max():.3g}")
    zs = np.interp(tr, T, Z)
    errs = [np.mean(np.abs(np.interp(tr - d, T, Z) - zr)) for d in shifts]
    k = int(np.argmin(errs))
    return {"raw": float(np.mean(np.abs(zs - zr))), "ahead": float(np.mean(zs - zr)),
            "shift": float(shifts[k]), "shifted": float(errs[k]), "n": int(sel.sum())}


def shepard(points, x, f, volume, h, kernel, dim, chunk: int = 4096):
    """sum_j V_j f_j W(|p - x_j|, h) / sum_j V_j W at each point (numpy, chunked)."""
    points, x = np.atleast_2d(points), np.asarray(x)
    f, volume = np.asarray(f), np.asarray(volume)
    out = np.empty((len(points),) + f.shape[1:])
    for a in range(0, len(points), chunk):
        p = points[a:a + chunk]
        r = np.linalg.norm(p[:, None, :] - x[None, :, :], axis=-1)
        w = np.asarray(kernel.w(r, h, dim)) * volume[None, :]
        den = w.sum(1)
        with np.errstate(invalid="ignore", divide="ignore"):
            out[a:a + chunk] = np.tensordot(w, f, axes=(1, 0)) / (den if f.ndim == 1
                                                                   else den[:, None])
    return out


def nearest_neighbour_spacing(x, box=None, chunk: int = 2048) -> np.ndarray:
    """Distance from each particle to its nearest neighbour, shape (N,).  ``box``: the
    period per axis (None or inf for free axes), minimum-image convention."""
    x = np.asarray(x, np.float64)
    per = None if box is None else np.asarray(box, np.float64)
    out = np.empty(len(x))
    for s in range(0, len(x), chunk):
        d = x[s:s + chunk, None, :] - x[None, :, :]
        if per is not None:
            p = np.where(np.isfinite(per), per, 0.0)
            d = np.where(p > 0, d - p * np.round(d / np.where(p > 0, p, 1.0)), d)
        r2 = np.sum(d * d, axis=-1)
        r2[np.arange(r2.shape[0]), np.arange(s, s + r2.shape[0])] = np.inf
        out[s:s + chunk] = np.sqrt(r2.min(axis=1))
    return out


def clumping(x, dx, box=None, threshold: float = 0.5) -> dict:
    """Pairing / clumping measure of a particle set with initial spacing ``dx``:
    ``min`` the smallest nearest-neighbour distance over dx, ``fraction`` the share of
    particles whose nearest neighbour is closer than ``threshold`` dx (0 on a lattice;
    the tensile instability pairs particles up, Swegle et al. 1995)."""
    nn = nearest_neighbour_spacing(x, box) / dx
    return {"min": float(nn.min()), "fraction": float(np.mean(nn < threshold))}
