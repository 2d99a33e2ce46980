"""Paint presets: every preset runs, budgets are exact over long runs, stages follow the
scene, viscoelastic paint rebounds, gradients reach the paint parameters."""

from __future__ import annotations

from dataclasses import replace

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxpaint as jp
from jaxpaint.io import conservation
from jaxpaint.step import step

PAINT_PRESETS = ["watercolor_drop", "watercolor_stroke", "watercolor_wash", "pollock_pour", "flower", "logo_drop",
                 "viscoelastic_compare"]


@pytest.mark.parametrize("dim", [2, 3])
@pytest.mark.parametrize("name", PAINT_PRESETS)
def test_every_preset_runs_its_default_size_without_nan(name, dim, tmp_path):
    scene = jp.make_scene(name, dim=dim)
    res = jp.simulate(scene, 40, chunk=40)
    f = res.state.fluid
    for leaf in jax.tree.leaves(f):
        assert np.all(np.isfinite(np.asarray(leaf)))
    assert float(res.state.health.max_density_error) < 0.1
    assert np.asarray(f.pigment).max() > 0  # every paint preset carries pigment
    # its picture is a valid, non-blank image (what `simulate` writes as final.png)
    from PIL import Image

    from jaxpaint.figures import save_image
    from jaxpaint.render import drying_for, render_state

    drying = drying_for(scene, params=scene.params)  # as `simulate` does: the watercolour presets dry
    img = render_state(res.state, rest_density=res.scene.params.rest_density,
                       drying=drying and drying[0], volatile=drying and drying[1])
    if drying:
        assert img["drying"]["regions"] >= 1
        np.testing.assert_allclose(np.asarray(img["density"]).sum(), np.asarray(img["before_drying"]["density"]).sum(),
                                   rtol=1e-4)
    path = save_image(img["srgb"], tmp_path / "final.png", min_height=32)
    pixels = np.asarray(Image.open(path).convert("RGB"), np.float64) / 255.0
    assert pixels.shape[0] >= 32 and pixels.shape[2] == 3
    assert pixels.std() > 0.02  # paint is visible against the paper


def _budget(scene, steps):
    before = conservation(scene.state)
    after = conservation(jp.simulate(scene, steps, chunk=250).state)
    return before, after


@pytest.mark.parametrize("precision, tol", [("float32", 1e-6), ("float64", 1e-12)])
def test_watercolor_drop_conserves_pigment_and_liquid_over_1000_steps(precision, tol):
    with jax.enable_x64(precision == "float64"):
        # a thicker (0.3 mm), faster-soaking paper, so that absorption, wicking and deposition are
        # well under way (it holds 5.7 % of the liquid; the preset's 0.2 mm paper 3.8 %)
        scene = jp.make_scene("watercolor_drop", dim=2, paper_thickness=3e-4)
        scene = scene.with_params(scene.params.set("solvent.capillary_radius", 1e-6))
        before, after = _budget(scene, 1000)
    assert after["absorbed_mass_kg"] > 0.05 * before["total_liquid_mass_kg"]
    assert after["pigment_paper_kg"][0] > 0.0
    assert after["pigment_total_kg"][0] == pytest.approx(before["pigment_total_kg"][0], rel=tol)
    assert after["total_liquid_mass_kg"] == pytest.approx(before["total_liquid_mass_kg"], rel=tol)


def test_scene_without_elasticity_has_no_strain_and_compiles_less_work():
    plain = jp.make_scene("watercolor_drop", dim=2)
    forced = jp.make_scene("watercolor_drop", dim=2, fitted=["binder.elasticity"])
    assert not plain.cfg.features.elastic and forced.cfg.features.elastic
    assert plain.state.fluid.strain is None
    assert forced.state.fluid.strain is not None

    def flops(scene):
        # the step as handed to XLA (lowered, not compiled: XLA only optimises it further, and
        # compiling both steps took ~25 s of this file)
        cost = jax.jit(lambda p, s: step(scene.cfg, p, s)).lower(scene.params, scene.state).cost_analysis()
        cost = cost[0] if isinstance(cost, (list, tuple)) else cost
        return float(cost["flops"])

    assert flops(plain) < flops(forced)


