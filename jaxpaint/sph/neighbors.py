"""Cell lists and fixed-capacity neighbour lists (docs/design.md decision 2).

The pattern follows jax-md's ``partition``: :func:`allocate` runs outside ``jit`` and sizes
the capacities from the actual configuration; :func:`update` runs inside ``jit`` with those
static capacities and reports overflow as data (``NeighborList.overflow``), never dropping
neighbours silently. The driver re-allocates with a larger capacity and re-runs the chunk.

Search layout. Cells are at least one search radius wide; along the row axis (the first
non-periodic axis) each is further split into ``row_subdivision`` sub-cells. Sources are
sorted by sub-cell index (row axis fastest) and ``CellList.start`` holds each sub-cell's first
sorted slot, so any run of consecutive sub-cells along the row axis is one contiguous range of
the sorted sources. A target searches the ``3^(dim-1)`` *rows* through the cells around it;
each row is trimmed to the target's search sphere: dropped when its cross-section is farther
than the radius, otherwise cut to the sub-cells within ``sqrt(r² - ρ²)`` of the target along
the row axis (ρ: the row's lateral distance). The target's *candidates* are these ranges laid
end to end (``NeighborList.max_row`` is the largest candidate count and
``NeighborSpec.row_capacity`` its capacity). In the ``db3d`` block that is about 4.5 candidates
per neighbour, against 8 in the ``3^dim`` cells around the target.

Candidates are examined 32 at a time (one bit word of "within the radius" flags per target),
in batches of targets sorted by candidate count, each batch looping only over the chunks its
targets need; the first ``capacity`` set bits are then extracted with population counts. Every
candidate is examined even past ``row_capacity`` (which only sizes the stored flags, so a
generous one is cheap), so ``max_count`` is always the true largest neighbour count and one
growth of the spec suffices after an overflow. Padding entries hold the index ``n_sources``.

Particles outside the grid are clamped into its border cells, which are treated as extending
to infinity when rows are trimmed (clamping is monotone, so a sub-cell range along the row axis
still holds every source whose coordinate lies in it), so no neighbour is lost; only the border
cells get fuller (and that overflow is reported).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int

MAX_CELLS = 4_000_000
MAX_SEARCH_CELLS = 4_000_000  # sub-cells in the search table; less row subdivision beyond that
CHUNK = 32  # candidates per bit word


@dataclass(frozen=True)
class Grid:
    """A regular grid of cells at least one search radius wide (static). ``origin`` is the
    lower corner, in metres.

    ``periodic[d]`` marks a periodic axis: its cells wrap around and the grid spans exactly the
    periodic length (at least 3 cells). Rows of contiguous cells run along ``row_axis``, the
    first axis that is not periodic. The neighbour search splits every cell into
    ``row_subdivision`` sub-cells along the row axis (see :attr:`search_subdivision`), which
    lets it trim each row to the search sphere; it changes the cost, never the result.
    """

    origin: tuple[float, ...]
    cell_size: tuple[float, ...] | float
    shape: tuple[int, ...]
    periodic: tuple[bool, ...] = ()
    row_subdivision: int = 4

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
        if int(self.row_subdivision) != self.row_subdivision or self.row_subdivision < 1:
            raise ValueError(f"row_subdivision must be a positive integer, got {self.row_subdivision}")

    @property
    def dim(self) -> int:
        """Spatial dimension."""
        return len(self.shape)

    @property
    def n_cells(self) -> int:
        """Number of cells."""
        return int(np.prod(self.shape))

    @property
    def box_length(self) -> tuple[float, ...]:
        """Periodic length per axis (0 for non-periodic axes), metres."""
        return tuple(float(n * c) if p else 0.0 for n, c, p in zip(self.shape, self.cell_size, self.periodic))

    @property
    def row_axis(self) -> int:
        """The axis along which search rows run: the first non-periodic axis."""
        return self.periodic.index(False)

    @property
    def order(self) -> tuple[int, ...]:
        """Axes from fastest to slowest in the linear cell index (row axis first)."""
        return (self.row_axis,) + tuple(d for d in range(self.dim) if d != self.row_axis)

    @property
    def strides(self) -> np.ndarray:
        """Linear-index stride of each axis."""
        return _strides(self.shape, self.order)

    # -- the search grid: cells split into search_subdivision sub-cells along the row axis ----

    @property
    def search_subdivision(self) -> int:
        """``row_subdivision``, lowered (to 1 at least) while the sub-cell table would exceed
        ``MAX_SEARCH_CELLS`` entries."""
        s = int(self.row_subdivision)
        while s > 1 and self.n_cells * s > MAX_SEARCH_CELLS:
            s -= 1
        return s

    @property
    def search_shape(self) -> tuple[int, ...]:
        """Cells per axis after sub-dividing the row axis."""
        s = self.search_subdivision
        return tuple(n * s if d == self.row_axis else n for d, n in enumerate(self.shape))

    @property
    def search_cell_size(self) -> tuple[float, ...]:
        """Search cell size per axis (m)."""
        s = self.search_subdivision
        return tuple(c / s if d == self.row_axis else c for d, c in enumerate(self.cell_size))

    @property
    def search_strides(self) -> np.ndarray:
        """Linear-index stride of each axis of the search grid."""
        return _strides(self.search_shape, self.order)

    @property
    def n_search_cells(self) -> int:
        """Number of search cells."""
        return int(np.prod(self.search_shape))


def _strides(shape, order) -> np.ndarray:
    st = np.zeros(len(shape), np.int64)
    acc = 1
    for d in order:
        st[d] = acc
        acc *= shape[d]
    return st.astype(np.int32)


def make_grid(lower, upper, cell_size: float, margin_cells: int = 1, periodic_length=None,
              row_subdivision: int = 4) -> Grid:
    """A grid covering the box ``[lower, upper]`` (any signs) plus a margin, cells ≥ ``cell_size``.

    A box thinner than one cell in some direction still gets at least one cell there (thin
    paint films are fine). Very large boxes get coarser cells so the grid stays under
    ``MAX_CELLS`` cells. ``periodic_length[d] > 0`` makes axis ``d`` periodic with that length,
    starting at ``lower[d]``. ``row_subdivision``: see :class:`Grid`.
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
    return Grid(origin=tuple(origin), cell_size=tuple(sizes), shape=tuple(shape), periodic=periodic,
                row_subdivision=row_subdivision)


