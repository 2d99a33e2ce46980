"""jaxpaint: a differentiable SPH paint simulator in JAX."""

__version__ = "0.1.0"

from .config import Features, SimConfig
from .driver import RunResult, SimulationError, simulate, sized_for
from .failure import Failure
from .params import Materials
from .scene import Scene, build_scene
from .scenes import PRESETS, make_scene
from .state import Boundary, Fluid, State
from .step import rollout, step

# the rendering, fitting and batch layers load on first use (``jp.render``, ``jp.run_fit`` …), so that
# ``import jaxpaint`` stays light for a simulation alone
_MODULES = ("render", "figures", "colour", "batch", "inverse", "physics", "timestep", "failure", "bench")
_NAMES = {"FitProblem": "inverse.fit", "run_fit": "inverse.fit", "differentiable": "inverse.fit",
          "run_fit_dir": "inverse.fitdir", "load_target": "inverse.targets", "Target": "inverse.targets"}


def __getattr__(name: str):
    import importlib

    if name in _MODULES:
        return importlib.import_module(f".{name}", __name__)
    if name in _NAMES:
        return getattr(importlib.import_module(f".{_NAMES[name]}", __name__), name)
    raise AttributeError(f"module 'jaxpaint' has no attribute {name!r}")


__all__ = ["Features", "SimConfig", "Materials", "Scene", "build_scene", "PRESETS", "make_scene", "Boundary",
           "Fluid", "State", "rollout", "step", "simulate", "sized_for", "Failure", "RunResult", "SimulationError",
           "__version__", *_MODULES, *_NAMES]
