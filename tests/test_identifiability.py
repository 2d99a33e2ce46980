"""What an image determines (jaxpaint.inverse.identifiability): the verdict rule, and the
verdict on a parameter the image cannot see (a capillary radius over a plate that drinks nothing)."""

from __future__ import annotations

import math

import jax.numpy as jnp
import numpy as np
import pytest

from jaxpaint.inverse.fit import FitProblem, ParamSpace, differentiable, gauss_newton_std
from jaxpaint.inverse.identifiability import ROUGH as ROUGH_FACTOR
from jaxpaint.inverse.identifiability import judge, tied_to_bounds, verdicts
from jaxpaint.scenes import geometry as geo
from jaxpaint.scenes.paint import paint_scene


def test_a_clear_and_tight_parameter_is_determined():
    v = judge("paint.viscosity", 0.1, fd=0.4, ad=0.5, std=0.01, bound=None)
    assert v.verdict == "determined" and "40 %" in v.reason


def test_a_parameter_the_image_does_not_see_is_not_determined_whatever_its_std():
    v = judge("paint.capillary_radius", 1e-6, fd=0.003, ad=0.0, std=1e-9, bound=None)
    assert v.verdict == "not determined" and "0.3 %" in v.reason


def test_a_parameter_whose_neighbouring_images_are_not_finite_is_not_determined_and_says_why():
    """s_FD NaN (an image at ±0.3 in ln p was NaN: a film out of its tries) is no slope: not
    determined, the reason saying the image was not finite — never "changes nan %"."""
    v = judge("paint.viscosity", 0.1, fd=math.nan, ad=0.4, std=0.001, bound=None)
    assert v.verdict == "not determined" and "not finite" in v.reason and "nan" not in v.reason.lower()


def test_an_infinite_or_larger_than_value_std_is_not_determined():
    assert judge("k", 1.0, fd=0.5, ad=0.5, std=math.inf, bound=None).verdict == "not determined"
    assert judge("k", 1.0, fd=0.5, ad=0.5, std=1.5, bound=None).verdict == "not determined"


def test_on_a_bound_faint_loose_or_rough_is_weakly_determined():
    bound = "at the upper search bound 5 Pa·s"
    on_bound = judge("k", 5.0, fd=0.5, ad=0.5, std=0.1, bound=bound)
    assert on_bound.verdict == "weakly determined" and bound in on_bound.reason
    assert judge("k", 1.0, fd=0.05, ad=0.05, std=0.01, bound=None).verdict == "weakly determined"
    assert judge("k", 1.0, fd=0.5, ad=0.5, std=0.5, bound=None).verdict == "weakly determined"
    rough = judge("k", 1.0, fd=0.5, ad=20.0, std=0.01, bound=None)
    assert rough.verdict == "weakly determined" and "rough" in rough.reason


def test_a_parameter_traded_off_against_one_held_by_its_bound_is_only_weakly_determined():
    bound = "at the upper search bound 3e-07 m"
    found = {"paint.viscosity": judge("paint.viscosity", 0.56, fd=0.12, ad=0.12, std=0.03, bound=None),
             "paint.capillary_radius": judge("paint.capillary_radius", 3e-7, fd=0.13, ad=0.13, std=2e-8, bound=bound),
             "paint.diffusivity_weight": judge("paint.diffusivity_weight", 4e-8, fd=0.2, ad=0.2, std=1e-9, bound=None)}
    assert found["paint.viscosity"].verdict == "determined"
    rho = np.array([[1.0, 0.93, 0.1], [0.93, 1.0, -0.2], [0.1, -0.2, 1.0]])
    tied = tied_to_bounds(found, rho)
    assert tied["paint.viscosity"].verdict == "weakly determined"
    assert "paint.capillary_radius" in tied["paint.viscosity"].reason and "0.93" in tied["paint.viscosity"].reason
    assert tied["paint.diffusivity_weight"].verdict == "determined"  # |ρ| 0.2 with the bound one: untouched
    assert tied["paint.capillary_radius"] == found["paint.capillary_radius"]
    # without a bound there is nothing to trade against
    free = dict(found, **{"paint.capillary_radius": judge("paint.capillary_radius", 3e-8, fd=0.13, ad=0.13,
                                                           std=2e-9, bound=None)})
    assert tied_to_bounds(free, rho)["paint.viscosity"].verdict == "determined"