def cell_coords(x: Float[Array, "n dim"], grid: Grid) -> Int[Array, "n dim"]:
    """Integer cell coordinates of positions: clamped into the grid, wrapped on periodic axes."""
    return _coords(x, grid.origin, grid.cell_size, grid.shape, grid.periodic)


def cell_ids(coords: Int[Array, "n dim"], grid: Grid) -> Int[Array, " n"]:
    """Linear cell index, row axis fastest."""
    return jnp.sum(coords * jnp.asarray(grid.strides), axis=-1)


def search_cell_ids(x: Float[Array, "n dim"], grid: Grid) -> Int[Array, " n"]:
    """Linear index of positions' search sub-cells (clamped / wrapped like :func:`cell_coords`),
    row axis fastest."""
    c = _coords(x, grid.origin, grid.search_cell_size, grid.search_shape, grid.periodic)
    return jnp.sum(c * jnp.asarray(grid.search_strides), axis=-1, dtype=jnp.int32)


def _coords(x, origin, cell_size, shape, periodic):
    origin = jnp.asarray(origin, x.dtype)
    c = jnp.floor((x - origin) / jnp.asarray(cell_size, x.dtype)).astype(jnp.int32)
    shape = jnp.asarray(shape, jnp.int32)
    return jnp.where(jnp.asarray(periodic), jnp.mod(c, shape), jnp.clip(c, 0, shape - 1))


class CellList(eqx.Module):
    """Sources sorted by search sub-cell: ``order[k]`` is the k-th source in sorted order and
    ``start[c]`` the first sorted slot of sub-cell ``c`` (``start[n_search_cells]`` = n_sources)."""

    order: Int[Array, " m"]
    start: Int[Array, " c1"]


