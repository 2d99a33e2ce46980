"""Boundary particles (Akinci et al. 2012; docs/model.md §2): walls, containers, paper.

Walls are built as layers of particles that continue the fluid's cubic lattice outside the
fluid domain. Their volume V_b is either Akinci's ``1/Σ_b' W_bb'`` (right for a single layer
or an irregular surface) or the lattice volume (right for several layers that continue the
lattice, where Akinci's sum would count only half a neighbourhood).
"""

from __future__ import annotations

import itertools

import jax.numpy as jnp
import numpy as np

from ..sph.kernels import Kernel
from ..sph.neighbors import allocate, make_grid, update


def akinci_volume(kernel: Kernel, x_b) -> np.ndarray:
    """V_b = 1 / Σ_{b'} W(x_b - x_b') over boundary particles, self included (m³)."""
    x_b = np.asarray(x_b, np.float32)
    if x_b.shape[0] == 0:
        return np.zeros((0,), np.float32)
    grid = make_grid(x_b.min(0), x_b.max(0), kernel.h)
    spec = allocate(x_b, x_b, kernel.h, grid, exclude_self=True)
    nl = update(spec, jnp.asarray(x_b), jnp.asarray(x_b))
    xb = jnp.asarray(x_b)
    d = xb[:, None, :] - jnp.take(xb, nl.idx, axis=0, mode="fill", fill_value=0)
    valid = nl.idx < x_b.shape[0]
    s = kernel.w0() + jnp.sum(kernel.w(jnp.sum(d * d, -1)) * valid, axis=1)
    return np.asarray(1.0 / s, np.float32)


def box_walls(lower, upper, spacing: float, layers: int = 2, open_top: bool = True,
              periodic: tuple[bool, ...] | None = None) -> np.ndarray:
    """Wall particles around the box ``[lower, upper]`` (m), continuing a lattice whose
    fluid particles sit at ``lower + (k + 1/2) spacing``. The last axis is vertical; with
    ``open_top`` there is no lid. Axes marked ``periodic`` get no walls.
    """
    lower = np.asarray(lower, np.float64)
    upper = np.asarray(upper, np.float64)
    dim = lower.size
    periodic = periodic or (False,) * dim
    counts = np.round((upper - lower) / spacing).astype(int)
    axes = []
    for d in range(dim):
        lo = 0 if periodic[d] else -layers
        hi = counts[d] if periodic[d] else counts[d] + layers
        if d == dim - 1 and open_top:
            hi = counts[d] + 2 * layers  # walls rise above the fluid (side walls only)
        axes.append(np.arange(lo, hi))
    pts = []
    for idx in itertools.product(*axes):
        idx = np.asarray(idx)
        inside = np.all((idx >= 0) & (idx < counts))
        if inside:
            continue
        if open_top and idx[-1] >= counts[-1]:
            # above the box: keep only side-wall columns
            side = np.any([(idx[d] < 0) | (idx[d] >= counts[d]) for d in range(dim - 1) if not periodic[d]])
            if not side:
                continue
        pts.append(idx)
    pts = np.asarray(pts, np.float64).reshape(-1, dim)
    return (lower + (pts + 0.5) * spacing).astype(np.float32)


def plane(lower, upper, spacing: float, height: float, layers: int = 1) -> np.ndarray:
    """A horizontal sheet (paper, canvas) of ``layers`` particle layers whose top layer is at
    ``height`` (m), spanning ``[lower, upper]`` in the horizontal axes."""
    lower = np.asarray(lower, np.float64)
    upper = np.asarray(upper, np.float64)
    n = np.maximum(np.round((upper - lower) / spacing).astype(int), 1)
    axes = [lower[d] + (np.arange(n[d]) + 0.5) * spacing for d in range(lower.size)]
    axes.append(height - np.arange(layers) * spacing)
    g = np.meshgrid(*axes, indexing="ij")
    return np.stack([a.ravel() for a in g], -1).astype(np.float32)


