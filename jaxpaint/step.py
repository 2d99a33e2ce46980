"""One time step from the stages a scene needs (docs/model.md §6), and rollouts by ``lax.scan``.

``step(cfg, params, state) -> state`` is pure; ``cfg`` is static. The stages are
:class:`jaxpaint.physics.Stage` modules on one interface (see :mod:`jaxpaint.physics.base`). The neighbour lists are
re-used while no particle has moved more than half the skin and rebuilt inside the step (a
``lax.cond``) otherwise; overflow is carried as data and handled by the driver
(:mod:`jaxpaint.driver`). Broken limits (NaN/Inf, compression, speed) are recorded in
``state.health`` as data and raised at the boundary, never silently.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

from .config import SimConfig
from .failure import Failure, raise_if_failed
from .params import Materials
from .physics import StepContext, StepUpdate, stages_for
from .physics.density import density
from .sph.neighbors import NeighborList, update
from .sph.operators import Box, make_pairs
from .state import Fluid, Health, State


def box_of(cfg: SimConfig) -> Box:
    """The periodic box (lengths in m, 0 on non-periodic axes) of ``cfg``'s neighbour grid."""
    return Box(length=tuple(float(v) for v in cfg.periodic_length))


def rebuild_neighbors(cfg: SimConfig, x, boundary) -> tuple[NeighborList, NeighborList]:
    """Fresh fluid–fluid and fluid–boundary lists at positions ``x`` (no gradient)."""
    ff = update(cfg.fluid_neighbors, x, x)
    fb = update(cfg.boundary_neighbors, x, boundary.x, boundary.cells)
    return ff, fb


def _merge_overflow(old: NeighborList, new: NeighborList) -> NeighborList:
    targets = None if new.max_targets is None else jnp.maximum(old.max_targets, new.max_targets)
    return NeighborList(idx=new.idx, max_count=jnp.maximum(old.max_count, new.max_count),
                        max_row=jnp.maximum(old.max_row, new.max_row), overflow=old.overflow | new.overflow,
                        rows=new.rows, max_targets=targets)


def refresh_neighbors(cfg: SimConfig, state: State) -> State:
    """Rebuild the lists if any particle moved more than half the skin since the last build."""
    box = box_of(cfg)
    x = jax.lax.stop_gradient(state.fluid.x)
    disp = box.minimum_image(x - state.x_ref)
    moved = jnp.max(jnp.sum(disp * disp, -1), initial=0.0)
    need = moved > (0.5 * cfg.skin) ** 2

    def rebuild(s: State) -> State:
        ff, fb = rebuild_neighbors(cfg, x, s.boundary)
        health = _replace(s.health, rebuilds=s.health.rebuilds + 1)
        return _replace(s, fluid_nbrs=_merge_overflow(s.fluid_nbrs, ff),
                        boundary_nbrs=_merge_overflow(s.boundary_nbrs, fb), x_ref=x, health=health)

    return jax.lax.cond(need, rebuild, lambda s: s, state)


def _replace(module, **changes):
    """Functional update of an ``eqx.Module``'s fields."""
    import equinox as eqx

    names = list(changes)
    return eqx.tree_at(lambda m: [getattr(m, k) for k in names], module, [changes[k] for k in names],
                       is_leaf=lambda v: v is None)


def step(cfg: SimConfig, params: Materials, state: State, dt=None) -> State:
    """Advance one time step Δt = ``cfg.dt`` (docs/model.md §6, steps 1–9).

    Builds the step's :class:`~jaxpaint.physics.StepContext` (pairs, effective masses, densities
    of §2, per-particle parameters), walks the configured stages (:func:`jaxpaint.physics.stages_for`),
    integrates by symplectic Euler (particles the paper has nearly drained rest) and records the health.
    ``dt`` (a scalar, may be traced) overrides ``cfg.dt`` without recompiling: the driver passes
    each chunk's step as data. PCISPH's δ ∝ 1/Δt² is rescaled from ``cfg.dt``.
    """
    state = refresh_neighbors(cfg, state)
    ctx = step_context(cfg, params, state, dt)
    update = first_update(ctx, state)
    for stage in stages_for(cfg):
        update = stage(ctx, update)
    return integrate(ctx, update, state)


def first_update(ctx: StepContext, state: State) -> StepUpdate:
    """The update a step's stages start from: gravity (its :func:`ghost_gravity` share where the
    paper drinks), no pressure, the context's fields and the state's internal pigment."""
    f = ctx.fluid
    gravity = jnp.broadcast_to(jnp.asarray(ctx.cfg.gravity, f.x.dtype), f.x.shape)
    if ctx.cfg.features.absorption:
        gravity = gravity * ghost_gravity(f.absorbed)[:, None]
    zero = jnp.zeros((), f.x.dtype)
    return StepUpdate(accel=gravity, pressure_accel=jnp.zeros_like(f.x), fluid=f, boundary=ctx.boundary,
                      pigment_internal=state.pigment_internal, pressure_residual=zero,
                      pressure_iterations=jnp.zeros((), jnp.int32), solver_residual=zero)


