"""Specification tests for cell lists and fixed-capacity neighbour lists
(jaxpaint/sph/neighbors.py).

The reference is an O(N·M) float64 brute force written in this file (with the minimum-image
convention on periodic axes). Pairs whose distance is within 1e-5 (relative) of the radius are
ambiguous in float32 and may go either way; every other pair must match exactly.
"""

from __future__ import annotations

import zlib
from dataclasses import replace

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxpaint.sph import neighbors as nb
from jaxpaint.sph.neighbors import (Grid, NeighborSpec, allocate, as_sets, brute_force, make_grid,
                                    update)

UPDATE = jax.jit(update, static_argnums=0)
AMBIGUOUS = 1e-5


# ---- reference ----------------------------------------------------------------------------

def reference(x_t, x_src, radius, exclude_self, box=None):
    """(sure, ambiguous): per target, the sets of sources surely within ``radius`` and those
    within AMBIGUOUS·radius of it. ``box[d] > 0`` makes axis d periodic (minimum image)."""
    xt = np.asarray(x_t, np.float64)
    xs = np.asarray(x_src, np.float64)
    d = xs[None, :, :] - xt[:, None, :]
    if box is not None:
        L = np.asarray(box, np.float64)
        per = L > 0
        Ls = np.where(per, L, 1.0)
        d = np.where(per, d - Ls * np.round(d / Ls), d)
    dist = np.sqrt(np.sum(d * d, axis=-1))
    sure = dist < radius * (1.0 - AMBIGUOUS)
    amb = np.abs(dist - radius) <= AMBIGUOUS * radius
    if exclude_self:
        n = min(xt.shape[0], xs.shape[0])
        sure[np.arange(n), np.arange(n)] = False
        amb[np.arange(n), np.arange(n)] = False
    return ([set(np.nonzero(row)[0].tolist()) for row in sure],
            [set(np.nonzero(row)[0].tolist()) for row in amb])


def check_list(nl, x_t, x_src, radius, exclude_self, box=None, expect_overflow=False):
    """Assert that ``nl`` is a correct, complete neighbour list (raises with details)."""
    x_t, x_src = np.asarray(x_t), np.asarray(x_src)
    n_t, n_src = x_t.shape[0], x_src.shape[0]
    idx = np.asarray(nl.idx)
    assert idx.ndim == 2 and idx.shape[0] == n_t
    assert np.issubdtype(idx.dtype, np.integer)
    assert idx.min(initial=0) >= 0 and idx.max(initial=0) <= n_src, "entries must be sources or padding"
    assert bool(nl.overflow) == expect_overflow
    sure, amb = reference(x_t, x_src, radius, exclude_self, box)
    bad = []
    for i in range(n_t):
        row = idx[i][idx[i] < n_src].tolist()
        got = set(row)
        if len(row) != len(got):
            bad.append((i, "duplicates", sorted(row)))
        missing = sure[i] - got
        extra = got - sure[i] - amb[i]
        if missing or extra:
            bad.append((i, "missing", sorted(missing), "extra", sorted(extra)))
    assert not bad, f"{len(bad)} wrong rows, first: {bad[:3]}"
    lo = max((len(s) for s in sure), default=0)
    hi = max((len(s | a) for s, a in zip(sure, amb)), default=0)
    assert lo <= int(nl.max_count) <= hi, (int(nl.max_count), lo, hi)
    return sure


def build(x_t, x_src, radius, exclude_self, periodic_length=None, margin_cells=1, lower=None, upper=None,
          use_allocate=True):
    """Grid from the positions' bounds, allocate (or capacities that cannot overflow: one
    compilation instead of two), jitted update."""
    x_t = np.asarray(x_t, np.float32)
    x_src = np.asarray(x_src, np.float32)
    both = np.concatenate([x_t, x_src])
    lower = both.min(0) if lower is None else lower
    upper = both.max(0) if upper is None else upper
    grid = make_grid(lower, upper, radius, margin_cells=margin_cells, periodic_length=periodic_length)
    if use_allocate:
        spec = allocate(x_t, x_src, radius, grid, exclude_self)
    else:
        m = x_src.shape[0]
        spec = NeighborSpec(radius=radius, capacity=m, row_capacity=m, grid=grid, exclude_self=exclude_self)
    nl = UPDATE(spec, jnp.asarray(x_t), jnp.asarray(x_src))
    return spec, nl


