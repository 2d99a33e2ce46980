"""The inverse layer: gradients of the image loss, recovery of known parameters, resuming."""

from __future__ import annotations

import json
from dataclasses import replace

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxpaint as jp
from jaxpaint.inverse.fit import FitProblem, ParamSpace, differentiable, run_fit, sized_for
from jaxpaint.inverse.synthetic import recovery_problem
from jaxpaint.scenes.fitting import TRUTH as RECOVERY_TRUTH
from jaxpaint.scenes.fitting import recovery_scene
from jaxpaint.inverse.losses import image_loss, multiscale_l2, sinkhorn



@pytest.fixture(scope="module")
def x64():
    jax.config.update("jax_enable_x64", True)
    yield
    jax.config.update("jax_enable_x64", False)


KEYS = ("paint.diffusivity_weight", "paint.viscosity", "paint.capillary_radius")  # ω_D, ν, r_c


START = {"paint.diffusivity_weight": 2.0, "paint.viscosity": 0.5, "paint.capillary_radius": 2.0}  # × truth
INIT = {k: START[k] * RECOVERY_TRUTH[k] for k in KEYS}


@pytest.fixture(scope="module")
def recovery(x64):
    """The recovery scene (jaxpaint.scenes.fitting) at 100 steps, lists sized once."""
    return sized_for(differentiable(recovery_scene()), 100)


@pytest.fixture(scope="module")
def clean(recovery):
    """One clean-target problem shared by the tests below (each compiled function once)."""
    return recovery_problem(KEYS, scene=recovery, start=INIT)


def test_recovery_scene_loss_is_smooth_and_unimodal_in_each_parameter(clean):
    """The diagnosis of the rugged loss, kept as a test: along each parameter (others at the
    truth) the 100-step loss rises monotonically away from the truth on both sides over 0.5×–2×
    (15 samples). (Before the lists were sized, the paper list overflowed from step 5 and the loss along r_c
    went up and down 9 times in 40 samples over 0.8×–1×.)"""
    problem, truth = clean
    f = problem.jitted("loss")
    u_true = problem.space.coords([truth[k] for k in KEYS])
    facs = np.exp(np.linspace(np.log(0.5), np.log(2.0), 15))
    for i, k in enumerate(KEYS):
        losses = []
        for fac in facs:
            v = np.array([truth[kk] for kk in KEYS])
            v[i] *= fac
            losses.append(float(f(jnp.asarray(problem.space.coords(v)))))
        losses = np.array(losses)
        below, above = losses[facs < 1], losses[facs > 1]
        assert np.all(np.diff(below) < 0), (k, losses)  # falls towards the truth
        assert np.all(np.diff(above) > 0), (k, losses)  # rises away from it
        assert float(f(jnp.asarray(u_true))) < 1e-20


def test_loss_gradient_matches_finite_differences_over_100_steps(clean):
    """d loss/d u for each of ω_D, ν, r_c (float64, 100 steps, away from the optimum: every
    parameter 1.5× off) against central differences with e = 1e-4 in u (a factor 1.0002 in the
    value)."""
    problem, truth = clean
    u = jnp.asarray(problem.space.coords([1.5 * truth[k] for k in KEYS]))
    g = np.asarray(problem.jitted("value_and_grad")(u)[1])
    f = problem.jitted("loss")
    e = 1e-4
    for i, k in enumerate(KEYS):
        du = jnp.zeros(3).at[i].set(e)
        fd = float((f(u + du) - f(u - du)) / (2 * e))
        assert np.isfinite(g[i]) and abs(g[i]) > 0, k
        assert g[i] == pytest.approx(fd, rel=1e-3), k


def test_recovery_of_three_parameters_from_a_clean_target(clean):
    """ω_D, ν, r_c fitted back (Levenberg–Marquardt) from a start 2× off in each (ν low, the
    others high) to within 5 %, from a target the simulation made at the truth."""
    problem, truth = clean
    res = run_fit(problem, INIT, 30, method="lm", uncertainty=False)
    for k in KEYS:
        assert res.values[k] == pytest.approx(truth[k], rel=0.05), (k, res.values[k] / truth[k])
    assert res.loss < 1e-3 * res.history[0]["loss"]