@pytest.fixture(scope="module")
def plate():
    """A block of paint on a plate that drinks nothing (absorbent=False), 30 steps, fitting μ and
    r_c at (0.1 Pa s, 3 µm), its target the image ×1.01 + 1e-3: (problem, u). Built and compiled
    once for the tests below."""
    dp = 1e-3
    x = geo.layer(2, -6 * dp, 6 * dp, 0.0, 3 * dp, dp)
    plate = geo.paper(2, -12 * dp, 12 * dp, dp)
    mat = {"viscosity": 0.1, "capillary_radius": 3e-6, "diffusivity_weight": 1e-6}
    scene = paint_scene("block_on_plate", 2, dp, 1e-3, {"paint": mat}, [(x, "paint", 0.3, 0.0)], plate, steps=1,
                        viscosity="implicit", absorbent=False,
                        fitted=("paint.viscosity", "paint.capillary_radius"))
    scene = differentiable(scene)
    keys = ("paint.viscosity", "paint.capillary_radius")
    space = ParamSpace.create(keys, around={"paint.viscosity": 0.1, "paint.capillary_radius": 3e-6})
    problem = FitProblem(scene=scene, space=space, steps=30, target=np.zeros((1, 24)),
                         extent=(-12 * dp, 12 * dp, -0.5, 0.5))
    u = jnp.asarray(space.coords([0.1, 3e-6]), jnp.float32)
    problem.target = np.asarray(problem.jitted("observe")(u)) * 1.01 + 1e-3  # a target near the image
    return problem, u


def test_the_capillary_radius_over_a_plate_is_not_determined_and_the_viscosity_is_seen(plate):
    problem, u = plate
    std, _ = gauss_newton_std(problem, u)
    found = verdicts(problem, u, std)
    rc = found["paint.capillary_radius"]
    assert rc.verdict == "not determined" and rc.sensitivity_fd == 0.0
    mu = found["paint.viscosity"]
    assert mu.sensitivity_fd > 0.01 and mu.verdict != "not determined"
    assert math.isfinite(mu.sensitivity_ad) and mu.sensitivity_ad > 0.0


def _plate_results(plate, out_dir, **fit) -> dict:
    """params.json as :func:`jaxpaint.inverse.fitdir.write_results` writes it for the plate fitted
    to μ = 0.1 Pa s ± 0.01 and r_c = 3 µm with a tight Laplace std (1 % of it, as a gradient that
    measures roughness gives); ``fit``: the result's iterations, converged and stop_reason."""
    import json
    from types import SimpleNamespace

    from jaxpaint.inverse import fitdir
    from jaxpaint.inverse.fit import FitResult

    problem, u = plate
    values = {"paint.viscosity": 0.1, "paint.capillary_radius": 3e-6}
    res = FitResult(values=values, std={"paint.viscosity": 0.01, "paint.capillary_radius": 3e-8},
                    correlation=np.eye(2), loss=1e-4, history=[], u=np.asarray(u), **fit)
    target = SimpleNamespace(source="plate", kind="density", extent=problem.extent)
    fitdir.write_results(problem, res, values, target, out_dir, 1.0)
    return json.loads((out_dir / "params.json").read_text())


