"""Joint film fits over several scans of one paint and the prediction of scans not fitted
(issue 15 items 5–6; jaxpaint/inverse/joint_fit.py, docs/model.md §12.3 Eq. 43): the joint
residual is the members' residuals end to end, so its squared norm is the sum of the losses of
each scan fitted alone; a fit.toml with bad ``images`` or ``held_out`` is named before anything
runs; a held-out scan's loss is reported with the fitted and the start paint, by the loss the
fit itself uses, and (``held_out_own``) with its own fit alone, for scale."""

from __future__ import annotations

import json
import math
from pathlib import Path

import jax.numpy as jnp
import numpy as np
import pytest
from PIL import Image

from jaxpaint.inverse.fitdir import build_problem, read_fit_toml, run_fit_dir

pytestmark = pytest.mark.filterwarnings("ignore:photo .* reports 100 dpi")  # the synthetic scans' scale

FIT = """
[scene]
preset = "film_stroke"
from_target = true
options = { paper_thickness = 1e-4 }
[target]
images = ["a.png", "b.png"]
kind = "photo"
crop = "none"
pixels = 24
[fit]
params = ["paint.viscosity", "paint.capillary_radius"]
method = "lm"
iterations = 1
film_seconds = 200
film_tries = 120
held_out = ["c.png"]
"""

# three strokes on one 32 × 48 px canvas at 100 dpi (0.254 mm pixels, 12 × 8 mm): one grid
# shape (16 × 24 cells at pixels = 24) for every scan, so the film compiles for one shape only
BARS = {"a.png": (slice(10, 22), slice(6, 42)), "b.png": (slice(8, 26), slice(10, 30)),
        "c.png": (slice(12, 20), slice(4, 44))}


def _write(d: Path, toml: str) -> Path:
    d.mkdir(parents=True, exist_ok=True)
    (d / "fit.toml").write_text(toml)
    for name, box in BARS.items():
        img = np.full((32, 48, 3), 240, np.uint8)
        img[box] = 40
        Image.fromarray(img).save(d / name, dpi=(100, 100))
    return d


_ALONE: dict = {}  # one problem (and its compiled loss) per scan, shared by the tests


def _alone(d: Path, image: str):
    """The FilmFitProblem of ``image`` fitted on its own (a one-image fit.toml, no joint code)."""
    if image not in _ALONE:
        one = FIT.replace('images = ["a.png", "b.png"]', f'image = "{image}"').replace('held_out = ["c.png"]\n', "")
        case = _write(d / f"alone_{image[0]}", one)
        problem, start, _ = build_problem(case, read_fit_toml(case))
        assert not hasattr(problem, "members")
        _ALONE[image] = problem, start
    return _ALONE[image]


@pytest.fixture(scope="module")
def case(tmp_path_factory):
    return _write(tmp_path_factory.mktemp("joint") / "case", FIT)


def test_the_joint_residual_is_the_scans_residuals_end_to_end_and_its_norm_the_sum_of_their_losses(case):
    joint, start, _ = build_problem(case, read_fit_toml(case))
    assert joint.names == ("a.png", "b.png") and len(joint.about["members"]) == 2
    u = jnp.asarray(joint.space.coords([start[k] for k in joint.space.keys]), jnp.float32)
    r = np.asarray(joint.jitted("residuals")(u), np.float64)
    (pa, sa), (pb, sb) = _alone(case.parent, "a.png"), _alone(case.parent, "b.png")
    assert sa == sb == start
    la, lb = (float(p.jitted("loss")(u)) for p in (pa, pb))
    assert la > 0 and lb > 0 and abs(la - lb) > 1e-3 * la  # two different strokes, both off at the start
    na = np.asarray(pa.jitted("residuals")(u)).size  # compiled: b's is shared with its own fit below
    assert r.size == na + np.asarray(pb.jitted("residuals")(u)).size
    assert float(r[:na] @ r[:na]) == pytest.approx(la, rel=1e-5)  # scan a first, then scan b
    assert float(r[na:] @ r[na:]) == pytest.approx(lb, rel=1e-5)
    assert float(r @ r) == pytest.approx(la + lb, rel=1e-5)
    # the joint "image" that the Laplace std and the verdicts read: both targets, flattened
    assert joint.target.shape == joint.shape == (pa.target.size + pb.target.size,)
    assert np.array_equal(joint.target[:pa.target.size], np.asarray(pa.target, np.float64).ravel())


