"""Scenes from a TOML file (README "Scenes from a file"): the shipped example runs from the command
line and from Python with the pigment the file asks for, and every malformed file is an error that
names the key, raised before any particle is built."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

import jaxpaint as jp
from jaxpaint.cli import main
from jaxpaint.scenes import from_file, geometry
from jaxpaint.scenes.from_file import SceneFileError, read_scene_file

ROOT = Path(__file__).resolve().parents[1]
EXAMPLE = ROOT / "examples" / "drop_on_paper.toml"


def pigment_mass(scene) -> float:
    """Σ m_i C_i over the fluid (kg; per metre of depth in 2D)."""
    f = scene.state.fluid
    return float(np.sum(np.asarray(f.mass, np.float64) * np.asarray(f.pigment, np.float64)[:, 0]))


@pytest.fixture(scope="module")
def example():
    return jp.make_scene(str(EXAMPLE))


def test_example_runs_from_the_command_line(tmp_path):
    out = tmp_path / "tmp"
    assert main(["simulate", str(EXAMPLE), "--steps", "20", "--out", str(out), "--quiet"]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["scene"] == "drop_on_paper" and summary["steps"] == 20 and summary["dim"] == 2
    assert summary["n_paper"] > 0 and "drying" in summary["image"]  # absorbent paper; the file asks to dry
    cons = summary["conservation"]
    assert cons["final"]["pigment_total_kg"] == pytest.approx(cons["initial"]["pigment_total_kg"], rel=1e-5)
    assert (out / "final.png").exists()


def test_example_from_python_has_what_the_file_says(example):
    spec = read_scene_file(EXAMPLE)
    drop = spec.shapes[0]
    scene = example
    assert scene.name == "drop_on_paper" and scene.materials == ("paint",) and scene.cfg.dim == 2
    assert scene.cfg.spacing == 0.001 and scene.cfg.features.viscosity == "explicit"
    assert float(scene.params.get("paint.capillary_radius")) == pytest.approx(1e-6)
    assert float(scene.params.get("paint.viscosity")) == pytest.approx(0.05)
    assert scene.cfg.features.absorption and scene.cfg.features.diffusion
    assert scene.default_steps == math.ceil(0.3 / scene.cfg.dt - 1e-9)  # time = 0.3 s
    assert scene.drying.volatile == ("paint",) and dict(scene.drying.settings) == {"settling_velocity": 2e-7}
    # its paper: 0.2 mm thick, porosity 0.5, one pore column per surface paper particle (50 mm / 1 mm)
    assert scene.cfg.paper_thickness == 2e-4 and scene.cfg.paper_porosity == 0.5
    pores = np.asarray(scene.state.boundary.pore_volume)
    assert np.sum(pores > 0) == 50 and pores.max() == pytest.approx(0.5 * 2e-4 * 1e-3, rel=1e-6)
    # the drop: C ρ0 V per particle (V the lattice volume, docs/model.md §1) over the disc's π r² / d_p²
    # particles, to the lattice's resolution of a disc of radius 4 d_p
    per_area = drop.pigment * 1000.0 * scene.cfg.particle_volume / scene.cfg.spacing ** 2
    assert pigment_mass(scene) == pytest.approx(per_area * math.pi * drop.geometry["radius"] ** 2, rel=0.05)
    # it falls at the file's velocity, from 2 mm above the paper
    np.testing.assert_allclose(np.asarray(scene.state.fluid.v), np.tile([0.0, -0.2], (scene.n_fluid, 1)), atol=1e-7)
    assert float(np.min(np.asarray(scene.state.fluid.x)[:, 1])) == pytest.approx(0.0025, abs=1e-6)
    res = jp.simulate(scene, 20, chunk=20, progress=False)
    assert np.all(np.isfinite(np.asarray(res.state.fluid.x)))


BLOCK_ON_A_PLATE = """
dim = 2
spacing = 0.001
steps = 10
[materials.ink]
viscosity = 0.5
[[blocks]]
material = "ink"
lower = [-0.005, 0.0]
upper = [0.005, 0.003]
pigment = 0.2
[plate]
size = [0.03]
"""


def test_a_block_on_a_plate_has_exactly_the_pigment_of_its_volume(tmp_path):
    path = tmp_path / "block.toml"
    path.write_text(BLOCK_ON_A_PLATE)
    scene = jp.make_scene(str(path))
    assert scene.n_fluid == 10 * 3 and scene.default_steps == 10
    # C ρ0 V per particle (V the lattice volume, docs/model.md §1) × the block's area / d_p²: exact
    per_area = 0.2 * 1000.0 * scene.cfg.particle_volume / 0.001 ** 2
    assert pigment_mass(scene) == pytest.approx(per_area * 0.010 * 0.003, rel=1e-6)
    assert not np.any(np.asarray(scene.state.boundary.paper))  # a plate drinks nothing
    assert not scene.cfg.features.absorption and scene.cfg.features.viscosity == "implicit"


VALID = """
dim = 2
spacing = 0.001
time = 0.1
[materials.paint]
viscosity = 0.05
[[drops]]
material = "paint"
radius = 0.003
pigment = 0.3
[paper]
size = [0.04]
"""

TANK = """
dim = 2
spacing = 0.001
[materials.water]
viscosity = 0.001
[[balls]]
material = "water"
centre = [0.01, 0.01]
radius = 0.004
[[balls]]
material = "water"
centre = [0.028, 0.01]
radius = 0.004
[tank]
lower = [0.0, 0.0]
upper = [0.03, 0.03]
"""

MALFORMED = [
    ("unknown top-level key", VALID + 'shade = "blue"\n', "shade: unknown key"),
    ("unknown material parameter", VALID.replace("viscosity = 0.05", "viscosty = 0.05"),
     "materials.paint.viscosty: unknown key; did you mean 'viscosity'"),
    ("negative radius", VALID.replace("radius = 0.003", "radius = -0.003"), "drops[0].radius: must be > 0"),
    ("missing spacing", VALID.replace("spacing = 0.001\n", ""), "spacing: missing"),
    ("wrong type", VALID.replace("spacing = 0.001", 'spacing = "1 mm"'), "spacing: must be a number"),
    ("material used but undefined", VALID.replace('material = "paint"', 'material = "ink"'),
     "drops[0].material: 'ink' is not defined under [materials]"),
    ("ball outside the tank", TANK, "balls[1]: reaches outside the tank"),
    ("bad dim", VALID.replace("dim = 2", "dim = 4"), "dim: must be 2 or 3"),
    ("TOML syntax error", VALID.replace("time = 0.1", "time = = 0.1"), "TOML syntax error"),
    ("empty scene", VALID.split("[[drops]]")[0] + "[paper]\n", "the scene has no fluid"),
    ("parameter out of range", VALID.replace("viscosity = 0.05", "viscosity = -1.0"),
     "materials.paint.viscosity: paint.viscosity = -1.0 is out of range"),
    ("velocity of the wrong length", VALID.replace("pigment = 0.3", "pigment = 0.3\nvelocity = [0.0, 0.0, -1.0]"),
     "drops[0].velocity: must be a list of 2 numbers"),
    ("pigment above one", VALID.replace("pigment = 0.3", "pigment = 1.5"), "drops[0].pigment: must be <= 1"),
    ("steps and time", VALID.replace("time = 0.1", "time = 0.1\nsteps = 10"), "steps: give steps or time"),
    ("two supports", VALID + "[tank]\nlower = [0.0, 0.0]\nupper = [0.1, 0.1]\n", "tank: a scene stands on one"),
    ("nothing to stand on", VALID.split("[paper]")[0], "needs something to stand on"),
    ("drop beyond the paper", VALID.replace("size = [0.04]", "size = [0.004]"), "drops[0]: reaches beyond the paper"),
    ("ball below the paper", VALID.replace('[[drops]]\nmaterial = "paint"\nradius',
                                           '[[balls]]\nmaterial = "paint"\ncentre = [0.0, 0.001]\nradius'),
     "balls[0]: reaches below the paper's surface"),
    ("porosity above one", VALID.replace("size = [0.04]", "size = [0.04]\nporosity = 1.5"),
     "paper.porosity: must be <= 1"),
    ("negative paper thickness", VALID.replace("size = [0.04]", "size = [0.04]\nthickness = -1e-4"),
     "paper.thickness: must be > 0"),
    ("unknown drying setting", VALID + "[drying]\nsettling_speed = 1e-7\n", "drying.settling_speed: unknown key"),
    ("bad drying value", VALID + "[drying]\nevaporation_rate = -1e-7\n", "Drying.evaporation_rate must be > 0"),
]


@pytest.fixture
def nothing_built(monkeypatch):
    """Make building any particle or scene an error, so a test shows its error came first."""
    def boom(*a, **k):
        raise AssertionError("a particle or scene was built before the error")

    for name in ("layer", "ball", "stroke", "paper"):
        monkeypatch.setattr(geometry, name, boom)
    monkeypatch.setattr(from_file, "paint_scene", boom)


@pytest.mark.parametrize("what, text, fragment", MALFORMED, ids=[m[0] for m in MALFORMED])
def test_a_malformed_scene_file_is_a_named_error_before_anything_is_built(what, text, fragment, tmp_path, nothing_built):
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(SceneFileError) as err:
        jp.make_scene(str(path))
    assert str(path) in str(err.value) and fragment in str(err.value), str(err.value)


def test_there_are_at_least_ten_malformed_scene_files():
    assert len({m[0] for m in MALFORMED}) >= 10


def test_the_syntax_error_names_its_line(tmp_path):
    path = tmp_path / "bad.toml"
    path.write_text("dim = 2\nspacing = = 0.001\n")
    with pytest.raises(SceneFileError, match=r"line 2"):
        read_scene_file(path)


def test_overlapping_shapes_are_named_before_the_scene_is_built(tmp_path, monkeypatch):
    monkeypatch.setattr(from_file, "paint_scene", lambda *a, **k: pytest.fail("the scene was built"))
    path = tmp_path / "overlap.toml"
    path.write_text(VALID.replace("[paper]", '[[blocks]]\nmaterial = "paint"\nlower = [-0.01, 0.0]\n'
                                             'upper = [0.01, 0.002]\n[paper]'))
    with pytest.raises(SceneFileError, match=r"drops\[0\] overlaps blocks\[0\]"):
        jp.make_scene(str(path))


def test_the_command_line_names_a_bad_scene_file_and_a_wrong_dim(tmp_path, capsys, nothing_built):
    path = tmp_path / "bad.toml"
    path.write_text(VALID.replace("radius = 0.003", "radius = -0.003"))
    assert main(["simulate", str(path), "--out", str(tmp_path / "o"), "--quiet"]) == 2
    assert "drops[0].radius" in capsys.readouterr().err
    assert main(["simulate", str(EXAMPLE), "--dim", "3", "--out", str(tmp_path / "o"), "--quiet"]) == 2
    assert "describes a 2D scene" in capsys.readouterr().err
    assert main(["simulate", str(tmp_path / "missing.toml"), "--out", str(tmp_path / "o"), "--quiet"]) == 2
    assert "not found" in capsys.readouterr().err


def test_the_readme_worked_example_is_the_shipped_file():
    import re

    text = (ROOT / "README.md").read_text()
    section = text.split("### Scenes from a file", 1)[1]
    block = re.search(r"```toml\n(.*?)```", section, re.S)
    assert block and block.group(1) == EXAMPLE.read_text()