def test_a_not_determined_parameter_is_reported_without_a_std(plate, tmp_path, monkeypatch, capsys):
    """Issue 15 item 1: a parameter the image does not determine is not reported as a value with
    a tight std. The plate's r_c, given a tight Laplace std (1 % of its value, as a gradient that
    measures roughness gives), is written to params.json with ``std: null``, the number kept as
    ``laplace_std_unreliable`` beside the verdict and its reason; the seen μ keeps its std. The
    console (``jaxpaint fit``) and compare.png's caption say "not determined", with no ± for r_c,
    and μ's value ± its std."""
    from jaxpaint.cli import main
    from jaxpaint.inverse import fitdir

    captions = []
    monkeypatch.setattr(fitdir, "_figures", lambda problem, res, out_dir, caption=None: captions.append(caption))
    saved = _plate_results(plate, tmp_path, iterations=1, converged=True, stop_reason="loss: test")
    rc, mu = saved["paint.capillary_radius"], saved["paint.viscosity"]
    assert rc["verdict"] == "not determined" and rc["std"] is None
    assert rc["laplace_std_unreliable"] == pytest.approx(3e-8) and rc["reason"]
    assert mu["verdict"] != "not determined" and mu["std"] == pytest.approx(0.01)
    assert "laplace_std_unreliable" not in mu
    # compare.png's caption: μ's value ± its std and verdict; r_c's value and "not determined",
    # no ± (its 3e-08 named as the Laplace std that measures nothing)
    (caption,) = captions
    (rc_caption,) = [line for line in caption.splitlines() if line.startswith("paint.capillary_radius")]
    (mu_caption,) = [line for line in caption.splitlines() if line.startswith("paint.viscosity")]
    assert rc_caption.startswith("paint.capillary_radius = 3e-06: not determined (") and "±" not in rc_caption
    assert "Laplace std (3e-08) measures nothing" in rc_caption
    assert mu_caption.startswith(f"paint.viscosity = 0.1 ± 0.01: {mu['verdict']} (")
    # the console of `jaxpaint fit` on these results
    monkeypatch.setattr(fitdir, "run_fit_dir", lambda d, **kw: saved)
    assert main(["fit", str(tmp_path), "--quiet"]) == 0
    err = capsys.readouterr().err
    (rc_line,) = [line for line in err.splitlines() if line.strip().startswith("paint.capillary_radius")]
    (mu_line,) = [line for line in err.splitlines() if line.strip().startswith("paint.viscosity")]
    assert "not determined" in rc_line and "±" not in rc_line and "unreliable" not in rc_line.split(":")[0]
    assert "± 0.01" in mu_line
    assert "did not converge" not in mu["reason"]  # this fit converged


def test_a_verdict_of_a_fit_that_did_not_converge_says_so(plate, tmp_path, monkeypatch):
    """A fit stopped by its budget away from the optimum can still see a parameter sharply where
    it stopped (the 3D drop's 100-step fit: μ "determined", std 3 % of a value 44 % off): the
    verdict's reason in params.json says the fit did not converge and the value is not the
    optimum; a not-determined parameter keeps its own reason."""
    from jaxpaint.inverse import fitdir

    monkeypatch.setattr(fitdir, "_figures", lambda *a, **k: None)
    saved = _plate_results(plate, tmp_path, iterations=20, converged=False, stop_reason="budget: 20 iterations spent")
    mu, rc = saved["paint.viscosity"], saved["paint.capillary_radius"]
    assert mu["verdict"] != "not determined" and mu["std"] == pytest.approx(0.01)
    assert "did not converge (budget: 20 iterations spent)" in mu["reason"] and "not the optimum" in mu["reason"]
    assert rc["verdict"] == "not determined" and "did not converge" not in rc["reason"]
    assert saved["converged"] is False


def test_a_rough_parameter_whose_image_change_does_not_shrink_with_the_step_is_not_determined():
    """The floor rule (judge's fd_fine): rough (AD ≫ FD) and the image changing nearly as much
    for ±0.1 as for ±0.3 in ln p is a floor, not a trend: not determined, whatever the std;
    rough but shrinking with the step stays weakly determined; without fd_fine, as before."""
    floor = judge("solvent.viscosity", 1e-3, fd=0.42, ad=2e4, std=1e-9, bound=None, fd_fine=1.08)
    assert floor.verdict == "not determined" and "floor" in floor.reason and floor.sensitivity_fd_fine == 1.08
    trend = judge("solvent.viscosity", 1e-3, fd=0.42, ad=2e4, std=1e-5, bound=None, fd_fine=0.45)
    assert trend.verdict == "weakly determined" and "rough" in trend.reason
    assert judge("k", 1.0, fd=0.42, ad=2e4, std=0.01, bound=None).verdict == "weakly determined"
    # a smooth parameter is never put to the floor test
    assert judge("k", 1.0, fd=0.42, ad=0.42, std=0.01, bound=None, fd_fine=5.0).verdict == "determined"


