"""PCISPH pressure (Solenthaler & Pajarola 2009; docs/model.md §3.2, Eq. 3).

The pressure acceleration uses the symmetric form of Eq. (3) with the rest density in the
denominators, ``-Σ_j m_j (p_i/ρ0_i² + p_j/ρ0_j²) ∇W_ij - (p_i/ρ0_i²) Σ_b ρ0_i V_b ∇W_ib``,
as PCISPH's δ derivation assumes (and as SPlisHSPlasH implements it): the pair term stays
antisymmetric, so momentum is conserved, and the kernel-gradient sums are computed once per
step, leaving one gather of ``p/ρ0²`` per iteration.

"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Float, Int

from ..sph.kernels import Kernel
from ..sph.operators import Box, Pairs, gradient_sum
from .base import Stage, StepContext, StepUpdate
from .density import density_at


class PressureResult(eqx.Module):
    """PCISPH outcome: pressure (Pa) and pressure acceleration (m/s²) per particle, the final
    density-error residual (relative) and the iterations used."""
    pressure: Float[Array, " n"]
    accel: Float[Array, "n dim"]
    residual: Float[Array, ""]
    iterations: Int[Array, ""]


def pressure_accel(ff: Pairs, self_sum: Float[Array, "n dim"], q: Float[Array, " n"],
                   mass_eff: Float[Array, " n"]) -> Float[Array, "n dim"]:
    """Eq. (3) with q = p/ρ0²: a_i = -q_i S_i - Σ_j m_j q_j ∇W_ij (m/s²), where
    S_i = Σ_j m_j ∇W_ij + Σ_b ρ0_i V_b ∇W_ib already holds the boundary term."""
    return -q[:, None] * self_sum - gradient_sum(ff, mass_eff * q)


def pcisph(kernel: Kernel, box: Box, delta: float, dt: float, ff: Pairs, fb: Pairs,
           x: Float[Array, "n dim"], v: Float[Array, "n dim"], a_np: Float[Array, "n dim"],
           mass_eff: Float[Array, " n"], rest_density: Float[Array, " n"], weight: Float[Array, " n"],
           x_b: Float[Array, "m dim"], boundary_volume: Float[Array, " m"], *, iterations: int,
           min_iterations: int, tol: float, fixed: bool, relaxation: float = 0.5,
           self_mass: Float[Array, " n"] | None = None) -> PressureResult:
    """Predictive–corrective pressure loop. ``weight`` (0..1) masks targets that cannot move
    (fully absorbed particles); ``self_mass`` is the own-term mass of the density (see
    :func:`jaxpaint.physics.density.density`).

    The update is ``p ← max(p + ω δ e, 0)`` with the signed error e = ρ* − ρ0 and a relaxation
    ω (default 0.5): clamping the pressure rather than the error lets an over-corrected region
    release pressure within the loop, and ω < 1 damps the Jacobi-like overshoot next to walls
    and corners, where a prototype-derived δ is too large (measured: ω = 1 pumps energy into a
    resting tank, ω = 0.5 keeps it still). The pressure starts from zero each step.

    In ``fixed`` mode exactly ``iterations`` corrections run (differentiable by scan);
    otherwise a ``while_loop`` stops once ``max e/ρ0 ≤ tol`` after ``min_iterations``.
    """
    inv_rho0_sq = 1.0 / (rest_density * rest_density)
    # S_i = Σ_j m_j ∇W_ij + Σ_b ρ0_i V_b ∇W_ib, fixed for the step (Akinci boundary term)
    self_sum = gradient_sum(ff, mass_eff) + rest_density[:, None] * fb.spread(gradient_sum(fb, boundary_volume))

    def body(carry):
        p, a_p, _, it = carry
        v_star = v + dt * (a_np + a_p)
        x_star = x + dt * v_star
        rho_star = density_at(kernel, box, x_star, ff.j, x_b, fb.j, mass_eff, rest_density, boundary_volume,
                              self_mass, rows_fb=fb.rows)
        err = (rho_star - rest_density) * weight
        p = jnp.maximum(p + relaxation * delta * err, 0.0)
        a_p = pressure_accel(ff, self_sum, p * inv_rho0_sq, mass_eff)
        return p, a_p, jnp.max(jnp.maximum(err, 0.0) / rest_density, initial=0.0), it + 1

    n, dim = x.shape
    init = (jnp.zeros((n,), x.dtype), jnp.zeros((n, dim), x.dtype), jnp.asarray(jnp.inf, x.dtype),
            jnp.zeros((), jnp.int32))
    if fixed:
        p, a_p, res, it = jax.lax.fori_loop(0, iterations, lambda _, c: body(c), init)
    else:
        def cond(c):
            _, _, res, it = c
            return (it < iterations) & ((it < min_iterations) | (res > tol))

        p, a_p, res, it = jax.lax.while_loop(cond, body, init)
    return PressureResult(pressure=p, accel=a_p, residual=res, iterations=it)


class PCISPH(Stage):
    """The pressure solve of §3.2 on the non-pressure acceleration of the stages before it."""

    phase = "pressure"
    name = "pressure"

    @classmethod
    def needed(cls, cfg) -> bool:
        return cfg.pressure_solver == "pcisph"

    def __call__(self, ctx: StepContext, update: StepUpdate) -> StepUpdate:
        cfg, f, b = ctx.cfg, ctx.fluid, ctx.boundary
        res = pcisph(ctx.kernel, ctx.box, ctx.pcisph_delta, ctx.dt, ctx.ff, ctx.fb, f.x, f.v, update.accel, ctx.mass,
                     ctx.rest_density, ctx.weight, b.x, b.volume, iterations=cfg.pci_iterations,
                     min_iterations=cfg.pci_min_iterations, tol=cfg.pci_tol, fixed=cfg.pci_fixed,
                     relaxation=cfg.pci_relaxation, self_mass=ctx.own_mass)
        fluid = eqx.tree_at(lambda q: q.pressure, update.fluid, res.pressure)
        return eqx.tree_at(lambda u: (u.pressure_accel, u.fluid, u.pressure_residual, u.pressure_iterations), update,
                           (res.accel, fluid, res.residual, res.iterations))
