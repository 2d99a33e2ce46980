"""Particle geometry for scenes, laid on the fluid lattice (host side, NumPy, metres).

A lattice of spacing d_p puts particles at ``lower + (k + 1/2) d_p`` per axis, so a block that
starts at z = 0 has its first layer at z = d_p / 2 and a paper sheet whose top layer sits at
z = −d_p / 2 continues the same lattice below it. The last axis is vertical (x–z in 2D,
x–y–z in 3D). These builders return ``[n, dim]`` float arrays of positions; they build no
:class:`~jaxpaint.scene.Scene` (see :mod:`jaxpaint.scenes.paint` and :mod:`jaxpaint.scenes.engine`).
"""

from __future__ import annotations

import math

import numpy as np

from ..physics.boundary import plane


def lattice_block(lower, counts, spacing: float) -> np.ndarray:
    """Particles at ``lower + (k + 1/2) spacing`` for k < counts per axis (m), ``[Π counts, dim]``."""
    axes = [lower[d] + (np.arange(counts[d]) + 0.5) * spacing for d in range(len(counts))]
    g = np.meshgrid(*axes, indexing="ij")
    return np.stack([a.ravel() for a in g], -1)


def slab_depth(spacing: float) -> float:
    """Periodic depth (y, m) of the 3D slab versions of 2D scenes: 8 particles, ≥ 3 search radii."""
    return 8 * spacing


def embed(points_xz: np.ndarray, dim: int, depth: float, spacing: float) -> np.ndarray:
    """x–z points turned into 3D (x, y, z) by stacking copies across a slab of ``depth`` (m)
    at y = (k + 1/2) spacing; in 2D the points are returned unchanged."""
    if dim == 2:
        return points_xz
    ny = int(round(depth / spacing))
    ys = (np.arange(ny) + 0.5) * spacing
    out = [np.column_stack([points_xz[:, 0], np.full(len(points_xz), y), points_xz[:, 1]]) for y in ys]
    return np.concatenate(out)


def layer(dim: int, x0: float, x1: float, z0: float, z1: float, dp: float, y0: float | None = None,
          y1: float | None = None) -> np.ndarray:
    """Lattice particles filling x0..x1 (and y0..y1 in 3D), z0..z1 (m); at least one per axis."""
    nx = max(1, int(round((x1 - x0) / dp)))
    nz = max(1, int(round((z1 - z0) / dp)))
    if dim == 2:
        return lattice_block((x0, z0), (nx, nz), dp)
    ny = max(1, int(round((y1 - y0) / dp)))
    return lattice_block((x0, y0, z0), (nx, ny, nz), dp)


def ball(dim: int, centre, radius: float, dp: float) -> np.ndarray:
    """Lattice particles inside a disc (2D) or sphere (3D) of ``radius`` about ``centre`` (m);
    the lattice sits at ``centre + (k + 1/2) dp``."""
    centre = np.asarray(centre, float)
    n = int(math.ceil(radius / dp)) + 1
    lo = centre - n * dp
    pts = lattice_block(lo, (2 * n,) * dim, dp)
    return pts[np.linalg.norm(pts - centre, axis=1) <= radius]


def paper(dim: int, x0: float, x1: float, dp: float, y0: float | None = None, y1: float | None = None) -> np.ndarray:
    """A sheet of two boundary layers spanning x0..x1 (and y0..y1 in 3D) whose top layer sits
    half a spacing below z = 0 (so fluid resting on it starts at z = d_p / 2)."""
    if dim == 2:
        return plane((x0,), (x1,), dp, height=-dp / 2, layers=2)
    return plane((x0, y0), (x1, y1), dp, height=-dp / 2, layers=2)


def rim(paper_x: np.ndarray, dp: float, height_layers: int = 4, width_layers: int = 2) -> np.ndarray:
    """A low non-absorbing wall around the paper sheet (the paper lies in a tray), continuing
    the lattice: ``width_layers`` particles wide, from the paper's lowest layer up to
    ``height_layers`` spacings above z = 0, so liquid that spreads to the edge stays on it."""
    dim = paper_x.shape[1]
    lo = paper_x[:, :-1].min(0) - 0.5 * dp
    hi = paper_x[:, :-1].max(0) + 0.5 * dp
    z = np.arange(paper_x[:, -1].min() / dp - 0.5, height_layers) * dp + 0.5 * dp
    axes = [np.arange(lo[d] - width_layers * dp, hi[d] + width_layers * dp - 1e-9 * dp, dp) + 0.5 * dp
            for d in range(dim - 1)]
    g = np.meshgrid(*axes, z, indexing="ij")
    pts = np.stack([a.ravel() for a in g], -1)
    inside = np.all((pts[:, :-1] > lo) & (pts[:, :-1] < hi), axis=1)
    return pts[~inside]


def stroke(dim: int, path, width: float, z0: float, z1: float, dp: float) -> np.ndarray:
    """A brush stroke: lattice particles z0..z1 (m) thick within ``width`` / 2 of the polyline
    ``path`` ([k, dim − 1] points on the paper, m, k ≥ 2). In 2D (an x–z section) the stroke
    is the layer under the path's x range and ``width`` is not used."""
    path = np.asarray(path, float).reshape(-1, dim - 1)
    if dim == 2:
        return layer(2, float(path[:, 0].min()), float(path[:, 0].max()), z0, z1, dp)
    r = width / 2
    lo, hi = path.min(0) - r, path.max(0) + r
    lo, hi = np.floor(lo / dp) * dp, np.ceil(hi / dp) * dp  # keep the box on the lattice of z = 0
    box = layer(3, lo[0], hi[0], z0, z1, dp, lo[1], hi[1])
    return box[distance_to_path(box[:, :2], path) <= r]


def distance_to_path(points: np.ndarray, path: np.ndarray) -> np.ndarray:
    """Distance (m) from each of ``points`` [n, 2] to the polyline ``path`` [k, 2] (its segments)."""
    a, b = path[:-1], path[1:]
    ab = b - a
    t = np.einsum("nkd,kd->nk", points[:, None, :] - a[None], ab) / np.maximum(np.einsum("kd,kd->k", ab, ab), 1e-300)
    foot = a[None] + np.clip(t, 0.0, 1.0)[..., None] * ab[None]
    return np.linalg.norm(points[:, None, :] - foot, axis=-1).min(axis=1)
