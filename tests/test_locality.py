"""Memory locality (jaxpaint.locality, docs/model.md §6.1): particles reordered by cell along a
Z-order curve, the whole state moved with them, the same physics, frames in the scene's order."""

from __future__ import annotations

from dataclasses import replace

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxpaint.config import Features, SimConfig
from jaxpaint.driver import simulate
from jaxpaint.io import conservation
from jaxpaint.locality import reorder
from jaxpaint.params import Materials
from jaxpaint.physics.boundary import box_walls
from jaxpaint.scene import build_scene
from jaxpaint.scenes import make_scene
from jaxpaint.sph.neighbors import as_sets, brute_force

SPACING = 0.01  # m
SIDE = 12  # a 12 x 12 x 12 block: 1,728 particles


def _tag(x):
    """A value tied to a particle's position (kg/kg of pigment): it must stay with its particle."""
    return 1.0 + x[:, 0] + 2.0 * x[:, 1] + 3.0 * x[:, 2]


@pytest.fixture(scope="module")
def shuffled_block():
    """A jittered water/ink block on a floor, its particles numbered in random order."""
    rng = np.random.default_rng(7)
    axes = [(np.arange(SIDE) + 0.5) * SPACING] * 3
    x = np.stack([a.ravel() for a in np.meshgrid(*axes, indexing="ij")], -1)
    x = x + rng.uniform(-0.1, 0.1, x.shape) * SPACING
    x = x[rng.permutation(len(x))]
    material = (x[:, 0] > 0.5 * SIDE * SPACING).astype(np.int32)  # ink on one side, water on the other
    walls = box_walls((0.0, 0.0, 0.0), (SIDE * SPACING,) * 3, SPACING, layers=1, open_top=True)
    # elastic and DFSPH: the state then has a strain and two warm-start pressures per particle too
    cfg = SimConfig(dim=3, spacing=SPACING, dt=1e-4, features=Features(n_pigments=1, elastic=True),
                    pressure_solver="dfsph")
    params = Materials.create({"water": {"rest_density": 1000.0, "viscosity": 1e-3},
                               "ink": {"rest_density": 1100.0, "viscosity": 2e-3}})
    scene = build_scene("block", cfg, params, x, material, boundary_x=walls, pigment=_tag(x)[:, None])
    state = scene.state
    t = jnp.asarray(_tag(x), state.fluid.x.dtype)  # every field that starts at zero gets its particle's tag
    f = state.fluid
    state = eqx.tree_at(lambda s: (s.fluid.v, s.fluid.pressure, s.fluid.absorbed, s.fluid.penetration,
                                   s.fluid.strain, s.fluid.kappa_density, s.fluid.kappa_divergence), state,
                        (t[:, None] * jnp.ones_like(f.v), 2 * t, 3 * t, 4 * t, t[:, None, None] * jnp.ones_like(f.strain),
                         5 * t, 6 * t))
    n = state.fluid.n
    new, order = reorder(scene.cfg.fluid_neighbors.grid, state, jnp.arange(n, dtype=jnp.int32))
    return scene, state, new, np.asarray(order)


def _msb(v):
    """Index of the highest set bit of each non-negative int (−1 for 0)."""
    out = np.full(v.shape, -1)
    for b in range(32):
        out = np.where(v >> b, b, out)
    return out