def test_recovery_with_noise_and_blur_is_within_15_percent_and_covered_by_the_std(recovery):
    """Target blurred by [¼, ½, ¼] and 5 % Gaussian noise (σ = 0.05 × max, per pixel of a
    band photographed over 4 rows, averaged over the rows as a 2D fit does): every parameter
    within 15 % and within 2 Gauss–Newton standard deviations of the truth."""
    problem, truth = recovery_problem(KEYS, scene=recovery, pixels=128, rows=4, noise=0.05, blur=True, seed=0,
                                      start=INIT)
    res = run_fit(problem, INIT, 30, method="lm")
    for k in KEYS:
        err = res.values[k] - truth[k]
        assert abs(err) < 0.15 * truth[k], (k, res.values[k] / truth[k])
        assert 0 < res.std[k] < truth[k], (k, res.std[k])
        assert abs(err) <= 2.0 * res.std[k], (k, err / res.std[k])


def test_levenberg_marquardt_fit_interrupted_and_resumed_equals_a_straight_run(clean, tmp_path):
    problem, _ = clean
    init = INIT
    straight = run_fit(problem, init, 4, method="lm", out_dir=tmp_path / "a", uncertainty=False)
    part = run_fit(problem, init, 4, method="lm", out_dir=tmp_path / "b", uncertainty=False, stop_after=2)
    assert part.iterations == 2 and len((tmp_path / "b" / "history.jsonl").read_text().splitlines()) == 2
    resumed = run_fit(problem, init, 4, method="lm", out_dir=tmp_path / "b", resume=True, uncertainty=False)
    np.testing.assert_array_equal(resumed.u, straight.u)
    assert [h["loss"] for h in resumed.history] == [h["loss"] for h in straight.history]
    assert straight.history[-1]["loss"] < straight.history[0]["loss"]


def test_rollout_with_overflowing_lists_gives_nan_loss_not_a_wrong_image(x64):
    """A fit's rollout cannot re-run with larger lists; if a list overflows the loss is NaN
    (rejected by run_fit) instead of an image with pairs silently missing."""
    scene = differentiable(recovery_scene())
    assert scene.cfg.boundary_neighbors.capacity < 40
    small = replace(scene, cfg=replace(scene.cfg, boundary_neighbors=replace(scene.cfg.boundary_neighbors,
                                                                               capacity=2)))
    small = small.with_state(jp.scene.fresh_state(small.cfg, scene.state.fluid, scene.state.boundary, 1,
                                                  scene.state.fluid.x.dtype))
    space = ParamSpace.create(["paint.viscosity"], around={"paint.viscosity": 0.1})
    p = FitProblem(scene=small, space=space, steps=5, target=np.ones((1, 16)), extent=(-0.02, 0.02, -0.5, 0.5),
                   size_lists=False)
    assert np.isnan(float(p.loss(jnp.zeros(1))))
    sized = FitProblem(scene=small, space=space, steps=5, target=np.ones((1, 16)), extent=(-0.02, 0.02, -0.5, 0.5))
    assert sized.scene.cfg.boundary_neighbors.capacity > 2
    assert np.isfinite(float(sized.loss(jnp.zeros(1))))