@pytest.mark.parametrize("change, error, fragment", [
    (('images = ["a.png", "b.png"]', "images = []"), ValueError, "at least one image"),
    (('images = ["a.png", "b.png"]', 'images = ["a.png", "nope.png"]'), FileNotFoundError, "nope.png"),
    (('images = ["a.png", "b.png"]', 'images = ["a.png", "a.png"]'), ValueError, "listed twice"),
    (('images = ["a.png", "b.png"]', 'images = ["a.png", "b.png"]\nimage = "c.png"'), ValueError, "not both"),
    (('held_out = ["c.png"]', 'held_out = "c.png"'), ValueError, r"\[fit\] held_out must list"),
    (('held_out = ["c.png"]', 'held_out = ["gone.png"]'), FileNotFoundError, "gone.png"),
    (('held_out = ["c.png"]', 'held_out = ["b.png"]'), ValueError, "also fitted"),
    (('preset = "film_stroke"\nfrom_target = true\noptions = { paper_thickness = 1e-4 }',
      'preset = "watercolor_stroke"\ndim = 3'), ValueError, "starts in the film phase"),
    (('held_out = ["c.png"]', 'held_out = ["c.png"]\nheld_out_own = "yes"'), ValueError,
     r"held_out_own must be true or false, got 'yes'"),
    (('held_out = ["c.png"]', 'held_out = ["c.png"]\nheld_out_own = 1'), ValueError,
     r"held_out_own must be true or false, got 1"),
    (('held_out = ["c.png"]', "held_out_own = true"), ValueError, "held_out_own = true needs held_out"),
    (('held_out = ["c.png"]', 'held_out = ["c.png"]\nheld_out_iterations = 5'), ValueError,
     "held_out_iterations needs held_out_own = true"),
    (('held_out = ["c.png"]', 'held_out = ["c.png"]\nheld_out_own = true\nheld_out_iterations = 0'), ValueError,
     "held_out_iterations must be a whole number"),
    (('held_out = ["c.png"]', 'held_out = ["c.png"]\nheld_out_own = true\nheld_out_iterations = 2.5'), ValueError,
     "held_out_iterations must be a whole number"),
])
def test_bad_images_or_held_out_are_named_before_anything_runs(tmp_path, change, error, fragment):
    toml = FIT.replace(*change)
    assert toml != FIT
    d = _write(tmp_path / "bad", toml)
    with pytest.raises(error, match=fragment):
        read_fit_toml(d)


def test_held_out_scans_are_reported_with_the_fitted_and_the_start_paint_by_the_fits_own_loss(case, monkeypatch):
    # the fit itself is replaced by one that ends at a known paint (twice the start viscosity, half
    # the radius), and the verdicts and figures (checked in test_film_deposit) are skipped: what is
    # tested is the report of the held-out scan, not the optimiser
    from jaxpaint.inverse import fit, fitdir
    from jaxpaint.inverse import identifiability as ident

    end = {}
    calls = []  # (problem, init, iterations, method) of each fit: the joint fit, then b's own fit

    def stub_fit(problem, init, iterations, **kw):
        k = len(calls) + 1  # the own fit ends elsewhere than the joint one (3× the viscosity), at loss 2
        calls.append((problem, dict(init), iterations, kw.get("method")))
        values = {"paint.viscosity": (k + 1) * init["paint.viscosity"],
                  "paint.capillary_radius": init["paint.capillary_radius"] / 2}
        u = np.asarray(problem.space.coords([values[k] for k in problem.space.keys]), np.float32)
        if k == 1:
            end.update(values)
        p = len(values)
        return fit.FitResult(values=values, std=dict.fromkeys(values, math.nan), correlation=np.full((p, p), np.nan),
                             loss=float(k), iterations=k, history=[], u=u, converged=False, stop_reason="budget: stub")

    monkeypatch.setattr(fit, "run_fit", stub_fit)
    monkeypatch.setattr(ident, "verdicts", lambda *a, **k: {})
    monkeypatch.setattr(fitdir, "_figures", lambda *a, **k: None)
    # fit a alone and hold b out: b's own problem (and its compiled loss) is shared with the test above
    # (and fit it on its own: held_out_own, 3 iterations, the fit's method)
    d = _write(case.parent / "held", FIT.replace('images = ["a.png", "b.png"]', 'images = ["a.png"]')
               .replace('held_out = ["c.png"]', 'held_out = ["b.png"]\nheld_out_own = true\nheld_out_iterations = 3'))
    out = run_fit_dir(d, out=str(d / "stub_results"), progress=False)
    saved = json.loads((d / "stub_results" / "params.json").read_text())
    assert saved["held_out"] == out["held_out"] and set(out["held_out"]) == {"b.png"}
    # the own fit: b's problem alone, from the start paint, with the fit's method and held_out_iterations,
    # its end values and loss reported as they came
    assert len(calls) == 2 and not hasattr(calls[1][0], "members")
    assert calls[0][1] == calls[1][1] and calls[1][2:] == (3, "lm")
    # each fitted scan's own loss at the joint optimum, beside the joint total
    assert set(saved["member_losses"]) == {"a.png"} and math.isfinite(saved["member_losses"]["a.png"])
    assert saved["member_losses"]["a.png"] > 0
    got = out["held_out"]["b.png"]
    pc, start = _alone(case.parent, "b.png")
    loss = pc.jitted("loss")
    fitted = float(loss(jnp.asarray(pc.space.coords([end[k] for k in pc.space.keys]), jnp.float32)))
    default = float(loss(jnp.asarray(pc.space.coords([start[k] for k in pc.space.keys]), jnp.float32)))
    assert math.isfinite(got["fitted_paint_loss"]) and math.isfinite(got["default_paint_loss"])
    assert abs(fitted - default) > 1e-4 * default  # the two paints dry the held-out stroke differently
    assert got["fitted_paint_loss"] == pytest.approx(fitted, rel=1e-5)
    assert got["default_paint_loss"] == pytest.approx(default, rel=1e-5)
    assert np.array_equal(np.asarray(calls[1][0].target), np.asarray(pc.target))  # b's own scan
    assert calls[1][1] == start
    assert got["own_fit_loss"] == 2.0 and got["own_fit_iterations"] == 2
    assert got["own_fit_values"] == pytest.approx({"paint.viscosity": 3 * start["paint.viscosity"],
                                                    "paint.capillary_radius": start["paint.capillary_radius"] / 2})


