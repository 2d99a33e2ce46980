"""The command-line contract of docs/design.md and the README's pasted example."""

from __future__ import annotations

import json
import re
import warnings
from pathlib import Path

import numpy as np
import pytest

from jaxpaint.cli import main

ROOT = Path(__file__).resolve().parents[1]


def test_simulate_writes_the_documented_files(tmp_path):
    out = tmp_path / "run"
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        rc = main(["simulate", "dam_break", "--dim", "2", "--spacing", "0.0057", "--steps", "30", "--frames", "3",
                   "--animation", "mp4", "--set", "water.viscosity=0.002", "--out", str(out), "--quiet"])
    assert rc == 0
    # the MP4 is written without a fork() that JAX warns would deadlock
    assert not [w for w in caught if "fork" in str(w.message)], [str(w.message) for w in caught]
    assert (out / "rollout.mp4").read_bytes()[4:8] == b"ftyp"
    summary = json.loads((out / "summary.json").read_text())
    for key in ("scene", "dim", "n_fluid", "n_boundary", "dt", "steps", "simulated_time", "simulation_wall_time",
                "compile_time", "command_wall_time", "params", "conservation"):
        assert key in summary, key
    # the whole command's time is the sum of its parts and holds the simulation's, which holds its compilation
    parts = summary["command_wall_time_parts"]
    assert summary["command_wall_time"] == pytest.approx(sum(parts.values()), rel=1e-9)
    assert parts["simulation"] == summary["simulation_wall_time"] >= summary["compile_time"] > 0
    assert summary["command_wall_time"] > summary["simulation_wall_time"]
    assert summary["steps"] == 30 and summary["dim"] == 2
    assert (summary["pressure_solver"], summary["wall_pressure"]) == ("pcisph", "single")  # the solve that ran
    assert summary["params"]["water.viscosity"] == pytest.approx(0.002)
    assert summary["simulated_time"] == pytest.approx(30 * summary["dt"], rel=1e-5)
    state = np.load(out / "state.npz")
    n = summary["n_fluid"]
    assert state["x"].shape == (n, 2) and state["v"].shape == (n, 2)
    for key in ("mass", "material", "rho", "pigment", "absorbed_fraction", "paper_x", "paper_pigment",
                "absorbed_mass"):
        assert key in state.files, key
    assert (out / "state0.npz").exists()
    frames = np.load(out / "frames.npz")
    assert frames["x"].shape == (3, n, 2)
    assert frames["t"][0] == 0.0 and frames["t"][-1] == pytest.approx(summary["simulated_time"], rel=1e-5)
    cons = summary["conservation"]
    assert cons["final"]["total_liquid_mass_kg"] == pytest.approx(cons["initial"]["total_liquid_mass_kg"], rel=1e-6)


@pytest.mark.parametrize("argv, message", [
    (["simulate", "no_such_scene"], "unknown scene"),
    (["simulate", "dam_break", "--set", "water.viscosity=-1"], "out of range"),
    (["simulate", "dam_break", "--set", "ink.viscosity=1"], "unknown material"),
    (["simulate", "dam_break", "--set", "water.viscosty=1"], "unknown parameter"),
    (["simulate", "dam_break", "--dt", "-0.1"], "dt must be"),
    (["simulate", "dam_break", "--spacing", "0"], "spacing must be"),
    (["simulate", "dam_break", "--relief", "-1"], "relief must be"),
])
def test_simulate_rejects_bad_input_with_a_named_error(argv, message, capsys, tmp_path):
    rc = main(argv + ["--out", str(tmp_path), "--quiet"])
    assert rc == 2
    assert message in capsys.readouterr().err


def test_readme_python_example_runs_when_pasted(tmp_path):
    import subprocess
    import sys

    text = (ROOT / "README.md").read_text()
    block = re.search(r"```python\n(.*?)```", text, re.S)
    assert block, "README has no python example"
    code = block.group(1)
    assert len(code.strip().splitlines()) <= 12, "the README example should stay about ten lines"
    # pasted into a fresh interpreter, in an empty directory
    proc = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stderr[-3000:]
    png = tmp_path / "drop.png"
    from PIL import Image

    with Image.open(png) as im:
        arr = np.asarray(im.convert("RGB"), dtype=float)
    assert arr.shape[0] > 32 and arr.std() > 1.0  # a picture with paint in it, not blank paper
    shape, sens = proc.stdout.strip().split(")", 1)
    assert float(sens) > 0  # a larger capillary radius absorbs more (Eqs. 9-10: K grows with r_c)


