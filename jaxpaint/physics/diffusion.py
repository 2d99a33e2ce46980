"""Pigment diffusion (docs/model.md §4: Eq. 7, and the curvature diffusivity proposal Eq. 8).

Pigment k is a mass fraction C^k (kg/kg) carried by every fluid particle; it diffuses among
all fluid neighbours, binder and solvent alike, by the Cleary & Monaghan (1999) conduction
operator (Eq. 7):

    dC_i/dt = Σ_j c_ij (C_j - C_i),
    c_ij = s · m_j/(ρ_i ρ_j) · K_ij · (-x_ij·∇_i W_ij)/(r_ij² + 0.01 h²)   ≥ 0   [1/s],

with K_ij = 4 (ρ_i D_i)(ρ_j D_j)/(ρ_i D_i + ρ_j D_j + ε_D) (harmonic, default) or
ρ_i D_i + ρ_j D_j (arithmetic). ``m_i c_ij`` is symmetric in (i, j), so on a symmetric
neighbour list Σ_i m_i dC_i/dt = 0 exactly: the operator moves pigment mass m C between
particles and never creates it. ``s`` (``laplacian_scale``, default 1 = docs/model.md as written) is
an optional constant calibration, see :func:`laplacian_lattice_scale`.

Explicit Euler with Δt Σ_j c_ij ≤ 1 is a convex combination, so the discrete maximum
principle holds; :func:`stable_substeps` gives the number of sub-steps that guarantees it and
:func:`diffuse` applies them with D held at its step-n value (docs/model.md Eq. 8, "evaluate D at
step n").

Units: lengths m, D and ω_D m²/s, densities kg/m³, masses kg, rates 1/s.
"""

from __future__ import annotations

import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float, Int

from ..sph.kernels import Kernel, lattice_offsets, lattice_volume
from ..sph.operators import Pairs, difference_sum, gather
from .base import Stage, StepContext, StepUpdate, largest, limit


def _safe_positive(x: Array) -> Array:
    return jnp.where(x > 0, x, 1.0)


def _radial_factor(ff: Pairs, h: float, reg: float) -> Float[Array, "n k"]:
    """``-x_ij·∇_i W_ij / (r_ij² + reg h²)`` ≥ 0, in m^-(dim+2); 0 on padding."""
    r2 = jnp.sum(ff.rij * ff.rij, axis=-1)
    xdotg = jnp.sum(ff.rij * ff.grad_w, axis=-1)  # ≤ 0 (kernel gradient points from i to j)
    return -xdotg * ff.mask / (r2 + reg * h * h)


def diffusivity(ff: Pairs, pigment: Float[Array, "n p"], mass_eff: Float[Array, " n"], rho: Float[Array, " n"],
                h: float, diffusivity_weight: Float[Array, " n"], curvature_coeff=1.0, kappa_max: float = 3.0,
                eps_g: float = 1e-3, reg: float = 0.01, eps_abs: float = 1e-3) -> Float[Array, "n p"]:
    """Curvature-based diffusivity D_i^k (Eq. 8 [PROPOSAL]), in m²/s.

    ``n_i = Σ_j V_j (C_j - C_i) ∇_i W_ij`` (1/m), ``L_i = 2 Σ_j V_j (C_i - C_j) x_ij·∇_i W_ij /
    (r_ij² + 0.01 h²)`` (1/m², the Brookshaw Laplacian), ``κ_i = -L_i / sqrt(|n_i|² + (ε_g/h)²)``
    (1/m) and ``D_i = ω_D,i (1 + c_κ κ̂_max tanh(|h κ_i|_s / κ̂_max))`` with V_j = m_j/ρ_j and
    the smoothed absolute value ``|u|_s = sqrt(u² + eps_abs²) - eps_abs`` (docs/model.md §7; the
    shift keeps D = ω_D exactly where κ = 0). Hence ω_D ≤ D ≤ (1 + c_κ κ̂_max) ω_D.

    ``curvature_coeff = 0`` (a Python number) returns the constant D = ω_D exactly (the
    ablation of docs/model.md §4). ``reg`` is the 0.01 of the r² + 0.01 h² guard.
    """
    n_p = pigment.shape[1]
    omega = jnp.broadcast_to(diffusivity_weight[:, None], (pigment.shape[0], n_p)).astype(pigment.dtype)
    if isinstance(curvature_coeff, (int, float)) and curvature_coeff == 0:
        return omega
    vol_j = gather(mass_eff, ff.j) / _safe_positive(gather(rho, ff.j)) * ff.mask  # [n,k] m^dim
    dc = gather(pigment, ff.j) - pigment[:, None, :]  # C_j - C_i  [n,k,p]
    grad = jnp.einsum("nk,nkp,nkd->npd", vol_j, dc, ff.grad_w)  # [n,p,dim]
    lap = 2.0 * jnp.einsum("nk,nkp,nk->np", vol_j, dc, _radial_factor(ff, h, reg))  # = 2ΣV(C_i-C_j)x·∇W/(…)
    kappa = -lap / jnp.sqrt(jnp.sum(grad * grad, axis=-1) + (eps_g / h) ** 2)
    u = h * kappa
    u_abs = jnp.sqrt(u * u + eps_abs * eps_abs) - eps_abs
    return omega * (1.0 + curvature_coeff * kappa_max * jnp.tanh(u_abs / kappa_max))


