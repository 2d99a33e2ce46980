"""DFSPH pressure stage (jaxpaint/physics/dfsph.py; docs/model.md §3.2–3.3): a settled hydrostatic
tank, momentum on a free block, the 2D dam break, gradients through the fixed-iteration mode, the
cost of one solver iteration against PCISPH's, and the opt-in mirrored wall pressure."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import equinox as eqx
import numpy as np
import pytest

import jaxpaint as jp
from jaxpaint.config import SimConfig
from jaxpaint.inverse.fit import sized_for
from jaxpaint.physics import DFSPH, PCISPH, stages_for
from jaxpaint.physics.boundary import box_walls
from jaxpaint.physics.dfsph import dfsph, dfsph_factor, filled_neighbourhood, pressure_acceleration, wall_mirror
from jaxpaint.physics.pressure import pcisph
from jaxpaint.scene import build_scene
from jaxpaint.scenes.engine import DAM_A
from jaxpaint.scenes.geometry import lattice_block
from jaxpaint.step import step, step_context

G = 9.81


def test_config_selects_one_pressure_stage_and_builds_its_state():
    cfg = SimConfig(dim=2, spacing=0.01, dt=1e-3, gravity=(0.0, 0.0))
    assert [type(s) for s in stages_for(cfg) if s.phase == "pressure"] == [PCISPH]
    dcfg = dataclasses.replace(cfg, pressure_solver="dfsph")
    assert [type(s) for s in stages_for(dcfg) if s.phase == "pressure"] == [DFSPH]
    with pytest.raises(ValueError, match="pressure_solver"):
        SimConfig(dim=2, spacing=0.01, dt=1e-3, pressure_solver="iisph")
    with pytest.raises(ValueError, match="dfsph_divergence_tol"):
        SimConfig(dim=2, spacing=0.01, dt=1e-3, dfsph_divergence_tol=0.0)
    with pytest.raises(ValueError, match="dfsph_relaxation"):
        SimConfig(dim=2, spacing=0.01, dt=1e-3, dfsph_relaxation=1.5)
    # the warm start exists only in a state built for DFSPH; a PCISPH-built state runs cold
    x = lattice_block((0.0, 0.0), (4, 4), 0.01) * 0.9
    water = jp.Materials.create({"water": {"viscosity": 0.05}})
    pci = build_scene("block", cfg, water, x, np.zeros(16, np.int32))
    dfs = build_scene("block", dcfg, water, x, np.zeros(16, np.int32))
    assert pci.state.fluid.kappa_density is None and pci.state.fluid.kappa_divergence is None
    assert float(jnp.sum(jnp.abs(dfs.state.fluid.kappa_density))) == 0.0
    cold = jax.jit(lambda s: step(dfs.cfg, water, s))(pci.state)
    assert cold.fluid.kappa_density is None and float(jnp.max(cold.fluid.pressure)) > 0.0


def test_the_free_surface_switch_is_the_same_for_identical_particles():
    """The 3D tank's lattice (a periodic slab of 8 identical x–z copies in y): the divergence
    solve's free-surface switch is the same in every copy: on for the top row away from the
    side walls (whose particles count the wall too) and off below it. Neighbours at exactly
    r = h, listed or not by round-off, used to flip it for 80 of the 160 top-row particles."""
    scene = jp.make_scene("hydrostatic", dim=3, pressure_solver="dfsph")
    ctx = step_context(scene.cfg, scene.params, scene.state)
    filled = np.asarray(filled_neighbourhood(ctx.ff, ctx.fb, 3))
    site = np.round(np.asarray(scene.state.fluid.x)[:, [0, 2]] / scene.cfg.spacing - 0.5).astype(int)
    flags = {}
    for (ix, iz), f in zip(map(tuple, site), filled):
        flags.setdefault((ix, iz), set()).add(bool(f))
    assert len(flags) * 8 == len(filled) and all(len(f) == 1 for f in flags.values())
    top, left, right = site[:, 1].max(), site[:, 0].min(), site[:, 0].max()
    inner_top = (site[:, 1] == top) & (site[:, 0] > left + 1) & (site[:, 0] < right - 1)
    assert inner_top.sum() == 8 * (right - left - 3) and not filled[inner_top].any()
    assert filled[site[:, 1] < top].all()


# ---------------------------------------------------------------- hydrostatic tank
@pytest.fixture(scope="module")
def settled_tank():
    """The 2D tank of tests/test_engine.py (20 × 20 particles, 0.2 m deep) with DFSPH: settled
    for 0.8 s with a damping viscosity, then 0.1 s with water's, averaging the last 10 samples."""
    scene = jp.make_scene("hydrostatic", dim=2, dt=1e-3, pressure_solver="dfsph")
    water = scene.params
    damped = scene.with_params(water.set("water.viscosity", 0.5))
    scene = jp.simulate(damped, 800, chunk=10).scene.with_params(water)  # one compiled chunk
    p, rho = [], []
    for _ in range(10):
        scene = jp.simulate(scene, 10, chunk=10).scene
        p.append(np.asarray(scene.state.fluid.pressure))
        rho.append(np.asarray(scene.state.fluid.rho))
    return scene, np.mean(p, 0), np.mean(rho, 0)


