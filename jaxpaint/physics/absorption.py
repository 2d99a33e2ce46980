"""Absorption into a porous paper layer (docs/model.md §5, Eqs. 9–10 and 9a–9d).

The paper is a layer of thickness H and porosity φ; each surface paper particle b stands for
the column of pores under its footprint A_b, of volume V_b^pore = φ H A_b, holding
``Boundary.pore_liquid`` (saturation s_b = V_b^liq / V_b^pore). Liquid enters a column from its
first contact with fluid at the Lucas–Washburn rate (Eq. 9 with the capillary pressure of
Eq. 10) of the liquid on it, with the column's equivalent penetration depth l_b = s_b H as the
depth already wet:

    l_b ← min(H, sqrt(l_b² + 2 c_b K_b Δt)),   K = (r_c² p_h + 2 γ_s cosθ r_c) / (8 η)   [m²/s]

(c_b ∈ [0, 1] is how much of the column's top is covered by liquid, Eq. 9b). The volume
φ A_b Δl_b is drawn from the fluid particles in contact, in proportion to the liquid each
offers, and never more than they hold; a saturated column (l_b = H) drinks nothing, so liquid
then stays on top. Nothing here depends on the particle size except through the contact
geometry: absorption starts at first contact, not when a particle's own length reaches d_p.

All functions are pure, jittable and differentiable in the continuous parameters.
"""

from __future__ import annotations

from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int

from ..sph.operators import Pairs, gather
from .base import Stage, StepContext, StepUpdate

COVER_DEPTH = 0.1  # c_b = 1 once the liquid in contact with a column is this many d_p deep (Eq. 9b)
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

    Over a compact list the result is per row of ``fb`` ([r]; :meth:`Pairs.put` writes it to the
    particles), as are :func:`deposition_weights` and :func:`uptake`'s per-particle inputs and
    results.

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


def pore_layout(x: np.ndarray, paper: np.ndarray, spacing: float, thickness: float,
                porosity: float) -> tuple[np.ndarray, np.ndarray]:
    """Pore volumes and in-plane lattice neighbours of a paper made of boundary particles (host side).

    The pore columns are the surface paper particles: those with no paper particle above them
    (along the last axis, within 1.5 d_p and half a spacing sideways). Each holds the pores of
    its footprint, V^pore = φ H d_p^(dim-1) (m³; m² in a 2D scene, per unit depth), Eq. 9a.
    Neighbours are the other pore columns within 1.2 d_p in the paper's plane and half a spacing
    in height (the 2 (dim-1) lattice neighbours of a flat sheet); rows are padded with M.

    Returns ``(pore_volume [M], pore_neighbors [M, q])``.
    """
    from scipy.spatial import cKDTree

    x = np.asarray(x, np.float64)
    m, dim = x.shape if x.ndim == 2 else (0, 1)
    paper = np.asarray(paper, bool).reshape(m)
    volume = np.zeros(m)
    if m == 0 or not paper.any():
        return volume, np.full((m, 1), m, np.int32)
    ids = np.flatnonzero(paper)
    tree = cKDTree(x[ids])
    surface = np.ones(len(ids), bool)
    for a, near in enumerate(tree.query_ball_point(x[ids], 1.5 * spacing)):
        d = x[ids[near]] - x[ids[a]]
        above = (d[:, -1] > 0.5 * spacing) & (np.linalg.norm(d[:, :-1], axis=1) < 0.5 * spacing)
        surface[a] = not above.any()
    cols = ids[surface]
    volume[cols] = porosity * thickness * spacing ** (dim - 1)
    tree = cKDTree(x[cols])
    rows = []
    for a, near in enumerate(tree.query_ball_point(x[cols], 1.2 * spacing)):
        d = x[cols[near]] - x[cols[a]]
        keep = (np.abs(d[:, -1]) < 0.5 * spacing) & (np.linalg.norm(d, axis=1) > 0.5 * spacing)
        rows.append(cols[np.asarray(near, int)[keep]])
    q = max(1, max(len(r) for r in rows))
    neighbors = np.full((m, q), m, np.int32)
    for c, r in zip(cols, rows):
        neighbors[c, :len(r)] = r
    return volume, neighbors


SOFT_P = 4.0  # exponent of the soft minimum of Eq. 9d
SHARE_FLOOR = 1e-6  # in covering layers: the scale below which a column's share fades (uptake)


def _expm1_ratio(x: Array) -> Array:
    """(1 − exp(−x)) / x for x ≥ 0, 1 at x = 0, smooth (a series below 1e-3)."""
    small = x < 1e-3
    safe = jnp.where(small, 1.0, x)
    return jnp.where(small, 1.0 - 0.5 * x + x * x / 6.0, -jnp.expm1(-safe) / safe)


