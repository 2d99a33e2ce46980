"""Wicking: liquid spreading inside the paper's pores (docs/model.md §5.2, Eqs. 9e–9g) [PROPOSAL].

Liquid drawn into the paper (:mod:`.absorption`) moves laterally between pore columns by
capillary diffusion of the saturation s (a Richards-type equation for a thin sheet):

    ∂s/∂t = ∇·(D(s) ∇s),   D(s) = D_w s^n,   D_w = 2 K_lat / λ_n²,   K_lat = γ cosθ r_c / (4 η)   (9e)

with n = :data:`WICKING_EXPONENT`. From a source held saturated the front of this equation
advances as x_f = λ_n sqrt(D_w t) (λ_n the Boltzmann similarity constant of D ∝ s^n,
:data:`FRONT_CONSTANT`), so the choice of D_w makes the front obey the lateral Lucas–Washburn
law x_f² = 2 K_lat t of the paper's capillaries (Eq. 9 without the hydrostatic term); D → 0 as
s → 0 gives a sharp wetting front ahead of which the paper is dry.

The sheet is the lattice of pore columns (``Boundary.pore_neighbors``); each pair of lattice
neighbours exchanges the volume (Eq. 9f)

    Q_bj = Δt V̄^pore (D_b + D_j) / 2 (s_j − s_b) / d_p²

(antisymmetric, so the total is conserved to round-off), carrying the donor's liquid
composition (each material's share) and its pigment concentration (upwind, Eq. 9g): pigment goes
where the liquid goes and stays where the liquid stops, at the wetting front.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Float, Int

from .absorption import washburn_coefficient
from .base import Stage, StepContext, StepUpdate, limit

WICKING_EXPONENT = 3
# λ_3: the front η_f = x_f / sqrt(D_w t) of the similarity solution of ∂s/∂t = ∂x(s³ ∂x s)
# with s(0, t) = 1, s(x, 0) = 0 (found by shooting from the front; docs/model.md §5.2)
FRONT_CONSTANT = 0.870570754
STABILITY = 0.25  # an explicit sub-step stays within 0.25 d_p² / ((dim − 1) D_w)


def wicking_diffusivity(capillary_radius: Float[Array, " k"], surface_tension: Float[Array, " k"],
                        contact_angle: Float[Array, " k"], viscosity: Float[Array, " k"]) -> Float[Array, " k"]:
    """D_w = 2 K_lat / λ_n² (m²/s) of Eq. (9e), per material: K_lat is the Washburn coefficient
    of Eqs. (9)–(10) without the hydrostatic term (:func:`~.absorption.washburn_coefficient` at
    p_h = 0), floored at 0 (a liquid that does not wet, θ > 90°, does not wick)."""
    k_lat = washburn_coefficient(capillary_radius, surface_tension, contact_angle, viscosity,
                                 jnp.zeros_like(capillary_radius))
    return 2.0 * jnp.maximum(k_lat, 0.0) / FRONT_CONSTANT ** 2


def wick(pore_volume: Float[Array, " m"], pore_liquid: Float[Array, "m k"], pore_pigment: Float[Array, "m p"],
         neighbors: Int[Array, "m q"], diffusivity: Float[Array, " k"], spacing: float, dt) -> tuple[Array, Array]:
    """One explicit step Δt (s) of Eqs. (9e)–(9g) on the pore lattice.

    ``pore_liquid`` [m, K] (m³) per material, ``pore_pigment`` [m, P] (kg), ``diffusivity`` D_w
    per material (m²/s; a column's D_w is its liquid's volume-weighted mean). Returns the new
    ``(pore_liquid, pore_pigment)``; Σ over columns of each is unchanged up to round-off.
    Stable (s stays in [0, 1]) for Δt ≤ 0.25 d_p² / ((dim − 1) max D_w); where D_w exceeds that
    bound it is held at it (:func:`substep_bound`: the presets size ``wicking_substeps`` so that
    it does not bind at their parameters).
    """
    m = pore_volume.shape[0]
    held = jnp.sum(pore_liquid, axis=1)
    pores = pore_volume > 0
    s = jnp.where(pores, held / jnp.where(pores, pore_volume, 1.0), 0.0)
    # a column holding less than 1e-6 of its pores (s³ D_w ≈ 0 there) neither gives nor passes on
    # a composition: dividing by a held volume near zero made gradients of 1/held overflow to NaN
    wet = held > 1e-6 * pore_volume
    share = jnp.where(wet[:, None], pore_liquid / jnp.where(wet, held, 1.0)[:, None], 0.0)  # [m,K]
    conc = jnp.where(wet[:, None], pore_pigment / jnp.where(wet, held, 1.0)[:, None], 0.0)  # [m,P] kg/m³
    # the explicit exchange is stable for D_w ≤ 0.25 d_p² / ((dim − 1) Δt), dim − 1 = q / 2 on the
    # lattice: a larger D_w (a fit's parameters far from the preset's, with the sub-steps sized for
    # those) is held there, so the paper wicks more slowly than Washburn but never blows up
    cap = STABILITY * spacing * spacing * 2.0 / (neighbors.shape[1] * dt)
    D = jnp.minimum(share @ diffusivity, cap) * s ** WICKING_EXPONENT  # [m]

    def at(field):  # field[neighbors] with zeros at the pad index m
        return jnp.take(field, neighbors, axis=0, mode="fill", fill_value=0)

    valid = neighbors < m
    flow = dt * 0.5 * (pore_volume[:, None] + at(pore_volume)) * 0.5 * (D[:, None] + at(D)) * \
        (at(s) - s[:, None]) / (spacing * spacing)  # [m,q] into b from j
    flow = jnp.where(valid & pores[:, None], flow, 0.0)
    incoming = flow > 0
    donor_share = jnp.where(incoming[..., None], at(share), share[:, None, :])  # [m,q,K]
    donor_conc = jnp.where(incoming[..., None], at(conc), conc[:, None, :])  # [m,q,P]
    liquid = pore_liquid + jnp.sum(flow[..., None] * donor_share, axis=1)
    pigment = pore_pigment + jnp.sum(flow[..., None] * donor_conc, axis=1)
    return liquid, pigment


def wick_steps(pore_volume, pore_liquid, pore_pigment, neighbors, diffusivity, spacing, dt, substeps: int):
    """``substeps`` steps of :func:`wick` of Δt / substeps each (``substeps`` static)."""
    def one(_, carry):
        return wick(pore_volume, carry[0], carry[1], neighbors, diffusivity, spacing, dt / substeps)

    return jax.lax.fori_loop(0, substeps, one, (pore_liquid, pore_pigment))


def substep_bound(spacing: float, dim: int, diffusivity: float) -> float:
    """Largest explicit sub-step of Eq. (9f) (s): 0.25 d_p² / ((dim − 1) D_w); ``inf`` for D_w = 0."""
    return limit(STABILITY * spacing * spacing, (dim - 1) * diffusivity)


class Wicking(Stage):
    """Lateral spreading of the pore liquid and its pigment in the paper (§5.2, Eqs. 9e–9g):
    ``cfg.wicking_substeps`` explicit sub-steps of :func:`wick` per step. Compiled where the
    scene absorbs (``Features.wicking``, on with absorption in the paint presets); the mass it
    moves is booked in ``Boundary.absorbed_mass`` with each material's rest density."""

    phase = "transport"
    name = "wicking"
    feature = "wicking"

    def __call__(self, ctx: StepContext, update: StepUpdate) -> StepUpdate:
        p, b = ctx.params, update.boundary
        diffusivity = wicking_diffusivity(p.capillary_radius, p.surface_tension, p.contact_angle, p.viscosity)
        liquid, pigment = wick_steps(b.pore_volume, b.pore_liquid, b.pore_pigment, b.pore_neighbors, diffusivity,
                                     ctx.cfg.spacing, ctx.dt, ctx.cfg.wicking_substeps)
        mass = b.absorbed_mass + (liquid - b.pore_liquid) @ p.rest_density
        b = eqx.tree_at(lambda q: (q.pore_liquid, q.pore_pigment, q.absorbed_mass), b, (liquid, pigment, mass))
        return eqx.tree_at(lambda u: u.boundary, update, b)

    # no dt_bounds: the exchange holds D_w at its stability bound (see :func:`wick`), so no Δt
    # breaks it; jaxpaint.scenes.paint.wicking_substeps says how many sub-steps keep it exact
