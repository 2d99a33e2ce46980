"""One time step from the stages a scene needs (MODEL.md §6), and rollouts by ``lax.scan``.

``step(cfg, params, state) -> state`` is pure; ``cfg`` is static. The neighbour lists are
re-used while no particle has moved more than half the skin and rebuilt inside the step (a
``lax.cond``) otherwise; overflow is carried as data and handled by the driver
(:mod:`jaxpaint.driver`). Broken limits (NaN/Inf, compression, speed) are recorded in
``state.health`` as data and raised at the boundary, never silently.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from .config import SimConfig
from .params import Materials
from .physics import absorption, diffusion, elasticity
from .physics.density import density
from .physics.pressure import pcisph
from .physics.viscosity import implicit_viscosity, viscous_accel
from .sph.neighbors import NeighborList, update
from .sph.operators import Box, make_pairs
from .state import Fluid, Health, State

FAILURES = {1: "non-finite position or velocity (NaN/Inf)", 2: "density error past the limit",
            3: "speed past the limit"}


def box_of(cfg: SimConfig) -> Box:
    """The periodic box (lengths in m, 0 on non-periodic axes) of ``cfg``'s neighbour grid."""
    return Box(length=tuple(float(v) for v in cfg.periodic_length))


def rebuild_neighbors(cfg: SimConfig, x, boundary) -> tuple[NeighborList, NeighborList]:
    """Fresh fluid–fluid and fluid–boundary lists at positions ``x`` (no gradient)."""
    ff = update(cfg.fluid_neighbors, x, x)
    fb = update(cfg.boundary_neighbors, x, boundary.x, boundary.cells)
    return ff, fb


def _merge_overflow(old: NeighborList, new: NeighborList) -> NeighborList:
    return NeighborList(idx=new.idx, max_count=jnp.maximum(old.max_count, new.max_count),
                        max_row=jnp.maximum(old.max_row, new.max_row), overflow=old.overflow | new.overflow)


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
    """Advance one time step Δt = ``cfg.dt`` (MODEL.md §6, steps 1–9).

    ``dt`` (a scalar, may be traced) overrides ``cfg.dt`` without recompiling: the adaptive
    driver passes each chunk's step as data. PCISPH's δ ∝ 1/Δt² is rescaled from ``cfg.dt``.
    """
    state = refresh_neighbors(cfg, state)
    kern = cfg.kern
    box = box_of(cfg)
    f, b = state.fluid, state.boundary
    if dt is None:
        dt = cfg.dt
        pci_delta = cfg.pcisph_delta
    else:
        dt = jnp.asarray(dt, f.x.dtype)
        pci_delta = cfg.pcisph_delta * (cfg.dt / dt) ** 2
    mat = f.material
    rho0 = params.rest_density[mat]
    mu = params.viscosity[mat]
    m_eff = f.effective_mass
    # a particle soaking in keeps its full mass in its own density term, so that its density
    # (and so its pressure against the paper) stays meaningful as its effective mass m(1 − a) → 0;
    # with the own term at m(1 − a) it saw no pressure and fell through the paper
    own_mass = f.mass if cfg.features.absorption else None
    weight = 1.0 - f.absorbed

    ff = make_pairs(kern, box, f.x, f.x, state.fluid_nbrs.idx)
    fb = make_pairs(kern, box, f.x, b.x, state.boundary_nbrs.idx)

    # 2. densities
    rho = density(kern, ff, fb, m_eff, rho0, b.volume, own_mass)

    # 3. viscoelastic strain (binder only), then 4. non-pressure accelerations
    g = jnp.asarray(cfg.gravity, f.x.dtype)
    a_np = jnp.broadcast_to(g, f.x.shape)
    strain = f.strain
    if cfg.features.elastic:
        grad_v = elasticity.velocity_gradient(ff, f.v, m_eff, rho)
        mu_e = params.elasticity[mat]
        strain = elasticity.update_strain(f.strain, grad_v, dt, params.plastic_decay[mat], params.yield_point[mat],
                                          mu_e > 0, cfg.plastic_smooth)
        a_np = a_np + elasticity.elastic_accel(ff, strain, mu_e, m_eff, rho)
    cg_res = jnp.zeros((), f.x.dtype)
    visc = cfg.features.viscosity
    if visc == "explicit":
        a_np = a_np + viscous_accel(kern, ff, fb, f.v, b.velocity, m_eff, rho, mu, b.volume, cfg.boundary_friction)
    elif visc == "implicit":
        v_star = f.v + dt * a_np
        v_visc, cg_res = implicit_viscosity(kern, dt, ff, fb, v_star, b.velocity, m_eff, rho, mu, b.volume,
                                    cfg.boundary_friction, cfg.cg_tol, cfg.cg_max_iterations)
        a_np = (v_visc - f.v) / dt

    # 5. pressure
    pres = pcisph(kern, box, pci_delta, dt, ff, fb, f.x, f.v, a_np, m_eff, rho0, weight, b.x, b.volume,
                  iterations=cfg.pci_iterations, min_iterations=cfg.pci_min_iterations, tol=cfg.pci_tol,
                  fixed=cfg.pci_fixed, relaxation=cfg.pci_relaxation, self_mass=own_mass)

    # 6. pigment diffusion (Eq. 7 with the diffusivity of Eq. 8 at step n)
    pigment = f.pigment
    if cfg.features.diffusion and cfg.features.n_pigments > 0:
        D = diffusion.diffusivity(ff, f.pigment, m_eff, rho, kern.h, params.diffusivity_weight[mat],
                                  cfg.curvature_coeff)
        pigment = diffusion.diffuse(ff, f.pigment, D, m_eff, rho, kern.h, dt, cfg.diffusion_substeps,
                                    harmonic=cfg.diffusion_harmonic)

    # 7. Lucas–Washburn absorption with the smooth absorbed fraction (MODEL.md §5, §7)
    absorbed, penetration = f.absorbed, f.penetration
    b_pigment, b_mass, p_int = b.pigment, b.absorbed_mass, state.pigment_internal
    if cfg.features.absorption:
        K = absorption.washburn_coefficient(params.capillary_radius[mat], params.surface_tension[mat],
                                            params.contact_angle[mat], mu, jnp.maximum(pres.pressure, 0.0))
        chi = absorption.contact_fraction(fb, b.paper, cfg.contact_distance, 0.1 * cfg.spacing)
        penetration = absorption.penetration_update(f.penetration, K, chi, dt)
        absorbed = jnp.maximum(absorption.absorbed_fraction(penetration, cfg.absorb_length, cfg.absorb_width),
                               f.absorbed)
        dep = absorption.deposit(fb, b.paper, absorbed - f.absorbed, f.mass, pigment, cfg.deposit_fraction)
        b_pigment = b.pigment + dep.paper_pigment
        b_mass = b.absorbed_mass + dep.paper_mass
        p_int = state.pigment_internal + dep.internal_pigment

    # 8. symplectic Euler; fully absorbed particles are frozen
    moving = (absorbed < 1.0)[:, None]
    v_new = jnp.where(moving, f.v + dt * (a_np + pres.accel), 0.0)
    x_new = f.x + dt * v_new
    if any(cfg.periodic_length):
        x_new = box.wrap(x_new, cfg.fluid_neighbors.grid.origin)

    fluid = _replace(f, x=x_new, v=v_new, rho=rho, pressure=pres.pressure, pigment=pigment, absorbed=absorbed,
                     penetration=penetration, strain=strain)
    boundary = _replace(b, pigment=b_pigment, absorbed_mass=b_mass)
    health = _check_health(cfg, state.health, state.step, fluid, rho, rho0, weight, pres, cg_res)
    return _replace(state, fluid=fluid, boundary=boundary, pigment_internal=p_int, time=state.time + dt,
                    step=state.step + 1, health=health)


