"""Viscoelastic strain and elastic force (docs/model.md §3, Eq. 5, and §3.1, A.3–A.7).

The binder carries an elastic strain ε (dimensionless, symmetric [dim, dim]) that grows with
the strain rate D = sym(∇v) and relaxes plastically above the von Mises yield point
(Goktekin et al. 2004, as used by Chang et al. 2009). Its stress σ = μ_e ε (Pa) enters the
momentum equation through the symmetric SPH divergence of Eq. (5).

Order within a step (docs/model.md §3.1 and §6): :func:`velocity_gradient` (A.4) at step n, then
:func:`update_strain` (A.3, A.5–A.7) giving ε^{n+1}, then :func:`elastic_accel` (Eq. 5) with
ε^{n+1}.

Dimension: the deviator of A.5 is ε' = ε - tr(ε)/dim · I, i.e. 1/3 in 3D as in docs/model.md and
1/2 in 2D, so that ε' is traceless in the simulated space. (A 2D vertical slice could also be
read as plane strain with ε_zz = 0, whose 3D deviator has in-plane part ε - tr(ε)/3 · I and
an out-of-plane component; that variant is not implemented.)

All functions are pure, jittable and differentiable; neighbour padding contributes zero.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float

from ..sph.operators import Pairs, gather
from .base import Stage, StepContext, StepUpdate, largest, limit


def _safe_positive(x: Array) -> Array:
    """``x`` where positive, else 1 (guards divisions by a density of padding/absorbed slots)."""
    return jnp.where(x > 0, x, 1.0)


def velocity_gradient(ff: Pairs, v: Float[Array, "n dim"], mass_eff: Float[Array, " n"],
                      rho: Float[Array, " n"]) -> Float[Array, "n dim dim"]:
    """SPH velocity gradient (A.4), in 1/s.

    ``(∇v)_i = Σ_j (m_j/ρ_j) (v_j - v_i) ⊗ ∇_i W_ij`` with ``[a, b] = ∂v_a/∂x_b``: for a linear
    field v = G x on a full, symmetric neighbourhood this gives λ G, where
    λ = (1/dim) Σ_j V_j r_ij (-W'(r_ij)) is the kernel's lattice moment (λ → 1 in the continuum
    limit; ≈ 0.87 for the spiky gradient at h = 2 d_p in 2D). Only sym(∇v) is used downstream.

    Args:
        ff: fluid–fluid pairs (``grad_w`` = ∇_i W_ij, 1/m^{dim+1}).
        v: velocities (m/s).
        mass_eff: effective masses (1 - a_j) m_j (kg).
        rho: densities (kg/m³).
    """
    vol_j = gather(mass_eff, ff.j) / _safe_positive(gather(rho, ff.j))  # [n,k] m^dim
    dv = gather(v, ff.j) - v[:, None, :]  # [n,k,dim]
    return jnp.einsum("nk,nka,nkb->nab", vol_j * ff.mask, dv, ff.grad_w)


def _smooth_relu(x: Array, smooth) -> Array:
    """max(0, x) for ``smooth == 0`` (static), else the softplus ``τ log(1 + e^{x/τ})``, τ = smooth."""
    if isinstance(smooth, (int, float)) and smooth == 0:
        return jnp.maximum(x, 0.0)
    return smooth * jax.nn.softplus(x / smooth)


def deviator(strain: Float[Array, "n dim dim"]) -> Float[Array, "n dim dim"]:
    """ε' = ε - tr(ε)/dim · I (A.5; 1/3 in 3D, 1/2 in 2D — see the module docstring)."""
    dim = strain.shape[-1]
    tr = jnp.trace(strain, axis1=-2, axis2=-1)
    return strain - (tr / dim)[..., None, None] * jnp.eye(dim, dtype=strain.dtype)


def plastic_rate(strain: Float[Array, "n dim dim"], plastic_decay: Float[Array, " n"],
                 yield_point: Float[Array, " n"], smooth: float = 0.0,
                 eps: float = 1e-6) -> Float[Array, "n dim dim"]:
    """Plastic strain rate (A.6), in 1/s: ``α ε'/‖ε'‖_F · max(0, ‖ε'‖_F - γ_Y)``.

    ``‖ε'‖_F`` is the safe norm ``sqrt(‖ε'‖_F² + eps²)`` (docs/model.md §7), finite in gradient at
    ε' = 0. With ``smooth = τ_Y > 0`` the max is a softplus of temperature τ_Y (docs/model.md §7): the
    rate is then nonzero, but O(τ_Y e^{-(γ_Y - ‖ε'‖)/τ_Y}), below the yield point and ≈ α τ_Y log 2
    at it; ``smooth = 0`` (a Python number) is the exact max.
    """
    dev = deviator(strain)
    norm = jnp.sqrt(jnp.sum(dev * dev, axis=(-2, -1)) + eps * eps)
    excess = _smooth_relu(norm - yield_point, smooth)
    return (plastic_decay * excess / norm)[:, None, None] * dev


def update_strain(strain: Float[Array, "n dim dim"], grad_v: Float[Array, "n dim dim"], dt,
                  plastic_decay: Float[Array, " n"], yield_point: Float[Array, " n"],
                  is_elastic: Bool[Array, " n"] | Float[Array, " n"], smooth: float = 0.0,
                  eps: float = 1e-6) -> Float[Array, "n dim dim"]:
    """Explicit strain update (A.7, with A.3 and A.5–A.6); dimensionless.

    ``ε^{n+1} = ε^n + Δt [D^n - α ε'^n/‖ε'^n‖_F · max(0, ‖ε'^n‖_F - γ_Y)]`` with
    ``D = (∇v + ∇vᵀ)/2`` (A.3). Under a constant deviatoric D' the deviator saturates at
    ``‖ε'‖_F = γ_Y + ‖D'‖_F/α`` (the fixed point is independent of Δt; convergence needs α Δt < 1).
    The trace part is not relaxed (A.6 acts on the deviator only).

    Args:
        strain: ε^n [n, dim, dim].
        grad_v: velocity gradient (A.4) at step n, 1/s.
        dt: time step (s).
        plastic_decay: α per particle (1/s).
        yield_point: γ_Y per particle (dimensionless).
        is_elastic: particles that carry strain (binder with μ_e > 0); any nonzero value counts
            as elastic. Others get ε^{n+1} = 0 exactly.
        smooth: softplus temperature τ_Y for the yield max (0 → exact max), see
            :func:`plastic_rate`.
        eps: guard of the safe Frobenius norm.
    """
    d = 0.5 * (grad_v + jnp.swapaxes(grad_v, -1, -2))
    new = strain + dt * (d - plastic_rate(strain, plastic_decay, yield_point, smooth, eps))
    elastic = jnp.asarray(is_elastic) != 0
    return jnp.where(elastic[:, None, None], new, jnp.zeros_like(new))


def elastic_accel(ff: Pairs, strain_new: Float[Array, "n dim dim"], elasticity: Float[Array, " n"],
                  mass_eff: Float[Array, " n"], rho: Float[Array, " n"]) -> Float[Array, "n dim"]:
    """Elastic acceleration (Eq. 5), in m/s², for all receivers.

    ``a_i = Σ_j m_j (σ_i/ρ_i² + σ_j/ρ_j²) ∇_i W_ij`` with ``σ = μ_e ε^{n+1}`` (Pa); the
    matrix acts on the gradient, ``(σ ∇W)_a = σ_ab ∂_b W``.

    Sign: this is the symmetric SPH form of ``(1/ρ) ∇·S`` for a total stress S. Eq. (3) is the
    same form with S = -p I, giving ``-Σ_j m_j (p_i/ρ_i² + p_j/ρ_j²) ∇_i W_ij``; the elastic
    stress enters S as ``+σ``, hence the plus sign here, and σ = -p I reproduces Eq. (3)
    exactly. Tension (σ > 0) therefore pulls particles together, like a negative pressure.

    Solvent has μ_e = 0, hence σ = 0, but it is still a receiver: a solvent particle next to
    binder feels ``m_j σ_j/ρ_j² ∇W``, which is the reaction to the binder's force, so
    Σ_i m_i a_i = 0 exactly on a symmetric neighbour list (pair terms are antisymmetric because
    ∇_j W_ji = -∇_i W_ij).

    Args:
        ff: fluid–fluid pairs.
        strain_new: ε^{n+1} from :func:`update_strain`.
        elasticity: μ_e per particle (Pa); 0 for solvent.
        mass_eff: effective masses (kg).
        rho: densities (kg/m³).
    """
    rho_i = _safe_positive(rho)
    q = (elasticity / (rho_i * rho_i))[:, None, None] * strain_new  # σ/ρ² [n,d,d], m⁵/(kg s²)
    q_j = gather(q, ff.j)  # zero at padding
    m_j = gather(mass_eff, ff.j) * ff.mask
    s = q[:, None, :, :] + q_j  # [n,k,d,d]
    return jnp.einsum("nk,nkab,nkb->na", m_j, s, ff.grad_w)


class Elasticity(Stage):
    """Viscoelastic binder (§3, §3.1): ε^{n+1} by A.7 from ∇v at step n (A.4), then the elastic
    acceleration of Eq. (5) with ε^{n+1}. Compiled where a material has μ_e > 0 (or is fitted)."""

    phase = "force"
    name = "elasticity"
    feature = "elastic"

    def __call__(self, ctx: StepContext, update: StepUpdate) -> StepUpdate:
        f = ctx.fluid
        grad_v = velocity_gradient(ctx.ff, f.v, ctx.mass, ctx.rho)
        mu_e = ctx.per_particle("elasticity")
        strain = update_strain(f.strain, grad_v, ctx.dt, ctx.per_particle("plastic_decay"),
                               ctx.per_particle("yield_point"), mu_e > 0, ctx.cfg.plastic_smooth)
        accel = update.accel + elastic_accel(ctx.ff, strain, mu_e, ctx.mass, ctx.rho)
        fluid = eqx.tree_at(lambda q: q.strain, update.fluid, strain)
        return eqx.tree_at(lambda u: (u.accel, u.fluid), update, (accel, fluid))

    def dt_bounds(self, cfg, params) -> dict[str, float]:
        """Elastic wave bound 0.4 h / √(μ_e/ρ0) (§6), at the stiffest material and lightest rest density."""
        me = largest(params.elasticity)
        rho0 = float(jnp.min(params.rest_density))
        return {"elastic": limit(0.4 * cfg.support, (me / rho0) ** 0.5 if me > 0 else 0.0)}