def test_dfsph_hydrostatic_density_error_below_one_percent(settled_tank):
    scene, _, rho = settled_tank
    z = np.asarray(scene.state.fluid.x)[:, 1]
    interior = z < z.max() - 2 * scene.cfg.support  # the free surface has a kernel deficiency
    err = np.abs(rho[interior] / 1000.0 - 1.0)
    assert err.max() < 0.01
    assert err.mean() < 0.005
    # the warm start is state, and carries the last step's pressures
    assert float(jnp.max(scene.state.fluid.kappa_density)) > 0.0
    assert float(scene.state.health.pci_residual) <= scene.cfg.pci_tol


def test_dfsph_hydrostatic_pressure_at_the_bottom_is_rho_g_h(settled_tank):
    scene, p, _ = settled_tank
    z = np.asarray(scene.state.fluid.x)[:, 1]
    sel = (z < z.max() - 2 * scene.cfg.support) & (z > 2 * scene.cfg.spacing)
    slope, p_floor = np.polyfit(z[sel], p[sel], 1)
    H = z.max() + scene.cfg.spacing / 2  # the free surface half a spacing above the top particles
    assert -slope == pytest.approx(1000.0 * G, rel=0.05)
    assert p_floor == pytest.approx(1000.0 * G * H, rel=0.05)  # the fitted pressure at the floor z = 0


# ---------------------------------------------------------------- momentum
def test_dfsph_conserves_linear_momentum():
    """Pressure + viscosity with gravity off and no walls: Σ m v constant to round-off (float64)."""
    with jax.enable_x64(True):
        rng = np.random.default_rng(3)
        x = lattice_block((0.0, 0.0), (12, 12), 0.01) + rng.normal(0, 0.001, (144, 2))
        v = rng.normal(0, 0.2, (144, 2))
        cfg = SimConfig(dim=2, spacing=0.01, dt=5e-4, gravity=(0.0, 0.0), pressure_solver="dfsph")
        params = jp.Materials.create({"water": {"viscosity": 0.05}}, dtype=jnp.float64)
        scene = build_scene("block", cfg, params, x, np.zeros(144, np.int32), v=v, dtype=jnp.float64)
        m = np.asarray(scene.state.fluid.mass)[:, None]
        p0 = np.sum(m * np.asarray(scene.state.fluid.v), 0)
        out = jp.simulate(scene, 40, chunk=40).state
        p1 = np.sum(m * np.asarray(out.fluid.v), 0)
        scale = np.sum(m * np.abs(np.asarray(out.fluid.v)), 0)
        assert np.all(np.abs(p1 - p0) <= 1e-12 * scale)
        assert float(out.health.max_speed) > 0.05
        assert float(jnp.max(out.fluid.pressure)) > 0.0  # the pressure solve really acted


# ---------------------------------------------------------------- dam break
@pytest.fixture(scope="module")
def dam_break():
    """The 2D dam break preset with DFSPH (its own state, with the warm start)."""
    return jp.make_scene("dam_break", dim=2, pressure_solver="dfsph")


def test_dfsph_dam_break_runs_and_its_front_moves(dam_break):
    scene = dam_break
    assert scene.state.fluid.kappa_density is not None
    res = jp.simulate(scene, 200, chunk=200)  # raises SimulationError on a broken limit
    x0 = np.asarray(scene.state.fluid.x)[:, 0].max()
    x = np.asarray(res.state.fluid.x)
    assert np.all(np.isfinite(x))
    assert (x[:, 0].max() - x0) / DAM_A > 0.5  # the surge front has run half a column width
    assert float(res.state.health.max_density_error) < 0.05


