"""The film phase: paint on the paper grid from wet to dry (docs/model.md §12.2, Eqs. 36–41).

Our [PROPOSAL] for items 1–2 of issue 14. After the SPH phase the liquid on the paper becomes a
film on the image grid (:func:`hand_off`, Eq. 36, conserving liquid and pigment to round-off),
and one film model carries it through seconds to minutes until it is dry (:func:`run`):

- **flow** (Eqs. 31–35, :mod:`.thin_film`): lubrication under gravity and surface tension with
  the paint's viscosity, semi-implicit, over a precursor film h_p;
- **pigment** carried by the flow's face fluxes (upwind, :func:`.thin_film.advect_pigment`) and
  dispersed with the diffusivity weight ω_D (Eq. 37, backward Euler, flux form);
- **uptake** into the porous paper by Lucas–Washburn (Eqs. 9–10, 9a–9c on the grid,
  :func:`.thin_film.washburn_uptake`) with the hydrostatic pressure ρ g h; the pigment the liquid
  carries in is filtered and held by the paper (Eq. 38);
- **wicking** of the absorbed liquid sideways in the paper, ∂s/∂t = ∇·(D_w s³ ∇s) (Eq. 9e on the
  grid, backward Euler with the coefficient of the old step, flux form; Eq. 39);
- **evaporation** at J₀ per unit area of wet film, enhanced where the film thins toward its
  contact line as (h/h̄)^(−λ) (a wedge: the d^(−λ) of Deegan 2000), never below the
  precursor (Eq. 40);
- **settling** of the suspended pigment onto the paper at the Stokes velocity v_s: a share
  1 − exp(−v_s Δt / h_liquid) per step, all of it once the film has dried (Eq. 41).

The state (:class:`FilmState`) holds the film height h (m, precursor included), the suspended
pigment σ and the pigment held by the paper (kg/m² per pigment), the wet depth l in the paper
(m; the pores hold φ l of liquid per unit area) and the evaporated liquid (m), so that the budgets
Σ (h − h_p + φ l + evaporated) ΔA and Σ (σ + deposited) ΔA are conserved to round-off (every
exchange is booked once on each side, every transport in flux form).

Steps are operator-split in that order, with the adaptive step of Eq. 35 on the flow
(:class:`.thin_film.Controller`): a rejected step is data (the state is kept, Δt shrinks), so a
run is a fixed-length ``lax.scan`` of tries that reverse mode can traverse (each try
checkpointed). Differentiable in the paint's parameters (:class:`FilmPaint`) and the initial
fields; Δt carries no gradient.
"""

from __future__ import annotations

from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax.scipy.sparse.linalg import cg
from jaxtyping import Array, Float

from ..physics.absorption import washburn_coefficient
from ..physics.wicking import wicking_diffusivity
from . import thin_film as tf

GRAVITY = 9.81


class FilmPaint(eqx.Module):
    """The film's liquid (differentiable leaves): one mixture of the paint's materials.

    ``viscosity`` μ (Pa s), ``surface_tension`` γ (N/m), ``density`` ρ (kg/m³),
    ``capillary_radius`` r_c (m), ``contact_angle`` θ (rad), ``diffusivity`` ω_D (m²/s, the
    pigment's dispersion in the film), ``evaporation_rate`` J₀ (m/s of liquid thickness),
    ``edge_exponent`` λ of the contact-line enhancement, ``settling_velocity`` v_s (m/s),
    ``gravity`` g (m/s²)."""

    viscosity: float | Array = 1e-2
    surface_tension: float | Array = 0.072
    density: float | Array = 1000.0
    capillary_radius: float | Array = 0.0
    contact_angle: float | Array = 0.0
    diffusivity: float | Array = 0.0
    evaporation_rate: float | Array = 1e-7
    edge_exponent: float | Array = 0.5
    settling_velocity: float | Array = 5e-7
    gravity: float | Array = GRAVITY