class Uptake(NamedTuple):
    """One step's uptake (docs/model.md §5, Eqs. 9a–9d).

    ``absorbed`` [n] is each fluid particle's new absorbed share a_i; ``pore_liquid`` [m, K] (m³),
    ``absorbed_mass`` [m] (kg), ``surface_pigment`` [m, P] and ``pore_pigment`` [m, P] (kg) are
    the increments of the paper's stores; ``depth`` [m] the new penetration depth l_b (m).
    """

    absorbed: Float[Array, " n"]
    pore_liquid: Float[Array, "m k"]
    absorbed_mass: Float[Array, " m"]
    surface_pigment: Float[Array, "m p"]
    pore_pigment: Float[Array, "m p"]
    depth: Float[Array, " m"]


def uptake(fb: Pairs, pore_volume: Float[Array, " m"], saturation: Float[Array, " m"],
           volume: Float[Array, " n"], absorbed: Float[Array, " n"], chi: Float[Array, " n"], K: Float[Array, " n"],
           rest_density: Float[Array, " n"], pigment: Float[Array, "n p"], material: Int[Array, " n"],
           n_materials: int, spacing: float, thickness: float, porosity: float, dt,
           f_dep=1.0, weights: Float[Array, "n k"] | None = None) -> Uptake:
    """Liquid and pigment drawn into the pore columns in one step Δt (Eqs. 9a–9d, §5).

    ``volume`` is each fluid particle's volume V_i = m_i / ρ0_i (m³) and ``absorbed`` the share
    a_i of it the paper already holds, ``chi`` its contact χ_i (:func:`contact_fraction`), ``K``
    its Washburn coefficient (m²/s). Particle i offers o_ib = χ_i w_ib V_i (1 − a_i) to column b
    (w_ib of :func:`deposition_weights`, or ``weights`` if the caller has them); column b sees
    L_b = Σ_i o_ib, covered to c_b = 1 − exp(−L_b / (0.1 d_p A_b)) (Eq. 9b), with the
    offer-weighted K_b; its depth advances l_b = s_b H → min(H, sqrt(l_b² + 2 c_b K_b Δt))
    (Eq. 9c) and it takes U_b = softmin(φ A_b Δl_b, L_b) (softmin(a, b) = ab/(a⁴ + b⁴)^¼: smooth, never more
    than either), drawn from each i in proportion to o_ib (Eq. 9d). Of the pigment that comes in
    (mass fraction C_i of the liquid's mass), the share ``f_dep`` is filtered at the surface, the
    rest enters the pores with the liquid.

    The particles' new a_i = min(a_i + ΔV_i / V_i, 1) is rounded once, and the paper is booked
    exactly what the rounded a_i gave ((a_i' − a_i) V_i), so that float32 round-off in a_i does
    not build up into a liquid budget error. Budgets hold to round-off: Σ_b pore_liquid =
    Σ_i (a_i' − a_i) V_i (per material), Σ absorbed_mass = Σ_i ρ0_i (a_i' − a_i) V_i, Σ (surface +
    pore) pigment = Σ_i ρ0_i (a_i' − a_i) V_i C_i.
    """
    liquid = volume * (1.0 - absorbed)
    m = pore_volume.shape[0]
    dtype = liquid.dtype
    pores = pore_volume > 0
    if weights is None:
        weights, _ = deposition_weights(fb, pores)
    offer = chi[:, None] * weights * liquid[:, None]  # [n,k] m³
    ids = fb.j.reshape(-1)
    seen = jax.ops.segment_sum(offer.reshape(-1), ids, num_segments=m)  # L_b
    k_seen = jax.ops.segment_sum((offer * K[:, None]).reshape(-1), ids, num_segments=m)
    area = pore_volume / (porosity * thickness)  # A_b (m²; m in 2D)
    # Everything per column is measured in its covering layer U_b = 0.1 d_p A_b (Eq. 9b), so that
    # no ratio is taken of volumes near float32's smallest (their squares underflow in gradients),
    # and nothing switches on or off at a threshold: uptake is continuous in the offers, which
    # finite differences and sharded layouts (different round-off) need.
    layer = jnp.where(pores, COVER_DEPTH * spacing * area, 1.0)  # U_b (m³)
    seen_u = jnp.where(pores, seen, 0.0) / layer  # L_b / U_b
    # c_b K_b = (1 − exp(−L̂)) Σ o K / L = (Σ o K / U_b) (1 − exp(−L̂)) / L̂, smooth at L̂ = 0
    cover_k = jnp.where(pores, k_seen, 0.0) / layer * _expm1_ratio(seen_u)
    depth = saturation * thickness
    new_depth = jnp.minimum(thickness, penetration_update(depth, cover_k, 1.0, dt))
    demand_u = porosity * area * jnp.maximum(new_depth - depth, 0.0) / layer
    # share of the offer taken, softmin(D, L) / L = D / (D^p + L^p)^(1/p) (Eq. 9d), with a floor
    # of 1e-6 covering layers under the p-norm (below it a column takes a vanishing share,
    # continuously; it changes nothing above it)
    share = demand_u / (demand_u ** SOFT_P + seen_u ** SOFT_P + SHARE_FLOOR ** SOFT_P) ** (1.0 / SOFT_P)
    taken = share * seen_u * layer  # U_b (m³)
    drawn = offer * gather(share, fb.j)  # [n,k] m³ (gather gives 0 at the pad index)
    given = jnp.sum(drawn, axis=1)
    fluid = volume > 0
    safe_volume = jnp.where(fluid, volume, 1.0)
    new_absorbed = jnp.where(fluid, jnp.minimum(absorbed + given / safe_volume, 1.0), absorbed)
    # book the paper exactly what the rounded a_i gave, (a_i' − a_i) V_i: a round-off correction,
    # so it carries no gradient (in exact arithmetic it is 1: a_i + ΔV_i/V_i ≤ 1 as U_b ≤ L_b)
    booked = (new_absorbed - absorbed) * volume
    gave = given > 0
    correction = jax.lax.stop_gradient(jnp.where(gave, booked / jnp.where(gave, given, 1.0), 0.0) - 1.0)
    drawn = drawn + drawn * correction[:, None]
    mass_pairs = drawn * rest_density[:, None]
    pig_pairs = mass_pairs[..., None] * pigment[:, None, :]  # [n,k,p]
    p = pigment.shape[1]
    f = jnp.asarray(f_dep, dtype)
    pig_in = jax.ops.segment_sum(pig_pairs.reshape(-1, p), ids, num_segments=m)
    mat_ids = (fb.j * n_materials + material[:, None]).reshape(-1)
    pore_liquid = jax.ops.segment_sum(drawn.reshape(-1), mat_ids, num_segments=m * n_materials)
    return Uptake(absorbed=new_absorbed, pore_liquid=pore_liquid.reshape(m, n_materials),
                  absorbed_mass=jax.ops.segment_sum(mass_pairs.reshape(-1), ids, num_segments=m),
                  surface_pigment=f * pig_in, pore_pigment=(1.0 - f) * pig_in,
                  depth=depth + jnp.where(pores, taken / jnp.where(pores, porosity * area, 1.0), 0.0))


