"""Cell lists and fixed-capacity neighbour lists (DESIGN.md decision 2).

The pattern follows jax-md's ``partition``: :func:`allocate` runs outside ``jit`` and sizes
the capacities from the actual configuration; :func:`update` runs inside ``jit`` with those
static capacities and reports overflow as data (``NeighborList.overflow``), never dropping
neighbours silently. The driver re-allocates with a larger capacity and re-runs the chunk.

Layout: sources are sorted by their cell index (cells numbered x-fastest), so the three cells
``(cx-1..cx+1, cy, cz)`` of a row are one contiguous range of the sorted array. A target
gathers candidates from the ``3^(dim-1)`` rows around its cell, ``row_capacity`` slots per row,
keeps those within ``radius`` and compacts them into ``capacity`` slots with a cumulative sum.
Padding entries hold the index ``n_sources``.

Particles outside the grid are clamped into its border cells. Clamping is 1-Lipschitz per
coordinate, so two particles within one cell size of each other stay in adjacent cells and
no neighbour is lost; only the border cells get fuller (and that overflow is reported).
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass, replace

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int

MAX_CELLS = 4_000_000


@dataclass(frozen=True)
class Grid:
    """A regular grid of cubic cells (static). ``origin`` is the lower corner, in metres.

    ``periodic[d]`` marks a periodic axis: its cells wrap around and the grid spans exactly the
    periodic length (at least 3 cells). Rows of contiguous cells run along ``row_axis``, the
    first axis that is not periodic.
    """

    origin: tuple[float, ...]
    cell_size: tuple[float, ...] | float
    shape: tuple[int, ...]
    periodic: tuple[bool, ...] = ()

    def __post_init__(self):
        if not self.periodic:
            object.__setattr__(self, "periodic", (False,) * len(self.shape))
        if isinstance(self.cell_size, (int, float)):
            object.__setattr__(self, "cell_size", (float(self.cell_size),) * len(self.shape))
        if all(self.periodic):
            raise ValueError("at least one axis of the neighbour grid must be non-periodic")
        for d, p in enumerate(self.periodic):
            if p and self.shape[d] < 3:
                raise ValueError(f"periodic axis {d} needs at least 3 cells of the search radius")

    @property
    def dim(self) -> int:
        return len(self.shape)

    @property
    def n_cells(self) -> int:
        return int(np.prod(self.shape))

    @property
    def box_length(self) -> tuple[float, ...]:
        """Periodic length per axis (0 for non-periodic axes), metres."""
        return tuple(float(n * c) if p else 0.0 for n, c, p in zip(self.shape, self.cell_size, self.periodic))

    @property
    def row_axis(self) -> int:
        return self.periodic.index(False)

    @property
    def order(self) -> tuple[int, ...]:
        """Axes from fastest to slowest in the linear cell index (row axis first)."""
        return (self.row_axis,) + tuple(d for d in range(self.dim) if d != self.row_axis)

    @property
    def strides(self) -> np.ndarray:
        st = np.zeros(self.dim, np.int64)
        acc = 1
        for d in self.order:
            st[d] = acc
            acc *= self.shape[d]
        return st.astype(np.int32)


def make_grid(lower, upper, cell_size: float, margin_cells: int = 1, periodic_length=None) -> Grid:
    """A grid covering the box ``[lower, upper]`` (any signs) plus a margin, cells ≥ ``cell_size``.

    A box thinner than one cell in some direction still gets at least one cell there (thin
    paint films are fine). Very large boxes get coarser cells so the grid stays under
    ``MAX_CELLS`` cells. ``periodic_length[d] > 0`` makes axis ``d`` periodic with that length,
    starting at ``lower[d]``.
    """
    lower = np.asarray(lower, np.float64)
    upper = np.asarray(upper, np.float64)
    if lower.shape != upper.shape or lower.ndim != 1 or lower.size not in (2, 3):
        raise ValueError(f"grid bounds must be two vectors of length 2 or 3, got {lower.shape}, {upper.shape}")
    if not (np.all(np.isfinite(lower)) and np.all(np.isfinite(upper))):
        raise ValueError("grid bounds must be finite (a particle position is NaN or Inf)")
    if not (cell_size > 0 and math.isfinite(cell_size)):
        raise ValueError(f"cell size must be positive and finite, got {cell_size}")
    dim = lower.size
    plen = np.zeros(dim) if periodic_length is None else np.asarray(periodic_length, np.float64)
    periodic = tuple(bool(v > 0) for v in plen)
    extent = np.maximum(upper - lower, 0.0) + 2 * margin_cells * cell_size
    size = float(cell_size)
    while True:
        shape, sizes, origin = [], [], []
        for d in range(dim):
            if periodic[d]:
                n = int(math.floor(plen[d] / cell_size * (1 + 1e-12)))
                if n < 3:
                    raise ValueError(f"periodic length {plen[d]} on axis {d} is shorter than 3 search radii "
                                     f"({3 * cell_size}); enlarge the box")
                shape.append(n)
                sizes.append(plen[d] / n)
                origin.append(float(lower[d]))
            else:
                shape.append(int(max(1, math.ceil(extent[d] / size))))
                sizes.append(size)
                origin.append(float(lower[d] - margin_cells * cell_size))
        if int(np.prod(shape)) <= MAX_CELLS:
            break
        size *= 1.25
    return Grid(origin=tuple(origin), cell_size=tuple(sizes), shape=tuple(shape), periodic=periodic)


def cell_coords(x: Float[Array, "n dim"], grid: Grid) -> Int[Array, "n dim"]:
    """Integer cell coordinates of positions: clamped into the grid, wrapped on periodic axes."""
    origin = jnp.asarray(grid.origin, x.dtype)
    c = jnp.floor((x - origin) / jnp.asarray(grid.cell_size, x.dtype)).astype(jnp.int32)
    shape = jnp.asarray(grid.shape, jnp.int32)
    per = jnp.asarray(grid.periodic)
    return jnp.where(per, jnp.mod(c, shape), jnp.clip(c, 0, shape - 1))


def cell_ids(coords: Int[Array, "n dim"], grid: Grid) -> Int[Array, " n"]:
    """Linear cell index, row axis fastest."""
    return jnp.sum(coords * jnp.asarray(grid.strides), axis=-1)


class CellList(eqx.Module):
    """Sources sorted by cell: ``order[k]`` is the k-th source in sorted order and
    ``start[c]`` the first sorted slot of cell ``c`` (``start[n_cells]`` = n_sources)."""

    order: Int[Array, " m"]
    start: Int[Array, " c1"]


def build_cells(x_src: Float[Array, "m dim"], grid: Grid) -> CellList:
    """Sort sources by cell index and find each cell's range (jittable)."""
    ids = cell_ids(cell_coords(x_src, grid), grid)
    order = jnp.argsort(ids).astype(jnp.int32)
    sorted_ids = ids[order]
    start = jnp.searchsorted(sorted_ids, jnp.arange(grid.n_cells + 1, dtype=jnp.int32), side="left")
    return CellList(order=order, start=start.astype(jnp.int32))