class FilmGrid(eqx.Module):
    """Static configuration of the film phase: the paper grid and the paper.

    ``extent`` (x0, x1, y0, y1) m and ``shape`` (H, W) of the image grid (H = 1: a 2D scene's
    plane film, per unit depth); ``paper_thickness`` H_p (m) and ``paper_porosity`` φ;
    ``precursor`` h_p (m, Eq. 33); ``dispersion``, ``absorption``, ``wicking``, ``evaporation``:
    which terms are compiled (a scene pays only for the physics it uses); ``solver_iterations``:
    the cap of the conjugate gradients of Eqs. 37 and 39; ``max_enhancement``: the cap of the
    contact-line factor of Eq. 40; ``flow_tolerance``: the relative residual of the flow's
    pressure solve (None: :class:`.thin_film.ThinFilm`'s default); ``deposit_fraction`` f_dep:
    the share of the pigment carried into the paper that its surface filters out (the rest
    enters the pores and moves with the wicking liquid, Eqs. 38–39; the SPH phase's
    ``cfg.deposit_fraction``); ``pinning`` ℓ_pin (m): the dry paper pins the film's edge
    (:class:`.thin_film.ThinFilm`'s ``pin_thickness``, Eq. 33a; 0: the edge spreads over the
    precursor)."""

    extent: tuple[float, float, float, float] = eqx.field(static=True)
    shape: tuple[int, int] = eqx.field(static=True)
    paper_thickness: float = eqx.field(static=True, default=2e-4)
    paper_porosity: float = eqx.field(static=True, default=0.5)
    precursor: float = eqx.field(static=True, default=2e-6)
    dispersion: bool = eqx.field(static=True, default=True)
    absorption: bool = eqx.field(static=True, default=True)
    wicking: bool = eqx.field(static=True, default=True)
    evaporation: bool = eqx.field(static=True, default=True)
    solver_iterations: int = eqx.field(static=True, default=200)
    max_enhancement: float = eqx.field(static=True, default=10.0)
    flow_tolerance: float | None = eqx.field(static=True, default=None)
    deposit_fraction: float = eqx.field(static=True, default=1.0)
    pinning: float = eqx.field(static=True, default=0.0)

    def __check_init__(self):
        h, w = self.shape
        x0, x1, y0, y1 = self.extent
        if not (h >= 1 and w >= 2 and x1 > x0 and (h == 1 or y1 > y0)):
            raise ValueError(f"FilmGrid: shape (H ≥ 1, W ≥ 2) and an extent with x1 > x0 (y1 > y0 for H > 1) "
                             f"are required, got shape {self.shape!r}, extent {self.extent!r}")
        if not self.pinning >= 0.0:
            raise ValueError(f"FilmGrid: pinning is a liquid thickness ≥ 0 (m), got {self.pinning!r}")
        if not 0.0 <= self.deposit_fraction <= 1.0:
            raise ValueError(f"FilmGrid: deposit_fraction is a share in [0, 1], got {self.deposit_fraction!r}")
        if not (self.paper_thickness > 0 and 0 < self.paper_porosity <= 1 and self.precursor > 0):
            raise ValueError(f"FilmGrid: paper_thickness > 0, 0 < paper_porosity ≤ 1 and precursor > 0 are "
                             f"required, got {self.paper_thickness!r}, {self.paper_porosity!r}, {self.precursor!r}")

    @property
    def dx(self) -> float:
        return (self.extent[1] - self.extent[0]) / self.shape[1]

    @property
    def dy(self) -> float:
        return (self.extent[3] - self.extent[2]) / self.shape[0] if self.shape[0] > 1 else 1.0

    @property
    def cell_area(self) -> float:
        """ΔA (m²; m, per unit depth, for H = 1)."""
        return self.dx * self.dy


class FilmState(eqx.Module):
    """Fields of the film phase on the grid (module docstring): ``height`` h (m, with the
    precursor), ``suspended`` σ, ``deposited`` (held by the paper's surface and fibres) and
    ``pore_pigment`` (carried in the pore liquid) (kg/m², per pigment), ``depth`` l (m, the wet
    depth in the paper), ``evaporated`` (m of liquid), ``time`` (s)."""

    height: Float[Array, "h w"]
    suspended: Float[Array, "h w p"]
    deposited: Float[Array, "h w p"]
    pore_pigment: Float[Array, "h w p"]
    depth: Float[Array, "h w"]
    evaporated: Float[Array, "h w"]
    time: Float[Array, ""]


def budgets(state: FilmState, grid: FilmGrid) -> dict[str, np.ndarray]:
    """Liquid (m³; m² in 2D) on the paper, in the pores and evaporated, and pigment (kg; kg/m)
    suspended and held by the paper (its surface and its pores), summed in float64: the conserved
    totals of the phase."""
    a = grid.cell_area
    h = np.asarray(state.height, np.float64) - grid.precursor
    pores = grid.paper_porosity * np.asarray(state.depth, np.float64)
    evap = np.asarray(state.evaporated, np.float64)
    sus = np.asarray(state.suspended, np.float64).sum((0, 1)) * a
    dep = np.asarray(state.deposited, np.float64).sum((0, 1)) * a
    pore = np.asarray(state.pore_pigment, np.float64).sum((0, 1)) * a
    return {"film_liquid": h.sum() * a, "pore_liquid": pores.sum() * a, "evaporated": evap.sum() * a,
            "liquid_total": (h + pores + evap).sum() * a, "pigment_suspended": sus, "pigment_paper": dep + pore,
            "pigment_surface": dep, "pigment_pores": pore, "pigment_total": sus + dep + pore}


