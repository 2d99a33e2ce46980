"""`jaxpaint fit FIT_DIR`: bad fit directories are named errors before any simulation runs."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from jaxpaint.cli import main
from jaxpaint.inverse.fitdir import read_fit_toml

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
[fit.init]
"solvent.capillary_radius" = 1e-6
"""


def _stroke_png(path: Path, paint: bool = True):
    img = np.full((40, 80, 3), 240, np.uint8)
    if paint:
        img[12:28, 10:70] = 20
    Image.fromarray(img).save(path, dpi=(400, 400))


def _fit_dir(tmp_path: Path, toml: str, image: str | None = "png") -> Path:
    d = tmp_path / "case"
    d.mkdir()
    (d / "fit.toml").write_text(toml)
    if image == "png":
        _stroke_png(d / "target.png")
    elif image == "blank":
        _stroke_png(d / "target.png", paint=False)
    elif image == "corrupt":
        (d / "target.png").write_bytes(b"\x89PNG\r\n\x1a\n" + b"not really a png" * 10)
    return d


@pytest.mark.parametrize("toml, image, fragment", [
    (GOOD.replace('iterations = 2', 'iterations = 2\nlearning_rate = 0.1'), "png", "learning_rate"),
    (GOOD.replace('[scene]', '[scene]\ncolour = "red"'), "png", "colour"),
    (GOOD, None, "target.png"),
    (GOOD, "corrupt", "target.png"),
    (GOOD.replace('crop = "none"', 'crop = "auto"'), "blank", "no paint"),
    (GOOD.replace('"solvent.capillary_radius"]', '"solvent.capilary_radius"]').replace(
        '"solvent.capillary_radius" = 1e-6', ''), "png", "capilary_radius"),
    (GOOD + '[fit.bounds]\n"solvent.capillary_radius" = [-1.0, 1.0]\n', "png", "lower"),
    (GOOD.replace("iterations = 2", "iterations = 0"), "png", "iterations"),
    (GOOD.replace('[fit]', '[fitting]'), "png", "fitting"),
    ("this is = not [toml", "png", "TOML"),
    (GOOD.replace("iterations = 2", "iterations = 2\nloss = { ssim = 1.0 }"), "png", "ssim"),
    (GOOD.replace("iterations = 2", "iterations = 2\nloss = { spectrum = -1.0 }"), "png", "spectrum"),
    (GOOD.replace("iterations = 2", 'iterations = 2\nmethod = "newton"'), "png", "newton"),
    (GOOD.replace("iterations = 2", "iterations = 2\nloss = { spectrum = 1.0 }"), "png", "3D"),
    (GOOD.replace("iterations = 2", "iterations = 2\ndrying = { settling_velocity = 1e-7 }"), "png", 'layer = "dried"'),
    (GOOD.replace("iterations = 2", 'iterations = 2\nlayer = "dried"\ndrying = { setling = 1.0 }'), "png", "setling"),
    (GOOD.replace("iterations = 2", 'iterations = 2\nlayer = "dry"'), "png", "'dry'"),
    (GOOD.replace("iterations = 2", "iterations = 2\nfilm_seconds = 600"), "png", 'film_seconds needs layer = "film"'),
    (GOOD.replace("iterations = 2", 'iterations = 2\nlayer = "film"\nfilm_seconds = -1'), "png", "film_seconds"),
    (GOOD.replace("iterations = 2", 'iterations = 2\njacobian = "fd"'), "png", 'needs method = "lm"'),
    (GOOD.replace("iterations = 2", 'iterations = 2\nmethod = "lm"\njacobian = "secant"'), "png", "'secant'"),
    (GOOD.replace("iterations = 2", 'iterations = 2\nmethod = "lm"\nfd_step = 0.1'), "png", 'fd_step needs jacobian'),
    (GOOD.replace("iterations = 2", 'iterations = 2\nmethod = "lm"\njacobian = "fd"\nfd_step = 0'), "png", "fd_step"),
])
def test_bad_fit_directory_is_a_named_error(tmp_path, capsys, toml, image, fragment):
    d = _fit_dir(tmp_path, toml, image)
    rc = main(["fit", str(d), "--quiet"])
    assert rc == 2
    assert fragment in capsys.readouterr().err