@pytest.mark.parametrize("argv, message", [
    (["no_such_scene"], "unknown scene"),
    (["dam_break", "--set", "water.viscosty=1"], "unknown parameter 'viscosty'"),
    (["dam_break", "--set", "ink.viscosity=1"], "unknown material 'ink'"),
    (["dam_break", "--set", "water.viscosity=-1"], "out of range"),
    (["dam_break", "--set", "water.viscosity=thick"], "not a number"),
    (["dam_break", "--steps", "0"], "--steps must be >= 1"),
    (["dam_break", "--steps", "-3"], "--steps must be >= 1"),
    (["dam_break", "--time", "0"], "--time must be a positive"),
    (["dam_break", "--chunk", "0"], "--chunk must be >= 1"),
    (["dam_break", "--resolution", "0"], "--resolution must be"),
    (["dam_break", "--frames", "1"], "--frames must be at least 2"),
    (["dam_break", "--dry-set", "settling_velocity=1e-7"], "does not dry"),
    (["dam_break", "--drying", "on", "--dry-set", "settling_speed=1e-7"], "unknown setting(s) ['settling_speed']"),
    (["watercolor_drop", "--dry-set", "steps=1.5"], "--dry-set steps: '1.5' is not a whole number"),
    (["watercolor_drop", "--dry-set", "evaporation_rate=-1"], "Drying.evaporation_rate must be > 0"),
    (["watercolor_drop", "--drying", "off", "--dry-set", "granulation=0.5"], "no effect with --drying off"),
    (["watercolor_drop", "--set", "binder.viscosity=-2"], "out of range"),
    (["watercolor_drop", "--film-tries", "10"], "--film-tries sets the tries of the film phase after the run: give "
                                                "--film SECONDS too"),
    (["watercolor_drop", "--film", "60", "--film-tries", "0"], "--film-tries must be >= 1"),
])
def test_simulate_checks_every_argument_before_building_the_scene(argv, message, capsys, tmp_path, monkeypatch):
    from dataclasses import replace

    from jaxpaint.scenes import registry

    def boom(**kw):
        raise AssertionError("the scene was built before its arguments were checked")

    for name in ("dam_break", "watercolor_drop"):
        monkeypatch.setitem(registry.PRESETS, name, replace(registry.PRESETS[name], build=boom))
    rc = main(["simulate", *argv, "--out", str(tmp_path), "--quiet"])
    assert rc == 2
    assert message in capsys.readouterr().err


def test_a_film_after_the_run_out_of_its_film_tries_names_the_option(tmp_path, capsys):
    """simulate --film 600 --film-tries 3 after a 2-step 2D drop: 3 film tries from Δt = 1 ms
    reach at most 7 ms of the 600 s, so the film phase stops with exit 3 and an error naming the
    3 tries and the simulate option that raises them (--film-tries), not the Python keyword
    max_tries; summary.json is not written."""
    out = tmp_path / "run"
    rc = main(["simulate", "watercolor_drop", "--steps", "2", "--film", "600", "--film-tries", "3",
               "--drying", "off", "--out", str(out), "--quiet"])
    err = capsys.readouterr().err
    assert rc == 3, err
    assert "in 3 tries" in err and "raise --film-tries" in err and "max_tries" not in err
    assert (out / "state.npz").exists() and not (out / "summary.json").exists()


def test_simulate_help_lists_every_scene(capsys):
    from jaxpaint.scenes import preset_names

    with pytest.raises(SystemExit) as done:
        main(["simulate", "--help"])
    assert done.value.code == 0
    text = " ".join(capsys.readouterr().out.split())  # argparse wraps the help
    assert len(preset_names()) >= 12 and "..." not in text
    for name in preset_names():
        assert name in text, name
    assert "NAME.toml" in text


def test_the_mit_licence_of_pyproject_is_in_the_repository():
    import tomllib

    assert tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["license"] == {"text": "MIT"}
    text = (ROOT / "LICENSE").read_text()
    assert text.startswith("MIT License") and "Copyright (c) 2026 the jaxpaint developers" in text