# ---------------------------------------------------------------------------------------------
# Hand-off from the SPH phase (Eq. 36)
# ---------------------------------------------------------------------------------------------

class HandOff(NamedTuple):
    """What :func:`hand_off` returns: the film's initial state, its paint (liquid-volume-weighted
    mixture of the materials on the paper), and the share of the liquid volume that was still
    moving faster than ``flight_speed`` when it was handed over (m³/m³)."""

    state: FilmState
    paint: FilmPaint
    moving: Float[Array, ""]


def hand_off(sph_state, params, grid: FilmGrid, radius: float | None = None, drying=None,
             flight_speed: float = 0.05) -> HandOff:
    """The SPH state on the paper as film fields (Eq. 36), conserving liquid and pigment.

    Each fluid particle's remaining liquid volume V_i (1 − a_i) (V_i = m_i/ρ0_i) and pigment
    m_i (1 − a_i) C_i are spread on the grid below it with the discretely normalised splat of
    :func:`jaxpaint.render.splat` (weights summing to 1 per particle), so Σ h ΔA is the liquid
    volume to round-off where ``grid.extent`` covers every splat; the paper's surface pigment
    becomes the deposited field and its pore pigment the pore field, its pore liquid the wet depth
    l = (pore volume per area)/φ (liquid above a full column, l > H_p, returns to the film with
    its share of the pore pigment). The film's paint is each
    parameter of ``params`` (:class:`jaxpaint.params.Materials`) weighted by the liquid volume of
    each material; ``drying`` (:class:`jaxpaint.film.drying.Drying`) gives J₀, λ and v_s.
    Every particle is handed over below where it is (one still falling lands there); the share
    of the liquid moving faster than ``flight_speed`` (m/s) is reported (``HandOff.moving``).
    Traceable: under ``jit``/``grad`` with ``grid`` static, the film is differentiable in the SPH
    state and ``params``."""
    from .. import render

    f, b = sph_state.fluid, sph_state.boundary
    dtype = f.x.dtype
    volume = render.liquid_volume(sph_state, params.rest_density)  # m³ (m² in 2D)
    pig = render.fluid_pigment_mass(sph_state)
    r = render.default_radius(sph_state) if radius is None else float(radius)
    shape, extent = tuple(grid.shape), tuple(map(float, grid.extent))
    film = render.splat(render.plane_coordinates(f.x), jnp.concatenate([volume[:, None], pig], axis=1), extent,
                        shape, r)
    height, suspended = film[..., 0], film[..., 1:]
    pore_volume = jnp.sum(b.pore_liquid, axis=1)
    n_pig = b.pigment.shape[1]
    paper = render.splat(render.plane_coordinates(b.x), jnp.concatenate([pore_volume[:, None], b.pigment, b.pore_pigment],
                                                                        axis=1), extent, shape, r)
    pore_depth = paper[..., 0] / grid.paper_porosity
    depth = jnp.minimum(pore_depth, grid.paper_thickness)
    height = height + grid.paper_porosity * (pore_depth - depth) + grid.precursor
    deposited, pore_pigment = paper[..., 1:1 + n_pig], paper[..., 1 + n_pig:]
    # pore liquid above a full column returns to the film: so does its share of the pore pigment
    back = jnp.where(pore_depth > depth, (pore_depth - depth) / jnp.where(pore_depth > depth, pore_depth, 1.0), 0.0)
    suspended = suspended + pore_pigment * back[..., None]
    pore_pigment = pore_pigment * (1.0 - back)[..., None]
    # the film's paint: every material parameter weighted by that material's liquid on the paper
    n_mat = jnp.asarray(params.rest_density).shape[0]
    share = jax.ops.segment_sum(volume, f.material, num_segments=n_mat)
    share = share / jnp.maximum(jnp.sum(share), jnp.finfo(dtype).tiny)

    def mix(values):
        return jnp.sum(share * jnp.asarray(values, dtype))

    dry = {} if drying is None else {"evaporation_rate": drying.evaporation_rate, "edge_exponent": drying.edge_exponent,
                                     "settling_velocity": drying.settling_velocity}
    paint = FilmPaint(viscosity=mix(params.viscosity), surface_tension=mix(params.surface_tension),
                      density=mix(params.rest_density), capillary_radius=mix(params.capillary_radius),
                      contact_angle=mix(params.contact_angle), diffusivity=mix(params.diffusivity_weight), **dry)
    # what was still moving at the hand-off (a hint that the SPH phase ended early)
    speed = jnp.sqrt(jnp.sum(f.v * f.v, axis=1))
    moving = jnp.sum(jnp.where(speed > flight_speed, volume, 0.0)) / jnp.maximum(jnp.sum(volume), jnp.finfo(dtype).tiny)
    zeros = jnp.zeros(shape, dtype)
    state = FilmState(height=height.astype(dtype), suspended=suspended.astype(dtype),
                      deposited=deposited.astype(dtype), pore_pigment=pore_pigment.astype(dtype),
                      depth=depth.astype(dtype), evaporated=zeros,
                      time=jnp.zeros((), dtype))
    return HandOff(state, paint, moving)


