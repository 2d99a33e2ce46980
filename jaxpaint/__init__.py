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

__all__ = ["Features", "SimConfig", "Materials", "Scene", "build_scene", "PRESETS", "make_scene", "Boundary",
           "Fluid", "State", "rollout", "step", "simulate", "sized_for", "Failure", "RunResult", "SimulationError",
           "__version__"]
