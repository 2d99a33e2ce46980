"""Fits through the film phase (issue 14): a paint is recovered from the dried image of a brush
stroke it made, and a parameter the paper cannot show is reported as not determined."""

from __future__ import annotations

import math
import warnings

import jax.numpy as jnp
import numpy as np
import pytest

from jaxpaint.bench import film as bench
from jaxpaint.film import phase
from jaxpaint.film.deposit import WATERCOLOUR_FILM
from jaxpaint.inverse.film_fit import FilmFitProblem, film_space
from jaxpaint.inverse.fit import gauss_newton_std, run_fit
from jaxpaint.inverse.identifiability import verdicts
from jaxpaint.inverse.synthetic import blur_and_noise

# a watercolour stroke (30 × 8 mm, 0.1 mm thick, bristle streaks ×(1 ± 0.5) in its load) on the
# benchmark's 80 × 60 grid at 0.5 mm, on paper that filters all the pigment it drinks and does
# not pin, 10 minutes wet to dry (wide enough for the coarse grid; the benchmark's own 2 mm
# stroke, made to be seen at 10 % per unit ln, needs its 0.25 mm grid)
PAINT = WATERCOLOUR_FILM
PAPER = dict(deposit_fraction=1.0, pinning=0.0)
WIDE = dict(width=8e-3, streaks=0.5)
TRUTH = {"paint.diffusivity_weight": PAINT["diffusivity"], "paint.viscosity": PAINT["viscosity"],
         "paint.capillary_radius": PAINT["capillary_radius"]}
START = {"paint.diffusivity_weight": 2.0 * TRUTH["paint.diffusivity_weight"],
         "paint.viscosity": 0.5 * TRUTH["paint.viscosity"],
         "paint.capillary_radius": 2.0 * TRUTH["paint.capillary_radius"]}


def problem(grid, target=None):
    paint = phase.FilmPaint(**{k: jnp.asarray(v, jnp.float32) for k, v in PAINT.items()})
    return FilmFitProblem(bench.stroke_deposit(grid, **WIDE), grid, paint, film_space(TRUTH),
                          np.zeros(grid.shape) if target is None else target)


def truth_coords(p):
    return jnp.asarray(p.space.coords([TRUTH[k] for k in p.space.keys]), jnp.float32)


@pytest.fixture(scope="module")
def stroke():
    """The stroke's dried image at the true paint with 1 % noise as the target (no blur: the
    problem has no model of a scanner's blur, and an unmodelled blur biases r_c by 16 %)."""
    grid = bench.stroke_grid(quick=True, **PAPER)
    clean = np.asarray(problem(grid).jitted("observe")(truth_coords(problem(grid))), np.float64)
    return grid, clean, blur_and_noise(clean, noise=0.01, seed=3)


def test_a_fit_from_starts_two_fold_off_recovers_diffusivity_viscosity_and_capillary_radius(stroke):
    grid, clean, target = stroke
    assert np.all(np.isfinite(clean)) and clean.max() > 0
    p = problem(grid, target)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # (stds and verdicts are asserted, not warned)
        res = run_fit(p, START, 15, method="lm", tolerance={"loss": 1e-6, "step": 1e-3})
    assert res.converged, res.stop_reason
    for k, true in TRUTH.items():
        err = res.values[k] / true - 1.0
        assert abs(err) < 0.10, (k, res.values[k], true)
        # the Laplace std covers the error (three standard deviations)
        assert math.isfinite(res.std[k]) and abs(res.values[k] - true) < 3.0 * res.std[k], (k, err, res.std[k])


def test_on_paper_that_drinks_nothing_the_capillary_radius_is_not_determined():
    grid = bench.stroke_grid(quick=True, absorption=False, wicking=False, **PAPER)
    p0 = problem(grid)
    u = truth_coords(p0)
    target = blur_and_noise(np.asarray(p0.jitted("observe")(u), np.float64), noise=0.01, seed=3)
    p = problem(grid, target)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        std, _ = gauss_newton_std(p, u)
        found = verdicts(p, u, std)
    # the image does not depend on it at all (its Jacobian column is exactly zero): std infinite
    assert std["paint.capillary_radius"] == math.inf
    assert found["paint.capillary_radius"].verdict == "not determined"
    # the paint's flow and its pigment's dispersion are still seen
    for k in ("paint.viscosity", "paint.diffusivity_weight"):
        assert found[k].verdict != "not determined", found[k]
        assert math.isfinite(std[k])


def test_a_film_fit_names_a_target_of_the_wrong_shape_and_an_unknown_parameter():
    grid = bench.stroke_grid(quick=True, **PAPER)
    with pytest.raises(ValueError, match="shape"):
        problem(grid, np.zeros((3, 4)))
    paint = phase.FilmPaint()
    with pytest.raises(ValueError, match="paint.NAME"):
        FilmFitProblem(bench.stroke_deposit(grid), grid, paint, film_space({"solvent.viscosity": 0.1}),
                       np.zeros(grid.shape))