def test_interrupted_and_resumed_fit_equals_a_straight_run(clean, tmp_path):
    """Adam: 3 iterations, stop, resume to 6 = 6 straight (optimiser state restored)."""
    problem, _ = clean
    straight = run_fit(problem, INIT, 6, lr=0.1, out_dir=tmp_path / "a", uncertainty=False)
    run_fit(problem, INIT, 6, lr=0.1, out_dir=tmp_path / "b", uncertainty=False, stop_after=3)
    lines = (tmp_path / "b" / "history.jsonl").read_text().splitlines()
    assert len(lines) == 3  # what was done is on disk
    resumed = run_fit(problem, INIT, 6, lr=0.1, out_dir=tmp_path / "b", resume=True, uncertainty=False)
    np.testing.assert_allclose(resumed.u, straight.u, rtol=1e-12)
    assert len((tmp_path / "b" / "history.jsonl").read_text().splitlines()) == 6
    assert json.loads(lines[0])["loss"] == pytest.approx(straight.history[0]["loss"], rel=1e-12)
    assert not np.allclose(straight.u, problem.space.coords([INIT[k] for k in KEYS]))  # it moved


def test_nan_loss_is_rejected_and_learning_rate_halved(recovery):
    space = ParamSpace.create(["paint.capillary_radius"], around={"paint.capillary_radius": 6e-5})
    bad = FitProblem(scene=recovery, space=space, steps=5, target=np.ones((2, 16)), extent=(-0.02, 0.02, -0.5, 0.5),
                     layer="layers", size_lists=False)
    bad.loss = lambda u: jnp.nan * jnp.sum(u)  # a loss that is always NaN
    res = run_fit(bad, {"paint.capillary_radius": 6e-5}, 3, lr=0.1, uncertainty=False)
    assert all(h["rejected"] for h in res.history)
    assert [h["lr"] for h in res.history] == pytest.approx([0.1, 0.05, 0.025])
    np.testing.assert_allclose(res.u, space.coords([6e-5]))  # never moved


def test_losses_see_shifted_shapes_that_do_not_overlap():
    x = np.linspace(0, 1, 64)
    a = np.exp(-((x - 0.3) / 0.03) ** 2)[None, :].repeat(8, 0)
    b = np.exp(-((x - 0.7) / 0.03) ** 2)[None, :].repeat(8, 0)
    c = np.exp(-((x - 0.6) / 0.03) ** 2)[None, :].repeat(8, 0)
    px = 1.0 / 64
    a, b, c = (v.astype(np.float32) for v in (a, b, c))  # float32, as fits run: no underflow far apart
    # the OT cost grows with the distance (≈ d² for equal shapes) even without overlap
    assert float(sinkhorn(a, b, px)) > float(sinkhorn(c, b, px)) > 0
    assert float(sinkhorn(a, b, px)) == pytest.approx(0.4 ** 2, rel=0.05)
    assert float(sinkhorn(c, b, px)) == pytest.approx(0.1 ** 2, rel=0.1)
    assert bool(jnp.all(jnp.isfinite(jax.grad(lambda s: sinkhorn(s, jnp.asarray(b), px))(jnp.asarray(a)))))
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


def _texture(n, corr, seed):
    """A positive random texture with correlation length ``corr`` pixels (Gaussian-filtered noise)."""
    rng = np.random.default_rng(seed)
    f = np.fft.fft2(rng.standard_normal((n, n)))
    k = np.fft.fftfreq(n)
    g = np.exp(-0.5 * (2 * np.pi * corr) ** 2 * (k[:, None] ** 2 + k[None, :] ** 2))
    x = np.real(np.fft.ifft2(f * g))
    return 1.0 + 0.3 * x / x.std()