def test_a_smooth_image_that_turns_back_within_the_step_is_not_called_a_floor():
    """An image S(u) = u − 8u³ in u = ln p (smooth, its slope 1 at u = 0, turning back at
    u = 0.2): over ±0.3 its change is 0.6 − 0.432 = 0.168, a slope of 0.28; over ±0.1 it is
    0.2 − 0.016 = 0.184, a slope of 0.92 — 3.3× the coarse one, as a floor would be, but the
    finer slope agrees with the gradient's 1: weakly determined (rough at ±0.3), not 'not determined'."""
    v = judge("k", 1.0, fd=0.28, ad=1.0, std=0.01, bound=None, fd_fine=0.92)
    assert v.verdict == "weakly determined" and "rough" in v.reason


class _Synthetic:
    """A stand-in FitProblem whose image is a smooth function of ln a, chaotic in ln b (an O(1)
    ripple at a scale of 1/300 in ln b: the image differs by the same amount for any step above
    it) and smooth in ln c with a faint fine ripple (rough to the gradient, a trend to differences)."""

    steps, layer, loss_weights, drying, film_seconds, film_tries, normalise = 1, "total", {"l2": 1.0}, None, 0.0, 0, False

    def __init__(self):
        import jax

        self.space = ParamSpace.create(("m.viscosity", "m.capillary_radius", "m.diffusivity_weight"), bounds={"m.viscosity": (0.01, 100.0), "m.capillary_radius": (0.01, 100.0),
                                                                       "m.diffusivity_weight": (0.01, 100.0)})
        self.target = np.zeros((8, 8))
        phase = jnp.asarray(np.random.default_rng(0).uniform(0, 2 * np.pi, (8, 8)), jnp.float32)
        base = jnp.ones((8, 8), jnp.float32)

        def observe(u):
            la, lb, lc = jnp.log(self.space.values(u))
            return base * (1.0 + 0.3 * la + 0.3 * lc) + 0.2 * jnp.sin(300.0 * lb + phase) \
                + 0.002 * jnp.sin(3000.0 * lc + phase)

        self.compared = observe
        self._observe = jax.jit(observe)

    def jitted(self, name):
        return self._observe


def test_verdicts_take_the_floor_test_for_a_rough_parameter_only():
    problem = _Synthetic()
    u = jnp.asarray(problem.space.coords([1.0, 1.0, 1.0]), jnp.float32)
    found = verdicts(problem, u, {"m.viscosity": 0.01, "m.capillary_radius": 0.01, "m.diffusivity_weight": 0.01})
    assert found["m.viscosity"].verdict == "determined" and math.isnan(found["m.viscosity"].sensitivity_fd_fine)
    b = found["m.capillary_radius"]
    assert b.sensitivity_ad > ROUGH_FACTOR * b.sensitivity_fd  # the gradient sees the ripple
    assert b.verdict == "not determined" and "floor" in b.reason, b.reason
    c = found["m.diffusivity_weight"]
    assert c.sensitivity_ad > ROUGH_FACTOR * c.sensitivity_fd  # rough to the gradient too ...
    assert c.verdict == "weakly determined" and "rough" in c.reason, c.reason  # ... but a trend to differences
    assert 0.9 < c.sensitivity_fd_fine / c.sensitivity_fd < 1.1


def test_a_joint_fits_per_scan_key_keeps_the_floor_verdict():
    """scan_verdicts re-judges a scan's own key on its own image (sensitivities × |S|/|S_i|): a key
    the floor rule put at 'not determined' stays there (its fine difference is scaled too)."""
    from types import SimpleNamespace

    from jaxpaint.inverse.joint_fit import scan_verdicts

    image = np.concatenate([np.full(4, 3.0), np.full(4, 4.0)])  # |S| = 10, |S_b| = 8
    problem = SimpleNamespace(normalise=False, labels=["a", "b"],
                              members=[SimpleNamespace(target=np.zeros(4)), SimpleNamespace(target=np.zeros(4))],
                              jitted=lambda name: (lambda u: image))
    key = "deposit.width@b"
    found = {key: judge(key, 1e-3, fd=0.336, ad=1.6e4, std=1e-9, bound=None, fd_fine=0.864)}
    assert found[key].verdict == "not determined"
    out = scan_verdicts(problem, found, np.zeros(1))
    assert out[key].verdict == "not determined" and "floor" in out[key].reason
    assert out[key].sensitivity_fd_fine == pytest.approx(0.864 * 10 / 8)