@dataclass(frozen=True)
class NeighborSpec:
    """Static description of one neighbour list: radius (m), capacities, grid, self-exclusion."""

    radius: float
    capacity: int
    row_capacity: int
    grid: Grid
    exclude_self: bool
    batch_size: int = 4096

    def grown(self, need_capacity: int, need_row: int, factor: float = 1.25) -> "NeighborSpec":
        """A spec with room for at least the given counts (plus slack)."""
        cap = max(self.capacity, int(math.ceil(need_capacity * factor)) + 1)
        row = max(self.row_capacity, int(math.ceil(need_row * factor)) + 1)
        return replace(self, capacity=cap, row_capacity=row)


class NeighborList(eqx.Module):
    """Fixed-capacity neighbour list. ``idx[i, k]`` is a source index or ``n_sources`` (padding).

    ``max_count``/``max_row`` are the largest counts seen since allocation (for re-allocation),
    ``overflow`` is true when either exceeded its capacity: the list is then incomplete and the
    chunk that used it must be re-run with a larger spec.
    """

    idx: Int[Array, "n k"]
    max_count: Int[Array, ""]
    max_row: Int[Array, ""]
    overflow: Bool[Array, ""]


def _row_offsets(dim: int) -> np.ndarray:
    return np.array(list(itertools.product((-1, 0, 1), repeat=dim - 1)), np.int32).reshape(-1, dim - 1)