def test_spectrum_and_edge_losses_compare_statistics_not_pixels():
    from jaxpaint.inverse.losses import radial_spectrum, residuals, spectrum_bins, spectrum_loss

    px = 1e-3
    a, b = _texture(32, 2.0, 0), _texture(32, 2.0, 1)  # same statistics, different pixels
    c = _texture(32, 5.0, 2)  # coarser texture
    big = _texture(128, 2.0, 3)  # a larger target with a's statistics: compared tile by tile
    s_ab, s_ac = float(spectrum_loss(jnp.asarray(a), b, px)), float(spectrum_loss(jnp.asarray(a), c, px))
    assert s_ac > 5 * s_ab
    assert float(spectrum_loss(jnp.asarray(a), big, px)) < 0.5 * s_ac
    assert float(spectrum_loss(jnp.asarray(a), a, px)) == pytest.approx(0.0, abs=1e-9)  # float32 round-off
    # a coarser texture has relatively more power at low frequency
    e = spectrum_bins((32, 32), px)
    pa, pc = np.asarray(radial_spectrum(a, px, e)), np.asarray(radial_spectrum(c, px, e))
    assert pc[0] / pc[-1] > pa[0] / pa[-1]
    # edge profile: a tide line (the dark side's first pixel row along the median contour made
    # 1.5× darker) raises the profile's first dark-side bin and nothing on the light side
    from jaxpaint.inverse.losses import _signed_distance, edge_bins, edge_profile

    w = {"spectrum": 1.0, "edge": 1.0}
    sd = np.asarray(_signed_distance(a > np.median(a), px))
    rim = a.copy()
    rim[(sd >= 0) & (sd < px)] *= 1.5
    eb = edge_bins(px)
    pa, pr = np.asarray(edge_profile(a, px, eb)), np.asarray(edge_profile(rim, px, eb))
    first_dark = int(np.searchsorted(eb, 0.0, side="right")) - 1
    assert pr[first_dark] > pa[first_dark] * 1.2
    assert float(image_loss(jnp.asarray(rim), a, px, {"edge": 1.0})) > 0
    assert float(image_loss(jnp.asarray(a), a, px, {"edge": 1.0})) == pytest.approx(0.0, abs=1e-9)
    # residual vector: |r|² is the loss; gradients are finite
    r = residuals(jnp.asarray(a), big, px, w)
    assert float(jnp.sum(r * r)) == pytest.approx(float(image_loss(jnp.asarray(a), big, px, w)), rel=1e-6)
    g = jax.grad(lambda s: image_loss(s, big, px, w))(jnp.asarray(a))
    assert np.all(np.isfinite(np.asarray(g))) and float(jnp.max(jnp.abs(g))) > 0
    # pixel terms refuse a target of another shape
    with pytest.raises(ValueError, match="grid"):
        image_loss(jnp.asarray(a), big, px, {"l2": 1.0, "spectrum": 1.0})


def test_a_parameter_the_image_does_not_see_gets_infinite_std(recovery):
    """A parameter with exactly no effect on the image (the recovery scene compiles no
    elasticity stage, so paint.elasticity changes nothing — as a capillary radius too small for
    any particle to reach the absorbed-fraction window within the rollout, the stroke fits'
    r_c = 1e-7 m over 40 steps) is undetermined: Gauss–Newton reports std = inf and NaN
    correlations, not the 0 that the pseudo-inverse of a zero column gives."""
    from jaxpaint.inverse.fit import gauss_newton_std

    keys = ("paint.viscosity", "paint.elasticity")
    problem, truth = recovery_problem(keys, scene=recovery, steps=100, pixels=32, noise=0.02, seed=1,
                                      start={"paint.viscosity": 0.1, "paint.elasticity": 1.0})
    u = jnp.asarray(problem.space.coords([0.12, 1.0]))
    std, corr = gauss_newton_std(problem, u)
    assert std["paint.elasticity"] == np.inf
    assert np.isfinite(std["paint.viscosity"]) and std["paint.viscosity"] > 0
    assert np.isnan(corr[0, 1]) and np.isnan(corr[1, 0])