@pytest.mark.filterwarnings("ignore:fit did not converge")  # 2 iterations: the budget, not the tolerance
def test_a_held_out_scan_fitted_on_its_own_ends_below_the_start_paint_at_the_values_it_reports(case):
    # b's own problem (shared with the tests above) fitted alone by two Levenberg–Marquardt
    # iterations from the start paint: LM takes only steps that lower the loss, so a working own
    # fit ends below the start paint's loss (a broken one, at or above it, or NaN), and its
    # reported loss is the loss at its reported values
    from jaxpaint.inverse.joint_fit import held_out_lines, held_out_own_fits

    pb, start = _alone(case.parent, "b.png")
    loss = pb.jitted("loss")
    default = float(loss(jnp.asarray(pb.space.coords([start[k] for k in pb.space.keys]), jnp.float32)))
    said = []
    got = held_out_own_fits({"b.png": pb}, start, 2, method="lm", say=said.append)["b.png"]
    assert set(got["own_fit_values"]) == set(pb.space.keys)
    assert 1 <= got["own_fit_iterations"] <= 2
    assert got["own_fit_loss"] < default  # LM's accepted steps lower the loss (0.01765 from 0.01778 here)
    at_values = float(loss(jnp.asarray(pb.space.coords([got["own_fit_values"][k] for k in pb.space.keys]),
                                       jnp.float32)))
    assert got["own_fit_loss"] == pytest.approx(at_values, rel=1e-4)
    assert got["own_fit_values"] != pytest.approx(start)  # it moved
    assert len(said) == 1 and "b.png" in said[0] and f"{got['own_fit_loss']:.4g}" in said[0]
    line, = held_out_lines({"b.png": {"fitted_paint_loss": 0.5, "default_paint_loss": default, **got}})
    assert line.endswith(f"{got['own_fit_loss']:.4g} fitted on its own")


@pytest.mark.slow
def test_a_joint_fit_with_a_held_out_scan_runs_from_the_cli(case):
    # one Levenberg–Marquardt iteration through the whole pipeline (259 s at load 2.9-3.0 on 2 cores)
    from jaxpaint.cli import main

    assert main(["fit", str(case), "--quiet"]) == 0
    out = json.loads((case / "results" / "params.json").read_text())
    assert [m["image"] for m in out["film"]["members"]] == ["a.png", "b.png"]
    assert all(m["grid"] == [16, 24] for m in out["film"]["members"])
    assert math.isfinite(out["loss"]) and (case / "results" / "compare.png").exists()
    for k in ("paint.viscosity", "paint.capillary_radius"):
        assert out[k]["verdict"] in ("determined", "weakly determined", "not determined")
    values = [out[k]["value"] for k in ("paint.viscosity", "paint.capillary_radius")]
    (pa, _), (pb, _), (pc, _) = (_alone(case.parent, f) for f in ("a.png", "b.png", "c.png"))
    u = jnp.asarray(pa.space.coords(values), jnp.float32)
    assert out["loss"] == pytest.approx(float(pa.loss(u)) + float(pb.loss(u)), rel=1e-4)
    assert out["held_out"]["c.png"]["fitted_paint_loss"] == pytest.approx(float(pc.loss(u)), rel=1e-4)
