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
])
def test_bad_fit_directory_is_a_named_error(tmp_path, capsys, toml, image, fragment):
    d = _fit_dir(tmp_path, toml, image)
    rc = main(["fit", str(d), "--quiet"])
    assert rc == 2
    assert fragment in capsys.readouterr().err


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
        assert (c / cfg["target"]["image"]).exists()
        assert (c / "LICENSE").exists()


def test_a_fit_on_the_dried_paper_takes_its_drying_settings_from_fit_toml(tmp_path):
    from jaxpaint.inverse.fitdir import build_problem

    toml = GOOD.replace("iterations = 2", 'iterations = 2\nlayer = "dried"\ndrying = { settling_velocity = 3e-7 }')
    d = _fit_dir(tmp_path, toml)
    problem, start, _ = build_problem(d, read_fit_toml(d))
    drying, volatile = problem.drying
    assert problem.layer == "dried" and float(drying.settling_velocity) == pytest.approx(3e-7)
    assert volatile == (1.0, 1.0)  # watercolor_stroke: binder and solvent both evaporate