def pair_coefficients(ff: Pairs, D: Float[Array, "n p"], mass_eff: Float[Array, " n"], rho: Float[Array, " n"],
                      h: float, harmonic: bool = True, eps_D: float = 1e-20, reg: float = 0.01,
                      laplacian_scale: float = 1.0) -> Float[Array, "n k p"]:
    """Pair coefficients c_ij ≥ 0 of Eq. (7), in 1/s (zero on padding).

    ``c_ij = s m_j/(ρ_i ρ_j) K_ij (-x_ij·∇_i W_ij)/(r_ij² + reg h²)``; ``K_ij`` is the harmonic
    mean ``4 (ρ_i D_i)(ρ_j D_j)/(ρ_i D_i + ρ_j D_j + ε_D)`` or, with ``harmonic=False``, the
    arithmetic ``ρ_i D_i + ρ_j D_j`` (kg/(m·s)); both equal 2ρD for equal sides (ε_D aside).
    """
    rho_i = _safe_positive(rho)
    rho_j = _safe_positive(gather(rho, ff.j))
    a_i = (rho_i[:, None] * D)[:, None, :]  # [n,1,p]
    a_j = gather(rho[:, None] * D, ff.j)  # [n,k,p]
    if harmonic:
        k_ij = 4.0 * a_i * a_j / (a_i + a_j + eps_D)
    else:
        k_ij = a_i + a_j
    geo = laplacian_scale * gather(mass_eff, ff.j) * _radial_factor(ff, h, reg) / (rho_i[:, None] * rho_j)
    return geo[..., None] * k_ij


def pigment_rate(ff: Pairs, pigment: Float[Array, "n p"], D: Float[Array, "n p"], mass_eff: Float[Array, " n"],
                 rho: Float[Array, " n"], h: float, harmonic: bool = True, eps_D: float = 1e-20,
                 reg: float = 0.01, laplacian_scale: float = 1.0) -> Float[Array, "n p"]:
    """dC_i^k/dt of Eq. (7), in 1/s: ``Σ_j c_ij (C_j - C_i)`` (see :func:`pair_coefficients`).

    Equivalent to docs/model.md's ``Σ_j m_j/(ρ_iρ_j) K_ij (C_i - C_j) x_ij·∇W/(r² + 0.01h²)`` because
    x_ij·∇_iW_ij ≤ 0. For equal D and ρ it is D times the Brookshaw Laplacian, which on a
    lattice equals D ∇²C times the lattice factor 1/:func:`laplacian_lattice_scale`.
    Σ_i m_i dC_i/dt = 0 to round-off on a symmetric neighbour list (``m`` = ``mass_eff``).
    """
    c = pair_coefficients(ff, D, mass_eff, rho, h, harmonic, eps_D, reg, laplacian_scale)
    return difference_sum(c, ff.j, pigment)


def diffusion_number(ff: Pairs, D: Float[Array, "n p"], mass_eff: Float[Array, " n"], rho: Float[Array, " n"],
                     h: float, dt, harmonic: bool = True, eps_D: float = 1e-20, reg: float = 0.01,
                     laplacian_scale: float = 1.0) -> Float[Array, ""]:
    """``max_{i,k} Δt Σ_j c_ij`` (dimensionless): explicit Euler keeps min C ≤ C ≤ max C iff ≤ 1 (§4)."""
    c = pair_coefficients(ff, D, mass_eff, rho, h, harmonic, eps_D, reg, laplacian_scale)
    return dt * jnp.max(jnp.sum(c, axis=1), initial=0.0)


def stable_substeps(ff: Pairs, D: Float[Array, "n p"], mass_eff: Float[Array, " n"], rho: Float[Array, " n"],
                    h: float, dt, courant: float = 1.0, harmonic: bool = True, eps_D: float = 1e-20,
                    reg: float = 0.01, laplacian_scale: float = 1.0) -> Int[Array, ""]:
    """Smallest sub-step count ``n ≥ 1`` with ``(Δt/n) max_i Σ_j c_ij ≤ courant`` (int32 scalar).

    ``courant ≤ 1`` guarantees the maximum principle. The result is a traced value: a caller
    that needs a static count (:func:`diffuse`) evaluates it outside ``jit`` (``int(...)``) or
    picks a fixed bound from it once (e.g. from the initial state, with a margin).
    """
    num = diffusion_number(ff, D, mass_eff, rho, h, dt, harmonic, eps_D, reg, laplacian_scale)
    return jnp.maximum(1, jnp.ceil(num / courant)).astype(jnp.int32)


