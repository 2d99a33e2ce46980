"""The paper as a porous layer (docs/model.md §5, Eqs. 9a–9g): uptake that is a property of the
paper, saturation that stops it, wicking whose front follows Lucas–Washburn, exact budgets."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxpaint as jp
from jaxpaint.driver import compiled_chunk
from jaxpaint.io import conservation
from jaxpaint.physics.wicking import wick, wick_steps, wicking_diffusivity
from jaxpaint.render import density_layers
from jaxpaint.scenes import geometry as geo
from jaxpaint.scenes.paint import paint_scene

WATER = {"viscosity": 1e-3, "capillary_radius": 2.3e-6, "surface_tension": 0.07, "contact_angle": 0.0}
K_WATER = 2 * 0.07 * 2.3e-6 / (8 * 1e-3)  # Eq. (9)–(10) without the hydrostatic term (m²/s)
WIDTH, DEPTH, POROSITY = 10e-3, 2e-3, 0.5
DT = 2.5e-4


def resting_film(dp: float, thickness: float = 2 * DEPTH, pigment: float = 0.3):
    """A 2D film of water 2 mm deep and 10 mm wide at rest on paper of the same width."""
    x = geo.layer(2, 0.0, WIDTH, 0.0, DEPTH, dp)
    paper = geo.paper(2, 0.0, WIDTH, dp)
    return paint_scene("film", 2, dp, DT, {"water": WATER}, [(x, "water", pigment, 0.0)], paper, steps=100,
                       viscosity="explicit", paper_thickness=thickness, paper_porosity=POROSITY)


def absorbed_share(scene, state) -> float:
    """Share of the liquid mass the paper holds."""
    total = float(np.sum(np.asarray(scene.state.fluid.mass, np.float64)))
    return float(np.sum(np.asarray(state.boundary.absorbed_mass, np.float64))) / total


def run(scene, steps: int, state=None):
    fn, _ = compiled_chunk(scene.cfg, scene.params, scene.state)
    return fn(scene.params, scene.state if state is None else state, steps, np.asarray(DT, np.float32))


def half_time(scene) -> float:
    """Time (s) at which the paper holds half the film's liquid (linear between 10-step samples)."""
    state, times, shares = scene.state, [0.0], [0.0]
    while shares[-1] < 0.5:
        state = run(scene, 10, state)
        times.append(times[-1] + 10 * DT)
        shares.append(absorbed_share(scene, state))
        assert times[-1] < 1.0
    return float(np.interp(0.5, shares, times))


@pytest.fixture(scope="module")
def coarse():
    return resting_film(0.5e-3)


def test_the_time_to_drink_half_a_film_is_a_property_of_the_paper(coarse):
    # Washburn (Eq. 9): the paper under a film holds φ l per unit area, l = sqrt(2 K t); half
    # the film's liquid volume (its particle masses over ρ0, per unit width) is in at l = h/(2φ)
    h = float(np.sum(np.asarray(coarse.state.fluid.mass, np.float64))) / 1000.0 / WIDTH
    analytic = (h / (2 * POROSITY)) ** 2 / (2 * K_WATER)
    t_coarse = half_time(coarse)
    t_fine = half_time(resting_film(0.25e-3))
    assert abs(t_fine / t_coarse - 1) < 0.10
    assert t_coarse == pytest.approx(analytic, rel=0.05) and t_fine == pytest.approx(analytic, rel=0.05)


def test_liquid_and_pigment_are_conserved_over_a_thousand_float32_steps(coarse):
    before = conservation(coarse.state)
    state = run(coarse, 1000)
    after = conservation(state)
    assert after["absorbed_mass_kg"] > 0.5 * before["total_liquid_mass_kg"]  # most of it moved
    assert after["pigment_total_kg"][0] == pytest.approx(before["pigment_total_kg"][0], rel=1e-6)
    # the liquid drifts by 2e-6 here (measured): float32 round-off of the paper's per-column
    # stores, which grow by ever smaller steps as the columns fill; exact in float64 (see
    # tests/test_paint_stages.py, 1e-12)
    assert after["total_liquid_mass_kg"] == pytest.approx(before["total_liquid_mass_kg"], rel=1e-5)
    # the pores hold what the particles gave, in volume
    held = after["pore_liquid_m3"][0] * 1000.0
    assert held == pytest.approx(after["absorbed_mass_kg"], rel=1e-5)


