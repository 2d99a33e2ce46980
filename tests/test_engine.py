"""Core SPH engine: hydrostatics, momentum, viscosity against analytic flows, dam break,
neighbour re-allocation, loud failure, gradients through fixed-count PCISPH."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxpaint as jp
from jaxpaint.config import Features, SimConfig
from jaxpaint.inverse.fit import sized_for
from jaxpaint.physics.boundary import box_walls
from jaxpaint.scene import build_scene
from jaxpaint.scenes.engine import DAM_A
from jaxpaint.scenes.geometry import lattice_block
from jaxpaint.sph.kernels import Kernel, lattice_gradient_sums, lattice_volume


# ---------------------------------------------------------------- hydrostatic tank
@pytest.fixture(scope="module")
def settled_tank():
    """A 2D tank (20 × 20 particles, 0.2 m deep) settled for 0.8 s with a damping viscosity,
    then run 0.1 s more with water's viscosity, averaging the last 10 samples."""
    scene = jp.make_scene("hydrostatic", dim=2, dt=1e-3, pressure_solver="pcisph")
    water = scene.params
    damped = scene.with_params(water.set("water.viscosity", 0.5))
    scene = jp.simulate(damped, 800, chunk=200).scene.with_params(water)
    p, rho = [], []
    for _ in range(10):
        scene = jp.simulate(scene, 10, chunk=10).scene
        p.append(np.asarray(scene.state.fluid.pressure))
        rho.append(np.asarray(scene.state.fluid.rho))
    return scene, np.mean(p, 0), np.mean(rho, 0)


def test_hydrostatic_density_error_is_small(settled_tank):
    scene, _, rho = settled_tank
    x = np.asarray(scene.state.fluid.x)
    z = x[:, 1]
    interior = z < z.max() - 2 * scene.cfg.support  # the free surface has a kernel deficiency
    err = np.abs(rho[interior] / 1000.0 - 1.0)
    assert err.mean() < 0.005
    assert err.max() < 0.02
    assert np.all(np.isfinite(np.asarray(scene.state.fluid.v)))


def test_hydrostatic_pressure_grows_as_rho_g_depth(settled_tank):
    scene, p, _ = settled_tank
    x = np.asarray(scene.state.fluid.x)
    z = x[:, 1]
    sel = (z < z.max() - 2 * scene.cfg.support) & (z > 2 * scene.cfg.spacing)
    slope, _ = np.polyfit(z[sel], p[sel], 1)
    assert -slope == pytest.approx(1000.0 * 9.81, rel=0.05)
    # and the pressure at depth: p ≈ ρ0 g (H - z) below the mid-depth, H the fitted-free surface
    H = z.max() + scene.cfg.spacing / 2
    deep = sel & (z < 0.5 * H)
    assert np.mean(p[deep]) == pytest.approx(np.mean(1000.0 * 9.81 * (H - z[deep])), rel=0.15)


def test_pcisph_coefficient_matches_model_reference():
    """docs/model.md §10: δ ≈ 850 Pa·m³/kg for d_p = 5 mm, h = 2 d_p, Δt = 2e-4 s (Müller spiky)."""
    k = Kernel("muller", 3, 0.01)
    s2, g2 = lattice_gradient_sums(k, 0.005)
    beta = 2.0 * (2e-4 * lattice_volume(k, 0.005)) ** 2
    assert 1.0 / (beta * (s2 + g2)) == pytest.approx(850.0, rel=0.01)
    assert SimConfig(dim=3, spacing=0.005, dt=2e-4).pcisph_delta > 0


# ---------------------------------------------------------------- momentum
def test_internal_forces_conserve_linear_momentum():
    """Pressure + viscosity with gravity off and no walls: Σ m v constant to round-off (float64)."""
    with jax.enable_x64(True):
        rng = np.random.default_rng(3)
        x = lattice_block((0.0, 0.0), (12, 12), 0.01) + rng.normal(0, 0.001, (144, 2))
        v = rng.normal(0, 0.2, (144, 2))
        cfg = SimConfig(dim=2, spacing=0.01, dt=5e-4, gravity=(0.0, 0.0))
        params = jp.Materials.create({"water": {"viscosity": 0.05}}, dtype=jnp.float64)
        scene = build_scene("block", cfg, params, x, np.zeros(144, np.int32), v=v, dtype=jnp.float64)
        p0 = np.sum(np.asarray(scene.state.fluid.mass)[:, None] * np.asarray(scene.state.fluid.v), 0)
        out = jp.simulate(scene, 40, chunk=40).state
        p1 = np.sum(np.asarray(out.fluid.mass)[:, None] * np.asarray(out.fluid.v), 0)
        scale = np.sum(np.asarray(out.fluid.mass)[:, None] * np.abs(np.asarray(out.fluid.v)), 0)
        assert np.all(np.abs(p1 - p0) <= 1e-12 * scale)
        assert float(out.health.max_speed) > 0.05  # the particles really moved and interacted