def _check_health(cfg: SimConfig, h: Health, step_index, fluid: Fluid, rho, rho0, weight, pres, cg_res) -> Health:
    """Record the first broken limit as data (MODEL.md decision 6: failure is loud)."""
    speed2 = jnp.sum(fluid.v * fluid.v, -1)
    finite = jnp.isfinite(fluid.x).all(-1) & jnp.isfinite(fluid.v).all(-1)
    comp = jnp.maximum(rho - rho0, 0.0) / rho0 * weight
    over_density = comp > cfg.density_limit
    over_speed = speed2 > cfg.speed_limit ** 2
    n_nonfinite = jnp.sum(~finite)
    n_density = jnp.sum(over_density)
    n_speed = jnp.sum(over_speed)
    code = jnp.where(n_nonfinite > 0, 1, jnp.where(n_density > 0, 2, jnp.where(n_speed > 0, 3, 0)))
    count = jnp.where(code == 1, n_nonfinite, jnp.where(code == 2, n_density, n_speed))
    first = (h.bad_step < 0) & (code > 0)
    max_speed = jnp.sqrt(jnp.max(jnp.where(finite, speed2, 0.0), initial=0.0))
    return _replace(
        h,
        bad_step=jnp.where(first, step_index, h.bad_step).astype(jnp.int32),
        bad_code=jnp.where(first, code, h.bad_code).astype(jnp.int32),
        bad_count=jnp.where(first, count, h.bad_count).astype(jnp.int32),
        max_density_error=jnp.maximum(h.max_density_error, jnp.max(jnp.where(finite, comp, 0.0), initial=0.0)),
        max_speed=jnp.maximum(h.max_speed, max_speed),
        pci_residual=pres.residual,
        pci_iterations=jnp.maximum(h.pci_iterations, pres.iterations),
        cg_residual=jnp.maximum(h.cg_residual, cg_res),
    )


def rollout(cfg: SimConfig, params: Materials, state: State, steps: int, frame_every: int = 0,
            checkpoint: str | None = None):
    """Run ``steps`` steps by ``lax.scan``. Returns ``(state, frames)``.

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
