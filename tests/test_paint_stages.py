"""The paint stages wired into the step: budgets stay exact, stages exist only when needed."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxpaint as jp
from jaxpaint.config import Features, SimConfig
from jaxpaint.io import conservation
from jaxpaint.physics.boundary import plane
from jaxpaint.scene import build_scene
from jaxpaint.scenes.geometry import lattice_block

DP = 1e-3


def _wet_paper_scene(capillary_radius: float, elastic: bool = False, dtype=jnp.float32):
    """A 2D film of solvent, 12 × 3 particles, half of it pigmented, resting on two layers of
    paper 2 mm thick (its pores hold a third of the film), with wicking in the paper."""
    x = lattice_block((0.0, 0.0), (12, 3), DP)
    paper = plane((-3 * DP,), (15 * DP,), DP, height=-DP / 2, layers=2)
    pigment = np.where(x[:, 0] < 6 * DP, 0.3, 0.0)[:, None]
    feats = Features(viscosity="explicit", elastic=elastic, diffusion=True, absorption=True, wicking=True,
                     n_pigments=1)
    cfg = SimConfig(dim=2, spacing=DP, dt=1e-4, features=feats, paper_thickness=2e-3)
    params = jp.Materials.create({"solvent": {"viscosity": 1e-3, "capillary_radius": capillary_radius,
                                              "diffusivity_weight": 1e-6, "elasticity": 10.0 if elastic else 0.0}},
                                 dtype=dtype)
    return build_scene("film", cfg, params, x, np.zeros(len(x), np.int32), boundary_x=paper,
                       paper=np.ones(len(paper), bool), pigment=pigment, dtype=dtype)


@pytest.fixture(scope="module")
def absorbing_run():
    with jax.enable_x64(True):
        scene = _wet_paper_scene(2.5e-5, dtype=jnp.float64)
        out = jp.simulate(scene, 150, chunk=150).state
        return conservation(scene.state), conservation(out), out


def test_pigment_budget_is_exact_in_float64(absorbing_run):
    before, after, _ = absorbing_run
    assert after["pigment_total_kg"][0] == pytest.approx(before["pigment_total_kg"][0], rel=1e-12)
    assert after["pigment_paper_kg"][0] > 0.1 * before["pigment_total_kg"][0]  # pigment really moved


def test_liquid_budget_is_exact_in_float64(absorbing_run):
    before, after, out = absorbing_run
    assert after["total_liquid_mass_kg"] == pytest.approx(before["total_liquid_mass_kg"], rel=1e-12)
    assert after["absorbed_mass_kg"] > 0.0
    a = np.asarray(out.fluid.absorbed)
    assert a.min() >= 0.0 and a.max() <= 1.0


def test_pigment_diffuses_into_the_clear_half(absorbing_run):
    _, _, out = absorbing_run
    x = np.asarray(out.fluid.x)
    c = np.asarray(out.fluid.pigment)[:, 0]
    right = x[:, 0] > 7 * DP
    assert c[right].max() > 0.0
    assert c.min() >= -1e-12 and c.max() <= 0.3 + 1e-12  # maximum principle


def test_zero_capillary_radius_absorbs_nothing():
    scene = _wet_paper_scene(0.0)
    out = jp.simulate(scene, 50, chunk=50).state
    assert float(jnp.max(out.fluid.absorbed)) == 0.0
    assert float(jnp.max(out.fluid.penetration)) == 0.0
    assert float(jnp.sum(out.boundary.absorbed_mass)) == 0.0


def test_strain_exists_only_with_an_elastic_stage():
    plain = _wet_paper_scene(0.0)
    assert plain.state.fluid.strain is None
    elastic = _wet_paper_scene(0.0, elastic=True)
    assert elastic.state.fluid.strain.shape == (elastic.n_fluid, 2, 2)
    out = jp.simulate(elastic, 30, chunk=30).state
    assert np.all(np.isfinite(np.asarray(out.fluid.strain)))
    assert float(jnp.max(jnp.abs(out.fluid.strain))) > 0.0
    n_plain = len(jax.tree.leaves(plain.state.fluid))
    assert len(jax.tree.leaves(elastic.state.fluid)) == n_plain + 1


@pytest.mark.parametrize("key, value", [("solvent.diffusivity_weight", 1e-6), ("solvent.viscosity", 1e-3),
                                        ("solvent.capillary_radius", 2.5e-5)])
def test_gradient_of_paper_pigment_matches_finite_differences(key, value, film_loss):
    loss = film_loss
    g = float(jax.grad(loss)(value, key))
    # central differences with a 1 % step: truncation error ~1e-4; smaller steps hit the
    # round-off floor of this loss (~1e-10 relative), measured in the closing note
    eps = 1e-2 * value
    fd = float((loss(value + eps, key) - loss(value - eps, key)) / (2 * eps))
    assert np.isfinite(g) and g != 0.0
    assert g == pytest.approx(fd, rel=1e-3)


@pytest.fixture(scope="module")
def film_loss():
    """Pigment on the paper after 20 steps of a fixed-count-PCISPH rollout, float64."""
    from dataclasses import replace

    jax.config.update("jax_enable_x64", True)
    scene = _wet_paper_scene(2.5e-5, dtype=jnp.float64)
    cfg = replace(scene.cfg, pci_fixed=True, pci_iterations=3)

    @jax.jit
    def run(params):
        s, _ = jp.rollout(cfg, params, scene.state, 20, checkpoint="step")
        return jnp.sum(s.boundary.pigment)

    def loss(value, key):
        return run(scene.params.set(key, value))

    yield loss
    jax.config.update("jax_enable_x64", False)