TYPO_IN_PARAMS = GOOD.replace('params = ["solvent.capillary_radius"]', 'params = ["solvent.capilary_radius"]')
TYPO_IN_MATERIAL = GOOD.replace('params = ["solvent.capillary_radius"]', 'params = ["solvnt.capillary_radius"]')


@pytest.mark.parametrize("toml, fragments", [
    # a misspelt fitted parameter whose correct spelling has a [fit.init] entry: named in params
    (TYPO_IN_PARAMS, ["[fit] params", "'solvent.capilary_radius'", "did you mean 'solvent.capillary_radius'"]),
    (TYPO_IN_MATERIAL, ["[fit] params", "'solvnt.capillary_radius'", "no material 'solvnt'",
                        "did you mean 'solvent.capillary_radius'"]),
    (GOOD.replace('params = ["solvent.capillary_radius"]', 'params = ["solvent.capillary_radius", "solvent.capillary_radius"]'),
     ["listed twice"]),
    (GOOD.replace('params = ["solvent.capillary_radius"]', 'params = []'), ["at least one"]),
    (GOOD + '[fit.bounds]\n"binder.capillary_radius" = [1e-8, 1e-4]\n', ["[fit.bounds] binder.capillary_radius",
                                                                         "not among the fitted params"]),
    (GOOD + '[fit.bounds]\n"solvent.capillary_radius" = [1e-8]\n', ["[fit.bounds] solvent.capillary_radius"]),
    (GOOD.replace('"solvent.capillary_radius" = 1e-6', '"solvent.capillary_radius" = -1e-6'), ["[fit.init]", "-1e-06"]),
    (GOOD.replace("iterations = 2", "iterations = 2\nlr = -0.1"), ["[fit] lr", "-0.1"]),
    (GOOD.replace("iterations = 2", "iterations = 2\nclip = 'big'"), ["[fit] clip", "'big'"]),
    (GOOD.replace("iterations = 2", "iterations = 2\nstarts = 0"), ["[fit] starts"]),
    (GOOD.replace("iterations = 2", "iterations = 2.5"), ["[fit] iterations", "integer"]),
    (GOOD.replace("iterations = 2", 'iterations = 2\nlayer = "dry"'), ["layer", "'dry'"]),
    (GOOD.replace("iterations = 2", 'iterations = 2\nlayer = "dried"\ndrying = { setling = 1.0 }'),
     ["[fit] drying", "'setling'", "did you mean 'settling_velocity'"]),
    (GOOD.replace("iterations = 2", 'iterations = 2\nlayer = "dried"\ndrying = { steps = 1.5 }'),
     ["[fit] drying steps", "integer"]),
    (GOOD.replace("iterations = 2", "iterations = 2\nloss = { spectrum = 1.0 }"), ["3D"]),
    (GOOD.replace("steps = 5", "steps = 0"), ["[scene] steps"]),
    (GOOD.replace("dim = 2", "dim = 4"), ["[scene] dim", "4"]),
    (GOOD.replace("dim = 2", "dim = 2\nspacing = '1 mm'"), ["[scene] spacing", "'1 mm'"]),
    (GOOD.replace("dim = 2", "dim = 2\nfrom_target = 1"), ["from_target"]),
    (GOOD.replace("dim = 2", 'dim = 2\nviscosity = "semi"'), ["[scene] viscosity", "'semi'", "implicit"]),
    (GOOD.replace("dim = 2", "dim = 2\noptions = 3"), ["[scene]", "options must be a table"]),
    (GOOD.replace('preset = "watercolor_stroke"', 'preset = "watercolour_stroke"'),
     ["'watercolour_stroke'", "did you mean 'watercolor_stroke'"]),
    (GOOD.replace('kind = "photo"', 'kinds = "photo"'), ["[target]", "'kinds'", "did you mean 'kind'"]),
    (GOOD.replace('image = "target.png"', 'image = "elsewhere.png"'), ["[target] image", "elsewhere.png"]),
    (GOOD.replace('crop = "none"', 'crop = "none"\npixels = 0'), ["[target] pixels"]),
])
def test_fit_toml_errors_are_named_before_anything_is_built(tmp_path, capsys, monkeypatch, toml, fragments):
    """Every fit.toml key and value is checked by read_fit_toml, before the target is read or a
    scene built: the builders are replaced by ones that fail the test if called."""
    import jaxpaint.inverse.fitdir as fitdir
    import jaxpaint.scenes as scenes

    built = []
    monkeypatch.setattr(fitdir, "build_problem", lambda *a, **k: built.append("problem"))
    monkeypatch.setattr(scenes, "make_scene", lambda *a, **k: built.append("scene"))
    d = _fit_dir(tmp_path, toml)
    rc = main(["fit", str(d), "--quiet"])
    err = capsys.readouterr().err
    assert rc == 2, err
    for fragment in fragments:
        assert fragment in err
    if not any("[fit.init]" in f for f in fragments):
        assert "[fit.init]" not in err  # a misspelling in params is not blamed on [fit.init]
    assert built == []