# ---------------------------------------------------------------------------------------------
# One step (Eqs. 36–41)
# ---------------------------------------------------------------------------------------------

def _face_mean(a):
    ax = 0.5 * (a[:, 1:] + a[:, :-1])
    ay = 0.5 * (a[1:, :] + a[:-1, :]) if a.shape[0] > 1 else None
    return ax, ay


def implicit_exchange(amount: Float[Array, "h w"], weight: Float[Array, "h w"], kx, ky, dt, grid: FilmGrid,
                      fluxes: bool = False):
    """One backward-Euler step of ``∂(w u)/∂t = ∇·(k ∇u)`` for the field ``amount`` = w u, in flux
    form (Eqs. 37, 39): solve ``w u' − Δt ∇·(k ∇u') = amount`` by conjugate gradients (Jacobi
    preconditioned, at most ``grid.solver_iterations``), then return
    ``amount + Δt ∇·(k ∇u')`` — so Σ amount is conserved to round-off whatever the residual.
    ``kx``, ``ky`` are the face coefficients (units of w × m²/s), ``weight`` w > 0; ``amount``
    may carry a trailing axis of fields that share the operator ([H, W, P]). With ``fluxes``,
    returns ``(new amount, (q_x, q_y))``: the face fluxes −k ∂u'/∂n (units of ``amount`` × m/s)
    the step moved, for what they carry (Eq. 39)."""
    dx, dy = grid.dx, grid.dy
    shape = amount.shape
    if amount.ndim == 3:  # several fields (e.g. one per pigment) on one operator: [H, W, P]
        weight, kx = weight[..., None], kx[..., None]
        ky = None if ky is None else ky[..., None]

    def flux_div(u):  # −∇·(k ∇u)
        return tf.divergence(*tf.face_fluxes(u, kx, ky, dx, dy), dx, dy, shape)

    # the diagonal of −∇·(k∇): each face's coefficient over the spacing², on both of its cells
    d = jnp.zeros(shape, amount.dtype).at[:, :-1].add(kx / dx ** 2).at[:, 1:].add(kx / dx ** 2)
    if ky is not None:
        d = d.at[:-1, :].add(ky / dy ** 2).at[1:, :].add(ky / dy ** 2)
    diag = jax.lax.stop_gradient(weight + dt * d)
    # solved for the correction to u0 = amount / w from zero, not from x0 = u0: jax's cg starts
    # its tangent solves from the primal's x0 too, so a parameter that does not enter (a zero
    # tangent) would get a spurious non-zero derivative and spend every iteration
    u0 = amount / weight
    correction, _ = cg(lambda u: weight * u + dt * flux_div(u), -dt * flux_div(u0), M=lambda r: r / diag,
                       maxiter=grid.solver_iterations, tol=1e-9 if amount.dtype == jnp.float64 else 1e-6)
    u = u0 + correction
    new = amount - dt * flux_div(u)
    return (new, tf.face_fluxes(u, kx, ky, dx, dy)) if fluxes else new


def carry_in_pores(pigment: Float[Array, "h w p"], content: Float[Array, "h w"], qx, qy, dt, grid: FilmGrid
                   ) -> Float[Array, "h w p"]:
    """Pore pigment (kg/m²) carried by the wicking liquid's face fluxes (m²/s) over ``dt``
    (Eq. 39b): upwind, at the donor column's concentration in its pore liquid ``content`` = φ l
    (m, before the step), each column's outflow capped at what it holds; flux form (conserved to
    round-off). Pigment stops where the liquid stops: at the wetting front."""
    wet = content > 1e-12 * grid.paper_thickness
    safe = jnp.where(wet, content, 1.0)  # a dry column holds no pore pigment and sends nothing
    return tf.advect_pigment(pigment * wet[..., None], safe, qx, qy, dt, grid.dx, grid.dy) + pigment * (~wet)[..., None]


class StepDiagnostics(NamedTuple):
    """Per try: the flow's new height (for the controller), the flow solve's relative residual."""

    flow_height: Float[Array, "h w"]
    residual: Float[Array, ""]


