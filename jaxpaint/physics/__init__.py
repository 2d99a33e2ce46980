"""Physical stages of the SPH step, one file each, on the shared interface of :mod:`.base`.

:data:`STAGES` lists the built-in stages in their order within a phase; :func:`stages_for`
picks those a configuration needs, adds its extra stages and orders them by phase.
"""

from __future__ import annotations

from .absorption import Absorption
from .base import PHASES, Stage, StepContext, StepUpdate
from .dfsph import DFSPH
from .diffusion import Diffusion
from .elasticity import Elasticity
from .pressure import PCISPH
from .surface_tension import SurfaceTension
from .viscosity import ExplicitViscosity, ImplicitViscosity
from .wicking import Wicking

STAGES = (Elasticity, SurfaceTension, ExplicitViscosity, ImplicitViscosity, PCISPH, DFSPH, Diffusion, Absorption,
          Wicking)


def stages_for(cfg) -> tuple[Stage, ...]:
    """The stages a step with configuration ``cfg`` runs, in order: the built-in stages whose
    :meth:`~.base.Stage.needed` is true, then ``cfg.extra_stages``, sorted (stably) by phase."""
    chosen = [stage() for stage in STAGES if stage.needed(cfg)] + list(cfg.extra_stages)
    return tuple(sorted(chosen, key=lambda s: PHASES.index(s.phase)))


__all__ = ["PHASES", "STAGES", "Stage", "StepContext", "StepUpdate", "stages_for", "Absorption", "Diffusion",
           "Elasticity", "PCISPH", "DFSPH", "ExplicitViscosity", "ImplicitViscosity", "SurfaceTension", "Wicking"]
