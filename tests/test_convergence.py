"""Fits that converge, or say they did not (issue 15, item 2): ``[fit] iterations`` is a budget and
``[fit] tolerance`` says when a fit has converged (relative loss change, step length in u,
gradient norm).

One cheap problem is shared by every fit here: the recovery band (jaxpaint.scenes.fitting) at
20 steps, its viscosity fitted back from 2× the truth to the band's own image (float32).
"""

from __future__ import annotations

import json
import math
import warnings
from types import SimpleNamespace

import jax.numpy as jnp
import numpy as np
import pytest

from jaxpaint.cli import main
from jaxpaint.inverse.fit import NotConvergedWarning, Tolerance, differentiable, run_fit, sized_for
from jaxpaint.inverse.synthetic import recovery_problem
from jaxpaint.scenes.fitting import TRUTH, recovery_scene

KEY = "paint.viscosity"
STEPS = 20
BUDGET = 15


@pytest.fixture(scope="module")
def viscosity_fit():
    """(problem, truth, start): the 20-step recovery band, its viscosity started 2× high."""
    scene = sized_for(differentiable(recovery_scene()), STEPS)
    problem, truth = recovery_problem([KEY], scene=scene, steps=STEPS, pixels=32, start={KEY: 2 * TRUTH[KEY]})
    return problem, truth, {KEY: 2 * truth[KEY]}


def _fit(problem, start, tolerance, budget=BUDGET, **kw):
    """run_fit with the warnings it gives: (result, [warning categories])."""
    with warnings.catch_warnings(record=True) as rec:
        warnings.simplefilter("always")
        res = run_fit(problem, start, budget, uncertainty=False, tolerance=tolerance, **kw)
    return res, [w.category for w in rec]


def _relative_changes(losses):
    return [abs(b - a) / abs(a) for a, b in zip(losses[:-1], losses[1:])]


def test_a_fit_meeting_a_loose_loss_tolerance_stops_early_and_says_so(viscosity_fit):
    """Levenberg–Marquardt with tolerance loss = 1e-3 (the others off): it stops before the
    budget, at the first iteration whose last step changed the loss by ≤ 0.1 % (relative), with
    converged = True, a stop reason naming "loss", no NotConvergedWarning, and the final loss
    that of the returned parameters."""
    problem, truth, start = viscosity_fit
    res, warned = _fit(problem, start, {"loss": 1e-3, "step": 0.0}, method="lm")
    assert res.converged and res.stop_reason.startswith("loss:"), res.stop_reason
    assert NotConvergedWarning not in warned
    assert 1 <= res.iterations < BUDGET and len(res.history) == res.iterations
    losses = [h["loss"] for h in res.history] + [res.loss]
    changes = _relative_changes(losses)
    assert changes[-1] <= 1e-3 and all(c > 1e-3 for c in changes[:-1]), changes  # the first one met
    r = np.asarray(problem.jitted("residuals")(jnp.asarray(res.u)), np.float64)
    assert res.loss == pytest.approx(float(r @ r), rel=1e-6)
    assert res.values[KEY] == pytest.approx(truth[KEY], rel=0.05)  # and there it has converged


def test_a_fit_meeting_a_loose_step_tolerance_stops_at_the_first_short_step(viscosity_fit):
    """Adam (lr 0.2) with tolerance step = 0.05 in u (the others off): it stops after the first
    step no longer than 0.05, named "step"; the recorded step is the distance in u between the
    last recorded point and the returned one."""
    problem, _, start = viscosity_fit
    res, warned = _fit(problem, start, {"loss": 0.0, "step": 0.05}, lr=0.2)
    assert res.converged and res.stop_reason.startswith("step:"), res.stop_reason
    assert NotConvergedWarning not in warned and res.iterations < BUDGET
    steps = [h["step"] for h in res.history]
    assert steps[-1] <= 0.05 and all(s > 0.05 for s in steps[:-1]), steps
    last_u = problem.space.coords([res.history[-1]["params"][KEY]])
    assert float(np.max(np.abs(res.u - last_u))) == pytest.approx(steps[-1], rel=1e-3, abs=1e-6)