def test_dried_observation_is_differentiable_and_matches_finite_differences(recovery):
    """layer = "dried" (the paper after evaporation, jaxpaint.film.drying) compared with a
    target rendered the same way: d loss/d u against central differences (float64)."""
    problem, truth = recovery_problem(KEYS, scene=recovery, start=INIT, layer="dried")
    assert problem.drying is not None
    u_truth = jnp.asarray(problem.space.coords([truth[k] for k in KEYS]))
    assert float(problem.jitted("loss")(u_truth)) == pytest.approx(0.0, abs=1e-20)  # its own target
    u = jnp.asarray(problem.space.coords([1.5 * truth[k] for k in KEYS]))
    loss, g = problem.jitted("value_and_grad")(u)
    assert float(loss) > 0
    f = problem.jitted("loss")
    e = 1e-4
    for i, k in enumerate(KEYS):
        du = jnp.zeros(3).at[i].set(e)
        fd = float((f(u + du) - f(u - du)) / (2 * e))
        assert np.isfinite(float(g[i])), k
        assert float(g[i]) == pytest.approx(fd, rel=1e-3, abs=1e-6 * abs(float(loss))), k
    # the dried image differs from the undried one: drying moved pigment
    wet = observe_state_total(problem, u)
    assert not np.allclose(np.asarray(problem.jitted("observe")(u)), wet, rtol=1e-3)


def observe_state_total(problem, u):
    from jaxpaint.inverse.fit import observe_state

    state, _ = jp.rollout(problem.scene.cfg, problem.params_at(u), problem.scene.state, problem.steps)
    return np.asarray(observe_state(state, problem.extent, problem.shape, problem.radius, "total"))


# --- stability limits and bounds (issue 13 item 4) ------------------------------------------


def _explicit_viscous_limit(scene) -> float:
    """μ at which docs/model.md §6's explicit-viscosity bound 0.125 ρ0 h²/μ equals the scene's Δt
    (Pa s), written out here from the equation."""
    rho0 = float(np.min(np.asarray(scene.params.rest_density)))
    return 0.125 * rho0 * scene.cfg.support ** 2 / scene.cfg.dt


def test_an_explicit_scene_never_searches_an_unstable_viscosity(recovery):
    """The recovery band runs explicit viscosity (Δt = 0.892 ms, h = 2 mm: μ ≤ 0.560 Pa s); a
    search range [1e-2, 10] Pa s is cut at that limit with a StabilityLimitWarning naming it, so
    no value the fit can reach (the whole sigmoid range) is above it. The other parameters keep
    their ranges (their bounds stay far from Δt), and the lower end (above the wicking limit
    5.1e-3 Pa s, D_w ∝ 1/μ) is untouched."""
    from jaxpaint.inverse.fit import StabilityLimitWarning

    assert recovery.cfg.features.viscosity == "explicit"
    limit = _explicit_viscous_limit(recovery)
    assert 0.5 < limit < 0.6
    keys = ("paint.diffusivity_weight", "paint.viscosity")
    space = ParamSpace.create(keys, bounds={"paint.diffusivity_weight": (1e-6, 1e-4), "paint.viscosity": (1e-2, 10.0)})
    with pytest.warns(StabilityLimitWarning, match=r"paint\.viscosity.*explicit-viscosity stability limit 0\.56 Pa s"):
        p = FitProblem(scene=recovery, space=space, steps=5, target=np.ones((2, 16)), extent=(-0.02, 0.02, -0.5, 0.5),
                       layer="layers", size_lists=False)
    lo, hi = p.space.lower[1], p.space.upper[1]
    assert lo == 1e-2 and hi <= limit and hi == pytest.approx(limit, rel=1e-5)
    assert p.space.lower[0] == 1e-6 and p.space.upper[0] == 1e-4
    reachable = np.asarray(p.space.values(jnp.stack([jnp.full(2, 40.0), jnp.full(2, -40.0)])))[:, 1]
    assert reachable.max() <= limit
    upper = [lim for lim in p.stability["paint.viscosity"] if lim.side == "upper"]
    assert [lim.bound for lim in upper] == ["viscous"]