def step(state: FilmState, dt, paint: FilmPaint, grid: FilmGrid) -> tuple[FilmState, StepDiagnostics]:
    """One operator-split step of length ``dt`` (s): flow and advection (Eqs. 31–35), dispersion
    (37), uptake with filtration (38), wicking (39), evaporation (40), settling (41)."""
    dx, dy, hp = grid.dx, grid.dy, grid.precursor
    h, sig, dep, depth, evap = state.height, state.suspended, state.deposited, state.depth, state.evaporated
    pore = state.pore_pigment
    film = tf.ThinFilm(viscosity=paint.viscosity, surface_tension=paint.surface_tension, density=paint.density,
                       gravity=paint.gravity, precursor=hp, solver_tolerance=grid.flow_tolerance,
                       pin_thickness=grid.pinning)
    flow = tf.step(h, dt, film, dx, dy)
    sig = tf.advect_pigment(sig, h, flow.qx, flow.qy, dt, dx, dy)
    h = flow.h
    if grid.dispersion:
        # Eq. 37: ∂σ/∂t = ∇·(ω_D h ∇c), c = σ/h, per pigment
        hx, hy = _face_mean(h)
        kx = paint.diffusivity * hx
        ky = None if hy is None else paint.diffusivity * hy
        sig = implicit_exchange(sig, h, kx, ky, dt, grid)
    if grid.absorption:
        # Eq. 38: Washburn with p_h = ρ g h of the film above; the liquid taken carries its pigment,
        # the paper's surface filters the share f_dep of it, the rest enters the pores
        K = washburn_coefficient(paint.capillary_radius, paint.surface_tension, paint.contact_angle, paint.viscosity,
                                 paint.density * paint.gravity * jnp.maximum(h - hp, 0.0))
        h_new, depth = tf.washburn_uptake(h, depth, K, grid.paper_thickness, grid.paper_porosity, dt, precursor=hp)
        carried = sig * ((h - h_new) / h)[..., None]
        filtered = grid.deposit_fraction * carried
        sig, dep, pore, h = sig - carried, dep + filtered, pore + (carried - filtered), h_new
    if grid.wicking:
        # Eq. 39: φ H ∂s/∂t = ∇·(φ H D_w s³ ∇s), s = l/H, coefficient of the old step
        H, phi = grid.paper_thickness, grid.paper_porosity
        s = depth / H
        d_w = wicking_diffusivity(paint.capillary_radius, paint.surface_tension, paint.contact_angle, paint.viscosity)
        sx, sy = _face_mean(s)
        kx = phi * H * d_w * sx ** 3
        ky = None if sy is None else phi * H * d_w * sy ** 3
        pores, (qx, qy) = implicit_exchange(phi * H * s, jnp.full_like(s, phi * H), kx, ky, dt, grid, fluxes=True)
        if grid.deposit_fraction < 1.0:  # Eq. 39b: the pore pigment moves with the liquid
            pore = carry_in_pores(pore, phi * depth, qx, qy, dt, grid)
        depth = pores / phi
    if grid.evaporation:
        # Eq. 40: J = J₀ w g / ⟨w g⟩_w, wet weight w the smoothstep of the liquid ℓ = h − h_p
        # from 0 at ℓ = h_p/2 to 1 at 3 h_p/2,
        # enhancement g = min((ℓ/ℓ̄)^(−λ), cap) with ℓ̄ the wet film's mean thickness (≥ h_p): near a
        # contact line a thin film is a wedge, ℓ ∝ d, so g ∝ d^(−λ) (Deegan 2000) — smooth in the
        # fields, so the dried image is differentiable (no wet/dry switch, no distance map)
        liquid = jnp.maximum(h - hp, 0.0)
        ramp = jnp.clip(liquid / hp - 0.5, 0.0, 1.0)
        wet = ramp * ramp * (3.0 - 2.0 * ramp)
        # (floors at the scale of the quantities, not at 1e-30: a ratio's tangent divides by the
        # floor squared, which overflows float32 once the film is gone — a NaN gradient)
        mean = jnp.sum(wet * liquid) / jnp.maximum(jnp.sum(wet), 1e-6)
        enhance = jnp.minimum((jnp.maximum(liquid, 1e-3 * hp) / jnp.maximum(mean, hp)) ** (-paint.edge_exponent),
                              grid.max_enhancement)
        profile = wet * enhance * jnp.sum(wet) / jnp.maximum(jnp.sum(wet * enhance), 1e-6)
        lost = jnp.minimum(paint.evaporation_rate * profile * dt, liquid)
        h, evap = h - lost, evap + lost
    # Eq. 41: settling, a share 1 − exp(−v_s Δt / h_liquid), everything once the film has dried
    liquid = jnp.maximum(h - hp, 0.0)
    settle = -jnp.expm1(-paint.settling_velocity * dt / (liquid + 1e-3 * hp))
    fallen = sig * settle[..., None]
    sig, dep = sig - fallen, dep + fallen
    new = FilmState(height=h, suspended=sig, deposited=dep, pore_pigment=pore, depth=depth, evaporated=evap,
                    time=state.time + dt)
    return new, StepDiagnostics(flow.h, flow.residual)