def argsort_ints(keys: Int[Array, " n"], key_bound: int) -> Int[Array, " n"]:
    """Stable argsort of integer keys in ``[0, key_bound)`` (jittable).

    XLA:CPU sorts a single int32 operand several times faster than (key, index) pairs, so the
    keys are sorted as packed words ``digit << b | index`` (``b`` bits hold an index), one
    least-significant-digit radix pass per ``31 - b`` bits of key.
    """
    n = keys.shape[0]
    index_bits = max(1, (n - 1).bit_length())
    digit_bits = 31 - index_bits
    key_bits = max(1, (max(int(key_bound), 1) - 1).bit_length())
    if digit_bits < 4:  # enormous arrays: the generic sort
        return jnp.argsort(keys, stable=True).astype(jnp.int32)
    index = jnp.arange(n, dtype=jnp.int32)
    perm = None
    for shift in range(0, key_bits, digit_bits):
        k = keys if perm is None else keys[perm]
        digit = (k >> shift) & ((1 << digit_bits) - 1)
        p = jnp.sort((digit << index_bits) | index) & ((1 << index_bits) - 1)
        perm = p if perm is None else perm[p]
    return perm


def build_cells(x_src: Float[Array, "m dim"], grid: Grid) -> CellList:
    """Sort sources by search sub-cell and find each sub-cell's range (jittable): a stable
    sort (:func:`argsort_ints`), then the range starts from a histogram and a cumulative sum."""
    ids = search_cell_ids(x_src, grid)
    order = argsort_ints(ids, grid.n_search_cells)
    counts = jnp.zeros((grid.n_search_cells,), jnp.int32).at[ids].add(1)
    start = jnp.concatenate([jnp.zeros((1,), jnp.int32), jnp.cumsum(counts).astype(jnp.int32)])
    return CellList(order=order, start=start)


@dataclass(frozen=True)
class NeighborSpec:
    """Static description of one neighbour list: radius (m), capacities, grid, self-exclusion.

    ``capacity`` is the number of neighbour slots per target; ``row_capacity`` the number of
    candidates per target that are stored for compaction (sources in its trimmed search rows,
    see the module docstring); ``batch_size`` targets are processed together.

    ``target_capacity`` makes the list *compact*: only the targets with at least one neighbour
    are listed, in ``NeighborList.rows`` (at most ``target_capacity`` of them), and ``idx`` has
    one row per listed target. For a fluid–wall list most fluid particles are far from every
    wall (86 % of the 3D block's at 0.15 s of its collapse), and every per-pair array of a step
    is then that much smaller. ``None`` (the default) lists every target in order.
    """

    radius: float
    capacity: int
    row_capacity: int
    grid: Grid
    exclude_self: bool
    batch_size: int = 4096
    target_capacity: int | None = None

    def __post_init__(self):
        if self.target_capacity is not None:
            if int(self.target_capacity) != self.target_capacity or self.target_capacity < 1:
                raise ValueError(f"target_capacity must be a positive integer or None, got {self.target_capacity}")
            if self.exclude_self:
                raise ValueError("a compact list (target_capacity) lists targets among other sources; "
                                 "it cannot exclude self pairs")

    def grown(self, need_capacity: int, need_row: int, factor: float = 1.25,
              need_targets: int | None = None, n_targets: int | None = None) -> "NeighborSpec":
        """A spec with room for at least the given counts (plus slack); ``need_targets`` grows a
        compact list's ``target_capacity``, to at most ``n_targets`` (every target: no more rows
        than a list of every target has)."""
        cap = max(self.capacity, int(math.ceil(need_capacity * factor)) + 1)
        row = max(self.row_capacity, int(math.ceil(need_row * factor)) + 1)
        targets = self.target_capacity
        if targets is not None and need_targets is not None:
            targets = max(targets, int(math.ceil(need_targets * factor)) + 1)
            if n_targets is not None:
                targets = max(self.target_capacity, min(targets, int(n_targets)))
        return replace(self, capacity=cap, row_capacity=row, target_capacity=targets)

    def grown_for(self, nl: "NeighborList", factor: float = 1.25, n_targets: int | None = None) -> "NeighborSpec":
        """A spec with room for what the list ``nl`` reported (its true largest counts); a compact
        list's rows at most ``n_targets``."""
        return self.grown(int(nl.max_count), int(nl.max_row), factor,
                          None if nl.max_targets is None else int(nl.max_targets), n_targets)


