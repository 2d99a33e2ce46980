"""The inverse layer: gradients of the image loss, recovery of known parameters, resuming."""

from __future__ import annotations

import json
from dataclasses import replace

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxpaint as jp
from jaxpaint.inverse.fit import FitProblem, ParamSpace, differentiable, run_fit
from jaxpaint.inverse.losses import image_loss, multiscale_l2, sinkhorn
from jaxpaint.render import density_image, density_layers, image_extent

TRUE_RC = 2.5e-6
W = 32


@pytest.fixture(scope="module")
def x64():
    jax.config.update("jax_enable_x64", True)
    yield
    jax.config.update("jax_enable_x64", False)


def _stroke_problem(steps, keys, noise=0.0, blur=False, seed=0, layer="total"):
    scene = differentiable(jp.make_scene("watercolor_stroke", dim=2))
    # a wide absorbed-fraction window (w = d_p): the contact layer is partly absorbed over the
    # whole range of capillary radii the fit explores, so the image varies smoothly with r_c
    scene = replace(scene, cfg=replace(scene.cfg, absorb_width=scene.cfg.spacing))
    scene = scene.with_params(scene.params.set("solvent.capillary_radius", TRUE_RC))
    ext = image_extent(scene.state, margin=0.01)
    s, _ = jp.rollout(scene.cfg, scene.params, scene.state, steps)
    if layer == "deposited":
        target = np.asarray(jnp.sum(density_layers(s, ext, (1, W), 2 * scene.cfg.spacing)[0], -1))
    else:
        target = np.asarray(jnp.sum(density_image(s, ext, (1, W), 2 * scene.cfg.spacing), -1))
    if blur:
        k = np.array([0.25, 0.5, 0.25])
        target = np.apply_along_axis(lambda r: np.convolve(r, k, mode="same"), 1, target)
    if noise:
        rng = np.random.default_rng(seed)
        target = target + noise * target.max() * rng.standard_normal(target.shape)
    truth = {k: float(scene.params.get(k)) for k in keys}
    space = ParamSpace.create(keys, around=truth)
    return FitProblem(scene=scene, space=space, steps=steps, target=target, extent=ext, layer=layer), truth


@pytest.mark.parametrize("key", ["solvent.diffusivity_weight", "solvent.viscosity", "solvent.capillary_radius"])
def test_loss_gradient_matches_finite_differences_over_100_steps(x64, key):
    problem, truth = _stroke_problem(100, [key])
    # evaluate away from the optimum (loss 0, gradient 0): start 1.5x off
    u = jnp.asarray(problem.space.coords([1.5 * truth[key]]))
    g = float(jax.grad(problem.loss)(u)[0])
    # the loss is rough at the 1e-3 scale of u over 100 steps (FD with e = 1e-3 is off by 25x for
    # the viscosity); central differences converge to the AD gradient as e → 0 (measured 8e-5 at 1e-4)
    e = 1e-5
    fd = float((problem.loss(u + e) - problem.loss(u - e)) / (2 * e))
    assert np.isfinite(g)
    assert g == pytest.approx(fd, rel=1e-3, abs=1e-12)


def test_interrupted_and_resumed_fit_equals_a_straight_run(x64, tmp_path):
    problem, _ = _stroke_problem(20, ["solvent.capillary_radius"])
    init = {"solvent.capillary_radius": 2 * TRUE_RC}
    straight = run_fit(problem, init, 6, lr=0.1, out_dir=tmp_path / "a", uncertainty=False)
    run_fit(problem, init, 6, lr=0.1, out_dir=tmp_path / "b", uncertainty=False, stop_after=3)
    lines = (tmp_path / "b" / "history.jsonl").read_text().splitlines()
    assert len(lines) == 3  # what was done is on disk
    resumed = run_fit(problem, init, 6, lr=0.1, out_dir=tmp_path / "b", resume=True, uncertainty=False)
    np.testing.assert_allclose(resumed.u, straight.u, rtol=1e-12)
    assert len((tmp_path / "b" / "history.jsonl").read_text().splitlines()) == 6
    assert json.loads(lines[0])["loss"] == pytest.approx(straight.history[0]["loss"], rel=1e-12)


def test_nan_loss_is_rejected_and_learning_rate_halved(x64):
    problem, _ = _stroke_problem(5, ["solvent.capillary_radius"])
    bad = FitProblem(scene=problem.scene, space=problem.space, steps=5, target=problem.target,
                     extent=problem.extent)
    bad.loss = lambda u: jnp.nan * jnp.sum(u)  # a loss that is always NaN
    res = run_fit(bad, {"solvent.capillary_radius": 2 * TRUE_RC}, 3, lr=0.1, uncertainty=False)
    assert all(h["rejected"] for h in res.history)
    assert [h["lr"] for h in res.history] == pytest.approx([0.1, 0.05, 0.025])
    np.testing.assert_allclose(res.u, problem.space.coords([2 * TRUE_RC]))  # never moved


def test_losses_see_shifted_shapes_that_do_not_overlap():
    x = np.linspace(0, 1, 64)
    a = np.exp(-((x - 0.3) / 0.03) ** 2)[None, :].repeat(8, 0)
    b = np.exp(-((x - 0.7) / 0.03) ** 2)[None, :].repeat(8, 0)
    c = np.exp(-((x - 0.6) / 0.03) ** 2)[None, :].repeat(8, 0)
    px = 1.0 / 64
    # the OT cost grows with the distance (≈ d² for equal shapes) even without overlap
    assert float(sinkhorn(a, b, px)) > float(sinkhorn(c, b, px)) > 0
    assert float(sinkhorn(b, b, px)) < 0.1 * float(sinkhorn(c, b, px))
    assert float(multiscale_l2(b, b)) == 0.0
    with pytest.raises(ValueError, match="unknown loss"):
        image_loss(jnp.asarray(a), jnp.asarray(b), px, {"ssim": 1.0})


def test_bad_fit_inputs_are_named_errors():
    scene = jp.make_scene("watercolor_stroke", dim=2)
    with pytest.raises(ValueError, match="unknown parameter"):
        ParamSpace.create(["solvent.visc"], around={"solvent.visc": 1.0})
    with pytest.raises(ValueError, match="bounds"):
        ParamSpace.create(["solvent.viscosity"], bounds={"solvent.viscosity": (-1.0, 1.0)})
    space = ParamSpace.create(["ink.viscosity"], around={"ink.viscosity": 1.0})
    with pytest.raises(ValueError, match="unknown material"):
        FitProblem(scene=scene, space=space, steps=5, target=np.ones((1, 8)), extent=(0, 1, -0.5, 0.5))
    space = ParamSpace.create(["solvent.viscosity"], around={"solvent.viscosity": 1.0})
    with pytest.raises(ValueError, match="target"):
        FitProblem(scene=scene, space=space, steps=5, target=np.full((1, 8), np.nan), extent=(0, 1, -0.5, 0.5))
