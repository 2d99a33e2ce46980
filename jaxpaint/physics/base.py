"""The shared shape of a physical stage of the SPH step (docs/model.md §6).

One step (:func:`jaxpaint.step.step`) builds a :class:`StepContext` once — the step's pairs and
kernel values, effective masses, densities, per-particle parameters and Δt — and then walks
the configured stages in order. Each stage is an :class:`Stage` (an ``eqx.Module`` holding only
static settings) that maps the step's :class:`StepUpdate` to a new one: it adds an
acceleration, replaces accelerations (an implicit solve), or updates particle or paper fields.
The integration (symplectic Euler, step 8 of §6) and the health checks follow the stages.

A stage says statically whether a scene needs it (:meth:`Stage.needed`, from
:class:`~jaxpaint.config.Features`): a scene pays only for the stages it compiles. It also
states its own time-step bound (:meth:`Stage.dt_bounds`, host side, docs/model.md §6);
:mod:`jaxpaint.timestep` collects them, so that the adaptive controller, the blow-up message and
``bench stability`` read the same numbers.

Stages run in the order of :data:`PHASES` — explicit forces, implicit force solves (which take
the explicit forces into their predicted velocity), the pressure solve, then transport and
exchange with the paper — and within a phase in the order of
:data:`jaxpaint.physics.STAGES`; a scene's extra stages (``SimConfig.extra_stages``) follow the
built-in ones of their phase. Adding a stage is one new file defining a subclass.
"""

from __future__ import annotations

import abc
import math
from typing import TYPE_CHECKING, ClassVar

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, Float, Int

from ..params import Materials
from ..sph.kernels import Kernel
from ..sph.operators import Box, Pairs
from ..state import Boundary, Fluid

if TYPE_CHECKING:  # (config imports nothing from here; only for annotations)
    from ..config import SimConfig

PHASES = ("force", "implicit", "pressure", "transport")


class StepContext(eqx.Module):
    """What every stage of one step reads (built once per step, docs/model.md §6 steps 1–2).

    ``fluid`` and ``boundary`` are the state at the start of the step; ``mass`` is the effective
    mass m_i (1 − a_i) (kg), ``own_mass`` the mass of a particle's own density term (the full mass
    when absorption is compiled, else ``None``: see :func:`jaxpaint.physics.density.density`),
    ``weight`` = 1 − a_i, ``rho`` the summed density ρ_i (kg/m³, §2), ``rest_density`` ρ0_i and
    ``viscosity`` μ_i (Pa·s) per particle. ``pcisph_delta`` is δ of §3.2 at this step's Δt;
    ``time`` (s) is the simulated time at the start of the step (``state.time``), for stages
    that follow a prescribed motion (:mod:`jaxpaint.physics.emitter`).
    """

    cfg: "SimConfig" = eqx.field(static=True)
    kernel: Kernel
    box: Box
    params: Materials
    dt: Float[Array, ""]
    pcisph_delta: Float[Array, ""]
    fluid: Fluid
    boundary: Boundary
    ff: Pairs
    fb: Pairs
    mass: Float[Array, " n"]
    own_mass: Float[Array, " n"] | None
    weight: Float[Array, " n"]
    rho: Float[Array, " n"]
    rest_density: Float[Array, " n"]
    viscosity: Float[Array, " n"]
    time: Float[Array, ""]

    def per_particle(self, name: str) -> Float[Array, " n"]:
        """The material parameter ``name`` (docs/model.md §8) at every fluid particle."""
        return getattr(self.params, name)[self.fluid.material]


class StepUpdate(eqx.Module):
    """What the stages of a step build up, and the integration then applies.

    ``accel`` is the non-pressure acceleration (m/s², starts at gravity), ``pressure_accel`` the
    pressure acceleration (m/s²), ``fluid`` the particles' new fields (positions and velocities
    are moved only by the integration), ``boundary`` the paper's new stores,
    ``pigment_internal`` the pigment carried into the paper (kg per pigment), and the solver
    diagnostics: PCISPH's final relative density error and iterations, the implicit solves'
    largest relative residual.
    """

    accel: Float[Array, "n dim"]
    pressure_accel: Float[Array, "n dim"]
    fluid: Fluid
    boundary: Boundary
    pigment_internal: Float[Array, " p"]
    pressure_residual: Float[Array, ""]
    pressure_iterations: Int[Array, ""]
    solver_residual: Float[Array, ""]


class Stage(eqx.Module):
    """One physical stage of the step: ``stage(ctx, update) -> update`` (pure, traceable).

    Subclasses set ``phase`` (one of :data:`PHASES`) and ``name`` and implement
    :meth:`__call__`; :meth:`needed` decides whether the stage is part of a configuration's
    default pipeline, :meth:`dt_bounds` states the stage's Δt limits.
    """

    phase: ClassVar[str] = "force"
    name: ClassVar[str] = "stage"
    feature: ClassVar[str | None] = None  # a Features flag that switches the stage on

    @classmethod
    def needed(cls, cfg: "SimConfig") -> bool:
        """Whether a scene with configuration ``cfg`` compiles this stage (static): by default,
        whether the :class:`~jaxpaint.config.Features` flag named ``feature`` is on."""
        return bool(getattr(cfg.features, cls.feature)) if cls.feature else False

    @abc.abstractmethod
    def __call__(self, ctx: StepContext, update: StepUpdate) -> StepUpdate:
        """The update after this stage."""

    def dt_bounds(self, cfg: "SimConfig", params: Materials) -> dict[str, float]:
        """This stage's Δt limits (s) at the parameters ``params`` (host side; docs/model.md §6)."""
        return {}


def largest(values, where: bool = True) -> float:
    """max of ``values`` as a Python float, 0 when ``where`` is false (host side)."""
    return float(jnp.max(jnp.asarray(values))) if where else 0.0


def limit(coefficient: float, scale: float) -> float:
    """``coefficient / scale``, or ``inf`` where ``scale`` is not positive (a bound that does not apply)."""
    return coefficient / scale if scale > 0 and math.isfinite(scale) else math.inf