# ---------------------------------------------------------------------------------------------
# A run (adaptive step, Eq. 35)
# ---------------------------------------------------------------------------------------------

DEFAULT_CONTROLLER = tf.Controller(dt_max=10.0)  # the film phase's step controller (Eq. 35) unless one is given


class RunStats(NamedTuple):
    """Accepted and rejected tries, the last proposed Δt (s), the largest accepted residual,
    whether ``t_end`` was reached within the tries, and the film's time at the run's end
    (``reached``, s: ``t_end`` when finished)."""

    accepted: Array
    rejected: Array
    dt: Array
    residual: Array
    finished: Array
    reached: Array


class FilmStuckError(RuntimeError):
    """The film phase rejected every try of a chunk at its smallest Δt (it cannot go on)."""


class FilmTriesError(RuntimeError):
    """The film phase spent its tries (accepted and rejected steps of Eq. 35's controller) before
    its end time: raised at the host boundary in place of a NaN image. Names the ``tries`` used,
    the time ``reached`` (s) of ``seconds`` (s), and the ``option`` that raises the tries."""

    def __init__(self, tries: int, rejected: int, reached: float, seconds: float, option: str,
                 what: str = "the film phase"):
        self.tries, self.rejected, self.reached, self.seconds, self.option = tries, rejected, reached, seconds, option
        super().__init__(f"{what} reached t = {reached:.4g} s of {seconds:g} s in {tries} tries ({rejected} "
                         f"rejected) and ran out of tries: raise {option} (or coarsen the grid)")


class FilmStartError(FilmTriesError):
    """A :class:`FilmTriesError` whose cause is the film's start, not its tries: the SPH end state
    handed over (Eq. 36) holds ``positions`` and ``velocities`` non-finite (NaN/Inf) particle
    positions and velocities of ``particles``, so the film's height is not finite and Eq. 35's
    controller rejects every try; raising the tries would not help (the SPH run failed)."""

    def __init__(self, tries: int, rejected: int, reached: float, seconds: float, positions: int, velocities: int,
                 particles: int, what: str = "the film phase"):
        super().__init__(tries, rejected, reached, seconds, None, what)
        self.positions, self.velocities, self.particles = positions, velocities, particles
        self.args = (f"{what} started from a non-finite SPH end state: {positions} of {particles} particle "
                     f"positions and {velocities} velocities are NaN/Inf, so all {tries} tries were rejected "
                     f"(t = {reached:.4g} s of {seconds:g} s); more film tries would not help: the SPH run broke "
                     f"before the hand-off (a smaller dt, or other parameter values)",)


def tries_error(stats: RunStats, seconds: float, option: str, what: str = "the film phase",
                labels=None) -> FilmTriesError | None:
    """Host side: the :class:`FilmTriesError` of a run whose ``stats`` (one run, or stacked over
    members, named by ``labels`` where given: the first unfinished one) did not reach
    ``seconds``, else None."""
    finished = np.atleast_1d(np.asarray(stats.finished))
    if finished.all():
        return None
    i = int(np.flatnonzero(~finished)[0])
    acc, rej, reached = (np.atleast_1d(np.asarray(a))[i] for a in (stats.accepted, stats.rejected, stats.reached))
    if labels is not None:
        what = f"{what} of {labels[i]}"
    elif finished.size > 1:
        what = f"{what} (member {i} of {finished.size})"
    return FilmTriesError(int(acc) + int(rej), int(rej), float(reached), float(seconds), option, what)


