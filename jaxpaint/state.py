"""Particle, paper and solver state: fixed-shape pytrees (docs/model.md §1).

Only the fields a scene's physics needs exist: without an elastic material ``Fluid.strain`` is
``None`` (no leaf in the pytree), so nothing elastic is stored or computed.
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float, Int

from .sph.neighbors import CellList, NeighborList


class Fluid(eqx.Module):
    """Fluid particles (binder, solvent, water …). SI units.

    ``absorbed`` is the fraction a_i ∈ [0, 1] of the particle's liquid that the paper has drawn
    in (docs/model.md §5): the particle's effective mass in every sum is ``(1 - a_i) m_i``;
    ``penetration`` (m) is the depth the liquid has reached in the paper under the particle at
    its last contact (a diagnostic, l = s H of §5). ``kappa_density`` and ``kappa_divergence``
    (Pa) are DFSPH's pressures of the last step, its warm start (``None`` unless
    ``SimConfig.pressure_solver == "dfsph"``; :mod:`jaxpaint.physics.dfsph`).
    """

    x: Float[Array, "n dim"]
    v: Float[Array, "n dim"]
    mass: Float[Array, " n"]
    material: Int[Array, " n"]
    rho: Float[Array, " n"]
    pressure: Float[Array, " n"]
    pigment: Float[Array, "n p"]
    absorbed: Float[Array, " n"]
    penetration: Float[Array, " n"]
    strain: Float[Array, "n dim dim"] | None = None
    kappa_density: Float[Array, " n"] | None = None
    kappa_divergence: Float[Array, " n"] | None = None

    @property
    def n(self) -> int:
        """Number of fluid particles N."""
        return self.x.shape[0]

    @property
    def effective_mass(self) -> Float[Array, " n"]:
        """Mass still liquid, m_i (1 − a_i) (kg): what SPH sums use after absorption."""
        return self.mass * (1.0 - self.absorbed)


class Boundary(eqx.Module):
    """Static boundary particles (Akinci et al. 2012): container walls and paper.

    ``volume`` is V_b = 1/Σ_b' W_bb' (m³); the boundary mass seen by fluid particle i is
    ρ0_i V_b. ``velocity`` is the prescribed wall velocity (for the viscous wall term).
    ``paper`` marks absorbent paper particles; ``pigment`` [M, P] (kg) is the pigment filtered
    at the paper's surface and ``absorbed_mass`` [M] (kg) the liquid the paper holds.

    The paper is a porous layer (docs/model.md §5): ``pore_volume`` [M] (m³; m² in 2D) is the pore
    volume φ H A_b of the column under each surface paper particle (0 elsewhere),
    ``pore_liquid`` [M, K] (m³) the volume of each of the K materials' liquid in it (saturation
    s_b = Σ_k pore_liquid / pore_volume), ``pore_pigment`` [M, P] (kg) the pigment carried into
    the pores with the liquid (mobile: wicking moves it), and ``pore_neighbors`` [M, q] the
    lattice neighbours of each pore column in the paper's plane (index M = none), along which
    wicking exchanges liquid (:mod:`jaxpaint.physics.wicking`).
    """

    x: Float[Array, "m dim"]
    volume: Float[Array, " m"]
    velocity: Float[Array, "m dim"]
    paper: Bool[Array, " m"]
    pigment: Float[Array, "m p"]
    absorbed_mass: Float[Array, " m"]
    cells: CellList
    pore_volume: Float[Array, " m"]
    pore_liquid: Float[Array, "m k"]
    pore_pigment: Float[Array, "m p"]
    pore_neighbors: Int[Array, "m q"]

    @property
    def saturation(self) -> Float[Array, " m"]:
        """Pore saturation s_b ∈ [0, 1] of each paper column (0 where there are no pores)."""
        held = jnp.sum(self.pore_liquid, axis=-1)
        return jnp.where(self.pore_volume > 0, held / jnp.where(self.pore_volume > 0, self.pore_volume, 1.0), 0.0)

    @property
    def n(self) -> int:
        """Number of boundary particles M."""
        return self.x.shape[0]


class Health(eqx.Module):
    """Solver diagnostics accumulated over a chunk, checked by the driver between chunks.

    ``bad_step`` is the first step (global count) at which a limit was broken, or -1;
    ``bad_code`` says which (a :class:`jaxpaint.failure.Failure`) and ``bad_count`` how many particles.
    """

    bad_step: Int[Array, ""]
    bad_code: Int[Array, ""]
    bad_count: Int[Array, ""]
    max_density_error: Float[Array, ""]
    max_speed: Float[Array, ""]
    pci_residual: Float[Array, ""]
    pci_iterations: Int[Array, ""]
    cg_residual: Float[Array, ""]
    rebuilds: Int[Array, ""]

    @classmethod
    def fresh(cls, dtype) -> "Health":
        """Diagnostics with no failure recorded (bad_step = −1) and zero maxima."""
        z = jnp.zeros((), dtype)
        i = jnp.zeros((), jnp.int32)
        return cls(bad_step=i - 1, bad_code=i, bad_count=i, max_density_error=z, max_speed=z,
                   pci_residual=z, pci_iterations=i, cg_residual=z, rebuilds=i)


class State(eqx.Module):
    """Everything that evolves: fluid, boundary stores, neighbour lists, clock, diagnostics."""

    fluid: Fluid
    boundary: Boundary
    fluid_nbrs: NeighborList
    boundary_nbrs: NeighborList
    x_ref: Float[Array, "n dim"]
    time: Float[Array, ""]
    step: Int[Array, ""]
    health: Health
    pigment_internal: Float[Array, " p"]
