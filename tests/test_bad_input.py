"""Bad input anywhere is a clear error that names the problem (issue 6, item 5)."""

from __future__ import annotations

import math

import numpy as np
import pytest

import jaxpaint as jp
from jaxpaint.cli import main
from jaxpaint.config import Features, SimConfig
from jaxpaint.params import Materials, split_key
from jaxpaint.scene import build_scene
from jaxpaint.sph.kernels import Kernel
from jaxpaint.sph.neighbors import Grid, allocate, make_grid

WATER = {"water": {"viscosity": 1e-3}}


def _block(n=4, dim=2):
    g = np.meshgrid(*[np.arange(n) * 0.01 + 0.005] * dim, indexing="ij")
    return np.stack([a.ravel() for a in g], -1)


CASES = [
    # parameters
    ("negative viscosity", lambda: Materials.create({"w": {"viscosity": -1.0}}), "w.viscosity"),
    ("NaN surface tension", lambda: Materials.create({"w": {"surface_tension": math.nan}}), "finite"),
    ("negative capillary radius", lambda: Materials.create({"w": {"capillary_radius": -1e-6}}), "capillary_radius"),
    ("contact angle above pi", lambda: Materials.create({"w": {"contact_angle": 4.0}}), "contact_angle"),
    ("zero rest density", lambda: Materials.create({"w": {"rest_density": 0.0}}), "rest_density"),
    ("unknown parameter", lambda: Materials.create({"w": {"viscosty": 1.0}}), "viscosty"),
    ("text value", lambda: Materials.create({"w": {"viscosity": "thick"}}), "thick"),
    ("no materials", lambda: Materials.create({}), "at least one material"),
    ("bad material name", lambda: Materials.create({"my paint": {}}), "identifier"),
    ("unknown material in set", lambda: Materials.create(WATER).set("ink.viscosity", 1.0), "unknown material"),
    ("key without dot", lambda: split_key("viscosity"), "MATERIAL.PARAM"),
    ("array value in set", lambda: Materials.create(WATER).set("water.viscosity", np.ones(3)), "scalar"),
    # configuration
    ("dim 4", lambda: SimConfig(dim=4, spacing=0.01, dt=1e-3), "dim"),
    ("negative spacing", lambda: SimConfig(dim=2, spacing=-0.01, dt=1e-3), "spacing"),
    ("zero dt", lambda: SimConfig(dim=2, spacing=0.01, dt=0.0), "dt"),
    ("NaN dt", lambda: SimConfig(dim=2, spacing=0.01, dt=math.nan), "dt"),
    ("unknown kernel", lambda: SimConfig(dim=2, spacing=0.01, dt=1e-3, kernel="gauss"), "kernel"),
    ("gravity of wrong length", lambda: SimConfig(dim=3, spacing=0.01, dt=1e-3, gravity=(0.0, -9.81)), "gravity"),
    ("periodic length of wrong count", lambda: SimConfig(dim=3, spacing=0.01, dt=1e-3, periodic_length=(0.5,)),
     "periodic_length"),
    ("negative periodic length", lambda: SimConfig(dim=2, spacing=0.01, dt=1e-3, periodic_length=(-0.5, 0.0)),
     "periodic_length"),
    ("PCISPH tolerance above 1", lambda: SimConfig(dim=2, spacing=0.01, dt=1e-3, pci_tol=2.0), "pci_tol"),
    ("zero PCISPH iterations", lambda: SimConfig(dim=2, spacing=0.01, dt=1e-3, pci_iterations=0), "iteration"),
    ("unknown viscosity solver", lambda: Features(viscosity="magic"), "viscosity solver"),
    ("negative pigment count", lambda: Features(n_pigments=-1), "n_pigments"),
    ("kernel with zero support", lambda: Kernel("wendland", 2, 0.0), "support"),
    # geometry and scenes
    ("positions of wrong dimension",
     lambda: build_scene("s", SimConfig(dim=3, spacing=0.01, dt=1e-3), Materials.create(WATER), _block(),
                         np.zeros(16, np.int32)), "[n, 3]"),
    ("no fluid particles",
     lambda: build_scene("s", SimConfig(dim=2, spacing=0.01, dt=1e-3), Materials.create(WATER), np.zeros((0, 2)),
                         np.zeros(0, np.int32)), "at least one fluid particle"),
    ("NaN position",
     lambda: build_scene("s", SimConfig(dim=2, spacing=0.01, dt=1e-3), Materials.create(WATER),
                         np.full((4, 2), np.nan), np.zeros(4, np.int32)), "NaN"),
    ("material index out of range",
     lambda: build_scene("s", SimConfig(dim=2, spacing=0.01, dt=1e-3), Materials.create(WATER), _block(),
                         np.ones(16, np.int32)), "out of range"),
    ("material array of wrong length",
     lambda: build_scene("s", SimConfig(dim=2, spacing=0.01, dt=1e-3), Materials.create(WATER), _block(),
                         np.zeros(3, np.int32)), "material"),
    ("bad boundary volume mode",
     lambda: build_scene("s", SimConfig(dim=2, spacing=0.01, dt=1e-3), Materials.create(WATER), _block(),
                         np.zeros(16, np.int32), boundary_x=_block() - 1, boundary_volume="guess"), "boundary_volume"),
    ("unknown preset", lambda: jp.make_scene("watercolour_drop"), "unknown scene"),
    ("preset in 4D", lambda: jp.make_scene("dam_break", dim=4), "dim"),
    ("preset with negative spacing", lambda: jp.make_scene("dam_break", spacing=-1.0), "spacing"),
    ("preset with infinite dt", lambda: jp.make_scene("dam_break", dt=math.inf), "dt"),
    # neighbours
    ("grid with NaN bounds", lambda: make_grid([0.0, math.nan], [1.0, 1.0], 0.1), "finite"),
    ("grid with zero cell size", lambda: make_grid([0.0, 0.0], [1.0, 1.0], 0.0), "cell size"),
    ("grid with 1D bounds", lambda: make_grid([0.0], [1.0], 0.1), "length 2 or 3"),
    ("periodic length too short", lambda: make_grid([0.0, 0.0], [1.0, 1.0], 0.1, periodic_length=(0.2, 0.0)),
     "shorter than 3"),
    ("all axes periodic", lambda: Grid(origin=(0.0, 0.0), cell_size=0.1, shape=(5, 5), periodic=(True, True)),
     "non-periodic"),
    ("allocate with NaN positions",
     lambda: allocate(np.full((3, 2), np.nan), np.zeros((3, 2)), 0.1, make_grid([0, 0], [1, 1], 0.1), True), "NaN"),
    ("allocate with wrong shapes",
     lambda: allocate(np.zeros((3, 3)), np.zeros((3, 3)), 0.1, make_grid([0, 0], [1, 1], 0.1), True), "[n, 2]"),
    # running
    ("negative step count", lambda: jp.simulate(jp.make_scene("dam_break", spacing=0.0143), -1), "steps"),
    ("one frame", lambda: jp.simulate(jp.make_scene("dam_break", spacing=0.0143), 10, frames=1), "frames"),
    ("zero chunk", lambda: jp.simulate(jp.make_scene("dam_break", spacing=0.0143), 10, chunk=0), "chunk"),
    ("unknown checkpoint mode",
     lambda: jp.rollout(*(lambda s: (s.cfg, s.params, s.state))(jp.make_scene("dam_break", spacing=0.0143)), 2,
                        checkpoint="always"), "checkpoint"),
]


