"""The `hydrostatic` preset rests (issue 17; docs/model.md §3.3, "the resting tank"): water in an
open tank, solved by default with DFSPH, the Adami wall (Eq. 3b), the full last pressure as the
warm start, only compression corrected and the warm-start error Shepard-averaged (Eq. 3c), from
the exact hydrostatic pressure. Its largest particle speed over the preset's 0.5 s stays below
1 % of √(g H) = 0.014 m/s for H = 0.2 m (SPlisHSPlasH 2.19's DFSPH on the same tank, 3D,
20 × 20 × 20 in a closed box: 0.23 m/s at 0.5 s, measured by helper-42)."""

import math

import jax.numpy as jnp
import numpy as np
import pytest

import jaxpaint as jp
from jaxpaint.physics.dfsph import shepard_average
from jaxpaint.scenes.engine import RESTING_TANK
from jaxpaint.step import step_context

G, DEPTH = 9.81, 0.2
LIMIT = 0.01 * math.sqrt(G * DEPTH)  # 1 % of √(g H), m/s


@pytest.mark.parametrize("dim, full", [(2, False), (3, False), (2, True)])
def test_the_hydrostatic_preset_rests_over_its_run(dim, full):
    """Measured (fifteenth session, float32, preset Δt 1.785 ms): the largest speed over the run
    2D 0.0100 m/s, 3D 0.0082 (the top row at about 0.04 s, the start's free-surface adjustment;
    at the end 0.0029 and 0.0020), the median particle at the end 2.8e-4 and 3.5e-4 m/s. The same
    tank with DFSPH's defaults (`pressure_solver="dfsph"`) reaches 0.42 and 0.43 m/s, with PCISPH
    0.17 and 0.23. At the full size (`full`, d_p 5 mm, its preset Δt 0.892 ms) it rests as well:
    0.0071 (2D), 0.0058 (3D, 12,800 particles, not run here: 54 s). At half the preset Δt it does
    not (2D 0.028, 3D 0.039: docs/model.md §3.3)."""
    scene = jp.make_scene("hydrostatic", dim=dim, full=full)
    assert scene.cfg.pressure_solver == "dfsph" and scene.cfg.wall_pressure == "adami"
    assert scene.default_steps * scene.cfg.dt == pytest.approx(0.5, rel=0.01)
    n = scene.n_fluid
    end = jp.simulate(scene, scene.default_steps, chunk=70).scene
    assert int(end.state.health.bad_code) == 0
    assert float(end.state.health.max_speed) < LIMIT  # the largest speed of any particle at any step
    v = np.linalg.norm(np.asarray(end.state.fluid.v), axis=1)
    assert np.median(v) < 0.1 * LIMIT
    x = np.asarray(end.state.fluid.x)
    assert end.n_fluid == n and np.all(np.isfinite(x))
    assert x[:, 0].min() > 0.0 and x[:, 0].max() < 0.2 and x[:, -1].min() > 0.0  # inside the tank
    # the pressure is hydrostatic: ρ0 g per metre of depth below the surface rows
    z, p = x[:, -1], np.asarray(end.state.fluid.pressure)
    deep = (z > 2 * scene.cfg.spacing) & (z < DEPTH - 3 * scene.cfg.spacing)
    slope = np.polyfit(z[deep], p[deep], 1)[0]
    assert -slope == pytest.approx(1000.0 * G, rel=0.02)


def test_naming_a_solver_builds_the_plain_tank():
    """`pressure_solver="pcisph"` (the accuracy bench, tests/test_engine.py) or `"dfsph"` gives that
    solver's defaults from zero pressure; no name gives the resting options and the hydrostatic start."""
    plain = jp.make_scene("hydrostatic", dim=2, pressure_solver="pcisph")
    assert plain.cfg.pressure_solver == "pcisph" and plain.cfg.wall_pressure == "single"
    assert float(jnp.abs(plain.state.fluid.pressure).max()) == 0.0
    dfsph = jp.make_scene("hydrostatic", dim=2, pressure_solver="dfsph")
    assert (dfsph.cfg.wall_pressure, dfsph.cfg.dfsph_warm_start, dfsph.cfg.dfsph_error_filter) == ("single", 0.5, False)
    resting = jp.make_scene("hydrostatic", dim=2)
    for key, value in RESTING_TANK.items():
        assert getattr(resting.cfg, key) == value, key
    z = np.asarray(resting.state.fluid.x)[:, -1]
    p = np.asarray(resting.state.fluid.kappa_density)
    np.testing.assert_allclose(p, 1000.0 * G * (DEPTH - z), rtol=1e-5)  # the water's surface is at 0.2 m
    assert np.allclose(np.asarray(resting.state.fluid.pressure), p)


def test_shepard_average_keeps_a_constant_and_removes_the_lattice_checkerboard():
    """Eq. 3c on the 2D tank's lattice: a constant comes back unchanged; a field alternating
    between neighbouring columns and rows, ±1, is averaged to below 0.3 in the interior (measured
    0.195), while the gradient sum the solve sees of it, Σ_j f_j ∇W_ij, is within round-off of 0
    (measured 0.54 against single terms up to 3.7e5 /m³)."""
    scene = jp.make_scene("hydrostatic", dim=2)
    ctx = step_context(scene.cfg, scene.params, scene.state)
    x = np.asarray(scene.state.fluid.x)
    d = scene.cfg.spacing
    own = ctx.kernel.w(jnp.zeros(()))
    volume = ctx.mass / ctx.rest_density
    const = shepard_average(ctx.ff, jnp.full((len(x),), 3.5), volume, own)
    np.testing.assert_allclose(np.asarray(const), 3.5, rtol=1e-6)
    i, k = np.round(x[:, 0] / d - 0.5).astype(int), np.round(x[:, 1] / d - 0.5).astype(int)
    checker = jnp.asarray((-1.0) ** (i + k), x.dtype)
    interior = (i >= 2) & (i <= 17) & (k >= 2) & (k <= 17)
    smooth = np.asarray(shepard_average(ctx.ff, checker, volume, own))
    assert np.abs(smooth[interior]).max() < 0.3
    gradient = np.asarray(jnp.einsum("nk,nkd->nd", ctx.ff.mask * checker[ctx.ff.j.clip(0, len(x) - 1)], ctx.ff.grad_w))
    assert np.abs(gradient[interior]).max() < 1e-4 * np.abs(np.asarray(ctx.ff.grad_w)).max()