def test_a_good_fit_toml_passes_validation_and_misspelt_option_is_named(tmp_path, capsys):
    d = _fit_dir(tmp_path, GOOD)
    assert read_fit_toml(d)["fit"]["params"] == ["solvent.capillary_radius"]
    # [scene] options are the preset's keywords: the builder names an unknown one before building
    (tmp_path / "b").mkdir()
    bad = _fit_dir(tmp_path / "b", GOOD.replace("dim = 2", "dim = 2\noptions = { lenght = 0.01 }"))
    assert main(["fit", str(bad), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "[scene] options" in err and "lenght" in err


def test_missing_fit_toml_is_a_named_error(tmp_path, capsys):
    rc = main(["fit", str(tmp_path), "--quiet"])
    assert rc == 2
    assert "fit.toml" in capsys.readouterr().err


def test_good_fit_toml_parses():
    import tomllib

    assert tomllib.loads(GOOD)["fit"]["iterations"] == 2


def test_shipped_fit_cases_are_valid():
    root = Path(__file__).resolve().parents[1] / "fits"
    cases = sorted(p.parent for p in root.glob("*/fit.toml"))
    assert len(cases) >= 4
    assert any("spectrum" in read_fit_toml(c)["fit"].get("loss", {}) for c in cases)  # a wash fitted on statistics
    for c in cases:
        cfg = read_fit_toml(c)
        for image in cfg["target"].get("images", [cfg["target"].get("image")]):  # a joint fit names several
            assert (c / image).exists()
        assert (c / "LICENSE").exists()


def test_a_fit_on_the_dried_paper_takes_its_drying_settings_from_fit_toml(tmp_path):
    from jaxpaint.inverse.fitdir import build_problem

    toml = GOOD.replace("iterations = 2", 'iterations = 2\nlayer = "dried"\ndrying = { settling_velocity = 3e-7 }')
    d = _fit_dir(tmp_path, toml)
    problem, start, _ = build_problem(d, read_fit_toml(d))
    drying, volatile = problem.drying
    assert problem.layer == "dried" and float(drying.settling_velocity) == pytest.approx(3e-7)
    assert volatile == (1.0, 1.0)  # watercolor_stroke: binder and solvent both evaporate



VISCOUS = GOOD.replace('params = ["solvent.capillary_radius"]', 'params = ["binder.viscosity"]').replace(
    '"solvent.capillary_radius" = 1e-6', '"binder.viscosity" = 0.05\n[fit.bounds]\n"binder.viscosity" = [1e-3, 10.0]')


def _explicit_limit(scene) -> float:
    """docs/model.md §6: explicit viscosity is stable for μ ≤ 0.125 ρ0 h²/Δt (Pa s)."""
    return 0.125 * float(np.min(np.asarray(scene.params.rest_density))) * scene.cfg.support ** 2 / scene.cfg.dt


@pytest.fixture(scope="module")
def explicit_fit(tmp_path_factory):
    """The 2D stroke fit of ``binder.viscosity`` with ``[scene] viscosity = "explicit"``, built
    once: (fit dir, problem, start, target, the warnings its build gave)."""
    import warnings

    from jaxpaint.inverse.fitdir import build_problem

    d = _fit_dir(tmp_path_factory.mktemp("explicit"), VISCOUS.replace("dim = 2", 'dim = 2\nviscosity = "explicit"'))
    with warnings.catch_warnings(record=True) as rec:
        warnings.simplefilter("always")
        problem, start, target = build_problem(d, read_fit_toml(d))
    return d, problem, start, target, rec


def test_a_fit_runs_implicit_viscosity_unless_told_and_explicit_is_cut_at_its_limit(tmp_path, explicit_fit):
    """By default a fit's scene solves viscosity implicitly (no Δt bound: the range [1e-3, 10]
    stays); ``[scene] viscosity = "explicit"`` keeps the preset's explicit solve and cuts the
    range at μ = 0.125 ρ0 h²/Δt (0.56 Pa s for the 2D stroke at 1 mm) with a named warning."""
    from jaxpaint.inverse.fit import StabilityLimitWarning
    from jaxpaint.inverse.fitdir import build_problem

    d = _fit_dir(tmp_path, VISCOUS)
    problem, _, _ = build_problem(d, read_fit_toml(d))
    assert problem.scene.cfg.features.viscosity == "implicit"
    assert (problem.space.lower, problem.space.upper) == ((1e-3,), (10.0,)) and problem.stability == {}
    _, explicit, _, _, rec = explicit_fit
    assert any(isinstance(w.message, StabilityLimitWarning) and "explicit-viscosity stability limit 0.56 Pa s"
               in str(w.message) for w in rec)
    assert explicit.scene.cfg.features.viscosity == "explicit"
    limit = _explicit_limit(explicit.scene)
    assert explicit.space.lower == (1e-3,) and explicit.space.upper[0] == pytest.approx(limit, rel=1e-5)
    assert explicit.space.upper[0] <= limit


def test_params_json_names_the_bound_a_fit_ends_on(explicit_fit, monkeypatch):
    """A result on the explicit limit (0.555 Pa s, within 5 % of 0.56) and one inside: params.json
    keeps each parameter's search range and names the bound ("bound"), with the limit and the
    solver; a value on a bound is an AtBoundWarning (what the console shows)."""
    import json
    import warnings

    from jaxpaint.inverse import fitdir
    from jaxpaint.inverse.fit import AtBoundWarning, FitResult

    d, problem, start, target, _ = explicit_fit
    monkeypatch.setattr(fitdir, "_figures", lambda *a, **k: None)  # the figures are not what is tested

    def written(value, out):
        res = FitResult(values={"binder.viscosity": value}, std={"binder.viscosity": 0.01}, correlation=np.ones((1, 1)),
                        loss=1.0, iterations=1, history=[], u=problem.space.coords([value]))
        fitdir.write_results(problem, res, start, target, out, 1.0)
        return json.loads((out / "params.json").read_text())

    with pytest.warns(AtBoundWarning, match="binder.viscosity = 0.555 ends at the explicit-viscosity stability limit"):
        out = written(0.555, d / "on")
    mu = out["binder.viscosity"]
    assert mu["bound"].startswith("at the explicit-viscosity stability limit 0.56 Pa s")
    assert mu["bounds"] == [1e-3, pytest.approx(_explicit_limit(problem.scene), rel=1e-5)]
    assert [lim["name"] for lim in out["stability_limits"]["binder.viscosity"]] == ["explicit-viscosity stability limit"]
    assert out["viscosity_solver"] == "explicit"
    # and its verdict says so: a value on a stability limit is never simply "determined"
    assert mu["verdict"] in ("weakly determined", "not determined") and mu["sensitivity_fd"] is not None
    if mu["verdict"] == "weakly determined":
        assert "ends at the explicit-viscosity stability limit" in mu["reason"]
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        inside = written(0.1, d / "inside")
    assert inside["binder.viscosity"]["bound"] is None
    assert inside["binder.viscosity"]["verdict"] in ("determined", "weakly determined", "not determined")
    assert "ends at" not in inside["binder.viscosity"]["reason"]
    with pytest.warns(AtBoundWarning, match="lower search bound 0.001 Pa s"):
        assert written(1.02e-3, d / "low")["binder.viscosity"]["bound"] == "at the lower search bound 0.001 Pa s"
