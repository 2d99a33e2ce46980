"""Memory locality: fluid particles reordered along a space-filling curve (docs/model.md §6.1).

A particle's neighbours are gathered by index every step (positions, velocities, masses of
``x[idx]``) and its pair terms scattered back; when neighbours in space are far apart in memory
every gather misses the cache. :func:`cell_permutation` orders the fluid particles by the
Z-order (Morton) index of their cell on the neighbour grid (cells at least one search radius
wide), so that particles close in space are close in memory; :func:`permute_state` moves every
per-particle array of a :class:`~jaxpaint.state.State` to that order at once and renumbers the
neighbour lists (the same pairs, new indices), so the physics is unchanged: sums over a
particle's neighbours run in the same order, only the scatter-adds over pairs and the totals
over particles are summed in another order (round-off).

The driver (:func:`jaxpaint.driver.run`) reorders at every chunk boundary when
``SimConfig.reorder == "cells"`` and keeps ``order`` (the original index of the particle in each
slot), so the frames it records and the state it returns are in the scene's original order
(:func:`restore`). Everything here is jittable; no gradient flows through the index arrays.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
from jaxtyping import Array, Float, Int

from .config import REORDER_MODES  # noqa: F401  (SimConfig.reorder's values)
from .sph.neighbors import Grid, NeighborList, argsort_ints, cell_coords
from .state import State


def morton_keys(x: Float[Array, "n dim"], grid: Grid) -> tuple[Int[Array, " n"], int]:
    """Z-order (Morton) index of each position's cell on ``grid`` and the key bound (2^bits).

    The cell coordinates (clamped into the grid, wrapped on periodic axes, as the neighbour
    search does) are interleaved bit by bit, lowest bits first, axis 0 before axis 1 before
    axis 2 at each bit level; an axis of ``s`` cells contributes ``ceil(log2 s)`` bits, so a grid
    of at most ``MAX_CELLS`` cells needs at most 25 bits (int32).
    """
    c = cell_coords(x, grid)
    bits = [max(1, (int(s) - 1).bit_length()) for s in grid.shape]
    key = jnp.zeros((x.shape[0],), jnp.int32)
    pos = 0
    for b in range(max(bits)):
        for d in range(grid.dim):
            if b < bits[d]:
                key = key | (((c[:, d] >> b) & 1) << pos)
                pos += 1
    if pos > 31:
        raise ValueError(f"the grid {grid.shape} needs {pos} bits of Morton key (at most 31)")
    return key, 1 << pos


def cell_permutation(x: Float[Array, "n dim"], grid: Grid) -> Int[Array, " n"]:
    """``perm`` with ``x[perm]`` in Z-order of cells (a stable sort: particles of one cell keep
    their relative order). Slot ``k`` of the reordered state holds particle ``perm[k]``."""
    keys, bound = morton_keys(jax.lax.stop_gradient(x), grid)
    return argsort_ints(keys, bound)


def inverse_permutation(perm: Int[Array, " n"]) -> Int[Array, " n"]:
    """``inv`` with ``inv[perm[k]] = k``: the slot that particle ``i`` moved to."""
    n = perm.shape[0]
    return jnp.zeros((n,), jnp.int32).at[perm].set(jnp.arange(n, dtype=jnp.int32))


def _rows(nl: NeighborList, perm, renumber=None) -> NeighborList:
    n = perm.shape[0]
    rows = nl.rows
    if rows is None:
        idx = nl.idx[perm]
    else:  # a compact list: its targets renumbered (padding n stays n), rows kept ascending
        inv = inverse_permutation(perm)
        moved = jnp.where(rows < n, inv[jnp.clip(rows, 0, n - 1)], n)
        order = jnp.argsort(moved)
        rows, idx = moved[order], nl.idx[order]
    if renumber is not None:  # fluid sources: old index j → its new slot; padding (n) stays n
        idx = jnp.where(idx < n, renumber[jnp.clip(idx, 0, n - 1)], n)
    return NeighborList(idx=idx, max_count=nl.max_count, max_row=nl.max_row, overflow=nl.overflow, rows=rows,
                        max_targets=nl.max_targets)


def permute_state(state: State, perm: Int[Array, " n"]) -> State:
    """The same state with fluid particle ``perm[k]`` in slot ``k``.

    Every leaf of ``state.fluid`` (positions, velocities, masses, materials, densities,
    pressures, pigment, absorbed share, penetration, strain and the DFSPH warm starts, whichever
    exist) and ``x_ref`` (the positions the lists were built at) are gathered by ``perm``; the
    fluid–fluid list's rows are gathered and its indices renumbered to the new slots, the
    fluid–boundary list's rows gathered (its indices are boundary particles, unchanged; a compact
    list keeps its rows and renumbers their targets, re-sorted ascending).
    The boundary (walls, paper, its pigment and pores), the clock, the health and the internal
    pigment are not per fluid particle and stay as they are. A ``Fluid`` leaf whose leading axis
    is not the particle count is an error (a new per-particle field must be one, or be handled
    here).
    """
    f = state.fluid
    n = f.x.shape[0]
    if perm.shape != (n,):
        raise ValueError(f"a permutation of the {n} fluid particles is an [{n}] int array, got {perm.shape}")

    def gather(a):
        if a.ndim == 0 or a.shape[0] != n:
            raise ValueError(f"Fluid leaf of shape {a.shape} is not per fluid particle (n = {n})")
        return a[perm]

    fluid = jax.tree.map(gather, f)
    inv = inverse_permutation(perm)
    return State(fluid=fluid, boundary=state.boundary, fluid_nbrs=_rows(state.fluid_nbrs, perm, inv),
                 boundary_nbrs=_rows(state.boundary_nbrs, perm), x_ref=state.x_ref[perm], time=state.time,
                 step=state.step, health=state.health, pigment_internal=state.pigment_internal)


@functools.partial(jax.jit, static_argnums=0)
def reorder(grid: Grid, state: State, order: Int[Array, " n"]) -> tuple[State, Int[Array, " n"]]:
    """``state`` moved to Z-order of cells on ``grid`` (:func:`cell_permutation`,
    :func:`permute_state`) and the original index of each new slot, ``order[perm]`` (``order``:
    the original index of each current slot; ``arange(n)`` at the start)."""
    perm = cell_permutation(state.fluid.x, grid)
    return permute_state(state, perm), order[perm]


@jax.jit
def restore(state: State, order: Int[Array, " n"]) -> State:
    """``state`` (slot ``k`` holding original particle ``order[k]``) back in the original order."""
    return permute_state(state, inverse_permutation(order))


def pair_index_distance(nl: NeighborList) -> float:
    """Median |i − j| over the pairs (i, j) of a fluid–fluid list: how far apart in memory the
    neighbours of a particle are (a diagnostic of :func:`cell_permutation`'s effect; the median,
    since a Z-order curve's rare long jumps between its quadrants dominate the mean)."""
    import numpy as np

    idx = np.asarray(nl.idx)
    n = idx.shape[0]
    i = np.broadcast_to(np.arange(n)[:, None], idx.shape)
    valid = idx < n
    return float(np.median(np.abs(i[valid] - idx[valid]))) if valid.any() else 0.0