# ---------------------------------------------------------------- differentiable rollout
def test_gradient_through_fixed_iteration_dfsph_matches_fd():
    with jax.enable_x64(True):
        x = lattice_block((0.0, 0.0), (6, 6), 0.01)
        cfg = SimConfig(dim=2, spacing=0.01, dt=1e-3, pci_fixed=True, pci_iterations=4, pressure_solver="dfsph")
        walls = box_walls((0.0, 0.0), (0.06, 0.06), 0.01)
        params = jp.Materials.create({"water": {"viscosity": 0.05}}, dtype=jnp.float64)
        scene = build_scene("box", cfg, params, x, np.zeros(36, np.int32), boundary_x=walls, dtype=jnp.float64)
        scene = sized_for(scene, 20)

        def loss(mu):
            p = scene.params.set("water.viscosity", mu)
            s, _ = jp.rollout(scene.cfg, p, scene.state, 20)
            return jnp.sum(s.fluid.mass * jnp.sum(s.fluid.v ** 2, -1))

        value_and_grad = jax.jit(jax.value_and_grad(loss))  # one compilation for AD and FD
        g = value_and_grad(0.05)[1]
        eps = 1e-5
        fd = (value_and_grad(0.05 + eps)[0] - value_and_grad(0.05 - eps)[0]) / (2 * eps)
        assert np.isfinite(g) and g != 0.0
        assert g == pytest.approx(float(fd), rel=1e-4)


# ---------------------------------------------------------------- cost of an iteration
def _loop_body_counts(fn) -> dict[str, int]:
    """Counts of gather and kernel-evaluating (sqrt, pow) operations inside the loop bodies of
    ``fn``'s jaxpr (what one solver iteration does)."""
    counts = {"gather": 0, "kernel": 0}

    def walk(jaxpr, inside):
        for eqn in jaxpr.eqns:
            name = eqn.primitive.name
            if inside and name == "gather":
                counts["gather"] += 1
            if inside and name in ("sqrt", "rsqrt", "pow", "integer_pow", "exp"):
                counts["kernel"] += 1
            for sub in _subjaxprs(eqn):
                walk(sub, inside or name in ("while", "scan"))

    walk(jax.make_jaxpr(fn)().jaxpr, False)
    return counts


def _subjaxprs(eqn):
    for v in eqn.params.values():
        for u in (v if isinstance(v, (tuple, list)) else (v,)):
            if hasattr(u, "jaxpr") and hasattr(u.jaxpr, "eqns"):
                yield u.jaxpr
            elif hasattr(u, "eqns"):
                yield u


def test_dfsph_iteration_evaluates_no_kernel_and_fewer_gathers_than_pcisph(dam_break):
    scene = dam_break
    cfg = dataclasses.replace(scene.cfg, pci_fixed=True)
    ctx = step_context(cfg, scene.params, scene.state)
    f, b = ctx.fluid, ctx.boundary
    a_np = jnp.broadcast_to(jnp.asarray(cfg.gravity, f.x.dtype), f.x.shape)
    kw = {"iterations": 3, "min_iterations": 1, "tol": cfg.pci_tol, "fixed": True}
    pci = _loop_body_counts(lambda: pcisph(ctx.kernel, ctx.box, ctx.pcisph_delta, ctx.dt, ctx.ff, ctx.fb, f.x, f.v,
                                           a_np, ctx.mass, ctx.rest_density, ctx.weight, b.x, b.volume, **kw).accel)
    dfs = _loop_body_counts(lambda: dfsph(ctx.dt, ctx.ff, ctx.fb, f.v, a_np, ctx.rho, ctx.mass, ctx.rest_density,
                                          ctx.weight, b.volume, divergence_tol=0.01, **kw).accel)
    # PCISPH: predicted positions over both lists, kernel values, then a gather of p/ρ0²;
    # DFSPH (two loops, one per solve): a gather of p/ρ0² and one of the velocities each
    assert pci["kernel"] > 0 and dfs["kernel"] == 0
    assert dfs["gather"] / 2 < pci["gather"]


# ---------------------------------------------------------------- mirrored wall pressure
def _exact_hydrostatic(scene):
    """The 2D tank's lattice with the exact p = ρ0 g (H − z) (Pa), H half a spacing above the
    top particles; the floor row, the two wall columns and the corner particles."""
    x = np.asarray(scene.state.fluid.x)
    d = scene.cfg.spacing
    H = x[:, 1].max() + d / 2
    p = jnp.asarray(1000.0 * G * (H - x[:, 1]), scene.state.fluid.x.dtype)
    floor, wall = x[:, 1] < d / 2 + 1e-6, (x[:, 0] < d / 2 + 1e-6) | (x[:, 0] > x[:, 0].max() - 1e-6)
    interior = (x[:, 1] > 2 * d) & (x[:, 1] < H - 3 * d) & (x[:, 0] > 2 * d) & (x[:, 0] < x[:, 0].max() - 2 * d)
    assert floor.sum() == 20 and wall.sum() == 40
    return x, p, floor, wall, interior