class Absorption(Stage):
    """Lucas–Washburn uptake into the porous paper (§5, Eqs. 9–10, 9a–9d): K from Eqs. (9)–(10)
    with this step's pressure as p_h, each pore column's depth advanced from its saturation, and
    the liquid and pigment drawn from the fluid particles in contact (:func:`uptake`). Compiled
    where the scene has paper and a material with r_c > 0 (or a fitted r_c)."""

    phase = "transport"
    name = "absorption"
    feature = "absorption"

    def __call__(self, ctx: StepContext, update: StepUpdate) -> StepUpdate:
        cfg, f, new, paper = ctx.cfg, ctx.fluid, update.fluid, update.boundary
        K = washburn_coefficient(ctx.per_particle("capillary_radius"), ctx.per_particle("surface_tension"),
                                 ctx.per_particle("contact_angle"), ctx.viscosity, jnp.maximum(new.pressure, 0.0))
        pores = paper.pore_volume > 0
        fb = ctx.fb  # per-target values are taken at its rows (fb.own) and written back (fb.put)
        chi = contact_fraction(fb, pores, cfg.contact_distance, 0.1 * cfg.spacing)
        volume = fb.own(f.mass / ctx.rest_density)  # V_i (m³)
        weights, _ = deposition_weights(fb, pores)
        got = uptake(fb, paper.pore_volume, paper.saturation, volume, fb.own(new.absorbed), chi, fb.own(K),
                     fb.own(ctx.rest_density), fb.own(new.pigment), fb.own(f.material), paper.pore_liquid.shape[1],
                     cfg.spacing, cfg.paper_thickness, cfg.paper_porosity, ctx.dt, cfg.deposit_fraction, weights)
        absorbed = fb.put(got.absorbed, new.absorbed)
        depth_here = jnp.sum(weights * gather(got.depth, fb.j), axis=1)
        penetration = fb.put(jnp.where(chi > 0, depth_here, fb.own(new.penetration)), new.penetration)
        paper = eqx.tree_at(lambda q: (q.pigment, q.absorbed_mass, q.pore_liquid, q.pore_pigment), paper,
                            (paper.pigment + got.surface_pigment, paper.absorbed_mass + got.absorbed_mass,
                             paper.pore_liquid + got.pore_liquid, paper.pore_pigment + got.pore_pigment))
        new = eqx.tree_at(lambda q: (q.absorbed, q.penetration), new, (absorbed, penetration))
        return eqx.tree_at(lambda u: (u.fluid, u.boundary), update, (new, paper))
