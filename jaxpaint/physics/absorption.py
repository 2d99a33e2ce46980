"""Absorption into the paper (docs/model.md §5, Eqs. 9–10, and the soft form of §7).

A fluid particle in contact with paper draws liquid into the pores at the Lucas–Washburn
rate (Eq. 9 with the capillary pressure of Eq. 10), written as d(l²)/dt = 2 χ K with

    K = (r_c² p_h + 2 γ_s cosθ r_c) / (8 η_LW)    [m²/s]

(docs/model.md §5 "implementation form": no division by r_c, so r_c = 0 gives K = 0). The
penetration length l (m) is non-decreasing; the soft absorbed fraction a = S((l - l_abs + w)/2w)
(§7) rises from 0 to 1 around l_abs, and each step's increase Δa moves Δa·m of liquid and
Δa·m·C of pigment from the particle into the paper (:func:`deposit`).

All functions are pure, jittable and differentiable in the continuous parameters.
"""

from __future__ import annotations

from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float

from ..sph.operators import Pairs, gather
from .base import Stage, StepContext, StepUpdate


def washburn_coefficient(capillary_radius: Float[Array, " n"], surface_tension: Float[Array, " n"],
                         contact_angle: Float[Array, " n"], viscosity: Float[Array, " n"],
                         hydrostatic_pressure: Float[Array, " n"], eta_floor: float = 1e-12) -> Float[Array, " n"]:
    """Lucas–Washburn coefficient K (m²/s) of Eqs. (9)–(10), implementation form of §5.

    ``K = (r_c² p_h + 2 γ_s cosθ r_c) / (8 η_LW)``: polynomial in r_c (no 1/r_c pole), so r_c = 0
    gives K = 0 with finite derivatives. Inputs: r_c (m), γ_s (N/m), θ (rad), η_LW (Pa·s; docs/model.md
    uses the particle's viscosity μ_v), p_h (Pa; docs/model.md takes max(p_i, 0) of the PCISPH
    pressure — clamp before calling if wanted). η is floored at ``eta_floor`` so that an inviscid
    liquid with r_c = 0 gives 0, not 0/0. K may be negative (θ > 90°); :func:`penetration_update`
    uses max(K, 0).
    """
    num = capillary_radius * capillary_radius * hydrostatic_pressure + \
        2.0 * surface_tension * jnp.cos(contact_angle) * capillary_radius
    return num / (8.0 * jnp.maximum(viscosity, eta_floor))


def _safe_sqrt(s: Array) -> Array:
    """sqrt(s) for s > 0, 0 otherwise, with a finite (zero) gradient at s ≤ 0 (double where)."""
    pos = s > 0
    return jnp.where(pos, jnp.sqrt(jnp.where(pos, s, 1.0)), 0.0)


def penetration_update(l: Float[Array, " n"], K: Float[Array, " n"], contact: Float[Array, " n"],
                       dt) -> Float[Array, " n"]:
    """``l^{n+1} = sqrt((l^n)² + 2 χ max(K, 0) Δt)`` (m), docs/model.md §5.

    Exact for constant K and χ = 1 (d(l²)/dt = 2K gives l = sqrt(l0² + 2Kt)); not singular at
    l = 0 (the 1/l of Eq. 9 is integrated analytically) and non-decreasing. The square root is
    safe: its gradient is finite (zero) where the argument is 0, e.g. for r_c = 0 at l = 0.
    ``contact`` is χ ∈ [0, 1] (:func:`contact_fraction`).
    """
    return _safe_sqrt(l * l + 2.0 * contact * jnp.maximum(K, 0.0) * dt)