def test_a_fit_meeting_a_gradient_tolerance_stops_where_the_gradient_is_that_small(viscosity_fit):
    """Levenberg–Marquardt with tolerance gradient = 1e-6 (loss units per unit u; the others off):
    it stops, named "gradient", where the reverse-mode gradient of the loss is ≤ 1e-6, having
    passed only larger ones."""
    problem, _, start = viscosity_fit
    res, _ = _fit(problem, start, {"loss": 0.0, "step": 0.0, "gradient": 1e-6}, method="lm")
    assert res.converged and res.stop_reason.startswith("gradient:"), res.stop_reason
    assert all(h["grad_norm"] > 1e-6 for h in res.history)
    g = np.asarray(problem.jitted("value_and_grad")(jnp.asarray(res.u))[1])
    assert float(np.linalg.norm(g)) <= 1e-6 * 1.01


def test_an_interrupted_and_resumed_fit_stops_where_a_straight_one_does(viscosity_fit, tmp_path):
    """Adam with tolerance step = 0.05: stopped after 3 iterations and resumed, it converges at
    the same iteration, point and loss, for the same reason, as a straight run."""
    problem, _, start = viscosity_fit
    tol = {"loss": 0.0, "step": 0.05}
    straight, _ = _fit(problem, start, tol, lr=0.2, out_dir=tmp_path / "a")
    part, warned = _fit(problem, start, tol, lr=0.2, out_dir=tmp_path / "b", stop_after=3)
    assert (part.iterations, part.converged) == (3, False) and NotConvergedWarning not in warned
    resumed, _ = _fit(problem, start, tol, lr=0.2, out_dir=tmp_path / "b", resume=True)
    assert straight.converged and straight.iterations > 3
    assert (resumed.iterations, resumed.converged, resumed.stop_reason) == \
        (straight.iterations, True, straight.stop_reason)
    np.testing.assert_array_equal(resumed.u, straight.u)
    assert resumed.loss == straight.loss
    assert len((tmp_path / "b" / "history.jsonl").read_text().splitlines()) == straight.iterations


@pytest.fixture(scope="module")
def not_converged(viscosity_fit, tmp_path_factory):
    """A 2-iteration Adam fit with a tolerance it cannot meet (1e-12 on loss and step), its
    warnings, and the results write_results wrote: (result, warning categories, out dir)."""
    from jaxpaint.inverse.fitdir import write_results

    problem, _, start = viscosity_fit
    res, warned = _fit(problem, start, {"loss": 1e-12, "step": 1e-12}, budget=2, lr=0.2)
    out = tmp_path_factory.mktemp("not_converged")
    target = SimpleNamespace(source="recovery band at the truth", kind="density", extent=problem.extent)
    write_results(problem, res, start, target, out, 1.0)
    return res, warned, out


def test_a_fit_that_spends_its_budget_first_warns_and_writes_converged_false(not_converged):
    res, warned, out = not_converged
    assert NotConvergedWarning in warned
    assert not res.converged and res.iterations == 2 and res.stop_reason.startswith("budget:")
    written = json.loads((out / "params.json").read_text())
    assert written["converged"] is False and written["stop_reason"] == res.stop_reason
    assert written["iterations"] == 2 and (out / "loss.png").exists()


def test_loss_png_marks_the_final_loss_after_the_last_iteration(not_converged, tmp_path):
    """The loss figure ends at the final loss (the returned parameters', after the last step:
    history holds the losses before each step), drawn as its own marked point."""
    from jaxpaint.inverse.fitdir import _loss_figure

    res, _, _ = not_converged
    assert math.isfinite(res.loss) and res.loss < res.history[-1]["loss"]  # not already a point of the curve
    fig = _loss_figure(res, tmp_path)
    lines = {ln.get_label(): ln for ln in fig.axes[0].get_lines()}
    final = [ln for label, ln in lines.items() if label.startswith("final")]
    assert len(final) == 1 and final[0].get_marker() not in ("", "None")
    np.testing.assert_allclose(final[0].get_xdata(), [res.iterations])
    np.testing.assert_allclose(final[0].get_ydata(), [res.loss])
    assert list(lines["iteration"].get_xdata()) == [0, 1]