@pytest.mark.parametrize("what, call, fragment", CASES, ids=[c[0] for c in CASES])
def test_bad_input_raises_a_named_value_error(what, call, fragment):
    with pytest.raises(ValueError) as info:
        call()
    assert fragment.lower() in str(info.value).lower(), str(info.value)


def test_there_are_at_least_thirty_distinct_bad_inputs():
    assert len({c[0] for c in CASES}) >= 30


@pytest.mark.parametrize("argv, fragment", [
    (["simulate", "dam_break", "--steps", "-3"], "--steps"),
    (["simulate", "dam_break", "--time", "nan"], "--time"),
    (["simulate", "dam_break", "--frames", "1"], "--frames"),
    (["simulate", "dam_break", "--set", "water.viscosity"], "MATERIAL.PARAM=VALUE"),
    (["simulate", "dam_break", "--set", "water.viscosity=thick"], "not a number"),
])
def test_cli_bad_arguments_exit_with_a_message(argv, fragment, capsys, tmp_path):
    try:
        rc = main(argv + ["--out", str(tmp_path), "--quiet"])
    except SystemExit as e:  # argparse-level or --set parse errors
        rc = e.code
        err = str(e.code) if isinstance(e.code, str) else capsys.readouterr().err
    else:
        err = capsys.readouterr().err
    assert rc not in (0, None)
    assert fragment in err


def test_unstable_rollout_names_the_step_and_a_stable_dt():
    scene = jp.make_scene("dam_break", dim=2, spacing=0.0057, dt=0.02)  # 50× the CFL limit
    with pytest.raises(jp.SimulationError) as info:
        jp.simulate(scene, 200, chunk=20)
    err = info.value
    assert 0 <= err.step < 200
    assert f"step {err.step}" in str(err)
    assert err.suggested_dt < 0.02
    assert err.count >= 1