class NeighborList(eqx.Module):
    """Fixed-capacity neighbour list. ``idx[i, k]`` is a source index or ``n_sources`` (padding).

    ``max_count``/``max_row`` are the largest neighbour and candidate counts seen since allocation
    (true counts, also past the capacities, for re-allocation); ``overflow`` is true when either
    exceeded its capacity: the list is then incomplete and the chunk that used it must be re-run
    with a larger spec (``spec.grown_for(list)`` is large enough).

    A compact list (``NeighborSpec.target_capacity``) has ``rows``: the target of each row of
    ``idx`` (ascending; the number of targets as padding), and ``max_targets``, the most targets
    with a neighbour seen since allocation (overflow past the capacity too). ``None`` for both in
    a list of every target.
    """

    idx: Int[Array, "r k"]
    max_count: Int[Array, ""]
    max_row: Int[Array, ""]
    overflow: Bool[Array, ""]
    rows: Int[Array, " r"] | None = None
    max_targets: Int[Array, ""] | None = None


# ---- the search ------------------------------------------------------------------------------

def _search_pad(spec: NeighborSpec) -> float:
    """Safety margin (m) added to the radius when rows are trimmed, so that float32 rounding of
    cell bounds never drops a pair that the exact float32 distance test accepts."""
    g = spec.grid
    span = max(abs(o) + n * c for o, n, c in zip(g.origin, g.shape, g.cell_size))
    return 1e-3 * spec.radius + 1e-6 * span


def _search_rows(spec: NeighborSpec, x: Float[Array, "n dim"], start: Int[Array, " c1"]):
    """Trimmed search rows of targets ``x``: (first sorted slot [n, R], length [n, R]).

    Along each lateral axis the 3 cells from the one holding ``x - r`` cover ``[x - r, x + r]``;
    their lateral distance ``ρ`` to ``x`` (border cells extend to infinity, since out-of-grid
    particles are clamped into them) drops rows with ``ρ ≥ r`` and limits the others to the
    sub-cells within ``sqrt(r² - ρ²)`` of ``x`` along the row axis. Non-finite targets get no
    candidates.
    """
    g = spec.grid
    shape, cs, strides, origin = g.search_shape, g.search_cell_size, g.search_strides, g.origin
    ra = g.row_axis
    n = x.shape[0]
    r = spec.radius
    rr = r + _search_pad(spec)
    m = jnp.arange(3, dtype=jnp.int32)[None, :]
    rho2 = jnp.zeros((n, 1), x.dtype)
    base = jnp.zeros((n, 1), jnp.int32)
    for a in range(g.dim):
        if a == ra:
            continue
        xa = x[:, a:a + 1]
        k0 = jnp.floor((xa - origin[a] - r) / cs[a]).astype(jnp.int32)  # cell of x - r
        if g.periodic[a]:  # unwrapped cell bounds, wrapped index
            k = k0 + m
            lower = origin[a] + k.astype(x.dtype) * cs[a]
            rho = jnp.maximum(jnp.maximum(lower - xa, xa - (lower + cs[a])), 0.0)
            cell = jnp.mod(k, shape[a])
        else:
            k = jnp.clip(k0, 0, shape[a] - 1) + m
            kf = k.astype(x.dtype)
            lower = jnp.where(k == 0, -jnp.inf, origin[a] + kf * cs[a])
            upper = jnp.where(k >= shape[a] - 1, jnp.inf, origin[a] + (kf + 1) * cs[a])
            rho = jnp.maximum(jnp.maximum(lower - xa, xa - upper), 0.0)
            rho = jnp.where(k < shape[a], rho, jnp.inf)  # past the grid's end: no row
            cell = jnp.minimum(k, shape[a] - 1)
        rho2 = (rho2[:, :, None] + (rho * rho)[:, None, :]).reshape(n, -1)
        base = (base[:, :, None] + (cell * int(strides[a]))[:, None, :]).reshape(n, -1)
    inside = (rho2 < rr * rr) & jnp.all(jnp.isfinite(x), axis=1, keepdims=True)
    w = jnp.sqrt(jnp.maximum(rr * rr - rho2, 0.0))
    xr = x[:, ra:ra + 1]
    lo = jnp.clip(jnp.floor((xr - w - origin[ra]) / cs[ra]).astype(jnp.int32), 0, shape[ra] - 1)
    hi = jnp.clip(jnp.floor((xr + w - origin[ra]) / cs[ra]).astype(jnp.int32), 0, shape[ra] - 1)
    # the row axis is the fastest in the sub-cell index (stride 1): a row is one slot range
    first = start.at[base + lo].get(mode="promise_in_bounds")
    last = start.at[base + hi + 1].get(mode="promise_in_bounds")
    return first, jnp.where(inside, last - first, 0)