def test_the_fit_console_summary_says_a_fit_did_not_converge(not_converged, monkeypatch, capsys, tmp_path):
    """``jaxpaint fit`` prints the stop reason of params.json, and "NOT CONVERGED" when the budget
    ran out first (the fit itself is replaced by the results written above)."""
    import jaxpaint.inverse.fitdir as fitdir

    _, _, out = not_converged
    written = json.loads((out / "params.json").read_text())
    monkeypatch.setattr(fitdir, "run_fit_dir", lambda *a, **k: written)
    assert main(["fit", str(tmp_path), "--quiet"]) == 0
    err = capsys.readouterr().err
    assert "NOT CONVERGED" in err and written["stop_reason"] in err
    monkeypatch.setattr(fitdir, "run_fit_dir", lambda *a, **k: dict(written, converged=True,
                                                                     stop_reason="loss: relative change 1e-05"))
    assert main(["fit", str(tmp_path), "--quiet"]) == 0
    err = capsys.readouterr().err
    assert "converged: loss: relative change 1e-05" in err and "NOT CONVERGED" not in err


GOOD = """
[scene]
preset = "watercolor_stroke"
dim = 2
steps = 5
[target]
image = "target.png"
kind = "photo"
crop = "none"
[fit]
params = ["solvent.capillary_radius"]
iterations = 2
"""


@pytest.mark.parametrize("tolerance, fragments", [
    ("{ los = 1e-4 }", ["[fit] tolerance", "'los'", "did you mean 'loss'"]),
    ("{ loss = 1e-4, gradient_norm = 1.0 }", ["[fit] tolerance", "'gradient_norm'", "did you mean 'gradient'"]),
    ("{ loss = -1e-4 }", ["[fit] tolerance loss", ">= 0", "-0.0001"]),
    ("{ step = 'tight' }", ["[fit] tolerance step", "'tight'"]),
    ("{ gradient = true }", ["[fit] tolerance gradient", "True"]),
    ("{ step = nan }", ["[fit] tolerance step", "nan"]),
    ("1e-4", ["[fit]", "tolerance must be a table"]),
])
def test_bad_tolerance_keys_and_values_are_named_before_anything_is_built(tmp_path, capsys, monkeypatch,
                                                                         tolerance, fragments):
    import jaxpaint.inverse.fitdir as fitdir
    import jaxpaint.scenes as scenes

    built = []
    monkeypatch.setattr(fitdir, "build_problem", lambda *a, **k: built.append("problem"))
    monkeypatch.setattr(scenes, "make_scene", lambda *a, **k: built.append("scene"))
    (tmp_path / "fit.toml").write_text(GOOD + f"tolerance = {tolerance}\n")
    (tmp_path / "target.png").write_bytes(b"")  # never read: the error comes first
    assert main(["fit", str(tmp_path), "--quiet"]) == 2
    err = capsys.readouterr().err
    for fragment in fragments:
        assert fragment in err, err
    assert built == []


def test_a_good_tolerance_table_passes_and_unset_criteria_keep_their_defaults(tmp_path):
    from jaxpaint.inverse.fitdir import read_fit_toml

    (tmp_path / "fit.toml").write_text(GOOD + "tolerance = { loss = 1e-3, gradient = 0 }\n")
    (tmp_path / "target.png").write_bytes(b"")
    tol = Tolerance.create(read_fit_toml(tmp_path)["fit"]["tolerance"])
    assert (tol.loss, tol.step, tol.gradient) == (1e-3, 1e-4, 0.0)
    assert Tolerance.create(None) == Tolerance(loss=1e-4, step=1e-4, gradient=0.0)


def test_bad_tolerances_given_to_run_fit_are_named_errors():
    with pytest.raises(ValueError, match="tolerance loss"):
        Tolerance(loss=-1.0)
    with pytest.raises(ValueError, match="tolerance step"):
        Tolerance(step=math.inf)
    with pytest.raises(ValueError, match="'steps'"):
        Tolerance.create({"steps": 1e-3})
