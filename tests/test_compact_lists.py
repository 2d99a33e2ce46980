"""Compact fluid–wall lists (NeighborSpec.target_capacity, SimConfig.wall_rows): only the targets
with a neighbour get a row. Specified against a float64 brute force, against the same sums over a
list of every target, and through whole steps: a scene runs the same with either list."""

from __future__ import annotations

from dataclasses import replace

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxpaint.config import SimConfig
from jaxpaint.driver import simulate
from jaxpaint.locality import permute_state
from jaxpaint.scene import fresh_state
from jaxpaint.scenes import make_scene
from jaxpaint.sph.kernels import Kernel
from jaxpaint.sph.neighbors import NeighborSpec, allocate, as_sets, make_grid, update
from jaxpaint.sph.operators import Box, gradient_sum, make_pairs

UPDATE = jax.jit(update, static_argnums=0)
RADIUS = 0.1
STEPS = 300  # the dam break's front runs along the floor (0.11 s)


def _cloud(seed=0, n=300, m=200, dim=3):
    """Targets in a unit box and sources in a slab at its bottom: most targets see no source."""
    rng = np.random.default_rng(seed)
    x_t = rng.uniform(0.0, 1.0, (n, dim)).astype(np.float32)
    x_src = rng.uniform(0.0, 1.0, (m, dim)).astype(np.float32)
    x_src[:, -1] *= 0.05
    return x_t, x_src


def _brute(x_t, x_src, radius=RADIUS):
    d = np.linalg.norm(x_t[:, None, :].astype(np.float64) - x_src[None, :, :].astype(np.float64), axis=-1)
    return [set(np.nonzero(row < radius)[0].tolist()) for row in d]


def _grid(x_t, x_src, dim=3):
    allx = np.concatenate([x_t, x_src])
    return make_grid(allx.min(0) - RADIUS, allx.max(0) + RADIUS, RADIUS, margin_cells=1)


def _spec(x_t, x_src, target_capacity, capacity=64):
    return NeighborSpec(radius=RADIUS, capacity=capacity, row_capacity=512, grid=_grid(x_t, x_src),
                        exclude_self=False, target_capacity=target_capacity)


def test_compact_list_lists_exactly_the_targets_with_neighbours_in_order():
    x_t, x_src = _cloud()
    want = _brute(x_t, x_src)
    listed = [i for i, s in enumerate(want) if s]
    assert 0 < len(listed) < len(x_t) // 2  # the cloud is what the compact list is for
    nl = UPDATE(_spec(x_t, x_src, target_capacity=len(listed) + 7), jnp.asarray(x_t), jnp.asarray(x_src))
    rows = np.asarray(nl.rows)
    assert not bool(nl.overflow) and int(nl.max_targets) == len(listed)
    assert rows[:len(listed)].tolist() == listed  # ascending target indices
    assert np.all(rows[len(listed):] == len(x_t))  # then padding rows ...
    assert np.all(np.asarray(nl.idx)[len(listed):] == len(x_src))  # ... with no pairs
    assert np.asarray(nl.idx).shape == (len(listed) + 7, 64)
    assert as_sets(nl, len(x_src), len(x_t)) == want


@pytest.mark.parametrize("target_capacity", [None, 200])
def test_many_small_batches_skip_only_the_targets_without_candidates(target_capacity):
    """Batches of 7 targets: the targets without candidates sort first and their batches are
    skipped; every other target keeps every neighbour (full and compact lists)."""
    x_t, x_src = _cloud(seed=6, n=120, m=80)
    spec = replace(_spec(x_t, x_src, target_capacity=target_capacity), batch_size=7)
    nl = UPDATE(spec, jnp.asarray(x_t), jnp.asarray(x_src))
    want = _brute(x_t, x_src)
    assert not bool(nl.overflow) and 0 < sum(1 for w in want if w) < len(want) - 14  # whole batches to skip
    assert as_sets(nl, len(x_src), len(x_t)) == want