def contact_fraction(fb: Pairs, paper_mask: Bool[Array, " m"], contact_distance, tau,
                     tau_d=None) -> Float[Array, " n"]:
    """Soft contact χ_i ∈ (0, 1) with the paper (docs/model.md §5 χ, smoothed as in §7).

    ``χ_i = σ((d_c - d̃_i)/τ_d)`` with the soft minimum distance
    ``d̃_i = -τ log Σ_b exp(-r_ib/τ)`` over the paper sources b in i's list within the support
    (``fb.mask``), d̃ ≤ min_b r_ib. χ_i = 0 exactly when i has no paper neighbour. ``tau_d``
    defaults to ``tau``. ``tau = 0`` (Python number) gives the hard rule χ = [min_b r_ib ≤ d_c].

    Args:
        fb: fluid→boundary pairs (sources are all boundary particles).
        paper_mask: [m] True for absorbent paper particles among the sources.
        contact_distance: d_c (m), default in docs/model.md 1.5 d_p.
        tau: soft-min length τ (m).
        tau_d: sigmoid width τ_d (m).
    """
    valid = (gather(paper_mask.astype(fb.r.dtype), fb.j) * fb.mask) > 0  # [n,k]
    any_paper = jnp.any(valid, axis=1)
    if isinstance(tau, (int, float)) and tau == 0:
        dmin = jnp.min(jnp.where(valid, fb.r, jnp.inf), axis=1)
        return jnp.where(any_paper & (dmin <= contact_distance), 1.0, 0.0).astype(fb.r.dtype)
    tau_d = tau if tau_d is None else tau_d
    z = -fb.r / tau
    zmax = jax.lax.stop_gradient(jnp.max(jnp.where(valid, z, -jnp.inf), axis=1))
    zmax = jnp.where(any_paper, zmax, 0.0)
    e = jnp.where(valid, jnp.exp(jnp.where(valid, z, zmax[:, None]) - zmax[:, None]), 0.0)
    s = jnp.sum(e, axis=1)
    d_soft = -tau * (zmax + jnp.log(jnp.where(any_paper, s, 1.0)))
    chi = jax.nn.sigmoid((contact_distance - d_soft) / tau_d)
    return jnp.where(any_paper, chi, 0.0)


def absorbed_fraction(l: Float[Array, " n"], l_abs, w) -> Float[Array, " n"]:
    """Soft absorbed fraction a = S(u), S(u) = 3u² - 2u³, u = clip((l - l_abs + w)/(2w), 0, 1) (§7).

    Exactly 0 for l ≤ l_abs - w, exactly 1 for l ≥ l_abs + w, C¹ and non-decreasing in l.
    ``w = 0`` (Python number) is the hard event of §5: a = [l ≥ l_abs].
    """
    if isinstance(w, (int, float)) and w == 0:
        return (l >= l_abs).astype(l.dtype)
    u = jnp.clip((l - l_abs + w) / (2.0 * w), 0.0, 1.0)
    return u * u * (3.0 - 2.0 * u)


class Deposit(NamedTuple):
    """What one step's absorption moves into the paper (kg).

    ``paper_pigment`` [m, P] and ``paper_mass`` [m] are increments of ``Boundary.pigment`` and
    ``Boundary.absorbed_mass``; ``internal_pigment`` [P] is the increment of the global store
    P_int; ``unplaced_mass`` (scalar) is liquid of particles that had no paper source at all in
    their list (0 in a consistent step, since χ = 0 there; reported so that the liquid budget
    Σ paper_mass + unplaced_mass = Σ Δa m stays exact and a wiring error is visible).
    """

    paper_pigment: Float[Array, "m p"]
    paper_mass: Float[Array, " m"]
    internal_pigment: Float[Array, " p"]
    unplaced_mass: Float[Array, ""]


def deposition_weights(fb: Pairs, paper_mask: Bool[Array, " m"]) -> tuple[Float[Array, "n k"], Bool[Array, " n"]]:
    """Normalised weights w_ib (Σ_b w_ib = 1 where defined) and whether i has any paper source.

    ``w_ib = W_poly6(x_ib) / Σ_b' W_poly6(x_ib')`` over paper sources in the list (docs/model.md §5).
    Fallback (docs/model.md §5 "fall back to the nearest b"): a particle whose paper sources all
    have zero kernel weight (e.g. only beyond h in a list with a skin) gives weight 1 to the
    nearest listed paper source. A particle with no paper source in its list gets all-zero
    weights and ``has_paper = False``.
    """
    m = paper_mask.shape[0]
    is_paper = (gather(paper_mask.astype(fb.w.dtype), fb.j) > 0) & (fb.j < m)  # [n,k]
    wk = jnp.where(is_paper, fb.w, 0.0)
    total = jnp.sum(wk, axis=1)
    has_w = total > 0
    any_paper = jnp.any(is_paper, axis=1)
    w_norm = wk / jnp.where(has_w, total, 1.0)[:, None]
    nearest = jnp.argmin(jnp.where(is_paper, fb.r, jnp.inf), axis=1)
    onehot = jax.nn.one_hot(nearest, fb.j.shape[1], dtype=fb.w.dtype) * is_paper
    weights = jnp.where(has_w[:, None], w_norm, jnp.where(any_paper[:, None], onehot, 0.0))
    return weights, any_paper