def run(state: FilmState, t_end, paint: FilmPaint, grid: FilmGrid, dt0=1e-3,
        controller: tf.Controller | None = None, max_steps: int = 400) -> tuple[FilmState, RunStats]:
    """Carry the film from ``state.time`` to ``t_end`` (s): a ``lax.scan`` of ``max_steps`` tries
    (each checkpointed), each of ``min(Δt, t_end − t)``, accepted or rejected by the controller of
    Eq. 35 on the flow's change of h (a rejection keeps the state). Returns the state and
    :class:`RunStats`; reverse-mode differentiable in ``paint`` and the state."""
    controller = DEFAULT_CONTROLLER if controller is None else controller
    dtype = state.height.dtype
    t_end_ = jnp.asarray(t_end, dtype)

    @jax.checkpoint
    def body(carry, _):
        st, dt, acc, rej, worst = carry

        def attempt(_):
            dt_try = jnp.minimum(dt, t_end_ - st.time)
            new, diag = step(st, dt_try, paint, grid)
            ok, dt_next = controller.decide(dt_try, jax.lax.stop_gradient(st.height),
                                            jax.lax.stop_gradient(diag.flow_height), diag.residual, grid.precursor)
            ok = ok & jnp.all(jnp.isfinite(new.height))
            dt_next = jnp.where(ok & (dt_try < dt), dt, dt_next)
            new = eqx.tree_at(lambda s: s.time, new, jnp.where(dt_try >= t_end_ - st.time, t_end_, new.time))
            kept = jax.tree.map(lambda a, b: jnp.where(ok, a, b), new, st)
            return kept, jax.lax.stop_gradient(dt_next), acc + ok, rej + (~ok), jnp.where(ok, jnp.maximum(worst, diag.residual), worst)

        return jax.lax.cond(st.time >= t_end_, lambda _: carry, attempt, None), None

    init = (state, jnp.asarray(dt0, dtype), jnp.zeros((), jnp.int32), jnp.zeros((), jnp.int32), jnp.zeros((), dtype))
    (st, dt, acc, rej, worst), _ = jax.lax.scan(body, init, None, length=max_steps)
    return st, RunStats(acc, rej, dt, worst, st.time >= t_end_, st.time)


def grid_for(scene, sph_state, resolution: float | None = None, **options) -> FilmGrid:
    """The film grid under a scene's SPH state: the image extent that covers the liquid and the
    paper (:func:`jaxpaint.render.image_extent`), cells of ``resolution`` m (default half the
    particle spacing), the scene's paper (``cfg.paper_thickness``, ``cfg.paper_porosity``);
    ``options`` set the other :class:`FilmGrid` fields."""
    from .. import render

    extent = tuple(map(float, render.image_extent(sph_state, include_paper=True)))
    res = 0.5 * float(scene.cfg.spacing) if resolution is None else float(resolution)
    shape = render.image_shape(extent, 1.0 / res, dim=scene.cfg.dim)  # (pixels per metre)
    options = {"deposit_fraction": float(scene.cfg.deposit_fraction), **options}
    return FilmGrid(extent=extent, shape=tuple(map(int, shape)), paper_thickness=float(scene.cfg.paper_thickness),
                    paper_porosity=float(scene.cfg.paper_porosity), **options)


class FilmRun(NamedTuple):
    """What :func:`carry` and :func:`after_sph` return: the film's final state, its grid and
    paint, the film's start (``handoff``: after an SPH run the hand-off of Eq. 36 with its
    ``moving`` share; for a scene that starts in the film phase, the brush deposit itself with
    ``moving`` 0 — nothing was in flight), the states at the frame times, and the totals of
    accepted and rejected tries."""

    state: FilmState
    grid: FilmGrid
    paint: FilmPaint
    handoff: HandOff
    frames: list
    accepted: int
    rejected: int


_RUN = jax.jit(run, static_argnames=("grid", "max_steps", "controller"))