def test_growth_never_gives_more_rows_than_targets():
    _, x_src = _cloud(seed=7, n=50, m=400)
    x_t = x_src[:50] + np.float32(0.01)  # every target next to a source: every target listed
    spec = _spec(x_t, x_src, target_capacity=10)
    nl = UPDATE(spec, jnp.asarray(x_t), jnp.asarray(x_src))
    assert int(nl.max_targets) == len(x_t) and bool(nl.overflow)
    assert spec.grown_for(nl).target_capacity > len(x_t)  # uncapped: the slack
    capped = spec.grown_for(nl, n_targets=len(x_t))
    assert capped.target_capacity == len(x_t)
    assert not bool(UPDATE(capped, jnp.asarray(x_t), jnp.asarray(x_src)).overflow)


def test_too_few_rows_overflow_with_the_true_count_and_one_growth_fits():
    x_t, x_src = _cloud(seed=1)
    need = sum(1 for s in _brute(x_t, x_src) if s)
    spec = _spec(x_t, x_src, target_capacity=need // 2)
    nl = UPDATE(spec, jnp.asarray(x_t), jnp.asarray(x_src))
    assert bool(nl.overflow) and int(nl.max_targets) == need
    grown = spec.grown_for(nl)
    assert grown.target_capacity >= need and grown.capacity == spec.capacity
    again = UPDATE(grown, jnp.asarray(x_t), jnp.asarray(x_src))
    assert not bool(again.overflow)
    assert as_sets(again, len(x_src), len(x_t)) == _brute(x_t, x_src)


def test_a_dense_list_has_no_rows_and_grown_for_leaves_it_dense():
    x_t, x_src = _cloud(seed=2)
    spec = _spec(x_t, x_src, target_capacity=None)
    nl = UPDATE(spec, jnp.asarray(x_t), jnp.asarray(x_src))
    assert nl.rows is None and nl.max_targets is None and np.asarray(nl.idx).shape[0] == len(x_t)
    assert spec.grown_for(nl).target_capacity is None


def test_allocate_sizes_the_rows_by_slack_floor_and_target_count():
    x_t, x_src = _cloud(seed=3)
    need = sum(1 for s in _brute(x_t, x_src) if s)
    grid = _grid(x_t, x_src)
    assert allocate(x_t, x_src, RADIUS, grid, False, target_slack=1.5).target_capacity == int(np.ceil(need * 1.5))
    assert allocate(x_t, x_src, RADIUS, grid, False, target_slack=1.0, target_floor=250).target_capacity == 250
    assert allocate(x_t, x_src, RADIUS, grid, False, target_slack=100.0).target_capacity == len(x_t)
    assert allocate(x_t, x_src, RADIUS, grid, False).target_capacity is None
    with pytest.raises(ValueError, match="target_slack"):
        allocate(x_t, x_src, RADIUS, grid, False, target_slack=0.0)


@pytest.mark.parametrize("bad", [0, -3, 2.5])
def test_a_spec_rejects_a_bad_row_capacity(bad):
    x_t, x_src = _cloud()
    with pytest.raises(ValueError, match="target_capacity"):
        _spec(x_t, x_src, target_capacity=bad)


def test_a_compact_list_cannot_exclude_self_pairs():
    x_t, x_src = _cloud()
    with pytest.raises(ValueError, match="exclude self"):
        NeighborSpec(radius=RADIUS, capacity=8, row_capacity=64, grid=_grid(x_t, x_src), exclude_self=True,
                     target_capacity=10)


@pytest.mark.parametrize("bad", [0.5, -1.0, float("inf"), "1.5"])
def test_sim_config_rejects_bad_wall_rows(bad):
    with pytest.raises(ValueError, match="wall_rows"):
        SimConfig(dim=2, spacing=0.01, dt=1e-4, wall_rows=bad)


def test_pair_sums_over_the_rows_put_back_equal_the_brute_force_sums():
    """Σ_b V_b ∇W(x_i − x_b) over a compact list, spread to every target, is the float64 sum
    over every source within h written out here (zero for a target far from every source);
    own() reads targets at the rows and put() writes only the listed targets."""
    x_t, x_src = _cloud(seed=4, n=120, m=90)
    with jax.enable_x64(True):
        kern = Kernel("wendland", 3, RADIUS)
        spec = _spec(x_t, x_src, target_capacity=120)
        nl = UPDATE(spec, jnp.asarray(x_t), jnp.asarray(x_src))
        xt, xs = x_t.astype(np.float64), x_src.astype(np.float64)
        pairs = make_pairs(kern, Box(length=(0.0, 0.0, 0.0)), jnp.asarray(xt), jnp.asarray(xs), nl.idx, nl.rows)
        volume = np.random.default_rng(5).uniform(0.5, 2.0, len(xs))
        got = np.asarray(pairs.spread(gradient_sum(pairs, jnp.asarray(volume))))
        want = np.zeros((len(xt), 3))
        for i in range(len(xt)):
            for b in range(len(xs)):
                if np.sum((xt[i] - xs[b]) ** 2) < RADIUS ** 2:
                    want[i] += volume[b] * np.asarray(kern.grad_w(jnp.asarray(xt[i] - xs[b])))
        assert np.count_nonzero(np.abs(want).sum(1)) > 0 and np.count_nonzero(np.abs(want).sum(1) == 0) > 0
        np.testing.assert_allclose(got, want, rtol=1e-10, atol=1e-12)
        rows = np.asarray(nl.rows)
        listed = rows[rows < len(xt)]
        field = np.arange(len(xt), dtype=np.float64)
        np.testing.assert_array_equal(np.asarray(pairs.own(jnp.asarray(field)))[:len(listed)], listed)
        put = np.asarray(pairs.put(jnp.full((len(rows),), -1.0), jnp.asarray(field)))
        np.testing.assert_array_equal(put, np.where(np.isin(np.arange(len(xt)), listed), -1.0, field))


def test_permuting_the_state_keeps_each_particles_wall_neighbours():
    scene = make_scene("dam_break", dim=2, wall_rows=1.5)
    state = scene.state
    n, m = state.fluid.x.shape[0], state.boundary.x.shape[0]
    perm = jnp.asarray(np.random.default_rng(0).permutation(n).astype(np.int32))
    moved = permute_state(state, perm)
    before, after = as_sets(state.boundary_nbrs, m, n), as_sets(moved.boundary_nbrs, m, n)
    assert sum(1 for s in before if s) > 0
    assert all(after[k] == before[int(p)] for k, p in enumerate(np.asarray(perm)))
    rows = np.asarray(moved.boundary_nbrs.rows)
    assert np.all(np.diff(rows) >= 0)  # still ascending


# ---- whole steps: a scene runs the same with a compact or a full fluid–wall list ----------------

def _same_run(name, steps, **kw):
    """Both runs' final states; positions agree to a thousandth of a spacing and velocities to a
    thousandth of a spacing per step (float32 round-off over a few tens of steps is below both)."""
    full = simulate(make_scene(name, dim=2, wall_rows=None, **kw), steps, chunk=steps)
    compact_scene = make_scene(name, dim=2, wall_rows=1.5, **kw)
    assert compact_scene.cfg.boundary_neighbors.target_capacity < compact_scene.n_fluid
    compact = simulate(compact_scene, steps, chunk=steps)
    a, b = full.scene.state, compact.scene.state
    dp, dt = compact_scene.cfg.spacing, compact_scene.cfg.dt
    np.testing.assert_allclose(np.asarray(b.fluid.x), np.asarray(a.fluid.x), rtol=0, atol=1e-3 * dp)
    np.testing.assert_allclose(np.asarray(b.fluid.v), np.asarray(a.fluid.v), rtol=0, atol=1e-3 * dp / dt)
    return a, b


def test_a_dam_break_with_a_mirrored_wall_runs_the_same_with_a_compact_list():
    """DFSPH with the mirrored wall pressure (every WallMirror term over the rows) and explicit
    viscosity with wall friction; 20 steps of the collapse agree (see :func:`_same_run`)."""
    _same_run("dam_break", 20, pressure_solver="dfsph", wall_pressure="mirror")


def test_a_watercolour_drop_soaks_the_same_into_the_paper_with_a_compact_list():
    """Absorption, pigment deposition and PCISPH over the rows: the absorbed shares, the paper's
    stores and the positions agree, and in both runs the paper holds exactly the liquid the
    particles gave (Σ_b pore liquid = Σ_i a_i V_i, to float32 round-off)."""
    a, b = _same_run("watercolor_drop", 40)
    assert float(np.max(np.asarray(a.fluid.absorbed))) > 0  # it soaks in
    params = make_scene("watercolor_drop", dim=2).params
    for st in (a, b):
        volume = np.asarray(st.fluid.mass) / np.asarray(params.rest_density)[np.asarray(st.fluid.material)]
        given = float(np.sum(np.asarray(st.fluid.absorbed, np.float64) * volume))
        np.testing.assert_allclose(float(np.sum(np.asarray(st.boundary.pore_liquid, np.float64))), given, rtol=1e-5)
    np.testing.assert_allclose(np.asarray(b.fluid.absorbed), np.asarray(a.fluid.absorbed), rtol=0, atol=1e-5)
    np.testing.assert_allclose(np.asarray(b.boundary.pore_liquid), np.asarray(a.boundary.pore_liquid),
                               rtol=1e-4, atol=1e-6 * float(np.max(np.asarray(a.boundary.pore_liquid))))
    np.testing.assert_allclose(np.asarray(b.boundary.pigment), np.asarray(a.boundary.pigment),
                               rtol=1e-4, atol=1e-6 * float(np.max(np.asarray(a.boundary.pigment)) + 1e-30))


def test_the_driver_grows_the_rows_when_more_liquid_reaches_a_wall():
    """A dam break whose rows only fit the liquid at the wall at the start: as the block spreads
    over the floor the list overflows, the driver grows it and re-runs the chunk, and the run ends
    where the run with a full list ends. In float64: over 300 steps float32 round-off alone moves
    particles by a millimetre (the same two runs differ by 1.2 mm in float32, 4e-12 m in float64)."""
    with jax.enable_x64(True):
        scene = make_scene("dam_break", dim=2, wall_rows=1.0)
        assert scene.state.fluid.x.dtype == jnp.float64
        listed = int(scene.state.boundary_nbrs.max_targets)
        cfg = replace(scene.cfg, boundary_neighbors=replace(scene.cfg.boundary_neighbors, target_capacity=listed))
        st = scene.state
        tight = replace(scene, cfg=cfg, state=fresh_state(cfg, st.fluid, st.boundary, st.pigment_internal.shape[0],
                                                          st.fluid.x.dtype))
        assert not bool(tight.state.boundary_nbrs.overflow)
        res = simulate(tight, STEPS, chunk=STEPS // 3)
        assert res.reallocations >= 1
        assert res.scene.cfg.boundary_neighbors.target_capacity > listed
        assert not bool(res.scene.state.boundary_nbrs.overflow)
        full = simulate(make_scene("dam_break", dim=2, wall_rows=None), STEPS, chunk=STEPS // 3)
        np.testing.assert_allclose(np.asarray(res.scene.state.fluid.x), np.asarray(full.scene.state.fluid.x),
                                   rtol=0, atol=1e-9)


def test_gradients_through_a_compact_list_are_those_of_the_full_list():
    """Reverse mode through 3 steps of the 2D dam break (DFSPH with the Adami wall, implicit
    viscosity, fixed iterations), float64: d(Σ w·x)/dv and d/dμ agree with either list."""
    import equinox as eqx

    from jaxpaint.step import rollout

    with jax.enable_x64(True):
        out = []
        for rows in (None, 1.5):
            scene = make_scene("dam_break", dim=2, wall_rows=rows, pressure_solver="dfsph", wall_pressure="adami",
                               viscosity="implicit", pci_fixed=True, pci_iterations=3)
            st = scene.state
            weight = jnp.asarray(np.random.default_rng(0).normal(size=st.fluid.x.shape))

            def loss(v, params):
                final, _ = rollout(scene.cfg, params, eqx.tree_at(lambda s: s.fluid.v, st, v), 3, throw=False)
                return jnp.sum(final.fluid.x * weight) / scene.cfg.spacing

            out.append(jax.jit(jax.grad(loss, argnums=(0, 1)))(st.fluid.v, scene.params))
        (gv_full, gp_full), (gv_rows, gp_rows) = out
        assert float(jnp.max(jnp.abs(gv_full))) > 0
        np.testing.assert_allclose(np.asarray(gv_rows), np.asarray(gv_full), rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(np.asarray(gp_rows.viscosity), np.asarray(gp_full.viscosity), rtol=1e-9, atol=1e-12)
        assert np.all(np.isfinite(np.asarray(gv_rows)))