def step_context(cfg: SimConfig, params: Materials, state: State, dt=None) -> StepContext:
    """The per-step context every stage reads (docs/model.md §6 steps 1–2): pairs and kernel values
    over the current lists, effective masses m (1 − a), densities of §2, ρ0 and μ per particle."""
    kern = cfg.kern
    box = box_of(cfg)
    f, b = state.fluid, state.boundary
    if dt is None:
        dt = jnp.asarray(cfg.dt, f.x.dtype)
        pci_delta = jnp.asarray(cfg.pcisph_delta, f.x.dtype)
    else:
        dt = jnp.asarray(dt, f.x.dtype)
        pci_delta = cfg.pcisph_delta * (cfg.dt / dt) ** 2
    rho0 = params.rest_density[f.material]
    m_eff = f.effective_mass
    # a particle soaking in keeps its full mass in its own density term, so that its density
    # (and so its pressure against the paper) stays meaningful as its effective mass m(1 − a) → 0;
    # with the own term at m(1 − a) it saw no pressure and fell through the paper
    own_mass = f.mass if cfg.features.absorption else None
    ff = make_pairs(kern, box, f.x, f.x, state.fluid_nbrs.idx)
    fb = make_pairs(kern, box, f.x, b.x, state.boundary_nbrs.idx, state.boundary_nbrs.rows)
    rho = density(kern, ff, fb, m_eff, rho0, b.volume, own_mass)
    return StepContext(cfg=cfg, kernel=kern, box=box, params=params, dt=dt, pcisph_delta=pci_delta, fluid=f,
                       boundary=b, ff=ff, fb=fb, mass=m_eff, own_mass=own_mass, weight=1.0 - f.absorbed, rho=rho,
                       rest_density=rho0, viscosity=params.viscosity[f.material],
                       time=jnp.asarray(state.time, f.x.dtype))


RESTING_SHARE = 1.0  # absorbed share a_i from which a fluid particle rests on the paper (docs/model.md §5.1)
GHOST_SHARE = 0.9  # absorbed share a_i from which gravity lets go of a particle the paper drains (§5)


def ghost_gravity(absorbed: Float[Array, " n"]) -> Float[Array, " n"]:
    """The share of gravity on a fluid particle of absorbed share a (docs/model.md §5): 1 up to
    :data:`GHOST_SHARE`, then a smoothstep down to 0 at a = 1. A particle the paper has drained to
    its last per cent builds almost no pressure ((1 − a)(ρ* − ρ0), §3.2), so under the full g it
    sank through the paper and fell until the speed limit stopped the run; below GHOST_SHARE
    nothing changes (the fits' particles stay there, and their gradients with them)."""
    r = jnp.clip((absorbed - GHOST_SHARE) / (1.0 - GHOST_SHARE), 0.0, 1.0)
    return 1.0 - r * r * (3.0 - 2.0 * r)


def integrate(ctx: StepContext, update: StepUpdate, state: State) -> State:
    """Symplectic Euler (§6 step 8) with the stages' accelerations, the new fields, the clock and
    the health record. A particle whose liquid the paper has drawn in to its last
    1 − :data:`RESTING_SHARE` rests where it is (v = 0): it would otherwise feel the full pressure
    of its neighbours while pushing back with almost no mass, and be thrown."""
    cfg, f, dt = ctx.cfg, ctx.fluid, ctx.dt
    moving = (update.fluid.absorbed < RESTING_SHARE)[:, None]
    v_new = jnp.where(moving, f.v + dt * (update.accel + update.pressure_accel), 0.0)
    x_new = f.x + dt * v_new
    if any(cfg.periodic_length):
        x_new = ctx.box.wrap(x_new, cfg.fluid_neighbors.grid.origin)
    fluid = _replace(update.fluid, x=x_new, v=v_new, rho=ctx.rho)
    health = _check_health(cfg, state.health, state.step, fluid, ctx.rho, ctx.rest_density, ctx.weight, update)
    return _replace(state, fluid=fluid, boundary=update.boundary, pigment_internal=update.pigment_internal,
                    time=state.time + dt, step=state.step + 1, health=health)


