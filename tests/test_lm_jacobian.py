"""Levenberg–Marquardt with a finite-difference Jacobian (issue 15 item 3): on a loss that is
rough on scales below the parameters' trend, the derivative at a point measures the roughness;
central differences over a step wider than the ripples measure the trend."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxpaint.inverse.fit import ParamSpace, fd_jacobian, run_fit

TRUTH = {"paint.viscosity": 0.2, "paint.capillary_radius": 3e-8}


class RoughProblem:
    """Residuals r = (ln v − ln v*) + a sin(ω ln v) per parameter: a quadratic bowl in ln v with
    ripples of amplitude ``a`` and wavelength 2π/ω (≪ 1 in ln v)."""

    stability: dict = {}
    # what fit.compiled_on keys a problem's compiled functions by
    target, steps, layer, loss_weights, drying, film_seconds, film_tries = np.zeros(2), 0, "total", {}, None, 0, 0

    def __init__(self, ripple: float, frequency: float = 300.0):
        self.space = ParamSpace.create(tuple(TRUTH), around=TRUTH)
        self.ripple, self.frequency = ripple, frequency

    def residuals(self, u):
        lv = jnp.log(self.space.values(u))
        return (lv - jnp.log(jnp.asarray(list(TRUTH.values())))) + self.ripple * jnp.sin(self.frequency * lv)

    def jitted(self, name):
        assert name == "residuals"
        if not hasattr(self, "_residuals"):
            self._residuals = jax.jit(self.residuals)
        return self._residuals


def test_central_differences_give_the_jacobian_of_a_smooth_function_to_second_order():
    def f(u):
        return jnp.stack([u[0] ** 2, jnp.sin(u[1]), u[0] * u[1]])

    u = jnp.asarray([0.7, -0.4], jnp.float64 if jax.config.jax_enable_x64 else jnp.float32)
    exact = np.array([[1.4, 0.0], [0.0, np.cos(-0.4)], [-0.4, 0.7]])
    for h in (1e-1, 5e-2):
        J, r = fd_jacobian(f, u, h)
        np.testing.assert_allclose(r, [0.49, np.sin(-0.4), -0.28], rtol=1e-5)
        # the error of a central difference is h²/6 f‴: here at most h² on the sin column
        assert np.max(np.abs(J - exact)) < h ** 2


def test_where_one_side_is_not_finite_the_difference_is_one_sided():
    def f(u):  # undefined (a film that does not dry) beyond u0 = 1
        return jnp.where(u[0] > 1.0, jnp.nan, jnp.stack([3.0 * u[0], u[1] ** 2]))

    J, _ = fd_jacobian(f, jnp.asarray([0.95, 0.5]), 0.1)
    np.testing.assert_allclose(J[:, 0], [3.0, 0.0], rtol=1e-5)  # backward difference of the linear column
    np.testing.assert_allclose(J[:, 1], [0.0, 1.0], rtol=1e-4)
    J, _ = fd_jacobian(lambda u: jnp.full(2, jnp.nan) * u[0], jnp.asarray([0.5, 0.5]), 0.1)
    assert np.all(np.isnan(J))


@pytest.mark.parametrize("jacobian, recovers", [("fd", True), ("ad", False)])
def test_a_rough_loss_is_fitted_by_the_trend_of_central_differences_not_by_its_local_slope(jacobian, recovers):
    problem = RoughProblem(ripple=0.02)  # slope of the ripples 6× that of the bowl
    start = {k: v * 2.5 for k, v in TRUTH.items()}
    res = run_fit(problem, start, 25, method="lm", jacobian=jacobian, fd_step=0.1, uncertainty=False,
                  tolerance={"loss": 0.0, "step": 1e-6})
    error = max(abs(np.log(res.values[k] / TRUTH[k])) for k in TRUTH)
    # the ripples move the minimum by at most a/(1 − aω)... ≈ 0.02 in ln v; the start is 0.92 off
    assert (error < 0.1) == recovers, (jacobian, res.values, res.stop_reason)


def test_fd_jacobian_is_only_for_levenberg_marquardt_and_needs_a_positive_step():
    problem = RoughProblem(ripple=0.0)
    with pytest.raises(ValueError, match='method = "lm"'):
        run_fit(problem, TRUTH, 1, method="adam", jacobian="fd")
    with pytest.raises(ValueError, match="fd_step"):
        run_fit(problem, TRUTH, 1, method="lm", jacobian="fd", fd_step=0.0)
    with pytest.raises(ValueError, match="jacobian must be one of"):
        run_fit(problem, TRUTH, 1, method="lm", jacobian="secant")


def test_a_latent_deposit_parameter_on_its_bound_is_named_with_its_unit():
    from jaxpaint.inverse.fit import bound_notes

    space = ParamSpace.create(("paint.viscosity", "deposit.thickness", "deposit.level"),
                              bounds={"deposit.thickness": (1e-5, 1e-3), "deposit.level": (0.2, 0.8)},
                              around={"paint.viscosity": 0.05})
    notes = bound_notes(space, {"paint.viscosity": 0.05, "deposit.thickness": 1e-3, "deposit.level": 0.2})
    assert notes == {"paint.viscosity": None, "deposit.thickness": "at the upper search bound 0.001 m",
                     "deposit.level": "at the lower search bound 0.2"}


def test_a_checkpoint_resumes_only_the_fit_that_made_it(tmp_path):
    problem = RoughProblem(0.0)
    start = {k: 2.0 * v for k, v in TRUTH.items()}
    kw = dict(method="lm", uncertainty=False, progress=False, out_dir=tmp_path)
    run_fit(problem, start, 2, jacobian="fd", fd_step=0.1, **kw)
    for other, fragment in ((dict(jacobian="ad"), "forward-mode"), (dict(jacobian="fd", fd_step=0.2), "fd_step 0.2")):
        with pytest.raises(ValueError, match=f"checkpoint is of a fit by lm with central differences .*{fragment}"):
            run_fit(problem, start, 4, **{**kw, **other}, resume=True)
    resumed = run_fit(problem, start, 4, jacobian="fd", fd_step=0.1, resume=True, **kw)
    assert resumed.iterations > 2  # the same fit goes on from its checkpoint