def _query_one(spec: NeighborSpec, xi, ci, self_index, x_src, cells: CellList, n_src: int, box_length):
    """Neighbours of one target: (idx [K], count, max row occupancy)."""
    grid = spec.grid
    dim = grid.dim
    ra = grid.row_axis
    others = [d for d in range(dim) if d != ra]
    shape = jnp.asarray(grid.shape, jnp.int32)
    per = jnp.asarray(grid.periodic)
    offs = jnp.asarray(_row_offsets(dim))  # [R, dim-1]
    other = ci[None, jnp.asarray(others)] + offs  # [R, dim-1]
    o_shape = shape[jnp.asarray(others)][None, :]
    o_per = per[jnp.asarray(others)][None, :]
    inside = (other >= 0) & (other < o_shape)
    valid_row = jnp.all(inside | o_per, axis=-1)
    other = jnp.where(o_per, jnp.mod(other, o_shape), jnp.clip(other, 0, o_shape - 1))
    lo = jnp.maximum(ci[ra] - 1, 0)
    hi = jnp.minimum(ci[ra] + 1, shape[ra] - 1)
    strides = jnp.asarray(grid.strides)
    base = jnp.sum(other * strides[jnp.asarray(others)][None, :], axis=-1)
    id_lo = base + lo * strides[ra]
    id_hi = base + hi * strides[ra]
    first = cells.start[id_lo]
    last = cells.start[id_hi + 1]
    row_count = jnp.where(valid_row, last - first, 0)
    slots = first[:, None] + jnp.arange(spec.row_capacity, dtype=jnp.int32)[None, :]
    in_row = (slots < last[:, None]) & valid_row[:, None]
    cand = cells.order[jnp.clip(slots, 0, n_src - 1)].reshape(-1)
    in_row = in_row.reshape(-1)
    d = x_src[cand] - xi[None, :]
    if any(grid.periodic):
        L = jnp.asarray(box_length, d.dtype)
        safe = jnp.where(L > 0, L, 1.0)
        d = jnp.where(L > 0, d - safe * jnp.round(d / safe), d)
    close = in_row & (jnp.sum(d * d, -1) < spec.radius * spec.radius)
    if spec.exclude_self:
        close = close & (cand != self_index)
    pos = jnp.cumsum(close.astype(jnp.int32)) - 1
    count = pos[-1] + 1
    pos = jnp.where(close, pos, spec.capacity)
    idx = jnp.full((spec.capacity + 1,), n_src, jnp.int32).at[pos].set(cand, mode="drop")
    return idx[: spec.capacity], count, jnp.max(row_count)


