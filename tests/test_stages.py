"""The stage interface, the failure enumeration and the one set of time-step limits (issue 12).

- A new physical stage is one class on :class:`jaxpaint.physics.Stage`: the drag stage below is
  defined here, in the test, with no edit anywhere else, and runs inside ``step``.
- A rollout that breaks a limit raises at the boundary with the failure named
  (``rollout(..., throw=True)``), or carries it as data (``throw=False``).
- The adaptive controller, the blow-up message and ``bench stability`` read the same Δt bounds.
"""

from __future__ import annotations

import math
from dataclasses import replace
from typing import ClassVar

import equinox as eqx
import jax
import numpy as np
import pytest

import jaxpaint as jp
from jaxpaint.config import Features, SimConfig
from jaxpaint.failure import Failure
from jaxpaint.physics import PHASES, STAGES, Stage, stages_for
from jaxpaint.scene import build_scene
from jaxpaint.timestep import dt_bounds, suggested_dt

DP = 0.01


class LinearDrag(Stage):
    """A demonstration stage: a drag a = −k v (k in 1/s) on every fluid particle, with its own Δt bound 1/k."""

    phase: ClassVar[str] = "force"
    name: ClassVar[str] = "drag"
    rate: float = eqx.field(static=True, default=5.0)

    def __call__(self, ctx, update):
        return eqx.tree_at(lambda u: u.accel, update, update.accel - self.rate * ctx.fluid.v)

    def dt_bounds(self, cfg, params):
        return {"drag": 1.0 / self.rate}


def _lone_particles(cfg: SimConfig, v0=(1.0, 0.5)):
    """Four particles farther apart than the kernel support, no walls, no gravity: no pair forces."""
    x = np.array([[0.0, 0.0], [0.1, 0.0], [0.0, 0.1], [0.1, 0.1]])
    params = jp.Materials.create({"water": {"viscosity": 1e-3}})
    return build_scene("lone", cfg, params, x, np.zeros(4, np.int32), v=np.tile(v0, (4, 1)))


@pytest.fixture(scope="module")
def free_cfg():
    return SimConfig(dim=2, spacing=DP, dt=1e-3, gravity=(0.0, 0.0))


def test_a_stage_defined_in_a_test_runs_inside_step(free_cfg):
    drag = LinearDrag(rate=5.0)
    cfg = replace(free_cfg, extra_stages=(drag,))
    names = [type(s).__name__ for s in stages_for(cfg)]
    # forces first (the built-in explicit viscosity, then the extra stage), then the pressure solve
    assert names == ["ExplicitViscosity", "LinearDrag", "PCISPH"]
    scene = _lone_particles(cfg)
    steps = 40
    final, _ = jp.rollout(scene.cfg, scene.params, scene.state, steps)
    expected = np.array([1.0, 0.5]) * (1.0 - 5.0 * cfg.dt) ** steps  # explicit Euler of dv/dt = −k v
    np.testing.assert_allclose(np.asarray(final.fluid.v), np.tile(expected, (4, 1)), rtol=1e-5)
    # without the stage nothing slows the lone particles down
    plain, _ = jp.rollout(replace(scene.cfg, extra_stages=()), scene.params, scene.state, steps)
    np.testing.assert_allclose(np.asarray(plain.fluid.v), np.tile([1.0, 0.5], (4, 1)), rtol=1e-6)
    # the stage's own bound enters the one set of Δt limits
    assert dt_bounds(cfg, scene.params)["drag"] == pytest.approx(0.2)
    assert "drag" not in dt_bounds(free_cfg, scene.params)


def test_extra_stages_must_be_stages(free_cfg):
    with pytest.raises(TypeError, match="extra_stages"):
        replace(free_cfg, extra_stages=(lambda ctx, u: u,))


def test_each_builtin_stage_is_compiled_only_where_needed(free_cfg):
    plain = {type(s).__name__ for s in stages_for(free_cfg)}
    assert plain == {"ExplicitViscosity", "PCISPH"}
    full = replace(free_cfg, features=Features(viscosity="implicit", elastic=True, diffusion=True, absorption=True,
                                               n_pigments=1))
    names = [type(s).__name__ for s in stages_for(full)]
    assert names == ["Elasticity", "ImplicitViscosity", "PCISPH", "Diffusion", "Absorption"]
    assert all(s.phase in PHASES for s in STAGES)
    off = replace(free_cfg, features=Features(viscosity="none"))
    assert [type(s).__name__ for s in stages_for(off)] == ["PCISPH"]


def test_rollout_raises_a_named_failure_at_the_boundary(free_cfg):
    cfg = replace(free_cfg, speed_limit=0.5)  # the particles start at 1.1 m/s
    scene = _lone_particles(cfg)
    cfg = scene.cfg
    with pytest.raises(Exception, match="speed past the limit"):
        jp.rollout(cfg, scene.params, scene.state, 3)
    with pytest.raises(Exception, match="speed past the limit"):  # inside jit as well
        jax.jit(lambda p, s: jp.rollout(cfg, p, s, 3)[0])(scene.params, scene.state)
    final, _ = jp.rollout(cfg, scene.params, scene.state, 3, throw=False)
    assert Failure(int(final.health.bad_code)) is Failure.SPEED and int(final.health.bad_step) == 0
    assert int(final.health.bad_count) == 4
    # the driver names the same failure and carries its code
    with pytest.raises(jp.SimulationError, match="speed past the limit") as e:
        jp.simulate(scene, 3)
    assert e.value.failure is Failure.SPEED