def test_the_permutation_is_a_bijection_into_z_order_of_the_cells(shuffled_block):
    scene, state, new, order = shuffled_block
    n = state.fluid.n
    assert np.array_equal(np.sort(order), np.arange(n))
    g = scene.cfg.fluid_neighbors.grid
    x = np.asarray(new.fluid.x, np.float64)
    c = np.clip(np.floor((x - np.asarray(g.origin)) / np.asarray(g.cell_size)), 0, np.asarray(g.shape) - 1)
    c = c.astype(np.int64)
    # Z-order without building keys (Chan's comparison): between consecutive particles the
    # axis whose coordinates differ in the highest bit (the later axis on a tie) must not decrease
    a, b = c[:-1], c[1:]
    level = _msb(a ^ b)
    rank = np.where(level >= 0, level * 3 + np.arange(3), -1)
    d = np.argmax(rank, axis=1)
    same = level.max(axis=1) < 0
    rows = np.arange(n - 1)
    assert np.all(same | (a[rows, d] < b[rows, d]))
    # each cell's particles are contiguous and keep their original relative order (stable)
    cell = (c * np.asarray([1, 1000, 1000 ** 2])).sum(1)
    starts = np.r_[True, cell[1:] != cell[:-1]]
    assert len(np.unique(cell)) == starts.sum()
    assert np.all(same <= (order[1:] > order[:-1]))
    assert starts.sum() > 20  # many cells, so the order is not trivial


def test_every_per_particle_field_moves_with_its_particle(shuffled_block):
    _, state, new, order = shuffled_block
    old_leaves, new_leaves = jax.tree.leaves(state.fluid), jax.tree.leaves(new.fluid)
    assert len(old_leaves) == len(new_leaves) == 12  # every Fluid field exists here
    for o, m in zip(old_leaves, new_leaves):
        assert np.array_equal(np.asarray(m), np.asarray(o)[order])
    x = np.asarray(new.fluid.x, np.float64)
    f = new.fluid
    for k, a in enumerate((f.pigment[:, 0], f.v[:, 2], f.pressure / 2, f.absorbed / 3, f.penetration / 4,
                           f.strain[:, 1, 2], f.kappa_density / 5, f.kappa_divergence / 6)):
        np.testing.assert_allclose(np.asarray(a), _tag(x), rtol=1e-6, err_msg=str(k))
    assert np.array_equal(np.asarray(new.fluid.material), (x[:, 0] > 0.5 * SIDE * SPACING).astype(np.int32))
    assert np.array_equal(np.asarray(new.x_ref), np.asarray(state.x_ref)[order])
    # the boundary, the clock and the diagnostics are not per fluid particle: untouched
    for o, m in zip(jax.tree.leaves((state.boundary, state.time, state.step, state.health, state.pigment_internal)),
                    jax.tree.leaves((new.boundary, new.time, new.step, new.health, new.pigment_internal))):
        assert np.array_equal(np.asarray(o), np.asarray(m))


def test_the_lists_hold_the_same_pairs_under_the_new_numbers(shuffled_block):
    scene, state, new, order = shuffled_block
    n, m = state.fluid.n, state.boundary.n
    inv = np.empty(n, int)
    inv[order] = np.arange(n)
    old_ff, new_ff = as_sets(state.fluid_nbrs, n), as_sets(new.fluid_nbrs, n)
    assert all(new_ff[k] == {int(inv[j]) for j in old_ff[order[k]]} for k in range(n))
    x = np.asarray(new.fluid.x)
    r = scene.cfg.search_radius
    assert new_ff == brute_force(x, x, r, exclude_self=True)
    old_fb, new_fb = as_sets(state.boundary_nbrs, m), as_sets(new.boundary_nbrs, m)
    assert sum(map(len, new_fb)) > 0
    assert all(new_fb[k] == old_fb[order[k]] for k in range(n))
    assert new_fb == brute_force(x, np.asarray(state.boundary.x), r, exclude_self=False)


def test_neighbours_become_close_in_memory(shuffled_block):
    _, state, new, _ = shuffled_block
    n = state.fluid.n

    def gaps(nl):
        idx = np.asarray(nl.idx)
        i = np.broadcast_to(np.arange(n)[:, None], idx.shape)
        ok = idx < n
        return np.abs(i[ok] - idx[ok])

    before, after = gaps(state.fluid_nbrs), gaps(new.fluid_nbrs)
    assert np.median(before) > n / 4  # shuffled: about n / 3 apart
    assert np.median(after) < np.median(before) / 5
    # the share of neighbours within 64 slots (768 bytes of float32 positions) of their particle
    assert np.mean(before < 64) < 0.1
    assert np.mean(after < 64) > 0.5