def _row_offsets(first: Int[Array, "b r"], length: Int[Array, "b r"]):
    """Rows laid end to end: (candidates before each row [b, r], slot-offset steps [b, r]).

    Candidate ``t`` of a target lies in the last row ``q`` with ``before[q] <= t`` and is
    sorted slot ``t + first[q] - before[q]``, i.e. ``t`` plus the steps of rows ``0..q``
    (``step[q]`` = ``first[q]`` minus the previous row's end); empty rows share ``before``
    with the next row, so their steps are summed with it.
    """
    n = first.shape[0]
    before, step = [], []
    seen = jnp.zeros((n, 1), jnp.int32)
    end = jnp.zeros((n, 1), jnp.int32)
    for q in range(first.shape[1]):
        before.append(seen)
        step.append(first[:, q:q + 1] - end)
        seen = seen + length[:, q:q + 1]
        end = first[:, q:q + 1] + length[:, q:q + 1]
    return jnp.concatenate(before, axis=1), jnp.concatenate(step, axis=1)


def _candidate_slots(t: Int[Array, "b c"], before: Int[Array, "b r"], step: Int[Array, "b r"]):
    """Sorted source slot of candidate ``t`` of each target (see :func:`_row_offsets`); one
    compare-and-add per row, vectorised along ``t``."""
    slot = t
    for q in range(before.shape[1]):
        slot = slot + jnp.where(before[:, q:q + 1] <= t, step[:, q:q + 1], 0)
    return slot


def _first_set_bits(words: Int[Array, "b g"], k: int) -> Int[Array, "b k"]:
    """Positions (bit ``j`` of word ``w`` is position ``32 w + j``) of the first ``k`` set bits of
    each row of ``words``; ``32 g`` where a row has fewer. Population counts locate the word
    (one select per word), then a 5-step binary search the bit in it."""
    b, g = words.shape
    j = jnp.arange(k, dtype=jnp.int32)[None, :]
    word = jnp.zeros((b, k), jnp.uint32)
    rank = j  # rank of the wanted bit within its word
    where_word = jnp.full((b, k), g, jnp.int32)
    seen = jnp.zeros((b, 1), jnp.int32)
    for w in range(g):
        here = words[:, w:w + 1]
        n_here = jax.lax.population_count(here).astype(jnp.int32)
        hit = (seen <= j) & (j < seen + n_here)
        word = jnp.where(hit, here, word)
        rank = jnp.where(hit, j - seen, rank)
        where_word = jnp.where(hit, w, where_word)
        seen = seen + n_here
    pos = jnp.zeros((b, k), jnp.int32)
    for step in (16, 8, 4, 2, 1):
        trial = pos + step
        below = jax.lax.population_count(word & ((jnp.uint32(1) << trial.astype(jnp.uint32)) - 1))
        pos = jnp.where(below.astype(jnp.int32) <= rank, trial, pos)
    return where_word * CHUNK + jnp.where(where_word < g, pos, 0)