# ---- plain configurations -----------------------------------------------------------------
#
# Compilation dominates the cost of these tests (about a second per distinct spec), so the
# plain scenarios of one dimension share one grid, one particle count and one spec whose
# capacities cannot overflow: a single compilation per dimension.

R3, N3 = 0.01, 480   # 3D: decimal radius
R2, N2 = 0.25, 400   # 2D: dyadic radius, so cell faces and lattice positions are exact in binary
N_INSIDE = {3: 200, 2: 120}  # "outside" scenario: particles inside the grid, listed first


def shared_spec(dim):
    r, n = (R3, N3) if dim == 3 else (R2, N2)
    grid = make_grid(np.full(dim, -6 * r), np.full(dim, 6 * r), r)  # origin -7r: faces at k·r
    return NeighborSpec(radius=r, capacity=n, row_capacity=n, grid=grid, exclude_self=True)


def ball(rng, n, centre, rad):
    dim = len(centre)
    d = rng.normal(size=(n, dim))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return np.asarray(centre) + d * rad * rng.random((n, 1)) ** (1 / dim)


def scenario(name, dim, seed=0):
    """Exactly N3 (3D) or N2 (2D) float32 positions for a named configuration."""
    r, n = (R3, N3) if dim == 3 else (R2, N2)
    rng = np.random.default_rng(zlib.crc32(f"{name}-{dim}-{seed}".encode()))
    if name == "random_negative":
        x = rng.uniform(-6.5 * r, 0.8 * r, (n, dim))
    elif name == "faces":
        k = np.arange(-6, 7)
        lattice = np.stack(np.meshgrid(*([k] * dim), indexing="ij"), -1).reshape(-1, dim) * (r / 2)
        n_lat = min(len(lattice), 330)
        lattice = lattice[rng.choice(len(lattice), n_lat, replace=False)]
        m = n - n_lat
        face = rng.integers(-3, 4, (m, dim)) * r
        generic = rng.uniform(-3 * r, 3 * r, (m, dim))
        x = np.concatenate([lattice, np.where(rng.random((m, dim)) < 0.6, face, generic)])
    elif name == "clusters":
        n_dense = 220 if dim == 3 else 180
        dense = ball(rng, n_dense, np.full(dim, -4 * r), 1.1 * r)
        lone = np.array([[5.5 * r, -5.5 * r, 0.0], [-5.5 * r, 5.5 * r, 5 * r],
                         [0.5 * r, 0.5 * r, -5.5 * r]])[:, :dim]
        sparse = np.full(dim, 3.5 * r) + rng.uniform(-2 * r, 2 * r, (n - n_dense - 3, dim))
        x = np.concatenate([dense, sparse, lone])
    elif name == "outside":
        # the shared grid spans [-7r, 7r]: most of these are clamped into its border cells
        e = np.eye(dim)
        parts = [rng.uniform(-2 * r, 2 * r, (N_INSIDE[dim], dim)),
                 -10 * r * e[0] + rng.uniform(-r, r, (60, dim)),            # beyond -x
                 np.full(dim, 9 * r) + rng.uniform(-r, r, (60, dim)),       # beyond a corner
                 np.array([2 * r, -9 * r, 10 * r])[:dim] + rng.uniform(-r, r, (60, dim)),
                 np.full(dim, -30 * r) + rng.uniform(-r, r, (30, dim))]     # far away
        m = n - sum(len(q) for q in parts)
        line = np.zeros((m, dim))
        line[:, 0] = np.linspace(4 * r, 10 * r, m)                          # crossing the border
        line[:, 1:] = 0.3 * r
        x = np.concatenate(parts + [line])
    else:
        raise KeyError(name)
    assert x.shape == (n, dim)
    return x.astype(np.float32)