def test_mirrored_wall_pressure_balances_the_exact_hydrostatic_state():
    """docs/model.md §3.2 (known limitation) and §3.3: with the exact hydrostatic pressure put on
    the `hydrostatic` lattice (no step), the net acceleration a(p) + g of Eq. (3) with the wall
    counted once is −100.6 m/s² on the floor row and (−81, −88) m/s² in the corners; with the
    mirrored wall pressure p_b = max(p_i + ρ0 g·(x_b − x_i), 0) it is below 1 m/s² on the floor
    row, both wall columns and the corners (measured: at most 6e-4 on the floor row, 0.35 at the
    top of the wall columns), and the interior is the same (< 1e-3) either way."""
    scene = jp.make_scene("hydrostatic", dim=2, pressure_solver="dfsph")
    ctx = step_context(scene.cfg, scene.params, scene.state)
    x, p, floor, wall, interior = _exact_hydrostatic(scene)
    g = jnp.asarray(scene.cfg.gravity, p.dtype)
    args = (ctx.ff, ctx.fb, p, ctx.mass, ctx.rest_density, ctx.boundary.volume)
    single = np.asarray(pressure_acceleration(*args)) + np.asarray(g)
    mirror = np.asarray(pressure_acceleration(*args, gravity=g)) + np.asarray(g)
    # the wall counted once: the floor row is pushed into the floor at 10 g, the corners too
    assert single[floor & ~wall, 1].min() == pytest.approx(-100.6, abs=0.5)
    assert np.all(single[floor & ~wall, 1] < -80.0)
    corner = single[floor & wall]
    assert len(corner) == 2 and np.all(np.abs(corner) > 50.0) and np.all(corner[:, 1] < 0)
    assert np.all(np.abs(single[wall & ~floor & (x[:, 1] < 0.1), 0]) > 10.0)  # into the side walls
    # mirrored, and the Adami wall (each wall pressure interpolated from its fluid neighbours,
    # Eq. 3b; measured the same: 6.1e-4 on the floor row, 0.35 at the wall columns' top):
    # balanced on every wall-adjacent particle
    adami = np.asarray(pressure_acceleration(*args, gravity=g, interpolated=True)) + np.asarray(g)
    for balanced in (mirror, adami):
        assert np.abs(balanced[floor | wall]).max() < 1.0
        assert np.abs(balanced[floor]).max() < 0.01
        assert np.abs(balanced[wall & (x[:, 1] < 0.17)]).max() < 0.01  # below the free surface
    for a in (single, mirror, adami):
        assert np.abs(a[interior]).max() < 1e-3