def _query_batch(spec: NeighborSpec, xs, n_src: int, batch):
    """Neighbours of one batch of targets: (sorted source slots [b, K] or ``n_src``, counts).

    Candidates are tested ``CHUNK`` at a time for as many chunks as the batch's largest
    candidate count needs; the first ``row_capacity`` candidates' flags are kept as bit words,
    the rest are only counted (so the counts are exact past the capacity).
    """
    x, first, length, total, self_slot = batch
    b = x.shape[0]
    before, step = _row_offsets(first, length)
    n_words = -(-spec.row_capacity // CHUNK)
    lane = jnp.arange(CHUNK, dtype=jnp.int32)
    bit = jnp.uint32(1) << lane.astype(jnp.uint32)
    box = spec.grid.box_length

    def chunk_word(c):
        t = c.astype(jnp.int32) * CHUNK + lane[None, :]
        slot = _candidate_slots(t, before, step)
        slot_c = jnp.clip(slot, 0, n_src - 1)
        d2 = jnp.zeros((b, CHUNK), x.dtype)
        for a in range(spec.grid.dim):
            d = xs[a].at[slot_c].get(mode="promise_in_bounds") - x[:, a:a + 1]
            if box[a] > 0:
                d = d - box[a] * jnp.round(d / box[a])
            d2 = d2 + d * d
        close = (t < total[:, None]) & (d2 < spec.radius * spec.radius)
        if self_slot is not None:
            close = close & (slot != self_slot[:, None])
        return jnp.sum(jnp.where(close, bit, jnp.uint32(0)), axis=1, dtype=jnp.uint32)

    n_chunks = (jnp.max(total) + CHUNK - 1) // CHUNK

    def stored(c, words):
        return jax.lax.dynamic_update_index_in_dim(words, chunk_word(c), c, axis=1)

    def counted(c, extra):
        return extra + jax.lax.population_count(chunk_word(c)).astype(jnp.int32)

    words = jax.lax.fori_loop(0, jnp.minimum(n_chunks, n_words), stored, jnp.zeros((b, n_words), jnp.uint32))
    extra = jax.lax.fori_loop(n_words, jnp.maximum(n_chunks, n_words), counted, jnp.zeros((b,), jnp.int32))
    count = jnp.sum(jax.lax.population_count(words).astype(jnp.int32), axis=1, dtype=jnp.int32) + extra
    t = _first_set_bits(words, spec.capacity)
    slot = _candidate_slots(t, before, step)
    return jnp.where(t < n_words * CHUNK, slot, n_src), count


def update(spec: NeighborSpec, x_t: Float[Array, "n dim"], x_src: Float[Array, "m dim"],
           cells: CellList | None = None) -> NeighborList:
    """Build the neighbour list of targets ``x_t`` among sources ``x_src`` (jittable).

    ``cells`` may be passed when the sources are static (paper and walls); otherwise it is
    built here. With ``spec.exclude_self`` targets and sources are the same set.
    """
    x_t = jax.lax.stop_gradient(x_t)
    x_src = jax.lax.stop_gradient(x_src)
    n, n_src = x_t.shape[0], x_src.shape[0]
    if n_src == 0 or n == 0:
        compact = spec.target_capacity is not None
        r = spec.target_capacity if compact else n
        return NeighborList(idx=jnp.full((r, spec.capacity), n_src, jnp.int32), max_count=jnp.int32(0),
                            max_row=jnp.int32(0), overflow=jnp.bool_(False),
                            rows=jnp.full((r,), n, jnp.int32) if compact else None,
                            max_targets=jnp.int32(0) if compact else None)
    if cells is None:
        cells = build_cells(x_src, spec.grid)
    if cells.start.shape != (spec.grid.n_search_cells + 1,) or cells.order.shape != (n_src,):
        raise ValueError("the cell list was built for another grid or another set of sources")
    order = cells.order
    xs = tuple(x_src[:, a][order] for a in range(spec.grid.dim))  # sources in sorted order
    first, length = _search_rows(spec, x_t, cells.start)
    total = jnp.sum(length, axis=1, dtype=jnp.int32)
    # batches of targets with similar candidate counts, so that each loops over few chunks
    b = max(1, min(spec.batch_size, n))
    n_batch = -(-n // b)
    key_bound = 1 << (31 - max(1, (n - 1).bit_length()))  # one radix pass
    by_count = argsort_ints(jnp.minimum((total + CHUNK - 1) // CHUNK, key_bound - 1), key_bound)
    # padded to whole batches; the padding targets (index 0 again) get no candidates
    pick = jnp.concatenate([by_count, jnp.zeros((n_batch * b - n,), jnp.int32)])
    real = jnp.arange(n_batch * b) < n
    self_slot = None
    if spec.exclude_self:  # targets are the sources: target i sits at sorted slot rank[i]
        rank = jnp.zeros((n,), jnp.int32).at[order].set(jnp.arange(n, dtype=jnp.int32))
        self_slot = rank[pick].reshape(n_batch, b)

    def batched(v):
        return v.reshape((n_batch, b) + v.shape[1:])

    batches = (batched(x_t[pick]), batched(first[pick]), batched(length[pick]),
               batched(jnp.where(real, total[pick], 0)), self_slot)
    def query(i, found):
        slot, count = _query_batch(spec, xs, n_src, tuple(None if v is None else v[i] for v in batches))
        return (jax.lax.dynamic_update_index_in_dim(found[0], slot, i, 0),
                jax.lax.dynamic_update_index_in_dim(found[1], count, i, 0))

    # The targets without candidates (e.g. far from every wall) sort first: their whole batches are
    # skipped, the others written in place, with no lax.cond per batch (the 3D block's wall list
    # alone: 16.6 ms with a cond per batch, 12.3 ms so; a whole step of the block: the same)
    first_batch = jnp.sum(total == 0, dtype=jnp.int32) // b
    slot, count = jax.lax.fori_loop(first_batch, n_batch, query,
                                    (jnp.full((n_batch, b, spec.capacity), n_src, jnp.int32),
                                     jnp.zeros((n_batch, b), jnp.int32)))
    # back to the targets' order: target by_count[i] is row i
    row_of = jnp.zeros((n,), jnp.int32).at[by_count].set(jnp.arange(n, dtype=jnp.int32))
    slot = slot.reshape(n_batch * b, spec.capacity)
    count = count.reshape(n_batch * b)
    max_count = jnp.max(count).astype(jnp.int32)
    max_row = jnp.max(total).astype(jnp.int32)
    overflow = (max_count > spec.capacity) | (max_row > spec.row_capacity)
    rows = max_targets = None
    if spec.target_capacity is None:
        slot = slot[row_of]
    else:  # the targets with a neighbour, ascending; their rows of the sorted batches
        listed = jnp.zeros((n,), bool).at[by_count].set(count[:n] > 0)
        max_targets = jnp.sum(listed, dtype=jnp.int32)
        rows = jnp.nonzero(listed, size=spec.target_capacity, fill_value=n)[0].astype(jnp.int32)
        slot = jnp.take(slot, jnp.take(row_of, rows, mode="fill", fill_value=n_batch * b), axis=0,
                        mode="fill", fill_value=n_src)
        overflow = overflow | (max_targets > spec.target_capacity)
    idx = jnp.where(slot < n_src, order[jnp.clip(slot, 0, n_src - 1)], n_src)
    return NeighborList(idx=idx, max_count=max_count, max_row=max_row, overflow=overflow, rows=rows,
                        max_targets=max_targets)


def _block_bound(x_src: np.ndarray, grid: Grid) -> int:
    """Most sources in any block of ``3^(dim-1)`` cells across the row axis by ``2s+1``
    sub-cells along it (clamped at the grid's ends, wrapped on periodic axes): a bound on any
    target's candidate count at these sources."""
    s = grid.search_subdivision
    ids = np.asarray(search_cell_ids(jnp.asarray(x_src), grid))
    counts = np.bincount(ids, minlength=grid.n_search_cells)
    axes = list(reversed(grid.order))  # the C-order axes of the linear index (row axis last)
    counts = counts.reshape([grid.search_shape[d] for d in axes])
    for i, d in enumerate(axes):
        half = s if d == grid.row_axis else 1
        mode = "wrap" if grid.periodic[d] else "constant"
        padded = np.pad(counts, [(half, half) if j == i else (0, 0) for j in range(grid.dim)], mode=mode)
        counts = sum(np.take(padded, np.arange(counts.shape[i]) + j, axis=i) for j in range(2 * half + 1))
    return int(counts.max(initial=0))


def allocate(x_t, x_src, radius: float, grid: Grid, exclude_self: bool, slack: float = 1.25,
             min_capacity: int = 4, row_slack: float = 1.15, floor: int = 0,
             target_slack: float | None = None, target_floor: int = 1) -> NeighborSpec:
    """Size a :class:`NeighborSpec` for the given configuration (host side, not jittable).

    One probe :func:`update` gives the exact largest neighbour and candidate counts (they are
    exact whatever the capacities). The neighbour capacity is the largest count times
    ``slack`` (at least ``floor``: a count the caller knows the run will reach, e.g. at a wall
    the liquid has not touched yet); the row capacity is the larger of the largest candidate
    count times ``row_slack`` and the most sources in any block of sub-cells a target can search
    (cheap: a larger row capacity only stores a few more bit words). ``target_slack`` makes the
    list compact (``NeighborSpec.target_capacity``): room for the targets that have a neighbour
    now times ``target_slack``, at least ``target_floor``, at most every target.
    """
    x_t = np.asarray(x_t)
    x_src = np.asarray(x_src)
    if x_t.ndim != 2 or x_src.ndim != 2 or x_t.shape[1] != grid.dim or x_src.shape[1] != grid.dim:
        raise ValueError(f"positions must be [n, {grid.dim}] arrays, got {x_t.shape} and {x_src.shape}")
    if not (np.all(np.isfinite(x_t)) and np.all(np.isfinite(x_src))):
        raise ValueError("cannot build neighbours: a particle position is NaN or Inf")
    if target_slack is not None and not (math.isfinite(target_slack) and target_slack > 0):
        raise ValueError(f"target_slack must be a positive number or None, got {target_slack}")
    compact = target_slack is not None

    def rows_for(listed: int) -> int | None:  # a compact list's rows for ``listed`` targets near a source
        if not compact:
            return None
        return max(1, min(max(int(math.ceil(listed * target_slack)), int(target_floor)), len(x_t)))

    if x_src.shape[0] == 0:
        return NeighborSpec(radius=radius, capacity=1, row_capacity=1, grid=grid, exclude_self=exclude_self,
                            target_capacity=rows_for(0))
    probe = NeighborSpec(radius=radius, capacity=1, row_capacity=1, grid=grid, exclude_self=exclude_self,
                         target_capacity=1 if compact else None)
    nl = jax.jit(update, static_argnums=0)(probe, jnp.asarray(x_t), jnp.asarray(x_src))
    cap = max(min_capacity, int(math.ceil(int(nl.max_count) * slack)), int(floor))
    row = max(int(math.ceil(int(nl.max_row) * row_slack)) + 1, _block_bound(x_src, grid))
    return NeighborSpec(radius=radius, capacity=cap, row_capacity=row, grid=grid, exclude_self=exclude_self,
                        target_capacity=rows_for(int(nl.max_targets)) if compact else None)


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


def as_sets(nl: NeighborList, n_src: int, n_targets: int | None = None) -> list[set[int]]:
    """The neighbour list as Python sets, one per target (tests and debugging); a compact list
    needs ``n_targets`` (its unlisted targets get empty sets)."""
    idx = np.asarray(nl.idx)
    rows = [set(int(j) for j in row if j < n_src) for row in idx]
    if nl.rows is None:
        return rows
    if n_targets is None:
        raise ValueError("a compact list (rows) needs n_targets")
    out = [set() for _ in range(n_targets)]
    for i, row in zip(np.asarray(nl.rows), rows):
        if i < n_targets:
            out[int(i)] = row
    return out