def test_an_unknown_reorder_mode_is_an_error():
    with pytest.raises(ValueError, match="reorder must be one of"):
        SimConfig(dim=2, spacing=0.01, dt=1e-3, reorder="morton")


STEPS, CHUNK, FRAMES = 40, 10, 3


@pytest.fixture(scope="module")
def paired_runs():
    """A 2D watercolor drop (pigment, absorption, pores, wicking) in float64, run with and
    without reordering (the chunk runner is compiled once: ``reorder`` is the driver's switch)."""
    with jax.enable_x64(True):
        scene = make_scene("watercolor_drop", dim=2)
        cells = replace(scene, cfg=replace(scene.cfg, reorder="cells"))
        plain = simulate(scene, STEPS, chunk=CHUNK, frames=FRAMES)
        moved = simulate(cells, STEPS, chunk=CHUNK, frames=FRAMES)
        n = scene.n_fluid
        _, order = reorder(scene.cfg.fluid_neighbors.grid, scene.state, jnp.arange(n, dtype=jnp.int32))
        x_ref = np.asarray(moved.state.x_ref)
        lists = (as_sets(moved.state.fluid_nbrs, n), brute_force(x_ref, x_ref, scene.cfg.search_radius, True))
        assert moved.state.fluid.x.dtype == jnp.float64
    return scene, plain, moved, np.asarray(order), lists


def test_a_reordered_run_has_the_same_physics_in_the_original_order(paired_runs):
    scene, plain, moved, order, _ = paired_runs
    assert not np.array_equal(order, np.arange(len(order)))  # the run did move its particles
    assert np.array_equal(moved.frames_x[0], np.asarray(scene.state.fluid.x))
    np.testing.assert_array_equal(moved.frames_t, plain.frames_t)
    d_p = scene.cfg.spacing
    np.testing.assert_allclose(moved.frames_x, plain.frames_x, rtol=0, atol=1e-9 * d_p)
    assert np.abs(plain.frames_x[-1] - plain.frames_x[0]).max() > 0.1 * d_p  # the paint moved
    a, b = plain.state.fluid, moved.state.fluid
    for name in ("x", "v", "rho", "pigment", "absorbed", "penetration", "mass", "material"):
        u, w = np.asarray(getattr(a, name)), np.asarray(getattr(b, name))
        np.testing.assert_allclose(w, u, rtol=0, atol=1e-9 * max(np.abs(u).max(), 1e-30), err_msg=name)
    assert float(np.asarray(a.absorbed).max()) > 0.01  # the paper drew liquid in
    pa, pb = plain.state.boundary, moved.state.boundary
    for name in ("pigment", "absorbed_mass", "pore_liquid", "pore_pigment"):
        u, w = np.asarray(getattr(pa, name)), np.asarray(getattr(pb, name))
        np.testing.assert_allclose(w, u, rtol=0, atol=1e-9 * max(np.abs(u).max(), 1e-30), err_msg=name)


def test_a_reordered_run_conserves_mass_pigment_and_matches_the_momentum(paired_runs):
    scene, plain, moved, _, _ = paired_runs
    c0, cp, cm = conservation(scene.state), conservation(plain.state), conservation(moved.state)
    assert cm["total_liquid_mass_kg"] == pytest.approx(c0["total_liquid_mass_kg"], rel=1e-12)
    assert cm["absorbed_mass_kg"] > 0.01 * c0["total_liquid_mass_kg"]
    np.testing.assert_allclose(cm["pigment_total_kg"], c0["pigment_total_kg"], rtol=1e-12)
    np.testing.assert_allclose(cm["momentum_kg_m_per_s"], cp["momentum_kg_m_per_s"], rtol=0,
                               atol=1e-9 * np.abs(cp["momentum_kg_m_per_s"]).max())


def test_the_returned_state_has_its_lists_in_the_original_numbering(paired_runs):
    *_, (returned, exact) = paired_runs  # the list vs every pair within the radius at x_ref
    assert sum(map(len, exact)) > 0
    assert returned == exact
