"""Drying: evaporation of the liquid left on the paper, with a pinned contact line (edge darkening).

The published model has no evaporation: the SPH phase covers fractions of a second, a wash dries
in minutes. This stage is our [PROPOSAL] (docs/model.md §13, Eqs. 19–29) for what happens after the SPH phase, on the image grid
of :mod:`jaxpaint.render`, under a separation of time scales: capillary relaxation of a film
thinner than a few millimetres takes milliseconds, evaporation takes minutes, so the liquid keeps
its equilibrium shape while it loses volume (the quasi-static limit of Deegan et al. 2000,
"Contact line deposits in an evaporating drop", Phys. Rev. E 62:756; Hu & Larson 2002).

The model, per connected wet region Ω (pixels whose liquid thickness h₀ exceeds a threshold;
the contact line is pinned at its edge, as absorbent paper pins it):

1. **Shape.** The equilibrium film under surface tension γ and gravity on the pinned footprint
   solves ``(−∇² + 1/ℓ_c²) s = 1`` in Ω, ``s = 0`` outside, with ``ℓ_c = √(γ/ρg)`` the capillary
   length (≈ 2.7 mm for water): a paraboloid cap for a small drop, a flat puddle with
   meniscus edges for a wide one. The thickness while drying is ``h(u, t) = f(t) h_eq(u)`` with
   ``h_eq = V₀ s / ∫_Ω s`` and remaining fraction f from 1 to 0 (V₀ the region's volume).
2. **Evaporation.** ``J(u) = J₀ ŵ(u)`` (m/s of liquid), ŵ of mean 1 over Ω. Diffusion-limited
   evaporation from a thin film is stronger at its edge, ``J ∝ (1 − r²/R²)^(−λ)`` with
   λ = ½ for a thin drop (Deegan 2000); for any footprint we use ``ŵ ∝ (d (2 d_max − d))^(−λ)``
   with d the distance to the contact line and d_max its largest value in Ω (exact for a disc).
   λ = 0 is uniform evaporation. The region dries in ``t_dry = V₀ / (J₀ |Ω|)``.
3. **Flow.** Mass conservation, ``∂h/∂t + ∇·q + J = 0``, with the lubrication flux
   ``q = −(h³/3μ) ∇p``, fixes q: since h/f and J are fixed in time, ``q t_dry = −k ∇φ`` with
   ``k = s³`` solves one Neumann problem per region, ``−∇·(k ∇φ) = h_eq − V₀ ŵ/∫_Ω ŵ``, whose right
   side has zero mean over each region. The outward flux this needs to resupply the thin,
   fast-evaporating edge is what carries pigment there (the coffee ring).
4. **Pigment.** Suspended pigment σ (kg/m²) is advected with the liquid, conservatively and
   upwind: over a step from f to r·f the liquid volume crossing a face is ``(1 − r) f`` times
   that face's share of ``q t_dry``, and the pigment it carries is that volume times the
   upwind cell's concentration σ/h. The fraction of a cell's pigment leaving through a face,
   ``(1 − r) F / (h_eq ΔA)``, is the same at every step, so drying is N applications of one
   linear map (outflow capped at the cell's content). Pigment also sediments onto the
   paper at the Stokes velocity v_s: over a step of length Δt a column of thickness h loses
   ``1 − exp(−v_s Δt / h)`` of its suspended pigment, and since Δt = t_dry (1 − r) f and
   h = f h_eq that share is again fixed. The balance of settling and outward flow, v_s/J₀
   against the film's shape, decides how dark the edge gets. What is still suspended when f
   reaches ``final_fraction`` settles where it is.
5. **Granulation** (optional). Paper is not flat: its surface has valleys between fibres, a
   texture τ(u) of correlation length ``paper_grain`` (a seeded random field, fixed per paper).
   Settling pigment rolls into the valleys: the dried deposit in the wet region drifts down
   the texture, in ``granulation_steps`` conservative upwind transfers whose largest share per
   face is ``granulation / (4 granulation_steps)`` (a quarter per face, so that a pixel never
   gives away more than it holds through its four faces; 0 = none, 1 = the steepest faces pass
   on up to a quarter of their content over the drying). Pigment is still conserved to round-off.

Exact: pigment is conserved to round-off (flux form), and nothing is created or lost.
Checked against analytics (tests/test_drying.py): for a disc with uniform evaporation and no
gravity, s = (R² − r²)/4, the radial flux is ``q = J₀ r (1 − r²/R²)/2`` and a pigment tracer
moves as ``r = r₀ f^(−1/4)``, so the pigment within radius ``xR`` at remaining fraction f is the
initial share within ``x f^(1/4) R``.

Differentiable in the suspended pigment (a linear map), the settling velocity, the evaporation
rate and the capillary length; the footprint, the distance and the region labels are discrete
(no gradient flows through them). 2D scenes (one image row) dry as a 1D film.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import jax.scipy.sparse.linalg as jsla
import numpy as np
from jaxtyping import Array, Bool, Float, Int

GRAVITY = 9.81


def stokes_velocity(particle_radius: float, pigment_density: float, liquid_density: float = 1000.0,
                    viscosity: float = 1e-3, gravity: float = GRAVITY) -> float:
    """Stokes settling velocity ``v_s = 2 (ρ_p − ρ) g a² / (9 μ)`` (m/s) of a pigment particle of
    radius a (m) and density ρ_p (kg/m³) in a liquid of density ρ and viscosity μ (Pa s); for
    ultramarine (a ≈ 0.5 µm, ρ_p ≈ 2350) in water ≈ 7e-7 m/s."""
    if particle_radius <= 0 or viscosity <= 0:
        raise ValueError(f"stokes_velocity needs a positive radius and viscosity, got a = {particle_radius}, "
                         f"μ = {viscosity}")
    return max(2.0 * (pigment_density - liquid_density) * gravity * particle_radius ** 2 / (9.0 * viscosity), 0.0)


def capillary_length(surface_tension: float, rest_density: float = 1000.0, gravity: float = GRAVITY) -> float:
    """ℓ_c = √(γ / (ρ g)) (m): the size above which gravity flattens a liquid film (2.7 mm for water)."""
    if surface_tension <= 0 or rest_density <= 0 or gravity <= 0:
        raise ValueError(f"capillary_length needs positive surface tension, density and gravity, got "
                         f"γ = {surface_tension}, ρ = {rest_density}, g = {gravity}")
    return math.sqrt(surface_tension / (rest_density * gravity))


def _bounds(value):
    """(min, max) of a concrete value, None for a tracer."""
    try:
        a = np.asarray(value, dtype=float)
    except (jax.errors.ConcretizationTypeError, jax.errors.TracerArrayConversionError):
        return None
    return float(a.min()), float(a.max())


class Drying(eqx.Module):
    """Drying settings (static configuration) and parameters (differentiable leaves).

    - ``evaporation_rate`` J₀ (m/s of liquid thickness; 1e-7 m/s ≈ 0.36 mm/hour, still room air);
    - ``edge_exponent`` λ (0 = uniform evaporation, 0.5 = thin drop of Deegan 2000);
    - ``capillary_length`` ℓ_c (m; ``inf`` for no gravity): see :func:`capillary_length`;
    - ``settling_velocity`` v_s (m/s): Stokes sedimentation of the pigment onto the paper
      (:func:`stokes_velocity`; 0 leaves all of it free to move to the edge);
    - ``viscosity`` μ (Pa s) and ``surface_tension`` γ (N/m) of the drying liquid: only for the
      check of the quasi-static assumption, ``relaxation_ratio`` = (3 μ ℓ⁴ / (γ h̄³)) / t_dry with
      ℓ = min(ℓ_c, d_max) and h̄ the region's mean thickness (a viscous paint that cannot relax
      its shape within the drying time does not flow to its edge: ratio ≳ 0.1 means this model
      overstates the edge);
    - ``granulation`` g in [0, 1]: how far settled pigment drifts into the paper's valleys (step 5);
    - ``paper_grain`` (m) and ``paper_seed``: the paper texture's correlation length and seed;
    - ``mobility_floor``: the lubrication mobility h³ is floored at this fraction of the
      thickest film cubed (keeps the flow solve well conditioned in float32);
    - ``wet_fraction``: pixels thicker than this fraction of the thickest are wet (Ω);
    - ``final_fraction``: remaining liquid fraction at which the rest settles in place;
    - ``steps``: advection steps from f = 1 to ``final_fraction`` (geometric in f);
    - ``solver_iterations``: conjugate-gradient cap for the two elliptic solves.
    """

    evaporation_rate: float | Array = 1e-7
    edge_exponent: float | Array = 0.5
    capillary_length: float | Array = 2.7e-3
    settling_velocity: float | Array = 5e-7
    viscosity: float | Array = 1e-3
    surface_tension: float | Array = 0.072
    granulation: float | Array = 0.0
    paper_grain: float = eqx.field(static=True, default=4e-4)
    paper_seed: int = eqx.field(static=True, default=0)
    granulation_steps: int = eqx.field(static=True, default=8)
    mobility_floor: float = eqx.field(static=True, default=0.05)
    wet_fraction: float = eqx.field(static=True, default=0.02)
    final_fraction: float = eqx.field(static=True, default=1e-3)
    steps: int = eqx.field(static=True, default=600)
    solver_iterations: int = eqx.field(static=True, default=4000)

    def __check_init__(self):
        checks = {"evaporation_rate": (0.0, None, "> 0"), "capillary_length": (0.0, None, "> 0"),
                  "viscosity": (0.0, None, "> 0"), "surface_tension": (0.0, None, "> 0"),
                  "settling_velocity": (None, None, "≥ 0"), "granulation": (None, 1.0 + 1e-12, "in [0, 1]"),
                  "edge_exponent": (None, 1.0, "in [0, 1) (an integrable edge flux)")}
        for name, (above, below, text) in checks.items():
            lo_hi = _bounds(getattr(self, name))
            if lo_hi is None:  # traced (inside jit or grad): checked where it was concrete
                continue
            lo, hi = lo_hi
            if (above is not None and not lo > above) or (above is None and not lo >= 0) or \
                    (below is not None and not hi < below):
                raise ValueError(f"Drying.{name} must be {text}, got {getattr(self, name)!r}")
        if not self.paper_grain > 0 or int(self.granulation_steps) < 1:
            raise ValueError(f"Drying.paper_grain must be > 0 and granulation_steps ≥ 1, got {self.paper_grain!r}, "
                             f"{self.granulation_steps!r}")
        if not 0 <= self.mobility_floor < 1:
            raise ValueError(f"Drying.mobility_floor must be in [0, 1), got {self.mobility_floor!r}")
        if not 0 < self.wet_fraction < 1:
            raise ValueError(f"Drying.wet_fraction must be in (0, 1), got {self.wet_fraction!r}")
        if not 0 < self.final_fraction < 1:
            raise ValueError(f"Drying.final_fraction must be in (0, 1), got {self.final_fraction!r}")
        if int(self.steps) < 1 or int(self.solver_iterations) < 1:
            raise ValueError(f"Drying.steps and solver_iterations must be ≥ 1, got {self.steps}, "
                             f"{self.solver_iterations}")


class DryingResult(NamedTuple):
    """What :func:`dry` returns: the dried deposit and diagnostics (all arrays, inside jit).

    ``deposited`` [H, W, P] kg/m²; ``courant`` the largest per-step outflow fraction before the
    cap (≤ 1 means the cap never acted); ``shape_residual`` and ``flow_residual`` the relative
    residuals of the two solves; ``regions`` the number of wet regions; ``drying_time`` the
    longest region's t_dry (s); ``relaxation_ratio`` the largest capillary relaxation time over
    t_dry (the quasi-static assumption wants ≪ 1; see :class:`Drying`); ``wet`` the footprint Ω.
    """

    deposited: Float[Array, "h w p"]
    courant: Float[Array, ""]
    shape_residual: Float[Array, ""]
    flow_residual: Float[Array, ""]
    regions: Int[Array, ""]
    drying_time: Float[Array, ""]
    relaxation_ratio: Float[Array, ""]
    wet: Bool[Array, "h w"]


# ---------------------------------------------------------------------------------------------
# Grid operators (cell-centred, spacings dx along columns, dy along rows; H = 1 is a 1D film)
# ---------------------------------------------------------------------------------------------

def _div_flux(fx, fy, h, w):
    """Net outflow per cell of face fluxes fx [H, W−1] (left→right) and fy [H−1, W] (row j→j+1)."""
    out = jnp.zeros((h, w), fx.dtype)
    out = out.at[:, :-1].add(fx).at[:, 1:].add(-fx)
    if fy is not None:
        out = out.at[:-1, :].add(fy).at[1:, :].add(-fy)
    return out


def _face_fluxes(phi, kx, ky, dx, dy):
    """Face fluxes −k ∂φ/∂n times the face length: [H, W−1] and [H−1, W] (None in 1D)."""
    fx = -kx * (phi[:, 1:] - phi[:, :-1]) / dx * dy
    fy = None if ky is None else -ky * (phi[1:, :] - phi[:-1, :]) / dy * dx
    return fx, fy


def _neg_div(phi, kx, ky, dx, dy):
    """−∇·(k∇φ) per unit area (finite volumes, five-point stencil)."""
    fx, fy = _face_fluxes(phi, kx, ky, dx, dy)
    return _div_flux(fx, fy, *phi.shape) / (dx * dy)


def _diag(kx, ky, dx, dy, h, w):
    """Diagonal of :func:`_neg_div` (for the Jacobi preconditioner)."""
    d = jnp.zeros((h, w), kx.dtype)
    d = d.at[:, :-1].add(kx / (dx * dx)).at[:, 1:].add(kx / (dx * dx))
    if ky is not None:
        d = d.at[:-1, :].add(ky / (dy * dy)).at[1:, :].add(ky / (dy * dy))
    return d


def _cg(op, rhs, diag, maxiter):
    """Jacobi-preconditioned CG (differentiable: jax.scipy's cg is a custom linear solve)."""
    tol = 1e-10 if rhs.dtype == jnp.float64 else 1e-6
    x, _ = jsla.cg(op, rhs, maxiter=maxiter, tol=tol, atol=0.0, M=lambda r: r / diag)
    res = jnp.sqrt(jnp.sum((op(x) - rhs) ** 2)) / jnp.maximum(jnp.sqrt(jnp.sum(rhs ** 2)), 1e-300)
    return x, res


def _neighbours(a, fill):
    """The four neighbours of every cell (left, right, up, down), ``fill`` beyond the grid."""
    p = jnp.pad(a, 1, constant_values=fill)
    return p[1:-1, :-2], p[1:-1, 2:], p[:-2, 1:-1], p[2:, 1:-1]


def region_labels(wet: Bool[Array, "h w"]) -> Int[Array, "h w"]:
    """Connected wet regions (4-neighbour): each wet cell gets the largest flat index in its region,
    dry cells −1. Iterates to a fixed point (discrete; no gradient)."""
    h, w = wet.shape
    init = jnp.where(wet, jnp.arange(h * w, dtype=jnp.int32).reshape(h, w), -1)

    def body(carry):
        lab, _ = carry
        left, right, up, down = _neighbours(lab, -1)
        nb = jnp.maximum(jnp.maximum(left, right), jnp.maximum(up, down))
        new = jnp.where(wet, jnp.maximum(lab, nb), -1)
        return new, jnp.any(new != lab)

    lab, _ = jax.lax.while_loop(lambda c: c[1], body, (init, jnp.array(True)))
    return lab


def edge_distance(wet: Bool[Array, "h w"], dx: float, dy: float) -> Float[Array, "h w"]:
    """Distance (m) from each wet cell centre to the contact line (the nearest dry cell, or the
    grid's border, less half a cell), by a chamfer sweep with diagonal steps; 0 on dry cells."""
    h, w = wet.shape
    big = jnp.asarray(1e30, jnp.result_type(float))
    d0 = jnp.where(wet, big, 0.0)
    diag = math.hypot(dx, dy)
    steps = [((0, 1), dx), ((0, -1), dx)]
    if h > 1:
        steps += [((1, 0), dy), ((-1, 0), dy), ((1, 1), diag), ((1, -1), diag), ((-1, 1), diag), ((-1, -1), diag)]

    def body(carry):
        d, _ = carry
        p = jnp.pad(d, 1, constant_values=0.0)
        best = d
        for (di, dj), step in steps:
            best = jnp.minimum(best, p[1 + di:1 + di + h, 1 + dj:1 + dj + w] + step)
        new = jnp.where(wet, best, 0.0)
        return new, jnp.any(new != d)

    d, _ = jax.lax.while_loop(lambda c: c[1], body, (d0, jnp.array(True)))
    half = 0.5 * (min(dx, dy) if h > 1 else dx)
    return jnp.where(wet, jnp.maximum(d - half, half), 0.0)


def _region_sum(values, labels, n):
    """Per-region sums broadcast back to the cells (0 on dry cells)."""
    flat = jnp.where(labels >= 0, labels, n).reshape(-1)
    sums = jax.ops.segment_sum(values.reshape(-1), flat, num_segments=n + 1)
    return jnp.where(labels >= 0, sums[flat].reshape(labels.shape), 0.0)


def _region_max(values, labels, n):
    flat = jnp.where(labels >= 0, labels, n).reshape(-1)
    mx = jax.ops.segment_max(values.reshape(-1), flat, num_segments=n + 1)
    return jnp.where(labels >= 0, mx[flat].reshape(labels.shape), 0.0)


def paper_texture(shape: tuple[int, int], dx: float, dy: float, grain: float, seed: int = 0) -> "np.ndarray":
    """The paper's surface texture τ [H, W] (zero mean, unit standard deviation): seeded white noise
    smoothed by a Gaussian of standard deviation ``grain`` (m), periodic (host side, deterministic)."""
    h, w = shape
    noise = np.random.default_rng(seed).standard_normal((h, w))
    ky = np.fft.fftfreq(h, d=dy if h > 1 else 1.0)[:, None]
    kx = np.fft.fftfreq(w, d=dx)[None, :]
    k2 = kx ** 2 + (ky ** 2 if h > 1 else 0.0)
    field = np.real(np.fft.ifft2(np.fft.fft2(noise) * np.exp(-2 * (np.pi * grain) ** 2 * k2)))
    field -= field.mean()
    sd = field.std()
    return field / sd if sd > 0 else field


def granulate(deposit: Float[Array, "h w p"], texture: Float[Array, "h w"], wet: Bool[Array, "h w"], granulation,
              steps: int = 8) -> Float[Array, "h w p"]:
    """Step 5: ``deposit`` (kg/m²) drifts down ``texture`` inside ``wet``: ``steps`` upwind transfers,
    each face passing ``(granulation / (4 steps)) · Δτ / max Δτ`` of the higher cell's pigment to
    the lower one (≤ 1/4 per face, so content stays non-negative; docs/model.md Eq. 26). Conserves pigment exactly."""
    h, w = texture.shape
    g = jnp.clip(jnp.asarray(granulation, deposit.dtype), 0.0, 1.0) / steps * 0.25
    dtx = texture[:, :-1] - texture[:, 1:]  # > 0: left cell higher, pigment moves right
    fx = wet[:, :-1] & wet[:, 1:]
    if h > 1:
        dty = texture[:-1, :] - texture[1:, :]
        fy = wet[:-1, :] & wet[1:, :]
        scale = jnp.maximum(jnp.max(jnp.abs(dtx)), jnp.max(jnp.abs(dty)))
    else:
        scale = jnp.max(jnp.abs(dtx))
    scale = jnp.maximum(scale, 1e-30)
    right = jnp.where(fx, g * jnp.maximum(dtx, 0) / scale, 0.0)[..., None]
    left = jnp.where(fx, g * jnp.maximum(-dtx, 0) / scale, 0.0)[..., None]
    if h > 1:
        down = jnp.where(fy, g * jnp.maximum(dty, 0) / scale, 0.0)[..., None]
        up = jnp.where(fy, g * jnp.maximum(-dty, 0) / scale, 0.0)[..., None]

    def one(dep, _):
        tx = dep[:, :-1] * right - dep[:, 1:] * left
        new = dep.at[:, :-1].add(-tx).at[:, 1:].add(tx)
        if h > 1:
            ty = dep[:-1, :] * down - dep[1:, :] * up
            new = new.at[:-1, :].add(-ty).at[1:, :].add(ty)
        return new, None

    out, _ = jax.lax.scan(one, deposit, None, length=steps)
    return out


# ---------------------------------------------------------------------------------------------
# The stage
# ---------------------------------------------------------------------------------------------

def equilibrium_shape(wet: Bool[Array, "h w"], capillary_length, dx: float, dy: float, maxiter: int = 4000
                      ) -> tuple[Float[Array, "h w"], Float[Array, ""]]:
    """The pinned film's shape s (m²) of step 1: ``(−∇² + 1/ℓ_c²) s = 1`` in Ω, ``s = 0`` on dry cells
    and beyond the grid; returns ``(s, relative residual)``."""
    h, w = wet.shape
    m = wet.astype(jnp.result_type(float))
    # faces touching Ω carry the Laplacian; a dry neighbour is held at 0 (Dirichlet)
    kx = jnp.maximum(m[:, 1:], m[:, :-1])
    ky = jnp.maximum(m[1:, :], m[:-1, :]) if h > 1 else None
    # Dirichlet at the grid's border: the missing outer faces add 1/dx² (1/dy²) to edge cells
    border = jnp.zeros((h, w), m.dtype).at[:, 0].add(1 / dx ** 2).at[:, -1].add(1 / dx ** 2)
    if h > 1:
        border = border.at[0, :].add(1 / dy ** 2).at[-1, :].add(1 / dy ** 2)
    screen = 1.0 / jnp.asarray(capillary_length) ** 2

    def op(x):
        xm = x * m
        return jnp.where(wet, _neg_div(xm, kx, ky, dx, dy) + (border + screen) * xm, x)

    diag = jnp.where(wet, _diag(kx, ky, dx, dy, h, w) + border + screen, 1.0)
    s, res = _cg(op, m, diag, maxiter)
    return jnp.where(wet, jnp.maximum(s, 0.0), 0.0), res


def dry(height: Float[Array, "h w"], suspended: Float[Array, "h w p"], extent, drying: Drying | None = None
        ) -> DryingResult:
    """Dry the liquid film ``height`` (m) carrying ``suspended`` pigment (kg/m²) on the image grid
    over ``extent`` (m; ``(x0, x1, y0, y1)``, y ignored for one row) and return the deposit
    (kg/m²) it leaves, with diagnostics (module docstring, steps 1–5). Jittable with ``extent``
    static; pigment is conserved to round-off."""
    drying = Drying() if drying is None else drying
    hgt = jnp.asarray(height)
    sig = jnp.asarray(suspended)
    dt_ = jnp.result_type(hgt, sig, float)
    hgt, sig = hgt.astype(dt_), sig.astype(dt_)
    h, w = hgt.shape
    x0, x1, y0, y1 = map(float, extent)
    dx = (x1 - x0) / w
    dy = (y1 - y0) / h if h > 1 else 1.0
    area = dx * dy
    n = h * w

    hs = jax.lax.stop_gradient(hgt)
    wet = hs > drying.wet_fraction * jnp.max(hs)
    labels = jax.lax.stop_gradient(region_labels(wet))
    regions = jnp.sum((labels == jnp.arange(n, dtype=jnp.int32).reshape(h, w)) & wet)
    m = wet.astype(dt_)

    # 1. shape, scaled to each region's volume
    s, shape_res = equilibrium_shape(wet, drying.capillary_length, dx, dy, drying.solver_iterations)
    volume = _region_sum(hgt * m * area, labels, n)  # V₀ of the cell's region (m³)
    s_int = _region_sum(s * area, labels, n)
    h_eq = jnp.where(wet, volume * s / jnp.where(wet, s_int, 1.0), 0.0)

    # 2. evaporation profile, mean 1 over each region
    d = jax.lax.stop_gradient(edge_distance(wet, dx, dy))
    dmax = _region_max(d, labels, n)
    lam = jnp.asarray(drying.edge_exponent, dt_)
    prof = jnp.where(wet, jnp.power(jnp.maximum(d * (2 * dmax - d), 1e-300), -lam), 0.0)
    cells = _region_sum(m, labels, n)
    w_hat = jnp.where(wet, prof * cells / jnp.where(wet, _region_sum(prof, labels, n), 1.0), 0.0)
    region_area = cells * area
    t_dry = jnp.where(wet, volume / (drying.evaporation_rate * jnp.where(wet, region_area, 1.0)), 0.0)

    # 3. flux per unit fraction dried: −∇·(k∇φ) = h_eq − V₀ ŵ / ∫ŵ  (zero mean per region)
    rhs = jnp.where(wet, h_eq - volume * w_hat / jnp.where(wet, region_area, 1.0), 0.0)
    # lubrication mobility ∝ h³ on faces inside Ω (its scale cancels in q), floored
    shape_n = h_eq / _region_max(h_eq, labels, n).clip(1e-300)
    mob = jnp.maximum(shape_n, drying.mobility_floor) ** 3
    kx = jnp.where(wet[:, 1:] & wet[:, :-1], 0.5 * (mob[:, 1:] + mob[:, :-1]), 0.0)
    if h > 1:
        ky = jnp.where(wet[1:, :] & wet[:-1, :], 0.5 * (mob[1:, :] + mob[:-1, :]), 0.0)
    else:
        ky = None
    diag0 = _diag(kx, ky, dx, dy, h, w)
    eps = 1e-10 * jnp.max(diag0)  # fixes the constant on each region (rhs has no such part)

    def flow_op(x):
        return jnp.where(wet, _neg_div(x * m, kx, ky, dx, dy) + eps * x, x)

    phi, flow_res = _cg(flow_op, rhs, jnp.where(wet, diag0 + eps, 1.0), drying.solver_iterations)
    fx, fy = _face_fluxes(phi * m, kx, ky, dx, dy)  # m³ per unit fraction, through each face

    # 4. the fixed per-step transfer fractions (upwind, outflow capped at the cell's content)
    r = drying.final_fraction ** (1.0 / drying.steps)
    cell_liquid = jnp.where(wet, h_eq * area, 1.0)
    out = jnp.zeros((h, w), dt_).at[:, :-1].add(jnp.maximum(fx, 0)).at[:, 1:].add(jnp.maximum(-fx, 0))
    if fy is not None:
        out = out.at[:-1, :].add(jnp.maximum(fy, 0)).at[1:, :].add(jnp.maximum(-fy, 0))
    theta = jnp.where(wet, (1 - r) * out / cell_liquid, 0.0)
    cap = 1.0 / jnp.maximum(theta, 1.0)
    beta = (1 - r) * cap / cell_liquid  # fraction of a cell's pigment per m³ of outflow
    ax_l = jnp.maximum(fx, 0) * beta[:, :-1]   # share of the left cell's pigment moving right
    ax_r = jnp.maximum(-fx, 0) * beta[:, 1:]   # share of the right cell's pigment moving left
    if fy is not None:
        ay_u = jnp.maximum(fy, 0) * beta[:-1, :]
        ay_d = jnp.maximum(-fy, 0) * beta[1:, :]

    def advect(sg):
        tx = sg[:, :-1] * ax_l[..., None] - sg[:, 1:] * ax_r[..., None]
        new = sg.at[:, :-1].add(-tx).at[:, 1:].add(tx)
        if fy is not None:
            ty = sg[:-1, :] * ay_u[..., None] - sg[1:, :] * ay_d[..., None]
            new = new.at[:-1, :].add(-ty).at[1:, :].add(ty)
        return new

    wet3 = wet[..., None]
    free = jnp.where(wet3, sig, 0.0)
    settled = jnp.where(wet3, 0.0, sig)  # pigment outside the wet film stays where it is

    # settling share per step, v_s Δt / h = v_s t_dry (1 − r) / h_eq: the same at every step
    stay = jnp.exp(-drying.settling_velocity * t_dry * (1 - r) / jnp.where(wet, h_eq, 1.0))[..., None]

    def step(carry, _):
        free, settled = carry
        settled = settled + free * (1 - stay)
        free = advect(free * stay)
        return (free, settled), None

    (free, settled), _ = jax.lax.scan(step, (free, settled), None, length=drying.steps)
    deposited = settled + free
    # (a traced granulation of 0 passes everything through unchanged, exactly)
    texture = jnp.asarray(paper_texture((h, w), dx, dy, drying.paper_grain, drying.paper_seed), dt_)
    deposited = granulate(deposited, texture, wet, drying.granulation, drying.granulation_steps)
    # quasi-static check: capillary relaxation 3 μ ℓ⁴ / (γ h̄³) against t_dry, per region
    ell = jnp.minimum(jnp.asarray(drying.capillary_length, dt_), jnp.maximum(dmax, 0.5 * min(dx, dy)))
    mean_h = jnp.where(wet, volume / jnp.where(wet, region_area, 1.0), 1.0)
    relax = 3 * drying.viscosity * ell ** 4 / (drying.surface_tension * mean_h ** 3)
    ratio = jnp.max(jnp.where(wet, relax / jnp.where(wet, t_dry, 1.0), 0.0))
    return DryingResult(deposited=deposited, courant=jnp.max(theta), shape_residual=shape_res,
                        flow_residual=flow_res, regions=regions, drying_time=jnp.max(t_dry),
                        relaxation_ratio=ratio, wet=wet)


__all__ = ("Drying", "DryingResult", "capillary_length", "stokes_velocity", "paper_texture", "granulate", "dry", "edge_distance", "equilibrium_shape",
           "region_labels")