def test_implicit_viscosity_keeps_the_search_range_and_a_range_with_no_stable_value_is_an_error(recovery):
    """Implicit viscosity has no Δt bound: the same range stays [1e-2, 10] with no warning. A
    range that lies wholly above the explicit limit is a named error."""
    import warnings

    from jaxpaint.inverse.fit import with_viscosity

    space = ParamSpace.create(["paint.viscosity"], bounds={"paint.viscosity": (1e-2, 10.0)})
    implicit = with_viscosity(recovery, "implicit")
    assert implicit.cfg.features.viscosity == "implicit"
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        p = FitProblem(scene=implicit, space=space, steps=5, target=np.ones((2, 16)), extent=(-0.02, 0.02, -0.5, 0.5),
                       layer="layers", size_lists=False)
    assert (p.space.lower, p.space.upper) == ((1e-2,), (10.0,)) and p.stability == {}
    above = ParamSpace.create(["paint.viscosity"], bounds={"paint.viscosity": (1.0, 10.0)})
    with pytest.raises(ValueError, match="every value in the search range.*explicit-viscosity stability limit"):
        FitProblem(scene=recovery, space=above, steps=5, target=np.ones((2, 16)), extent=(-0.02, 0.02, -0.5, 0.5),
                   layer="layers", size_lists=False)


def test_a_fit_that_ends_on_a_bound_says_so_by_name(recovery):
    """A loss that falls without end toward large μ and small r_c (ω_D has an interior minimum):
    Adam drives μ onto the explicit stability limit and r_c onto the lower search bound; the
    result names both (FitResult.bound, an AtBoundWarning each) and leaves ω_D unnamed."""
    from jaxpaint.inverse.fit import AtBoundWarning

    space = ParamSpace.create(KEYS, bounds={"paint.diffusivity_weight": (1e-6, 1e-4), "paint.viscosity": (1e-2, 10.0),
                                            "paint.capillary_radius": (1e-7, 1e-4)})
    with pytest.warns(UserWarning):
        p = FitProblem(scene=recovery, space=space, steps=5, target=np.ones((2, 16)), extent=(-0.02, 0.02, -0.5, 0.5),
                       layer="layers", size_lists=False)

    def loss(u):  # no simulation: the shape of the loss is all this test needs
        w, mu, rc = jnp.log(p.space.values(u))
        return (w - np.log(1e-5)) ** 2 - mu + rc

    p.loss = loss
    with pytest.warns(AtBoundWarning) as rec:
        res = run_fit(p, {"paint.diffusivity_weight": 3e-5, "paint.viscosity": 0.05, "paint.capillary_radius": 1e-5},
                      40, lr=0.5, uncertainty=False, tolerance={"loss": 0.0, "step": 0.0})  # all 40 steps
    limit = _explicit_viscous_limit(recovery)
    assert res.values["paint.viscosity"] == pytest.approx(limit, rel=0.05)
    assert res.bound["paint.viscosity"].startswith("at the explicit-viscosity stability limit 0.56 Pa s")
    assert res.bound["paint.capillary_radius"] == "at the lower search bound 1e-07 m"
    assert res.bound["paint.diffusivity_weight"] is None
    assert res.values["paint.diffusivity_weight"] == pytest.approx(1e-5, rel=0.1)
    named = " ".join(str(w.message) for w in rec)
    assert "paint.viscosity" in named and "paint.capillary_radius" in named and "diffusivity" not in named


def test_a_non_finite_jacobian_gives_nan_std_not_a_crash(recovery):
    """Where the image's derivative is NaN (a stage whose gradient is not finite), the
    Gauss–Newton std is NaN for every parameter, not an SVD error that loses the fit."""
    from jaxpaint.inverse.fit import gauss_newton_std

    space = ParamSpace.create(["paint.viscosity"], bounds={"paint.viscosity": (1e-2, 1.0)})
    with pytest.warns(UserWarning):
        p = FitProblem(scene=recovery, space=space, steps=2, target=np.ones((2, 16)), extent=(-0.02, 0.02, -0.5, 0.5),
                       layer="layers", size_lists=False)
    p.compared = lambda u: jnp.sqrt(-jnp.ones((2, 16)) * p.space.values(u)[0])  # NaN image and derivative
    std, corr = gauss_newton_std(p, jnp.zeros(1))
    assert np.isnan(std["paint.viscosity"]) and np.all(np.isnan(corr))