def test_dfsph_factor_with_the_mirror_is_the_diagonal_of_the_density_map():
    """α_i of docs/model.md §3.3 with the mirror: ρ0_i²/α_i = D'_i = −ρ0_i² ∂(Dρ/Dt)_i(a(p))/∂p_i,
    the density rate written out here from the pairs (Σ_j m_j (a_i − a_j)·∇W_ij + ρ0 Σ_b V_b
    a_i·∇W_ib) and differentiated by JAX at the exact hydrostatic pressure, on a floor, a corner, a
    wall-column (below and at the free surface) and an interior particle. The wall part of S'_i
    doubles where p_b > 0; it enters D' as S_i·S'_i, so it shows where S_i ≠ 0: at the top of the
    wall column D' differs from the single-term D (by 12 %), on the lattice's floor S_i ≈ 0."""
    scene = jp.make_scene("hydrostatic", dim=2, pressure_solver="dfsph")
    ctx = step_context(scene.cfg, scene.params, scene.state)
    x, p, *_ = _exact_hydrostatic(scene)
    g = jnp.asarray(scene.cfg.gravity, p.dtype)
    ff, fb, m, rho0, vol = ctx.ff, ctx.fb, ctx.mass, ctx.rest_density, ctx.boundary.volume

    jf, jb = jnp.minimum(ff.j, len(x) - 1), jnp.minimum(fb.j, vol.shape[0] - 1)  # padding → any index

    def rate_of(pressure):
        a = pressure_acceleration(ff, fb, pressure, m, rho0, vol, gravity=g)
        m_j, a_j, vb = m[jf], a[jf], vol[jb]  # padding entries have mask 0
        fluid = jnp.sum(ff.mask * m_j * jnp.sum((a[:, None] - a_j) * ff.grad_w, -1), 1)
        return fluid + rho0 * jnp.sum(fb.mask * vb * jnp.sum(a[:, None] * fb.grad_w, -1), 1)

    self_sum = jnp.einsum("nk,nkd->nd", ff.mask * m[jf], ff.grad_w) + rho0[:, None] * jnp.einsum(
        "nk,nkd->nd", fb.mask * vol[jb], fb.grad_w)
    mirror = wall_mirror(fb, rho0, vol, g)
    alpha = np.asarray(dfsph_factor(ff, self_sum, m, rho0, mirror.doubled_sum(p, rho0)))
    alpha_single = np.asarray(dfsph_factor(ff, self_sum, m, rho0))
    d = scene.cfg.spacing
    picks = {"floor": (0.105, 0.005), "corner": (0.005, 0.005), "wall": (0.005, 0.105), "wall top": (0.005, 0.195),
             "interior": (0.105, 0.105)}
    for name, at in picks.items():
        i = int(np.argmin(np.sum((x - np.asarray(at)) ** 2, 1)))
        assert np.allclose(x[i], at, atol=d / 10), name
        tangent = jnp.zeros_like(p).at[i].set(1.0)
        d_rate = float(jax.jvp(rate_of, (p,), (tangent,))[1][i])
        assert float(rho0[i]) ** 2 / alpha[i] == pytest.approx(-float(rho0[i]) ** 2 * d_rate, rel=1e-3), name
    top = int(np.argmin(np.sum((x - np.asarray(picks["wall top"])) ** 2, 1)))
    assert abs(alpha[top] / alpha_single[top] - 1.0) > 0.05


def test_wall_pressure_option_is_validated_and_dfsph_only():
    with pytest.raises(ValueError, match=r"wall_pressure must be one of \('single', 'mirror', 'adami'\)"):
        SimConfig(dim=2, spacing=0.01, dt=1e-3, pressure_solver="dfsph", wall_pressure="double")
    with pytest.raises(ValueError, match="DFSPH stage only"):
        SimConfig(dim=2, spacing=0.01, dt=1e-3, wall_pressure="mirror")  # PCISPH, the default solver
    with pytest.raises(ValueError, match="dfsph_warm_start"):
        SimConfig(dim=2, spacing=0.01, dt=1e-3, pressure_solver="dfsph", dfsph_warm_start=1.5)
    cfg = SimConfig(dim=2, spacing=0.01, dt=1e-3)
    assert (cfg.wall_pressure, cfg.dfsph_warm_start, cfg.dfsph_warm_everywhere, cfg.dfsph_compression_only) == (
        "single", 0.5, False, False)


def test_one_dfsph_step_with_the_mirror_keeps_the_exact_hydrostatic_tank_still():
    """One step of the 2D `hydrostatic` preset from the exact hydrostatic pressure as the warm
    start, with the mirrored wall, the full last pressure at every particle and only compression
    corrected (docs/model.md §3.3): the factor α_i and both solves are consistent with the mirror,
    so the 14 lowest rows stay still (measured 5.6e-6 m/s; the same options with the wall counted
    once: 0.12 m/s on the floor row) and the free-surface rows move < 2e-3 m/s (measured 7.4e-4)."""
    scene = jp.make_scene("hydrostatic", dim=2, pressure_solver="dfsph", wall_pressure="mirror",
                          dfsph_warm_start=1.0, dfsph_warm_everywhere=True, dfsph_compression_only=True)
    x, p, *_ = _exact_hydrostatic(scene)
    state = eqx.tree_at(lambda s: (s.fluid.kappa_density, s.fluid.pressure), scene.state, (p, p))
    out = jax.jit(lambda s: step(scene.cfg, scene.params, s))(state)
    speed = np.linalg.norm(np.asarray(out.fluid.v), axis=1)
    rows = np.round(x[:, 1] / scene.cfg.spacing - 0.5).astype(int)
    assert rows.max() == 19
    assert speed[rows <= 13].max() < 1e-4
    assert speed.max() < 2e-3
    assert float(jnp.max(out.fluid.pressure)) == pytest.approx(1000.0 * G * 0.2, rel=0.05)  # it did solve