def test_rollout_raises_on_a_neighbour_overflow(free_cfg):
    x = np.stack(np.meshgrid(np.arange(6) * DP, np.arange(6) * DP), -1).reshape(-1, 2)
    params = jp.Materials.create({"water": {"viscosity": 1e-3}})
    scene = build_scene("tight", free_cfg, params, x, np.zeros(len(x), np.int32))
    squeezed = eqx.tree_at(lambda s: s.fluid.x, scene.state, scene.state.fluid.x * 0.3)  # 3× denser than sized
    squeezed = eqx.tree_at(lambda s: s.x_ref, squeezed, squeezed.x_ref + 1.0)  # forces a rebuild in step 1
    cfg = replace(scene.cfg, density_limit=1e3)  # (the squeeze is a 10× compression: only the lists fail)
    with pytest.raises(Exception, match="neighbour list overflow"):
        jp.rollout(cfg, params, squeezed, 1)
    final, _ = jp.rollout(cfg, params, squeezed, 1, throw=False)
    assert int(final.health.bad_step) == -1
    assert bool(final.fluid_nbrs.overflow)


def test_the_blow_up_message_and_the_bounds_read_the_same_numbers():
    """An explicit-viscosity box at 40× its viscous bound: the SimulationError suggests half the
    smallest bound of dt_bounds, and bench stability reports the same bounds."""
    from jaxpaint.bench.stability import bounds
    from jaxpaint.physics.boundary import box_walls

    mu = 2.0
    cfg = SimConfig(dim=2, spacing=DP, dt=1.0, density_limit=0.5)
    x = np.stack(np.meshgrid(np.arange(6) * DP + DP, np.arange(6) * DP + DP), -1).reshape(-1, 2)
    params = jp.Materials.create({"water": {"viscosity": mu}})
    viscous = 0.125 * 1000.0 * cfg.support ** 2 / mu
    cfg = replace(cfg, dt=40 * viscous)
    scene = build_scene("box", cfg, params, x, np.zeros(len(x), np.int32),
                        boundary_x=box_walls((0.0, 0.0), (0.08, 0.12), DP))
    cfg = scene.cfg
    b = dt_bounds(cfg, params, 1.0)
    assert b["viscous"] == pytest.approx(viscous) and b["cfl"] == pytest.approx(0.4 * DP / 1.0)
    assert b["elastic"] == math.inf and b["diffusion"] == math.inf
    with pytest.raises(jp.SimulationError) as e:
        jp.simulate(scene, 50, chunk=5)
    state = e.value  # the error carries the suggestion made from the failing state
    assert e.value.suggested_dt <= 0.5 * viscous * (1 + 1e-9)
    sb, maxima = bounds(scene, 1.0)
    assert sb == b and maxima["max_viscosity"] == pytest.approx(mu)
    assert suggested_dt(cfg, params, scene.state) == pytest.approx(0.5 * min(dt_bounds(
        cfg, params, math.sqrt(2 * 9.81 * DP)).values()))
    assert state.dt == pytest.approx(cfg.dt)


def test_readme_stage_example_runs_when_pasted(tmp_path):
    """The README's "Inside a step" block, pasted into a fresh interpreter: the drag slows the dam break."""
    import re
    import subprocess
    import sys
    from pathlib import Path

    text = (Path(__file__).resolve().parents[1] / "README.md").read_text()
    section = text[text.index("## Inside a step"):]
    code = re.search(r"```python\n(.*?)```", section, re.S).group(1)
    proc = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert 0.0 < float(proc.stdout.strip()) < 1.0  # 20 steps of the dam break: moving, and slower than free fall


def test_public_api_resolves_and_no_private_name_crosses_a_module():
    import ast
    from pathlib import Path

    for name in jp.__all__:
        assert getattr(jp, name) is not None, name
    root = Path(jp.__file__).parent
    crossings = []
    for path in root.rglob("*.py"):
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom) and (node.level > 0 or (node.module or "").startswith("jaxpaint")):
                crossings += [f"{path.relative_to(root)}: {a.name}" for a in node.names
                              if a.name.startswith("_") and not a.name.startswith("__")]
    assert crossings == []


@pytest.mark.parametrize("module", ["jaxpaint.scenes.paint", "jaxpaint.scenes.engine", "jaxpaint.film.drying",
                                    "jaxpaint.inverse.targets", "jaxpaint.timestep"])
def test_each_module_imports_on_its_own(module):
    import subprocess
    import sys

    proc = subprocess.run([sys.executable, "-c", f"import {module}"], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]


def test_readme_and_docs_link_only_inside_the_repository():
    """A fresh clone has no ../shared: every relative link of README.md and docs/*.md resolves in the tree."""
    import re
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    broken = []
    for doc in [root / "README.md", *sorted((root / "docs").glob("*.md"))]:
        for target in re.findall(r"\]\(([^)\s]+)\)", doc.read_text()):
            if re.match(r"[a-z]+:", target) or target.startswith("#"):
                continue  # a web address or an anchor
            path = (doc.parent / target.split("#")[0]).resolve()
            if not path.is_relative_to(root) or not path.exists():
                broken.append(f"{doc.name}: {target}")
    assert broken == []