def carry(state: FilmState, seconds: float, paint: FilmPaint, grid: FilmGrid, frames: int = 0,
          controller: tf.Controller | None = None, chunk: int = 100, max_tries: int = 20000,
          progress=None, tries_option: str = "max_tries") -> FilmRun:
    """Carry the film ``state`` on ``grid`` with ``paint`` ``seconds`` (s) on from its time
    (Eqs. 36–41 by :func:`run`), in compiled chunks of ``chunk`` tries (one compilation serves
    them all per grid; a last chunk cut to the tries left compiles once more), reporting
    ``progress(t, seconds)`` between chunks and recording ``frames`` states evenly spaced in
    time (the first is ``state``); raises
    :class:`FilmTriesError` (a ``RuntimeError``) naming the tries, the time reached and
    ``tries_option`` (what sets ``max_tries`` for the caller: ``--film-tries`` for the CLI) if
    ``max_tries`` tries do not reach the end, or ``RuntimeError`` as soon as a whole
    chunk of tries is rejected at the controller's smallest Δt (a film the controller cannot step). The run's ``handoff`` is ``state`` with ``moving`` 0 (a brush deposit:
    :mod:`jaxpaint.film.deposit`); :func:`after_sph` puts the SPH hand-off there."""
    if not seconds > 0:
        raise ValueError(f"the film phase: seconds must be > 0, got {seconds!r}")
    t0 = float(state.time)
    # the frame times and the end in the state's own precision: the run stops at exactly these
    # (a float64 goal that float32 rounds down would never be reached)
    goals = t0 + np.append(np.linspace(0.0, seconds, frames)[1:-1] if frames > 2 else np.zeros(0), seconds)
    goals = [float(g) for g in goals.astype(np.dtype(state.height.dtype))]
    end = goals[-1]
    st, recorded, acc, rej = state, ([state] if frames > 0 else []), 0, 0
    dt = 1e-3
    dt_min = (DEFAULT_CONTROLLER if controller is None else controller).dt_min
    for goal in goals:
        while float(st.time) < goal:
            left = max_tries - acc - rej  # (a last chunk of fewer tries: max_tries is what runs)
            if left <= 0:
                raise FilmTriesError(acc + rej, rej, float(st.time) - t0, seconds, tries_option,
                                     f"the film phase (last Δt {dt:.3g} s)")
            dt_in = dt  # (a rejection never raises Δt: a chunk begun at Δt_min tried only Δt_min)
            st, stats = _RUN(st, goal, paint, grid=grid, dt0=dt, controller=controller, max_steps=min(chunk, left))
            tries = int(stats.accepted) + int(stats.rejected)
            acc, rej, dt = acc + int(stats.accepted), rej + tries - int(stats.accepted), float(stats.dt)
            if progress is not None:
                progress(float(st.time) - t0, seconds)
            if tries == 0:  # the run saw its end reached (round-off of the goal): nothing left to do
                break
            if int(stats.accepted) == 0 and dt_in <= dt_min * (1 + 1e-6):  # every try of a chunk refused at Δt_min
                raise FilmStuckError(f"the film phase is stuck at t = {float(st.time) - t0:.4g} s of {seconds:g} s: "
                                   f"{tries} tries in a row were rejected at the smallest Δt ({dt_min:g} s; the "
                                   f"flow's change, positivity or solve residual of Eq. 35): lower the controller's "
                                   f"dt_min or coarsen the grid")
        if frames > 1 and goal < end:
            recorded.append(st)
    if frames > 1:
        recorded.append(st)
    start = HandOff(state, paint, jnp.zeros((), state.height.dtype))
    return FilmRun(st, grid, paint, start, recorded, acc, rej)


def after_sph(scene, sph_state, seconds: float, resolution: float | None = None, frames: int = 0,
              controller: tf.Controller | None = None, chunk: int = 100, max_tries: int = 20000,
              progress=None, drying=None, tries_option: str = "max_tries") -> FilmRun:
    """The film phase after an SPH run: hand ``sph_state`` of ``scene`` over (Eq. 36, on
    :func:`grid_for`'s grid at ``resolution`` m) and carry the film ``seconds`` (s) on
    (:func:`carry`: ``frames``, ``controller``, ``chunk``, ``max_tries``, ``progress``,
    ``tries_option``; the first frame is the hand-off). ``drying`` defaults to the scene's
    (:func:`jaxpaint.render.drying_for`)."""
    from ..render import drying_for

    if not seconds > 0:
        raise ValueError(f"after_sph: seconds must be > 0, got {seconds!r}")
    if drying is None:
        spec = drying_for(scene, params=scene.params)
        drying = spec[0] if spec else None
    grid = grid_for(scene, sph_state, resolution)
    ho = hand_off(sph_state, scene.params, grid, drying=drying)
    film = carry(ho.state, seconds, ho.paint, grid, frames=frames, controller=controller, chunk=chunk,
                 max_tries=max_tries, progress=progress, tries_option=tries_option)
    return film._replace(handoff=ho)


def dried(state: FilmState, grid: FilmGrid) -> Float[Array, "h w p"]:
    """The pigment on the paper once the film has dried (kg/m²): what the paper holds (surface and
    pores) plus what is still suspended (it settles where it is when the last liquid goes)."""
    return state.deposited + state.pore_pigment + state.suspended


def dried_density(state: FilmState, stats: RunStats, grid: FilmGrid) -> Float[Array, "h w"]:
    """The dried paper of a run (kg/m², summed over pigments: :func:`dried`), NaN everywhere if
    the run did not reach its end (what a fit compares: a NaN loss it rejects)."""
    return jnp.where(stats.finished, jnp.sum(dried(state, grid), axis=-1), jnp.nan)


__all__ = ["FilmGrid", "FilmPaint", "FilmRun", "FilmStartError", "FilmState", "FilmTriesError", "HandOff", "RunStats", "StepDiagnostics", "after_sph",
           "budgets", "carry", "carry_in_pores", "dried", "dried_density", "grid_for", "hand_off", "implicit_exchange",
           "run", "step", "tries_error"]