# ---------------------------------------------------------------- viscosity vs analytic flows
def _channel(solver: str, dt_factor: float, top_velocity: float, body_force: float):
    """Periodic 2D channel, 10 × 10 particles at 1 mm, μ = 1 Pa·s, two wall layers each side."""
    dp, n = 1e-3, 10
    L = H = n * dp
    mu, rho = 1.0, 1000.0
    x = lattice_block((0.0, 0.0), (n, n), dp)
    walls = box_walls((0.0, 0.0), (L, H), dp, layers=2, open_top=False, periodic=(True, False))
    vb = np.zeros_like(walls)
    vb[walls[:, 1] > H, 0] = top_velocity
    dt_visc = 0.125 * rho * (2 * dp) ** 2 / mu  # explicit limit of docs/model.md §6
    cfg = SimConfig(dim=2, spacing=dp, dt=dt_factor * dt_visc, gravity=(body_force, 0.0),
                    features=Features(viscosity=solver), periodic_length=(L, 0.0))
    scene = build_scene("channel", cfg, jp.Materials.create({"w": {"viscosity": mu}}), x, np.zeros(len(x), np.int32),
                        boundary_x=walls, boundary_velocity=vb, periodic_origin=(0.0, 0.0))
    steps = math.ceil(6 * H * H / (mu / rho) / cfg.dt)  # six viscous times: steady to e^-59
    out = jp.simulate(scene, steps, chunk=max(1, steps // 3)).state
    # no-slip sits on the first boundary layer, half a spacing outside the fluid
    z = np.asarray(out.fluid.x)[:, 1]
    return z, np.asarray(out.fluid.v), -dp / 2, H + dp / 2, mu / rho, cfg, dt_visc, float(out.health.cg_residual)


def test_implicit_viscosity_couette_profile_at_20x_explicit_limit():
    U = 1e-3
    z, v, zb, zt, _, cfg, dt_visc, cg_residual = _channel("implicit", 20.0, U, 0.0)
    assert cfg.dt >= 20 * dt_visc
    assert 0.0 < cg_residual < 10 * cfg.cg_tol  # the CG solve converged, and the diagnostic is live
    exact = U * (z - zb) / (zt - zb)
    assert np.max(np.abs(v[:, 0] - exact)) < 0.02 * U
    assert np.max(np.abs(v[:, 1])) < 1e-2 * U  # no transverse flow beyond solver noise


def test_implicit_viscosity_poiseuille_profile_at_20x_explicit_limit():
    g = 0.1
    z, v, zb, zt, nu, _, _, _ = _channel("implicit", 20.0, 0.0, g)
    exact = g / (2 * nu) * (z - zb) * (zt - z)
    assert np.max(np.abs(v[:, 0] - exact)) < 0.02 * exact.max()


def test_explicit_viscosity_poiseuille_profile_below_its_limit():
    g = 0.1
    z, v, zb, zt, nu, _, _, _ = _channel("explicit", 0.5, 0.0, g)
    exact = g / (2 * nu) * (z - zb) * (zt - z)
    assert np.max(np.abs(v[:, 0] - exact)) < 0.02 * exact.max()


def test_explicit_viscosity_fails_loudly_far_above_its_limit():
    with pytest.raises(jp.SimulationError) as info:
        _channel("explicit", 20.0, 0.0, 0.1)
    assert info.value.step >= 0
    assert info.value.suggested_dt < 20 * 0.125 * 1000 * 4e-6


# ---------------------------------------------------------------- dam break
@pytest.fixture(scope="module")
def dam_break_run():
    scene = jp.make_scene("dam_break", dim=2)
    return scene, jp.simulate(scene, scene.default_steps, chunk=150, frames=4)


def test_dam_break_2d_runs_to_t_star_3(dam_break_run):
    _, res = dam_break_run
    t_star = float(res.state.time) * math.sqrt(2 * 9.81 / DAM_A)
    assert t_star >= 3.0
    x = np.asarray(res.state.fluid.x)
    assert np.all(np.isfinite(x)) and np.all(np.isfinite(np.asarray(res.state.fluid.v)))
    front = x[:, 0].max() / DAM_A
    # Martin & Moyce (1952) measure the surge front at x/a ≈ 3.5–4 near t* = 3
    assert 3.0 < front < 5.0
    assert float(res.state.health.max_density_error) < 0.05


def test_dam_break_frames_are_evenly_spaced_from_zero(dam_break_run):
    scene, res = dam_break_run
    assert res.frames_x.shape == (4, scene.n_fluid, 2)
    assert res.frames_t[0] == 0.0
    np.testing.assert_allclose(np.diff(res.frames_t), res.frames_t[-1] / 3, rtol=0.02)
    np.testing.assert_array_equal(res.frames_x[0], np.asarray(scene.state.fluid.x))


# ---------------------------------------------------------------- neighbour overflow in the driver
@pytest.fixture(scope="module")
def small_dam():
    """The 2D dam break at a coarse d_p = a/10 (one scene build for the tests below)."""
    return jp.make_scene("dam_break", dim=2, spacing=DAM_A / 10)


def test_driver_recovers_from_neighbour_overflow(small_dam):
    """A list sized for a sparse start overflows as the fluid compacts; the driver grows it,
    re-runs the chunk, and ends where a generously sized run ends."""
    from dataclasses import replace

    base = small_dam
    tight = replace(base.cfg.fluid_neighbors, capacity=6)
    cfg = replace(base.cfg, fluid_neighbors=tight)
    from jaxpaint.scene import fresh_state

    small = replace(base, cfg=cfg, state=fresh_state(cfg, base.state.fluid, base.state.boundary, 0, jnp.float32))
    assert bool(small.state.fluid_nbrs.overflow)
    res = jp.simulate(small, 60, chunk=20)
    ref = jp.simulate(base, 60, chunk=20)
    assert res.reallocations >= 1
    assert res.scene.cfg.fluid_neighbors.capacity > 6
    np.testing.assert_allclose(np.asarray(res.state.fluid.x), np.asarray(ref.state.fluid.x), atol=1e-5)


# ---------------------------------------------------------------- differentiable rollout
def test_gradient_through_fixed_count_pcisph_rollout_is_finite_and_matches_fd():
    with jax.enable_x64(True):
        x = lattice_block((0.0, 0.0), (6, 6), 0.01)
        cfg = SimConfig(dim=2, spacing=0.01, dt=1e-3, pci_fixed=True, pci_iterations=4)
        walls = box_walls((0.0, 0.0), (0.06, 0.06), 0.01)
        params = jp.Materials.create({"water": {"viscosity": 0.05}}, dtype=jnp.float64)
        scene = build_scene("box", cfg, params, x, np.zeros(36, np.int32), boundary_x=walls, dtype=jnp.float64)
        scene = sized_for(scene, 30)  # lists that hold the 30 steps (rollout raises on an overflow)

        def loss(mu):
            p = scene.params.set("water.viscosity", mu)
            s, _ = jp.rollout(scene.cfg, p, scene.state, 30, checkpoint="step")
            return jnp.sum(s.fluid.mass * jnp.sum(s.fluid.v ** 2, -1))

        # one compiled function for the gradient and the finite differences' losses (its value
        # is the same forward pass): one compilation of the 30-step rollout, not two
        value_and_grad = jax.jit(jax.value_and_grad(loss))
        g = value_and_grad(0.05)[1]
        eps = 1e-5
        fd = (value_and_grad(0.05 + eps)[0] - value_and_grad(0.05 - eps)[0]) / (2 * eps)
        assert np.isfinite(g) and g != 0.0
        assert g == pytest.approx(float(fd), rel=1e-4)


def test_rollout_is_deterministic_bitwise(small_dam):
    scene = small_dam
    run = jax.jit(lambda p, s: jp.rollout(scene.cfg, p, s, 10)[0].fluid.x)
    a = np.asarray(run(scene.params, scene.state))
    b = np.asarray(run(scene.params, scene.state))
    np.testing.assert_array_equal(a, b)