def test_fitted_parameter_keeps_its_stage_even_at_zero():
    scene = jp.make_scene("pollock_pour", dim=2)  # no absorbing liquid on canvas
    assert not scene.cfg.features.absorption
    fitted = jp.make_scene("pollock_pour", dim=2, fitted=["binder.capillary_radius"])
    assert fitted.cfg.features.absorption


@pytest.fixture(scope="module")
def compare_3d():
    scene = jp.make_scene("viscoelastic_compare", dim=3)
    mat = np.asarray(scene.state.fluid.material)
    res = jp.simulate(scene, scene.default_steps, chunk=250, frames=26)
    heights = np.stack([[x[mat == k][:, -1].max() for k in range(3)] for x in res.frames_x])
    return scene, heights, res.state


def test_viscoelastic_blob_rebounds_and_viscous_blob_does_not(compare_3d):
    scene, heights, _ = compare_3d
    diameter = 2 * 5 * scene.cfg.spacing  # the blobs' radius is 5 d_p (viscoelastic_compare)

    def rebound(h):
        k = int(np.argmin(h[: len(h) * 2 // 3]))  # deepest point of the impact
        return (h[k:].max() - h[k]) / diameter

    elastic, viscous = heights[:, 0], heights[:, 1]
    assert rebound(elastic) > 0.15
    assert rebound(viscous) < 0.05
    assert elastic[-1] > 2 * viscous[-1]  # the elastic blob keeps its shape, the viscous one spreads


def test_viscoelastic_comparison_keeps_all_its_paint_on_the_plate(compare_3d):
    """At the end of the default run (3D) every particle of the three blobs lies on the plate:
    above its top surface (the top boundary layer's centres are d_p/2 below z = 0; a particle
    resting on it has its centre near z = d_p/2, so z > −d_p/2 allows for the compression of
    contact) and short of the tray wall's first layer (its centres d_p beyond the plate's
    outermost centres; liquid pressed against the wall sits half-way, d_p/2 beyond). The plain
    paint (μ_v 0.05) runs out thin and throws particles on impact; on the earlier 16r × 4r plate
    in a rim 8 d_p high, 28 were off it by this measure, fallen down to z = −0.3 m."""
    scene, _, state = compare_3d
    dp = scene.cfg.spacing
    b = state.boundary
    plate = np.asarray(b.x)[np.asarray(b.paper)]
    lo, hi = plate[:, :2].min(0) - dp, plate[:, :2].max(0) + dp
    x = np.asarray(state.fluid.x)
    off = (x[:, -1] < -dp / 2) | np.any(x[:, :2] < lo, axis=1) | np.any(x[:, :2] > hi, axis=1)
    assert not off.any(), x[off]


GRADIENT_KEYS = ["solvent.diffusivity_weight", "solvent.viscosity", "solvent.capillary_radius"]


@pytest.fixture(scope="module")
def drop_loss():
    """Pigment on the paper after 24 steps of watercolor_drop (float64, fixed-count PCISPH), and
    its gradient with respect to each of GRADIENT_KEYS at the scene's values (one reverse pass
    for the three partial derivatives: one compilation, where a gradient per key compiled one
    per key)."""
    jax.config.update("jax_enable_x64", True)
    scene = jp.make_scene("watercolor_drop", dim=2)
    params = scene.params.set("solvent.capillary_radius", 2.5e-6)
    scene = replace(scene, cfg=replace(scene.cfg, pci_fixed=True, pci_iterations=3))
    scene = jp.sized_for(scene, 24, params=params)  # lists that hold the 24 steps (an overflow raises)
    cfg = scene.cfg

    @jax.jit
    def run(p):
        s, _ = jp.rollout(cfg, p, scene.state, 24, checkpoint="step")
        return jnp.sum(s.boundary.pigment)

    def at(values):  # the loss with GRADIENT_KEYS set to ``values``
        p = params
        for k, v in zip(GRADIENT_KEYS, values):
            p = p.set(k, v)
        return run(p)

    grads = np.asarray(jax.grad(at)(jnp.asarray([float(params.get(k)) for k in GRADIENT_KEYS])))
    yield lambda key, value: run(params.set(key, value)), params, dict(zip(GRADIENT_KEYS, grads))
    jax.config.update("jax_enable_x64", False)


@pytest.mark.parametrize("key", GRADIENT_KEYS)
def test_watercolor_drop_gradients_are_alive_and_match_finite_differences(drop_loss, key):
    loss, params, grads = drop_loss
    value = float(params.get(key))
    g = float(grads[key])
    # central differences at 0.1 %: with lists that hold the run (no silent overflow) the loss is
    # curved enough in μ that a 1 % step is 1 % off, while AD matches a 0.01 % step to 1e-8
    eps = 1e-3 * value
    fd = float((loss(key, value + eps) - loss(key, value - eps)) / (2 * eps))
    assert np.isfinite(g) and g != 0.0
    assert g == pytest.approx(fd, rel=1e-3)


def test_pollock_pour_lays_a_rope_along_the_hands_figure_of_eight():
    """3D pollock_pour after 0.3 s of its pour from a moving nozzle (docs/model.md §10c): the hand
    traces H(t) = (A sin Ωt, 0.4 A sin 2Ωt), A = 0.1 m, Ω = 2π / 0.7 s; the paint that has landed
    lies along the path the hand has traced so far (most pigment within 2 cm of it), thick and not
    spread into a sheet (none in the loops' eyes), and what has not been poured yet is still held
    in the nozzle over the hand, within its radius of 2 d_p."""
    import equinox as eqx

    from jaxpaint.render import density_image, pixel_area, pixel_centres

    scene = jp.make_scene("pollock_pour", dim=3)
    res = jp.simulate(scene, 300, chunk=100)
    st = res.state
    t = float(st.time)
    x = np.asarray(st.fluid.x)

    def hand(times):
        om = 2 * np.pi / 0.7
        return 0.1 * np.column_stack([np.sin(om * times), 0.4 * np.sin(2 * om * times)])

    held = x[:, 2] > 0.04
    assert 0.4 < held.mean() < 0.8  # the column still holds what the rest of the pour will lay
    assert np.max(np.linalg.norm(x[held, :2] - hand(np.array([t])), axis=1)) <= 2 * scene.cfg.spacing
    landed = x[:, 2] < 0.02
    assert landed.sum() > 0.2 * len(x)
    ext, shape = (-0.16, 0.16, -0.12, 0.12), (96, 128)
    on_canvas = eqx.tree_at(lambda s: s.fluid.pigment, st, jnp.where(landed[:, None], st.fluid.pigment, 0.0))
    dens = np.asarray(density_image(on_canvas, ext, shape, 2 * scene.cfg.spacing)).sum(-1)
    xs, ys = pixel_centres(ext, shape)
    path = hand(np.linspace(0.0, t, 301))
    px = np.stack(np.meshgrid(xs, ys), -1).reshape(-1, 2)
    dist = np.min(np.linalg.norm(px[:, None, :] - path[None, :, :], axis=-1), axis=1).reshape(shape)
    total = dens.sum()
    assert dens[dist < 0.02].sum() > 0.85 * total
    eyes = (np.hypot(px[:, 0] - 0.065, px[:, 1]) < 0.012) | (np.hypot(px[:, 0] + 0.065, px[:, 1]) < 0.012)
    assert dens.reshape(-1)[eyes].sum() < 1e-3 * total
    # the image holds the landed paint's pigment (the budget of docs/model.md §10.1)
    landed_pigment = float(np.sum(np.asarray(st.fluid.mass)[landed, None] * np.asarray(st.fluid.pigment)[landed]))
    assert abs(total * pixel_area(ext, shape) / landed_pigment - 1) < 0.01