def test_a_saturated_paper_drinks_no_more_and_the_rest_stays_on_top():
    thin = resting_film(0.5e-3, thickness=0.8e-3)  # holds 0.4 mm of the 2 mm film
    capacity = float(np.sum(np.asarray(thin.state.boundary.pore_volume, np.float64))) * 1000.0  # kg
    state = run(thin, 400)  # 0.1 s: the paper saturates after ~0.002 s
    held = float(np.sum(np.asarray(state.boundary.absorbed_mass, np.float64)))
    assert held == pytest.approx(capacity, rel=1e-4)
    later = run(thin, 200, state)
    assert float(np.sum(np.asarray(later.boundary.absorbed_mass, np.float64))) == pytest.approx(held, rel=1e-6)
    sat = np.asarray(later.boundary.saturation)[np.asarray(later.boundary.pore_volume) > 0]
    assert sat.min() > 0.999 and sat.max() < 1.0 + 1e-5
    assert float(np.min(np.asarray(later.fluid.absorbed))) < 0.01  # the upper layers kept their liquid


def test_the_liquid_on_the_paper_stays_on_it_and_what_it_drained_does_not_fall(coarse):
    """Liquid stays on the paper; a particle whose liquid the paper has drunk past 90 % builds
    almost no pressure ((1 − a)(ρ* − ρ0), §3.2) and is a ghost that the liquid above pushes
    aside, and gravity lets go of it (:func:`jaxpaint.step.ghost_gravity`: full up to a = 0.9,
    none at 1), so it does not fall. With the full gravity such ghosts fell at g through the
    paper until the speed limit stopped the run (a 2D drop on 0.5 mm paper at r_c = 1 µm: two of
    132 particles below the paper after 40 steps; here 1.6 m/s after 0.2 s). Measured with
    ghost_gravity: 7 ghosts (a 0.961–0.996) below the paper after 0.2 s."""
    state = coarse.state
    for _ in range(80):  # 0.2 s in the compiled 10-step chunk of half_time: the lower layers drain
        state = run(coarse, 10, state)
    boundary = coarse.state.boundary
    surface = float(np.max(np.asarray(boundary.x)[np.asarray(boundary.paper), 1]))
    a = np.asarray(state.fluid.absorbed)
    below = np.asarray(state.fluid.x)[:, 1] < surface
    assert below.any()  # ghosts there are
    assert a[below].min() > 0.9  # all of them past the share where gravity lets go
    assert float(np.max(np.linalg.norm(np.asarray(state.fluid.v), axis=1))) < 0.5


def test_uptake_starts_at_first_contact_and_the_image_sees_the_capillary_radius(coarse):
    # before this model the derivative was exactly zero until a particle's own penetration
    # reached d_p (0.04–0.6 s); now the first steps of contact already depend on r_c
    from dataclasses import replace

    cfg = replace(coarse.cfg, pci_fixed=True, pci_iterations=3)
    extent = (0.0, WIDTH, -1e-3, 1e-3)

    def deposited(r_c):
        state, _ = jp.rollout(cfg, coarse.params.set("water.capillary_radius", r_c), coarse.state, 5, throw=False)
        return jnp.sum(density_layers(state, extent, (1, 20), radius=1e-3)[0] ** 2)

    value, slope = jax.jit(jax.value_and_grad(deposited))(2.3e-6)
    assert float(value) > 0 and math.isfinite(float(slope)) and float(slope) > 0


# --- wicking in the sheet (Eqs. 9e–9g), on the pore lattice alone -------------------------------

def _line(n: int, dp: float):
    """A 1D sheet of n pore columns (a 2D scene's paper): volumes and lattice neighbours."""
    idx = np.arange(n)
    nbrs = np.stack([idx - 1, idx + 1], 1)
    nbrs[nbrs < 0] = n
    nbrs[nbrs >= n] = n
    return jnp.full((n,), POROSITY * 0.2e-3 * dp, jnp.float32), jnp.asarray(nbrs, jnp.int32)


_wick = jax.jit(wick_steps, static_argnums=(5, 7))


def test_a_wetting_front_from_a_source_advances_as_lucas_washburn():
    # a saturated source column in the middle of a dry line: the front obeys x_f² = 2 K_lat t
    # (Washburn in the sheet's plane), K_lat = γ cosθ r_c / (4 η)
    dp, n = 0.1e-3, 401
    volume, nbrs = _line(n, dp)
    D = wicking_diffusivity(*(jnp.asarray([WATER[k]], jnp.float32) for k in
                              ("capillary_radius", "surface_tension", "contact_angle", "viscosity")))
    k_lat = WATER["surface_tension"] * WATER["capillary_radius"] / (4 * WATER["viscosity"])
    dt = jnp.float32(0.2 * dp * dp / float(D[0]))
    src = n // 2

    @jax.jit
    def held_source(liquid, pigment):  # 1600 steps with the drop above keeping the source full
        def one(_, c):
            liq, pig = wick(volume, c[0], c[1], nbrs, D, dp, dt)
            return liq.at[src, 0].set(volume[src]), pig
        return jax.lax.fori_loop(0, 1600, one, (liquid, pigment))

    liquid = jnp.zeros((n, 1), jnp.float32).at[src, 0].set(volume[src])
    pigment = jnp.zeros((n, 1), jnp.float32)
    fronts, times = [], []
    for block in range(40):
        liquid, pigment = held_source(liquid, pigment)
        s = np.asarray(liquid[:, 0] / volume)[src:]
        fronts.append(np.flatnonzero(s > 0.05).max() * dp)
        times.append((block + 1) * 1600 * float(dt))
    times, fronts = np.array(times), np.array(fronts)
    analytic = np.sqrt(2 * k_lat * times)
    use = times >= times[-1] / 10  # a decade of time
    assert fronts[use].min() > 20 * dp
    np.testing.assert_allclose(fronts[use], analytic[use], rtol=0.05)