def diffuse(ff: Pairs, pigment: Float[Array, "n p"], D: Float[Array, "n p"], mass_eff: Float[Array, " n"],
            rho: Float[Array, " n"], h: float, dt, substeps: int = 1, harmonic: bool = True,
            eps_D: float = 1e-20, reg: float = 0.01, laplacian_scale: float = 1.0) -> Float[Array, "n p"]:
    """C^{n+1}: ``substeps`` explicit-Euler steps of Eq. (7) with Δt/substeps each (static int).

    The pair coefficients (D, ρ, masses and geometry at step n) are computed once and held
    fixed over the sub-steps; Σ_i m_i C_i is conserved by every sub-step.
    """
    if int(substeps) != substeps or substeps < 1:
        raise ValueError(f"substeps must be a positive integer, got {substeps!r}")
    substeps = int(substeps)
    c = pair_coefficients(ff, D, mass_eff, rho, h, harmonic, eps_D, reg, laplacian_scale)
    h_dt = dt / substeps

    def body(_, cc):
        return cc + h_dt * difference_sum(c, ff.j, cc)

    if substeps == 1:
        return body(0, pigment)
    return jax.lax.fori_loop(0, substeps, body, pigment)


def laplacian_lattice_scale(kernel: Kernel, spacing: float, reg: float = 0.01) -> float:
    """Calibration s making Eq. (7) exact for quadratic C on the prototype lattice (host side).

    On a simple cubic (square) lattice of ``spacing`` d_p with V = 1/Σ W (docs/model.md §1), the
    operator gives D ∇²C · (1/dim) Σ_j V (-x_ij·∇W_ij) r_ij²/(r_ij² + reg h²), and the lattice
    sum is not 1: for the spiky gradient at h = 2 d_p it is ≈ 0.85 in 2D and ≈ 0.92 in 3D (the
    0.01 h² guard alone costs 3–5 %). Passing ``laplacian_scale = s`` (this function's value)
    removes that bias at the resolution of the lattice, like PCISPH's prototype δ; s is a
    constant, so conservation and the maximum principle are unaffected.
    """
    pts = lattice_offsets(kernel.dim, spacing, kernel.h)
    vol = lattice_volume(kernel, spacing)
    with jax.ensure_compile_time_eval():
        g = np.asarray(kernel.grad_w(jnp.asarray(pts)), np.float64)
    r2 = np.sum(pts * pts, axis=-1)
    # rij = pts (x_i - x_j with x_i at the origin ⇒ rij = -x_j; the sum is symmetric anyway)
    moment = np.sum(vol * (-np.sum(pts * g, -1)) * r2 / (r2 + reg * kernel.h ** 2)) / kernel.dim
    if not (moment > 0 and math.isfinite(moment)):
        raise ValueError(f"lattice moment {moment} is not positive: spacing {spacing} vs h {kernel.h}")
    return float(1.0 / moment)


def substep_bound(support: float, diffusivity_weight: float, curvature_coeff: float, curvature_max: float) -> float:
    """Largest explicit sub-step of Eq. (7) (s): 0.1 h² / (ω_D (1 + c_κ κ̂_max)) (§4, §6), with the
    largest diffusivity Eq. (8) can give; ``inf`` for ω_D = 0."""
    return limit(0.1 * support * support, diffusivity_weight * (1.0 + curvature_coeff * curvature_max))


def substeps_for(dt: float, bound: float) -> int:
    """Sub-steps n ≥ 1 with Δt/n within ``bound`` (forgiving float32 rounding of the parameters)."""
    if not math.isfinite(bound):
        return 1
    return max(1, int(math.ceil(dt / bound * (1 - 1e-6))))


class Diffusion(Stage):
    """Pigment diffusion (§4): D at step n by Eq. (8), then ``cfg.diffusion_substeps`` explicit
    sub-steps of Eq. (7). Compiled where a material has ω_D > 0 (or a fitted ω_D) and pigment."""

    phase = "transport"
    name = "diffusion"

    @classmethod
    def needed(cls, cfg) -> bool:
        return cfg.features.diffusion and cfg.features.n_pigments > 0

    def __call__(self, ctx: StepContext, update: StepUpdate) -> StepUpdate:
        cfg, f = ctx.cfg, ctx.fluid
        h = ctx.kernel.h
        D = diffusivity(ctx.ff, f.pigment, ctx.mass, ctx.rho, h, ctx.per_particle("diffusivity_weight"),
                        cfg.curvature_coeff, cfg.curvature_max)
        pigment = diffuse(ctx.ff, f.pigment, D, ctx.mass, ctx.rho, h, ctx.dt, cfg.diffusion_substeps,
                          harmonic=cfg.diffusion_harmonic)
        return eqx.tree_at(lambda u: u.fluid.pigment, update, pigment)

    def dt_bounds(self, cfg, params) -> dict[str, float]:
        """The sub-step bound of :func:`substep_bound` times ``cfg.diffusion_substeps``: a limit on Δt."""
        one = substep_bound(cfg.support, largest(params.diffusivity_weight), cfg.curvature_coeff, cfg.curvature_max)
        return {"diffusion": one * cfg.diffusion_substeps}