def deposit(fb: Pairs, paper_mask: Bool[Array, " m"], delta_a: Float[Array, " n"], mass: Float[Array, " n"],
            pigment: Float[Array, "n p"], f_dep=1.0) -> Deposit:
    """Move this step's absorbed liquid and pigment into the paper (docs/model.md §5 and §7).

    Particle i absorbs Δa_i m_i of liquid (``mass`` is the full particle mass m_i, kg) and
    Δa_i m_i C_i^k of pigment k; its C_i is unchanged (its effective mass (1 - a_i) m_i drops
    instead). With the weights of :func:`deposition_weights`:

    - ``paper_pigment[b] += f_dep w_ib Δa_i m_i C_i``, ``internal_pigment += (1 - f_dep) Δa_i m_i C_i``;
    - ``paper_mass[b] += w_ib Δa_i m_i``;
    - a particle with no paper source in its list puts all its pigment into ``internal_pigment``
      and its liquid into ``unplaced_mass`` (documented fallback; never happens when Δa comes
      from l driven by :func:`contact_fraction` on the same list, since χ = 0 there).

    Budgets hold to round-off: Σ paper_pigment + internal_pigment = Σ_i Δa_i m_i C_i and
    Σ paper_mass + unplaced_mass = Σ_i Δa_i m_i. ``f_dep`` is a scalar or per particle [n].
    """
    m = paper_mask.shape[0]
    weights, any_paper = deposition_weights(fb, paper_mask)
    liquid = delta_a * mass  # [n] kg
    pig = liquid[:, None] * pigment  # [n,p] kg
    f = jnp.asarray(f_dep, pig.dtype)
    f = f[:, None] if f.ndim == 1 else f
    placed = jnp.where(any_paper[:, None], f * pig, 0.0)  # [n,p] to the paper surface
    internal = jnp.sum(pig - placed, axis=0)
    ids = fb.j.reshape(-1)
    pig_pairs = (weights[..., None] * placed[:, None, :]).reshape(-1, pig.shape[1])
    mass_pairs = (weights * liquid[:, None]).reshape(-1)
    paper_pigment = jax.ops.segment_sum(pig_pairs, ids, num_segments=m)
    paper_mass = jax.ops.segment_sum(mass_pairs, ids, num_segments=m)
    unplaced = jnp.sum(jnp.where(any_paper, 0.0, liquid))
    return Deposit(paper_pigment, paper_mass, internal, unplaced)


class Absorption(Stage):
    """Lucas–Washburn uptake into the paper (§5, §7): K from Eqs. (9)–(10) with the PCISPH pressure
    of this step as p_h, the penetration length, the soft absorbed fraction, and this step's
    liquid and pigment moved into the paper (:func:`deposit`). Compiled where the scene has
    paper and a material with r_c > 0 (or a fitted r_c)."""

    phase = "transport"
    name = "absorption"
    feature = "absorption"

    def __call__(self, ctx: StepContext, update: StepUpdate) -> StepUpdate:
        cfg, f, b, new = ctx.cfg, ctx.fluid, ctx.boundary, update.fluid
        K = washburn_coefficient(ctx.per_particle("capillary_radius"), ctx.per_particle("surface_tension"),
                                 ctx.per_particle("contact_angle"), ctx.viscosity, jnp.maximum(new.pressure, 0.0))
        chi = contact_fraction(ctx.fb, b.paper, cfg.contact_distance, 0.1 * cfg.spacing)
        penetration = penetration_update(f.penetration, K, chi, ctx.dt)
        absorbed = jnp.maximum(absorbed_fraction(penetration, cfg.absorb_length, cfg.absorb_width), f.absorbed)
        dep = deposit(ctx.fb, b.paper, absorbed - f.absorbed, f.mass, new.pigment, cfg.deposit_fraction)
        paper = update.boundary
        paper = eqx.tree_at(lambda q: (q.pigment, q.absorbed_mass), paper,
                            (paper.pigment + dep.paper_pigment, paper.absorbed_mass + dep.paper_mass))
        new = eqx.tree_at(lambda q: (q.absorbed, q.penetration), new, (absorbed, penetration))
        return eqx.tree_at(lambda u: (u.fluid, u.boundary, u.pigment_internal), update,
                           (new, paper, update.pigment_internal + dep.internal_pigment))