def _check_health(cfg: SimConfig, h: Health, step_index, fluid: Fluid, rho, rho0, weight,
                  update: StepUpdate) -> Health:
    """Record the first broken limit as data (docs/design.md decision 6: failure is loud), with its
    :class:`~jaxpaint.failure.Failure` code and the number of particles that broke it."""
    speed2 = jnp.sum(fluid.v * fluid.v, -1)
    finite = jnp.isfinite(fluid.x).all(-1) & jnp.isfinite(fluid.v).all(-1)
    comp = jnp.maximum(rho - rho0, 0.0) / rho0 * weight
    n_nonfinite = jnp.sum(~finite)
    n_density = jnp.sum(comp > cfg.density_limit)
    n_speed = jnp.sum(speed2 > cfg.speed_limit ** 2)
    unsolved = ~(update.solver_residual <= cfg.solver_limit)
    code = jnp.select([n_nonfinite > 0, n_density > 0, n_speed > 0, unsolved],
                      [int(Failure.NON_FINITE), int(Failure.COMPRESSION), int(Failure.SPEED),
                       int(Failure.SOLVER_NOT_CONVERGED)], int(Failure.NONE))
    count = jnp.select([code == Failure.NON_FINITE, code == Failure.COMPRESSION, code == Failure.SPEED],
                       [n_nonfinite, n_density, n_speed], fluid.n)
    first = (h.bad_step < 0) & (code > 0)
    max_speed = jnp.sqrt(jnp.max(jnp.where(finite, speed2, 0.0), initial=0.0))
    return _replace(
        h,
        bad_step=jnp.where(first, step_index, h.bad_step).astype(jnp.int32),
        bad_code=jnp.where(first, code, h.bad_code).astype(jnp.int32),
        bad_count=jnp.where(first, count, h.bad_count).astype(jnp.int32),
        max_density_error=jnp.maximum(h.max_density_error, jnp.max(jnp.where(finite, comp, 0.0), initial=0.0)),
        max_speed=jnp.maximum(h.max_speed, max_speed),
        pci_residual=update.pressure_residual,
        pci_iterations=jnp.maximum(h.pci_iterations, update.pressure_iterations),
        cg_residual=jnp.maximum(h.cg_residual, update.solver_residual),
    )


def rollout(cfg: SimConfig, params: Materials, state: State, steps: int, frame_every: int = 0,
            checkpoint: str | None = None, throw: bool = True):
    """Run ``steps`` steps by ``lax.scan``. Returns ``(state, frames)``.

    ``throw=True`` raises at the end of the rollout (inside or outside ``jit``; see
    :func:`jaxpaint.failure.raise_if_failed`) if a limit broke (NaN/Inf, compression, speed, an
    implicit solve that did not converge) or a neighbour list overflowed, as the CLI does;
    ``throw=False`` returns the state with the failure recorded in ``state.health`` and the
    lists' ``overflow`` flags (what fits that reject a failed step and the batch drivers use).

    ``frame_every = k > 0`` records fluid positions after every k-th step (``frames`` is
    ``[steps // k, n, dim]``), else ``frames`` is None. ``checkpoint="step"`` rematerialises
    each step in the backward pass (memory independent of the state's intermediates),
    ``"chunk"`` checkpoints groups of ``frame_every`` (or √steps) steps.
    """
    one = (lambda s: step(cfg, params, s))
    if checkpoint == "step":
        one = jax.checkpoint(one)
    elif checkpoint not in (None, "chunk"):
        raise ValueError(f"checkpoint must be None, 'step' or 'chunk', got {checkpoint!r}")
    if steps < 0:
        raise ValueError(f"steps must be >= 0, got {steps}")
    state, frames = _scan(one, state, steps, frame_every, checkpoint)
    return (raise_if_failed(state) if throw else state), frames


def _scan(one, state: State, steps: int, frame_every: int, checkpoint: str | None):
    def run(s, n):
        return jax.lax.scan(lambda c, _: (one(c), None), s, None, length=n)[0]

    if checkpoint == "chunk" and not frame_every:
        k = max(1, int(round(steps ** 0.5)))
        n_outer, rest = divmod(steps, k)
        inner = jax.checkpoint(lambda s: run(s, k))
        state = jax.lax.scan(lambda c, _: (inner(c), None), state, None, length=n_outer)[0]
        return run(state, rest), None
    if frame_every:
        n_outer, rest = divmod(steps, frame_every)
        inner = (lambda s: run(s, frame_every))
        if checkpoint == "chunk":
            inner = jax.checkpoint(inner)

        def outer(c, _):
            c = inner(c)
            return c, c.fluid.x

        state, frames = jax.lax.scan(outer, state, None, length=n_outer)
        return run(state, rest), frames
    return run(state, steps), None