def run_shared(name, dim):
    spec = shared_spec(dim)
    x = scenario(name, dim)
    nl = UPDATE(spec, jnp.asarray(x), jnp.asarray(x))
    sure = check_list(nl, x, x, spec.radius, True)
    return spec, x, sure


@pytest.mark.parametrize("dim", [3, 2])
def test_random_negative_coordinates(dim):
    spec, x, sure = run_shared("random_negative", dim)
    assert np.mean(x < 0) > 0.8
    assert sum(map(len, sure)) > 3 * len(x)  # a non-trivial test
    # the library's own brute force agrees with this file's reference (other tests rely on it)
    lib = brute_force(x, x, spec.radius, True)
    _, amb = reference(x, x, spec.radius, True)
    assert all(s <= b <= s | a for s, b, a in zip(sure, lib, amb))


@pytest.mark.parametrize("dim", [3, 2])
def test_particles_on_cell_faces(dim):
    """Positions at integer multiples of the cell size (= radius), and half-cells in between."""
    spec, x, sure = run_shared("faces", dim)
    r = spec.radius
    origin = np.asarray(spec.grid.origin)
    assert np.allclose(origin / r, np.round(origin / r)) and np.allclose(spec.grid.cell_size, r)
    on_face = np.isclose(x / r, np.round(x / r), atol=1e-6).any(1)
    assert on_face.mean() > 0.5


@pytest.mark.parametrize("dim", [3, 2])
def test_empty_cells_and_dense_clusters(dim):
    """Clusters far apart (most cells empty), a dense blob, sparse points and singletons."""
    spec, x, sure = run_shared("clusters", dim)
    cells = np.floor((x - np.asarray(spec.grid.origin)) / np.asarray(spec.grid.cell_size))
    assert len(np.unique(cells, axis=0)) < 0.35 * spec.grid.n_cells  # most cells are empty
    assert max(map(len, sure)) > 120
    assert all(len(sure[i]) == 0 for i in range(len(x) - 3, len(x)))


@pytest.mark.parametrize("dim", [3, 2])
def test_particles_outside_the_grid_keep_all_neighbours(dim):
    spec, x, sure = run_shared("outside", dim)
    g = spec.grid
    lo = np.asarray(g.origin)
    hi = lo + np.asarray(g.shape) * np.asarray(g.cell_size)
    outside = np.any((x < lo) | (x > hi), 1)
    assert outside.sum() > 200
    k = N_INSIDE[dim]
    assert all(len(sure[i]) > 0 for i in range(k, k + 180))  # the three clamped clusters


def test_allocate_on_particles_outside_the_grid():
    """allocate sizes its capacities with the same clamping: no overflow on that configuration."""
    x = scenario("outside", 3)
    grid = shared_spec(3).grid
    spec = allocate(x, x, R3, grid, exclude_self=True)
    nl = UPDATE(spec, jnp.asarray(x), jnp.asarray(x))
    check_list(nl, x, x, R3, True)
    assert int(nl.max_row) <= spec.row_capacity and int(nl.max_count) <= spec.capacity


def test_targets_differ_from_sources_without_self_exclusion():
    """E.g. fluid targets against paper sources; and a set against itself with self kept."""
    r = 0.004
    rng = np.random.default_rng(40)
    paper = np.stack(np.meshgrid(np.arange(-10, 10) * r / 2, np.arange(-10, 10) * r / 2,
                                 indexing="ij"), -1).reshape(-1, 2)
    paper = np.concatenate([paper, np.zeros((len(paper), 1))], 1)  # z = 0 plane
    fluid = rng.uniform([-5 * r, -5 * r, -0.5 * r], [5 * r, 5 * r, 2 * r], (250, 3))
    fluid, paper = fluid.astype(np.float32), paper.astype(np.float32)
    spec, nl = build(fluid, paper, r, exclude_self=False, use_allocate=False)
    assert nl.idx.shape[0] == len(fluid)
    sure = check_list(nl, fluid, paper, r, False)
    assert sum(map(len, sure)) > len(fluid)
    # same set, self kept: every particle is its own neighbour
    spec2 = NeighborSpec(radius=r, capacity=len(fluid), row_capacity=len(fluid), grid=spec.grid,
                         exclude_self=False)
    nl2 = UPDATE(spec2, jnp.asarray(fluid), jnp.asarray(fluid))
    assert not bool(nl2.overflow)
    sets = as_sets(nl2, len(fluid))
    assert all(i in s for i, s in enumerate(sets))
    check_list(nl2, fluid, fluid, r, False)