def test_wicking_conserves_liquid_and_pigment_and_carries_pigment_to_the_front():
    dp, n = 0.1e-3, 101
    volume, nbrs = _line(n, dp)
    D = jnp.asarray([1e-5, 4e-5], jnp.float32)  # two liquids wicking at different rates
    dt = 0.2 * dp * dp / float(D.max())
    liquid = jnp.zeros((n, 2), jnp.float32).at[45:55, 0].set(0.6 * volume[0]).at[45:55, 1].set(0.3 * volume[0])
    conc = 40.0  # kg/m³ of pigment in the liquid
    pigment = jnp.sum(liquid, 1, keepdims=True) * conc
    out_l, out_p = _wick(volume, liquid, pigment, nbrs, D, dp, jnp.float32(1000 * dt), 1000)
    l0, p0 = np.asarray(liquid, np.float64).sum(0), np.asarray(pigment, np.float64).sum(0)
    np.testing.assert_allclose(np.asarray(out_l, np.float64).sum(0), l0, rtol=1e-6)
    np.testing.assert_allclose(np.asarray(out_p, np.float64).sum(0), p0, rtol=1e-6)
    held = np.asarray(out_l).sum(1)
    wet = held > 1e-3 * float(volume[0])
    assert wet.sum() >= 16  # it spread beyond the 10 columns it started in
    assert np.all(np.asarray(out_l) >= -1e-12) and np.all(held <= float(volume[0]) * (1 + 1e-5))
    # tinted liquid wicks out equally tinted: the pigment went with the liquid to its front
    np.testing.assert_allclose(np.asarray(out_p)[wet, 0] / held[wet], conc, rtol=1e-4)
    assert np.all(np.asarray(out_p)[held == 0] == 0)


def test_a_scene_without_a_drinking_paper_compiles_no_paper_stage():
    from jaxpaint.physics import stages_for

    x = geo.layer(2, 0.0, WIDTH, 0.0, DEPTH, 0.5e-3)
    paper = geo.paper(2, 0.0, WIDTH, 0.5e-3)
    plate = paint_scene("plate", 2, 0.5e-3, DT, {"water": WATER}, [(x, "water", 0.3, 0.0)], paper, steps=1,
                        viscosity="explicit", absorbent=False)
    dry_water = dict(WATER, capillary_radius=0.0)
    sealed = paint_scene("sealed", 2, 0.5e-3, DT, {"water": dry_water}, [(x, "water", 0.3, 0.0)], paper, steps=1,
                         viscosity="explicit")
    drinking = resting_film(0.5e-3)
    names = {sc.name: {s.name for s in stages_for(sc.cfg)} for sc in (plate, sealed, drinking)}
    assert not names["plate"] & {"absorption", "wicking"}
    assert not names["sealed"] & {"absorption", "wicking"}
    assert {"absorption", "wicking"} <= names["film"]
    assert float(np.sum(np.asarray(plate.state.boundary.pore_volume))) == 0.0  # a plate has no pores


def test_gravity_lets_go_of_a_drained_particle_smoothly():
    """ghost_gravity (docs/model.md §5): the full gravity up to an absorbed share of 0.9, none at 1,
    a smoothstep between (half at 0.95), never increasing, with no jump in value or slope at 0.9."""
    from jaxpaint.step import GHOST_SHARE, ghost_gravity

    a = jnp.asarray([0.0, 0.5, GHOST_SHARE, 0.95, 1.0])
    np.testing.assert_allclose(np.asarray(ghost_gravity(a)), [1.0, 1.0, 1.0, 0.5, 0.0], atol=1e-6)
    fine = jnp.linspace(0.0, 1.0, 2001)
    share = np.asarray(ghost_gravity(fine))
    assert np.all(np.diff(share) <= 1e-7)
    slope = np.asarray(jax.vmap(jax.grad(ghost_gravity))(jnp.asarray([GHOST_SHARE - 1e-4, GHOST_SHARE + 1e-4,
                                                                       1.0 - 1e-4])))
    assert np.all(np.abs(slope) < 0.1)  # smoothstep: zero slope at both ends
