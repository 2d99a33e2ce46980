"""Viscosity (docs/model.md Eq. 4): explicit Müller form and an implicit, CG-solved backward-Euler form.

Eq. (4), with the symmetric pair viscosity μ_ij = (μ_i + μ_j)/2 and optional wall friction
(wall particles at their prescribed velocity, mass ρ0_i V_b and density ρ0_i):

    a_i = (1/ρ_i) Σ_j μ_ij m_j (v_j - v_i)/ρ_j ∇²W_ij + (1/ρ_i) Σ_b μ_i V_b (v_b - v_i) ∇²W_ib.

The implicit form solves backward Euler ``(M - Δt M A) v' = M v* + Δt M a_wall(v_b)`` for the
new velocity. Multiplied by the masses the operator is symmetric positive definite (a weighted
graph Laplacian plus the mass matrix), so conjugate gradients apply; the solve goes through
``jax.lax.custom_linear_solve`` (via ``jax.scipy.sparse.linalg.cg``) and is differentiated
implicitly, not by unrolling the iterations. This removes the viscous Δt limit
0.125 ρ0 h²/μ of §6.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

from ..sph.kernels import Kernel
from ..sph.operators import Pairs, component_sum, difference_sum, gather, gather_components
from .base import Stage, StepContext, StepUpdate, largest, limit


def _pair_coefficients(kernel: Kernel, ff: Pairs, fb: Pairs, mass_eff, rho, mu, boundary_volume, friction: bool):
    """c_ij = μ_ij m_j ∇²W_ij /(ρ_i ρ_j) [1/s] and wall c_ib = μ_i V_b ∇²W_ib / ρ_i [1/s]."""
    mu_ij = 0.5 * (mu[:, None] + gather(mu, ff.j))
    rho_j = gather(rho, ff.j)
    rho_j = jnp.where(ff.mask > 0, rho_j, 1.0)
    c_ff = mu_ij * gather(mass_eff, ff.j) * kernel.lap_visc(ff.r) * ff.mask / (rho[:, None] * rho_j)
    if friction:
        rho_i = fb.own(rho)[:, None]
        c_fb = fb.own(mu)[:, None] * gather(boundary_volume, fb.j) * kernel.lap_visc(fb.r) * fb.mask / \
            jnp.where(rho_i > 0, rho_i, 1.0)  # (a compact list's padding rows have ρ = 0)
    else:
        c_fb = jnp.zeros_like(fb.mask)
    return c_ff, c_fb


def viscous_accel(kernel: Kernel, ff: Pairs, fb: Pairs, v: Float[Array, "n dim"], v_b: Float[Array, "m dim"],
                  mass_eff: Float[Array, " n"], rho: Float[Array, " n"], mu: Float[Array, " n"],
                  boundary_volume: Float[Array, " m"], friction: bool = True) -> Float[Array, "n dim"]:
    """Explicit Eq. (4) acceleration (m/s²)."""
    c_ff, c_fb = _pair_coefficients(kernel, ff, fb, mass_eff, rho, mu, boundary_volume, friction)
    a = difference_sum(c_ff, ff.j, v)
    return a + fb.spread(difference_sum(c_fb, fb.j, v_b, target=fb.own(v)))


def implicit_viscosity(kernel: Kernel, dt: float, ff: Pairs, fb: Pairs, v_star: Float[Array, "n dim"],
                       v_b: Float[Array, "m dim"], mass_eff: Float[Array, " n"], rho: Float[Array, " n"],
                       mu: Float[Array, " n"], boundary_volume: Float[Array, " m"], friction: bool = True,
                       tol: float = 1e-5, max_iterations: int = 100):
    """Backward-Euler viscous velocity v' with (I - Δt A) v' = v* + Δt a_wall(v_b).

    Returns ``(v', residual)``: the system is solved by Jacobi-preconditioned CG in the
    mass-weighted (symmetric) form, and ``residual`` = ‖A v' − b‖ / ‖b‖ is the relative residual
    it reached (a diagnostic, not differentiated). Massless (absorbed) particles keep v'.
    """
    c_ff, c_fb = _pair_coefficients(kernel, ff, fb, mass_eff, rho, mu, boundary_volume, friction)
    m = jnp.maximum(mass_eff, 1e-30 * jnp.max(mass_eff))
    wall_rate = fb.spread(jnp.sum(c_fb, 1))  # Σ_b c_ib (1/s)
    diag = m * (1.0 + dt * (jnp.sum(c_ff, 1) + wall_rate))

    def matvec(u):
        lap = difference_sum(c_ff, ff.j, u)
        return m[:, None] * (u - dt * lap) + (dt * m * wall_rate)[:, None] * u

    wall = fb.spread(component_sum(c_fb, gather_components(v_b, fb.j)))
    rhs = m[:, None] * (v_star + dt * wall)
    inv_diag = 1.0 / diag
    # CG for the correction v' − v* from zero, not for v' from x0 = v*: jax's cg starts the
    # tangent (forward mode) and transpose (reverse mode) solves of custom_linear_solve from the
    # same x0, so from v* a zero right-hand side (a parameter that does not move the particles,
    # a cotangent the loss does not see) ran max_iterations and left their remainder in the
    # derivative, which the chaotic motion of a long rollout grows (the 3D watercolour drop, 300
    # steps: d x / d ln ω_D = 10 m where it is 0). From zero such a solve returns exactly zero.
    # The primal iterates are the same in exact arithmetic, but the stop (‖r‖ ≤ tol ‖b‖) is now
    # relative to the correction's right-hand side b − A v*, a stricter stop (measured by the
    # review: 2.8 → 3.9 CG iterations per step on the 2D watercolour drop, |Δv| ≤ 2.3e-6 m/s).
    dv, _ = jax.scipy.sparse.linalg.cg(matvec, rhs - matvec(v_star), tol=tol, maxiter=max_iterations,
                                       M=lambda r: inv_diag[:, None] * r)
    v_new = v_star + dv
    fixed = jax.lax.stop_gradient(v_new)
    residual = jnp.linalg.norm(matvec(fixed) - jax.lax.stop_gradient(rhs)) / \
        (jnp.linalg.norm(jax.lax.stop_gradient(rhs)) + 1e-30)
    return v_new, residual


class ViscositySolver(Stage):
    """The viscosity stages: compiled where ``Features.viscosity`` names their ``solver``."""

    name = "viscosity"
    solver = "none"

    @classmethod
    def needed(cls, cfg) -> bool:
        return cfg.features.viscosity == cls.solver


class ExplicitViscosity(ViscositySolver):
    """Eq. (4) evaluated at step n and added to the non-pressure acceleration; limited by the
    viscous bound 0.125 ρ0 h²/μ of §6."""

    phase = "force"
    solver = "explicit"

    def __call__(self, ctx: StepContext, update: StepUpdate) -> StepUpdate:
        b = ctx.boundary
        a = viscous_accel(ctx.kernel, ctx.ff, ctx.fb, ctx.fluid.v, b.velocity, ctx.mass, ctx.rho, ctx.viscosity,
                          b.volume, ctx.cfg.boundary_friction)
        return eqx.tree_at(lambda u: u.accel, update, update.accel + a)

    def dt_bounds(self, cfg, params) -> dict[str, float]:
        """0.125 ρ0 h² / μ (§6) at the most viscous material and lightest rest density."""
        rho0 = float(jnp.min(params.rest_density))
        return {"viscous": limit(0.125 * rho0 * cfg.support ** 2, largest(params.viscosity))}


class ImplicitViscosity(ViscositySolver):
    """Backward Euler of Eq. (4) on the velocity predicted from every explicit force
    (:func:`implicit_viscosity`); replaces the non-pressure acceleration by (v' − v)/Δt. No Δt bound."""

    phase = "implicit"
    solver = "implicit"

    def __call__(self, ctx: StepContext, update: StepUpdate) -> StepUpdate:
        b, cfg, v = ctx.boundary, ctx.cfg, ctx.fluid.v
        v_star = v + ctx.dt * update.accel
        v_visc, residual = implicit_viscosity(ctx.kernel, ctx.dt, ctx.ff, ctx.fb, v_star, b.velocity, ctx.mass,
                                              ctx.rho, ctx.viscosity, b.volume, cfg.boundary_friction, cfg.cg_tol,
                                              cfg.cg_max_iterations)
        return eqx.tree_at(lambda u: (u.accel, u.solver_residual), update,
                           ((v_visc - v) / ctx.dt, jnp.maximum(update.solver_residual, residual)))