def test_no_sources():
    r = 0.01
    x = np.zeros((5, 3), np.float32)
    empty = np.zeros((0, 3), np.float32)
    grid = make_grid(np.zeros(3), np.ones(3) * 0.05, r)
    spec = allocate(x, empty, r, grid, exclude_self=False)
    nl = update(spec, jnp.asarray(x), jnp.asarray(empty))
    assert not bool(nl.overflow)
    assert as_sets(nl, 0) == [set()] * 5


# ---- periodic axes ------------------------------------------------------------------------

PERIODIC_CASES = [
    # (dim, periodic lengths in units of r (0 = not periodic))
    (3, (4.3, 3.2, 0.0)),  # x, y periodic: rows along z
    (3, (0.0, 0.0, 5.0)),  # z periodic only
    (2, (3.5, 0.0)),       # x periodic: rows along y (row axis != 0)
    (2, (0.0, 6.0)),
]


@pytest.mark.parametrize("dim,plen", PERIODIC_CASES, ids=str)
def test_periodic_axes_minimum_image(dim, plen):
    r = 0.01
    rng = np.random.default_rng(50 + dim + int(10 * sum(plen)))
    L = np.asarray(plen) * r
    lower = np.full(dim, -0.02)
    ext = np.where(L > 0, L, 4 * r)
    n = 450 if dim == 3 else 300
    x = (lower + rng.random((n, dim)) * ext).astype(np.float32)
    # put some particles right at the periodic boundaries so many pairs cross them
    for d in np.nonzero(L > 0)[0]:
        sel = rng.choice(n, n // 5, replace=False)
        x[sel, d] = (lower[d] + rng.choice([0.0, 1e-4, L[d] - 1e-4, L[d] - 1e-7], len(sel))).astype(np.float32)
    spec, nl = build(x, x, r, True, periodic_length=tuple(L), lower=lower, upper=lower + ext,
                     use_allocate=plen == (0.0, 0.0, 5.0))
    assert spec.grid.periodic == tuple(bool(v > 0) for v in L)
    assert all(c >= r for c in spec.grid.cell_size)
    box = np.asarray(spec.grid.box_length)
    np.testing.assert_allclose(box, L, rtol=1e-12)
    sure = check_list(nl, x, x, r, True, box=L)
    # wrap-around pairs exist (otherwise this would not test periodicity)
    plain, _ = reference(x, x, r, True)
    assert sum(len(s - p) for s, p in zip(sure, plain)) > 20


def test_periodic_positions_outside_the_periodic_interval():
    """Positions not wrapped into [lower, lower + L) are still found through the images
    (same grid and particle count as the first periodic case: no new compilation)."""
    r = 0.01
    rng = np.random.default_rng(60)
    L = np.array([4.3, 3.2, 0.0]) * r
    lower = np.full(3, -0.02)
    ext = np.where(L > 0, L, 4 * r)
    base = lower + rng.random((450, 3)) * ext
    shift = rng.integers(-2, 3, (450, 3)) * L
    x = (base + shift).astype(np.float32)
    assert np.mean(np.any((x < lower) | (x >= lower + ext), 1)) > 0.5
    spec, nl = build(x, x, r, True, periodic_length=tuple(L), lower=lower, upper=lower + ext,
                     use_allocate=False)
    check_list(nl, x, x, r, True, box=L)


def test_periodic_length_of_exactly_three_radii():
    r = 0.25  # exact in binary: 0.75 / 0.25 == 3
    g = make_grid([0.0, 0.0], [1.0, 1.0], r, periodic_length=(0.75, 0.0))
    assert g.shape[0] == 3 and g.periodic == (True, False)


def test_periodic_length_of_exactly_three_radii_decimal():
    g = make_grid([0.0, 0.0], [1.0, 1.0], 0.1, periodic_length=(0.3, 0.0))
    assert g.shape[0] == 3


# ---- overflow and growth ------------------------------------------------------------------

def _sparse_then_dense():
    r = 0.01
    rng = np.random.default_rng(70)
    sparse = rng.uniform(-6 * r, 6 * r, (300, 3)).astype(np.float32)
    dense = (0.25 * sparse).astype(np.float32)  # same grid covers it; ~55 neighbours max
    grid = make_grid(sparse.min(0), sparse.max(0), r)
    spec = allocate(sparse, sparse, r, grid, exclude_self=True)
    return r, sparse, dense, spec


def test_allocate_fits_the_configuration_it_was_sized_for():
    r, sparse, dense, spec = _sparse_then_dense()
    nl = UPDATE(spec, jnp.asarray(sparse), jnp.asarray(sparse))
    check_list(nl, sparse, sparse, r, True)
    assert int(nl.max_count) <= spec.capacity and int(nl.max_row) <= spec.row_capacity


def test_allocate_capacity_is_the_largest_count_times_slack_or_the_floor():
    """The neighbour capacity is ceil(largest count × slack), raised to ``floor`` when the caller
    knows the run will need more; the row capacity grows with ``row_slack``. A simple cubic lattice
    of spacing d within radius 1.5 d has 18 neighbours in its interior (6 faces + 12 edges)."""
    d = 0.01
    g = np.arange(7) * d
    x = np.stack(np.meshgrid(g, g, g, indexing="ij"), -1).reshape(-1, 3).astype(np.float32)
    grid = make_grid(x.min(0), x.max(0), 1.5 * d)
    plain = allocate(x, x, 1.5 * d, grid, exclude_self=True, slack=1.0, row_slack=1.0)
    assert plain.capacity == 18
    assert allocate(x, x, 1.5 * d, grid, exclude_self=True, slack=1.6).capacity == 29  # ceil(18 × 1.6)
    assert allocate(x, x, 1.5 * d, grid, exclude_self=True, slack=1.0, floor=40).capacity == 40
    assert allocate(x, x, 1.5 * d, grid, exclude_self=True, slack=1.6, floor=20).capacity == 29
    # rows: ceil(largest candidate count × row_slack) + 1 once that exceeds the sub-cell block bound,
    # so doubling a large row_slack doubles the row capacity less its one spare slot
    rows = [allocate(x, x, 1.5 * d, grid, exclude_self=True, slack=1.0, row_slack=k).row_capacity for k in (4.0, 8.0)]
    assert rows[1] - 1 == 2 * (rows[0] - 1) and rows[0] > plain.row_capacity


def test_overflow_when_only_the_neighbour_capacity_is_exceeded():
    """Row capacity large enough, neighbour capacity too small: overflow, exact max_count,
    and the grown spec is complete."""
    r, sparse, dense, spec = _sparse_then_dense()
    spec = replace(spec, capacity=8, row_capacity=len(dense))
    nl = UPDATE(spec, jnp.asarray(dense), jnp.asarray(dense))
    assert bool(nl.overflow)
    sure, amb = reference(dense, dense, r, True)
    true_max = max(map(len, sure))
    assert true_max > spec.capacity
    assert true_max <= int(nl.max_count) <= max(len(s | a) for s, a in zip(sure, amb))
    # the truncated list holds only true neighbours (nothing spurious), capacity entries at most
    idx = np.asarray(nl.idx)
    for i in range(len(dense)):
        row = set(idx[i][idx[i] < len(dense)].tolist())
        assert row <= sure[i] | amb[i]
        assert len(row) == min(spec.capacity, len(sure[i])) or amb[i]
    big = spec.grown(int(nl.max_count), int(nl.max_row))
    assert big.capacity >= int(nl.max_count)
    nl2 = UPDATE(big, jnp.asarray(dense), jnp.asarray(dense))
    check_list(nl2, dense, dense, r, True)


def test_overflow_sets_flag_and_true_counts_then_grown_spec_is_complete():
    """The brief's scenario, flag part: sized on a sparse configuration, packed densely."""
    r, sparse, dense, spec = _sparse_then_dense()
    nl = UPDATE(spec, jnp.asarray(dense), jnp.asarray(dense))
    assert bool(nl.overflow)
    assert int(nl.max_row) > spec.row_capacity  # the row capacity is exceeded too here


def test_overflow_max_count_is_true_count_and_one_growth_suffices():
    """Both capacities exceeded: max_count is still the true count (candidates past the row
    capacity are examined too), so one growth from the reported counts is complete."""
    r, sparse, dense, spec = _sparse_then_dense()
    nl = UPDATE(spec, jnp.asarray(dense), jnp.asarray(dense))
    assert bool(nl.overflow)
    sure, amb = reference(dense, dense, r, True)
    true_max = max(map(len, sure))
    assert true_max <= int(nl.max_count) <= max(len(s | a) for s, a in zip(sure, amb))
    big = spec.grown(int(nl.max_count), int(nl.max_row))
    nl2 = UPDATE(big, jnp.asarray(dense), jnp.asarray(dense))
    check_list(nl2, dense, dense, r, True)


def test_repeated_growth_converges_to_a_complete_list():
    """What the driver does: grow from the reported counts until no overflow (few rounds)."""
    r, sparse, dense, spec = _sparse_then_dense()
    for _ in range(4):
        nl = UPDATE(spec, jnp.asarray(dense), jnp.asarray(dense))
        if not bool(nl.overflow):
            break
        spec = spec.grown(int(nl.max_count), int(nl.max_row))
    check_list(nl, dense, dense, r, True)


def test_grown_never_shrinks_and_adds_slack():
    g = make_grid([0.0, 0.0], [1.0, 1.0], 0.1)
    s = NeighborSpec(radius=0.1, capacity=50, row_capacity=20, grid=g, exclude_self=True)
    t = s.grown(10, 5)
    assert (t.capacity, t.row_capacity) == (50, 20)
    u = s.grown(100, 40)
    assert u.capacity >= 100 * 1.25 and u.row_capacity >= 40 * 1.25
    assert u.capacity > 100 and u.row_capacity > 40
    assert (u.radius, u.grid, u.exclude_self) == (s.radius, s.grid, s.exclude_self)
    assert s.capacity == 50  # unchanged (frozen)


def test_max_row_is_the_candidate_capacity_needed():
    """A row capacity of exactly max_row holds every candidate; one less overflows, and the
    counts stay exact either way."""
    x = scenario("clusters", 3)
    spec = shared_spec(3)
    nl = UPDATE(spec, jnp.asarray(x), jnp.asarray(x))
    need = int(nl.max_row)
    assert 0 < need <= nb._block_bound(x, spec.grid)
    ok = UPDATE(replace(spec, row_capacity=need), jnp.asarray(x), jnp.asarray(x))
    check_list(ok, x, x, R3, True)
    short = UPDATE(replace(spec, row_capacity=need - 1), jnp.asarray(x), jnp.asarray(x))
    assert bool(short.overflow)
    assert (int(short.max_count), int(short.max_row)) == (int(nl.max_count), need)


# ---- search internals: batches, row subdivision, sorting -----------------------------------

@pytest.mark.parametrize("dim,row_subdivision,batch_size", [(3, 4, 37), (3, 1, 4096), (3, 3, 100), (2, 4, 37)])
def test_batches_and_row_subdivisions(dim, row_subdivision, batch_size):
    """Targets spread over many batches (the count not a multiple of the batch size), and
    cells that are not subdivided (1) or subdivided 3 times, give the same complete lists."""
    base = shared_spec(dim)
    spec = replace(base, grid=replace(base.grid, row_subdivision=row_subdivision), batch_size=batch_size)
    assert spec.grid.search_subdivision == row_subdivision
    x = scenario("clusters", dim)
    nl = UPDATE(spec, jnp.asarray(x), jnp.asarray(x))
    check_list(nl, x, x, spec.radius, True)


def test_non_finite_targets_get_no_neighbours():
    """A NaN or Inf particle has an empty row and is nobody's neighbour; the others are intact
    (same spec and particle count as the shared 3D scenarios: no new compilation)."""
    spec = shared_spec(3)
    x = scenario("random_negative", 3).copy()
    bad = [3, 100]
    x[3, 0] = np.nan
    x[100, 2] = np.inf
    nl = UPDATE(spec, jnp.asarray(x), jnp.asarray(x))
    idx = np.asarray(nl.idx)
    assert (idx[bad] == len(x)).all()
    far = x.copy()
    far[bad] = 1e6  # the reference without them
    sure, amb = reference(far, far, spec.radius, True)
    for i in set(range(len(x))) - set(bad):
        got = set(idx[i][idx[i] < len(x)].tolist())
        assert sure[i] <= got <= sure[i] | amb[i], i


def test_float64_positions_under_x64():
    """With 64-bit types enabled (as the float64 engine tests run) the list is unchanged."""
    spec = shared_spec(3)
    x = scenario("faces", 3).astype(np.float64)
    with jax.enable_x64(True):
        nl = jax.jit(update, static_argnums=0)(spec, jnp.asarray(x), jnp.asarray(x))
        assert nl.idx.dtype == jnp.int32 and nl.max_count.dtype == jnp.int32
        check_list(nl, x, x, spec.radius, True)


def test_cell_list_of_another_grid_is_rejected():
    spec = shared_spec(3)
    x = jnp.asarray(scenario("faces", 3))
    cells = nb.build_cells(x, replace(spec.grid, row_subdivision=2))
    with pytest.raises(ValueError, match="another grid"):
        update(spec, x, x, cells)


def test_search_subdivision_is_lowered_for_huge_tables(monkeypatch):
    g = make_grid([0.0, 0.0, 0.0], [0.1, 0.1, 0.1], 0.01)
    assert g.row_subdivision == 4 and g.search_subdivision == 4
    assert g.search_shape[g.row_axis] == 4 * g.shape[g.row_axis]
    monkeypatch.setattr(nb, "MAX_SEARCH_CELLS", 2 * g.n_cells)
    assert g.search_subdivision == 2 and g.n_search_cells == 2 * g.n_cells
    monkeypatch.setattr(nb, "MAX_SEARCH_CELLS", 1)
    assert g.search_subdivision == 1 and g.search_shape == g.shape


@pytest.mark.parametrize("n,bound", [(1, 1), (7, 3), (1000, 5), (1000, 2 ** 20), (70_000, 400_000),
                                     (300_000, 2 ** 30)])
def test_argsort_ints_is_a_stable_argsort(n, bound):
    """One, two and three radix passes (the key and index bits do not fit one int32 word)."""
    keys = np.random.default_rng(n).integers(0, bound, n).astype(np.int32)
    got = jax.jit(nb.argsort_ints, static_argnums=1)(jnp.asarray(keys), bound)
    np.testing.assert_array_equal(np.asarray(got), np.argsort(keys, kind="stable"))


# ---- outside the grid, thin layers, coarse grids -------------------------------------------

@pytest.mark.parametrize("margin", [1, 0])
def test_thin_layer_all_z_equal(margin):
    """A one-particle-thick film: every z equal; the grid is one (or a few) cells thick."""
    r = 0.004
    rng = np.random.default_rng(90 + margin)
    g = np.arange(-12, 12) * (r / 2)
    xy = np.stack(np.meshgrid(g, g, indexing="ij"), -1).reshape(-1, 2)
    xy = xy[rng.choice(len(xy), 450, replace=False)] + rng.normal(0, 0.05 * r, (450, 2))
    x = np.concatenate([xy, np.full((450, 1), 0.00123)], 1).astype(np.float32)
    assert np.ptp(x[:, 2]) == 0
    spec, nl = build(x, x, r, True, margin_cells=margin, use_allocate=margin == 1)
    if margin == 0:
        assert spec.grid.shape[2] == 1
    sure = check_list(nl, x, x, r, True)
    assert np.mean([len(s) for s in sure]) > 4


def test_coarse_grid_when_too_many_cells(monkeypatch):
    """make_grid coarsens the cells (never below the radius) to stay under MAX_CELLS."""
    monkeypatch.setattr(nb, "MAX_CELLS", 300)
    r = 0.01
    grid = make_grid([-0.1, -0.1, -0.1], [0.1, 0.1, 0.1], r)
    assert grid.n_cells <= 300
    assert all(c > r for c in grid.cell_size)
    covered = np.asarray(grid.origin) + np.asarray(grid.shape) * np.asarray(grid.cell_size)
    assert np.all(np.asarray(grid.origin) <= -0.1) and np.all(covered >= 0.1)
    rng = np.random.default_rng(100)
    x = rng.uniform(-0.1, 0.1, (400, 3))
    x[:150] = rng.uniform(-0.02, 0.0, (150, 3))  # a denser corner
    x = x.astype(np.float32)
    spec = NeighborSpec(radius=r, capacity=len(x), row_capacity=len(x), grid=grid, exclude_self=True)
    nl = UPDATE(spec, jnp.asarray(x), jnp.asarray(x))
    check_list(nl, x, x, r, True)


# ---- validation -----------------------------------------------------------------------------

@pytest.mark.parametrize("kwargs,match", [
    (dict(lower=[0.0, 0.0], upper=[1.0, 1.0, 1.0]), "length 2 or 3"),
    (dict(lower=[0.0], upper=[1.0]), "length 2 or 3"),
    (dict(lower=[0.0, 0.0, 0.0, 0.0], upper=[1.0, 1.0, 1.0, 1.0]), "length 2 or 3"),
    (dict(lower=[0.0, np.nan], upper=[1.0, 1.0]), "finite"),
    (dict(lower=[0.0, 0.0], upper=[np.inf, 1.0]), "finite"),
    (dict(lower=[0.0, 0.0], upper=[1.0, 1.0], cell_size=0.0), "cell size"),
    (dict(lower=[0.0, 0.0], upper=[1.0, 1.0], cell_size=-0.1), "cell size"),
    (dict(lower=[0.0, 0.0], upper=[1.0, 1.0], cell_size=np.nan), "cell size"),
    (dict(lower=[0.0, 0.0], upper=[1.0, 1.0], periodic_length=(0.25, 0.0)), "periodic length"),
    (dict(lower=[0.0, 0.0], upper=[1.0, 1.0], periodic_length=(1.0, 1.0)), "non-periodic"),
])
def test_make_grid_rejects_bad_input(kwargs, match):
    kwargs.setdefault("cell_size", 0.1)
    with pytest.raises(ValueError, match=match):
        make_grid(**kwargs)


def test_grid_rejects_all_periodic_and_short_periodic_axes():
    with pytest.raises(ValueError, match="non-periodic"):
        Grid(origin=(0.0, 0.0), cell_size=0.1, shape=(5, 5), periodic=(True, True))
    with pytest.raises(ValueError, match="axis 1"):
        Grid(origin=(0.0, 0.0), cell_size=0.1, shape=(5, 2), periodic=(False, True))
    with pytest.raises(ValueError, match="row_subdivision"):
        Grid(origin=(0.0, 0.0), cell_size=0.1, shape=(5, 5), row_subdivision=0)


def test_allocate_rejects_nan_and_bad_shapes():
    grid = make_grid([0.0, 0.0, 0.0], [0.1, 0.1, 0.1], 0.01)
    x = np.zeros((4, 3), np.float32)
    bad = x.copy()
    bad[2, 1] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        allocate(bad, x, 0.01, grid, True)
    with pytest.raises(ValueError, match="NaN"):
        allocate(x, bad, 0.01, grid, True)
    with pytest.raises(ValueError, match=r"\[n, 3\]"):
        allocate(np.zeros((4, 2)), x, 0.01, grid, True)
    with pytest.raises(ValueError, match=r"\[n, 3\]"):
        allocate(np.zeros(4), x, 0.01, grid, True)