def update(spec: NeighborSpec, x_t: Float[Array, "n dim"], x_src: Float[Array, "m dim"],
           cells: CellList | None = None) -> NeighborList:
    """Build the neighbour list of targets ``x_t`` among sources ``x_src`` (jittable).

    ``cells`` may be passed when the sources are static (paper and walls); otherwise it is
    built here. With ``spec.exclude_self`` targets and sources are the same set.
    """
    x_t = jax.lax.stop_gradient(x_t)
    x_src = jax.lax.stop_gradient(x_src)
    n_src = x_src.shape[0]
    if cells is None:
        cells = build_cells(x_src, spec.grid)
    coords = cell_coords(x_t, spec.grid)
    self_index = jnp.arange(x_t.shape[0], dtype=jnp.int32)
    box_length = spec.grid.box_length

    def one(args):
        xi, ci, si = args
        return _query_one(spec, xi, ci, si, x_src, cells, n_src, box_length)

    if n_src == 0:
        n = x_t.shape[0]
        return NeighborList(idx=jnp.zeros((n, spec.capacity), jnp.int32), max_count=jnp.int32(0),
                            max_row=jnp.int32(0), overflow=jnp.bool_(False))
    idx, count, row = jax.lax.map(one, (x_t, coords, self_index), batch_size=min(spec.batch_size, max(1, x_t.shape[0])))
    max_count = jnp.max(count, initial=0).astype(jnp.int32)
    max_row = jnp.max(row, initial=0).astype(jnp.int32)
    overflow = (max_count > spec.capacity) | (max_row > spec.row_capacity)
    return NeighborList(idx=idx, max_count=max_count, max_row=max_row, overflow=overflow)


def allocate(x_t, x_src, radius: float, grid: Grid, exclude_self: bool, slack: float = 1.25,
             min_capacity: int = 4) -> NeighborSpec:
    """Size a :class:`NeighborSpec` for the given configuration (host side, not jittable).

    The row capacity is the exact largest row occupancy from a histogram of cell counts; the
    neighbour capacity is the largest neighbour count times ``slack``.
    """
    x_t = np.asarray(x_t)
    x_src = np.asarray(x_src)
    if x_t.ndim != 2 or x_src.ndim != 2 or x_t.shape[1] != grid.dim or x_src.shape[1] != grid.dim:
        raise ValueError(f"positions must be [n, {grid.dim}] arrays, got {x_t.shape} and {x_src.shape}")
    if not (np.all(np.isfinite(x_t)) and np.all(np.isfinite(x_src))):
        raise ValueError("cannot build neighbours: a particle position is NaN or Inf")
    if x_src.shape[0] == 0:
        return NeighborSpec(radius=radius, capacity=1, row_capacity=1, grid=grid, exclude_self=exclude_self)
    c = np.asarray(cell_coords(jnp.asarray(x_src), grid))
    counts = np.zeros(grid.shape, np.int64)
    np.add.at(counts, tuple(c.T), 1)
    # row occupancy: sum over 3 consecutive cells along the row axis (clamped at its ends)
    counts = np.moveaxis(counts, grid.row_axis, -1)
    padded = np.pad(counts, [(0, 0)] * (grid.dim - 1) + [(1, 1)])
    rows = padded[..., :-2] + padded[..., 1:-1] + padded[..., 2:]
    row_cap = int(rows.max())
    probe = NeighborSpec(radius=radius, capacity=max(1, row_cap * 3 ** (grid.dim - 1)), row_capacity=row_cap,
                         grid=grid, exclude_self=exclude_self)
    nl = jax.jit(update, static_argnums=0)(probe, jnp.asarray(x_t), jnp.asarray(x_src))
    need = int(nl.max_count)
    cap = max(min_capacity, int(math.ceil(need * slack)))
    return NeighborSpec(radius=radius, capacity=cap, row_capacity=int(math.ceil(row_cap * 1.15)) + 1,
                        grid=grid, exclude_self=exclude_self)


def brute_force(x_t, x_src, radius: float, exclude_self: bool) -> list[set[int]]:
    """O(N·M) reference: for each target, the set of source indices closer than ``radius``."""
    x_t = np.asarray(x_t, np.float64)
    x_src = np.asarray(x_src, np.float64)
    out = []
    for i, xi in enumerate(x_t):
        d2 = np.sum((x_src - xi) ** 2, axis=-1)
        js = set(np.nonzero(d2 < radius * radius)[0].tolist())
        if exclude_self:
            js.discard(i)
        out.append(js)
    return out


def as_sets(nl: NeighborList, n_src: int) -> list[set[int]]:
    """The neighbour list as Python sets (tests and debugging)."""
    idx = np.asarray(nl.idx)
    return [set(int(j) for j in row if j < n_src) for row in idx]
