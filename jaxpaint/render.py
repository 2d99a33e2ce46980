"""The top view of the paper: pigment-density and height images (docs/model.md §9).

An image covers the physical rectangle ``extent = (x0, x1, y0, y1)`` (m) of the paper plane
with ``shape = (H, W)`` pixels. Row 0 is the *top* of the picture (largest y, as in a photo or
a PNG seen from above with y pointing up the page) and column 0 the left (smallest x): pixel
(j, i) has its centre at ``x = x0 + (i + ½)Δx``, ``y = y1 − (j + ½)Δy`` with
``Δx = (x1 − x0)/W``, ``Δy = (y1 − y0)/H``.

Splatting (docs/model.md §9, "Deposited pigment on the paper")
---------------------------------------------------------
Each particle's amount is spread with the 2D poly6 profile ``(r_g² − s²)³`` over the in-plane
distance s, normalised *discretely*: its weights over the pixel centres of an unbounded pixel
lattice are divided by their sum, which replaces the analytic constant ``4/(π r_g⁸)`` (the two
agree as Δx/r_g → 0). So a particle whose support lies inside the extent puts exactly its
amount into the image (Σ density × pixel area = amount, to round-off), and one partly outside
loses exactly the share that falls on pixels outside. The weights are smooth in the particle's
position (the profile and its derivative vanish at s = r_g, so pixels entering or leaving a
particle's window do so with zero weight and zero slope), which makes the image differentiable
in positions as well as in amounts. The splat radius is raised to at least one pixel diagonal
so that every particle touches a pixel (no 0/0 and no lost particle on coarse images).

What is drawn
-------------
- deposited pigment: ``boundary.pigment + boundary.pore_pigment [M, P]`` (kg) at the boundary
  particles' positions (filtered at the paper's surface, and carried into its pores with the
  liquid: a paper 0.1–0.3 mm thick shows what its pores hold; :func:`paper_pigment`);
- wet pigment: ``mass·(1 − absorbed)·pigment [N, P]`` (kg) of every fluid particle, projected
  along z onto the paper plane (the column density σ_wet of docs/model.md §9.1);
- pigment booked to no paper column (``state.pigment_internal``) is not drawn.
- under it all, the paper: uniform (``paper_reflectance``) or, with ``paper=``, a textured sheet
  whose height the pigment granulates into (:func:`paper_layers`, docs/model.md §9.3).

Every fluid particle is projected, whatever its height: the column integral of docs/model.md §9.1
over φ < 0 is, for particle amounts, the sum over the non-absorbed particles, and their
(1 − a) weight already removes absorbed liquid. Particles that left the paper (ran off its edge
or through it) are still drawn at their (x, y), so the budget stays exact; choose the extent
to leave them out if they should not be seen.

Two-dimensional scenes
----------------------
A 2D scene is an x–z slice whose masses are per unit depth (kg/m). Its image is one row,
``[1, W, P]``, over ``x0..x1``: amount per unit depth per unit x-length, i.e. again an *areal*
density in kg/m² (that of a paint layer uniform in depth), splatted with the 1D profile
``(r_g² − s²)³``. ``shape[0]`` and the extent's y-range are ignored; the "pixel area" is
Δx × 1 m (:func:`pixel_area`). :func:`image_extent` returns ``y0, y1 = −0.5, 0.5`` for 2D so
that ``(x1 − x0)/W × (y1 − y0)/1`` is that area.

All image functions are pure JAX: jittable with ``extent``, ``shape`` and ``radius`` static,
``vmap``-able over a batch of states, and differentiable with respect to positions, pigment
fractions, absorbed fractions, masses and deposited pigment.
"""

from __future__ import annotations

import functools
import math
from typing import Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from . import colour as km
from .film.drying import Drying, dry, granulate
from .scene import DryingSpec
from .state import State

Extent = tuple[float, float, float, float]
DEFAULT_IMAGE_SIZE = 512  # pixels on the long side of the pictures `simulate` writes (issue 17 item 4)


# ---------------------------------------------------------------------------------------------
# Geometry helpers (host side)
# ---------------------------------------------------------------------------------------------

def _concrete(a) -> np.ndarray | None:
    try:
        return np.asarray(a)
    except (jax.errors.TracerArrayConversionError, jax.errors.ConcretizationTypeError):
        return None


def estimate_spacing(state: State) -> float:
    """Particle spacing d_p (m) estimated from the particle volumes m/ρ: ``median(m/ρ)^(1/dim)``
    (host side; needs a concrete state)."""
    m = _concrete(state.fluid.mass)
    rho = _concrete(state.fluid.rho)
    if m is None or rho is None:
        raise ValueError("estimating the particle spacing needs a concrete state: pass radius= explicitly "
                         "under jit/vmap/grad")
    dim = state.fluid.x.shape[-1]
    ok = rho > 0
    vol = np.median(m[ok] / rho[ok]) if np.any(ok) else np.median(m) / 1000.0
    return float(vol ** (1.0 / dim))


def default_radius(state: State) -> float:
    """Default splat radius r_g = 2 d_p (m), the SPH support radius of the default scenes."""
    return 2.0 * estimate_spacing(state)


def image_extent(state: State, margin: float | None = None, include_paper: bool = False) -> Extent:
    """The paper-plane rectangle ``(x0, x1, y0, y1)`` (m) covering the paint: every fluid
    particle and every boundary particle holding deposited pigment, plus ``margin`` (m) on
    each side (default: 1.5 × :func:`default_radius`, so whole splats fit). With
    ``include_paper`` the whole sheet of paper particles is covered too.

    In 2D (x–z slices) y0, y1 = −0.5, 0.5: a unit depth (see the module docstring).
    Host side (needs a concrete state).
    """
    x = np.asarray(state.fluid.x, np.float64)
    dim = x.shape[1]
    pts = [x]
    xb = np.asarray(state.boundary.x, np.float64)
    if xb.shape[0]:
        dep = np.asarray(paper_pigment(state)).sum(-1) > 0 if state.boundary.pigment.shape[-1] else np.zeros(len(xb), bool)
        pts.append(xb[dep])
        if include_paper:
            pts.append(xb[np.asarray(state.boundary.paper)])
    p = np.concatenate(pts)
    if margin is None:
        margin = 1.5 * default_radius(state)
    lo, hi = p.min(0) - margin, p.max(0) + margin
    if dim == 2:
        return (float(lo[0]), float(hi[0]), -0.5, 0.5)
    return (float(lo[0]), float(hi[0]), float(lo[1]), float(hi[1]))


def image_shape(extent: Extent, resolution: float, dim: int = 3, max_pixels: int = 4096) -> tuple[int, int]:
    """``(H, W)`` for ``resolution`` pixels per metre over ``extent`` (H = 1 in 2D), each side
    at least 1 and at most ``max_pixels``."""
    x0, x1, y0, y1 = extent
    w = int(min(max(round((x1 - x0) * resolution), 1), max_pixels))
    h = 1 if dim == 2 else int(min(max(round((y1 - y0) * resolution), 1), max_pixels))
    return (h, w)


def pixel_area(extent: Extent, shape: tuple[int, int], dim: int = 3) -> float:
    """Area of one pixel (m²); in 2D Δx × 1 m (unit depth)."""
    x0, x1, y0, y1 = extent
    h, w = shape
    dx = (x1 - x0) / w
    return dx if dim == 2 else dx * (y1 - y0) / h


def pixel_centres(extent: Extent, shape: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """x of the columns [W] and y of the rows [H] (row 0 at the top, largest y), m."""
    x0, x1, y0, y1 = extent
    h, w = shape
    dx, dy = (x1 - x0) / w, (y1 - y0) / h
    return x0 + (np.arange(w) + 0.5) * dx, y1 - (np.arange(h) + 0.5) * dy


def _check(extent, shape, dim):
    if len(extent) != 4:
        raise ValueError(f"extent must be (x0, x1, y0, y1) in metres, got {extent!r}")
    x0, x1, y0, y1 = map(float, extent)
    if not (x1 > x0) or (dim == 3 and not (y1 > y0)):
        raise ValueError(f"extent must have x1 > x0 and y1 > y0, got {extent!r}")
    h, w = int(shape[0]), int(shape[1])
    if w < 1 or (dim == 3 and h < 1):
        raise ValueError(f"shape must be positive (H, W), got {shape!r}")
    return (x0, x1, y0, y1), ((1 if dim == 2 else h), w)


# ---------------------------------------------------------------------------------------------
# The splat
# ---------------------------------------------------------------------------------------------

def splat(u: Float[Array, "n k"], amount: Float[Array, "n c"], extent: Extent, shape: tuple[int, int],
          radius: float) -> Float[Array, "h w c"]:
    """Areal density image ``[H, W, C]`` (amount per m²) of point amounts ``amount [N, C]`` at
    paper-plane positions ``u [N, k]`` (m; k = 2, or k = 1 for a 2D scene's single row),
    each spread with the discretely normalised poly6 profile ``(r² − s²)³`` of radius
    ``radius`` (m, raised to one pixel diagonal). See the module docstring.

    Cost: N × (window pixels) × C, the window being about (2r/Δx + 2)^k pixels. Compiled once
    per (extent, shape, radius) and array shapes; inlined when called under an outer ``jit``.
    """
    k = u.shape[-1]
    extent, shape = _check(extent, shape, 3 if k == 2 else 2)
    if amount.shape[-1] == 0 or u.shape[0] == 0:  # no pigments, or no particles
        return jnp.zeros(tuple(shape) + (amount.shape[-1],), jnp.result_type(u, amount))
    return _splat(u, amount, extent, shape, float(radius))


@functools.partial(jax.jit, static_argnums=(2, 3, 4))
def _splat(u, amount, extent, shape, radius):
    k = u.shape[-1]
    (x0, x1, y0, y1), (h, w) = extent, shape
    dx = (x1 - x0) / w
    dy = (y1 - y0) / h if k == 2 else 0.0
    r = max(float(radius), math.hypot(dx, dy))
    r2 = r * r
    kx = int(math.floor(2.0 * r / dx)) + 2
    dt = u.dtype
    # first column whose centre is ≥ u - r (a discrete choice: no gradient flows through it)
    ux = u[:, 0]
    c0 = jnp.ceil((jax.lax.stop_gradient(ux) - r - x0) / dx - 0.5).astype(jnp.int32)
    cols = c0[:, None] + jnp.arange(kx, dtype=jnp.int32)[None, :]  # [N, kx]
    sx = (x0 + (cols.astype(dt) + 0.5) * dx) - ux[:, None]
    if k == 1:
        wgt = jnp.maximum(r2 - sx * sx, 0.0) ** 3  # [N, kx]
        flat = jnp.where((cols >= 0) & (cols < w), cols, w)
        npix = w
    else:
        ky = int(math.floor(2.0 * r / dy)) + 2
        uy = u[:, 1]
        r0 = jnp.ceil((y1 - jax.lax.stop_gradient(uy) - r) / dy - 0.5).astype(jnp.int32)
        rows = r0[:, None] + jnp.arange(ky, dtype=jnp.int32)[None, :]  # [N, ky]
        sy = (y1 - (rows.astype(dt) + 0.5) * dy) - uy[:, None]
        s2 = sx[:, None, :] ** 2 + sy[:, :, None] ** 2  # [N, ky, kx]
        wgt = jnp.maximum(r2 - s2, 0.0) ** 3
        inside = ((rows >= 0) & (rows < h))[:, :, None] & ((cols >= 0) & (cols < w))[:, None, :]
        flat = jnp.where(inside, rows[:, :, None] * w + cols[:, None, :], h * w)
        npix = h * w
    n = u.shape[0]
    wgt = wgt.reshape(n, -1)
    norm = jnp.sum(wgt, axis=1, keepdims=True)
    wgt = wgt / jnp.where(norm > 0, norm, 1.0)
    contrib = wgt[:, :, None] * amount[:, None, :]  # [N, window, C]
    img = jnp.zeros((npix, amount.shape[-1]), contrib.dtype)
    img = img.at[flat.reshape(-1)].add(contrib.reshape(-1, amount.shape[-1]), mode="drop")
    area = dx * dy if k == 2 else dx
    return (img / area).reshape(h, w, amount.shape[-1])


def plane_coordinates(x: Float[Array, "n dim"]) -> Float[Array, "n k"]:
    """Paper-plane coordinates: (x, y) in 3D, x in a 2D x–z slice."""
    return x[:, :2] if x.shape[-1] == 3 else x[:, :1]


def _radius(state, radius):
    return default_radius(state) if radius is None else float(radius)


def fluid_pigment_mass(state: State) -> Float[Array, "n p"]:
    """Pigment still in the liquid, per particle (kg; kg/m in 2D): ``m (1 − a) C``."""
    f = state.fluid
    return (f.mass * (1.0 - f.absorbed))[:, None] * f.pigment


def paper_pigment(state: State) -> Float[Array, "m p"]:
    """Pigment the paper holds at each boundary particle (kg): on its surface and in its pores."""
    return state.boundary.pigment + state.boundary.pore_pigment


def density_layers(state: State, extent: Extent, shape: tuple[int, int], radius: float | None = None
                   ) -> tuple[Float[Array, "h w p"], Float[Array, "h w p"]]:
    """``(deposited, wet)`` areal pigment densities ``[H, W, P]`` (kg/m²): pigment on the paper
    (docs/model.md §9 σ_dep) and the column density of pigment in the liquid above it (§9.1
    σ_wet), each splatted with the 2D poly6 profile of radius ``radius`` (m; default
    :func:`default_radius`). In 2D scenes ``[1, W, P]`` (module docstring)."""
    r = _radius(state, radius)
    dep = splat(plane_coordinates(state.boundary.x), paper_pigment(state), extent, shape, r)
    wet = splat(plane_coordinates(state.fluid.x), fluid_pigment_mass(state), extent, shape, r)
    return dep, wet


def density_image(state: State, extent: Extent, shape: tuple[int, int], radius: float | None = None
                  ) -> Float[Array, "h w p"]:
    """Areal pigment density ``[H, W, P]`` (kg/m²) seen from above: deposited plus wet pigment
    (the sum of :func:`density_layers`). ``Σ density × pixel_area`` equals the fluid plus
    deposited pigment to round-off when ``extent`` covers every splat (docs/model.md §10.1).
    2D scenes give ``[1, W, P]`` (kg/m², per unit depth)."""
    r = _radius(state, radius)
    u = jnp.concatenate([plane_coordinates(state.boundary.x), plane_coordinates(state.fluid.x)])
    amount = jnp.concatenate([paper_pigment(state), fluid_pigment_mass(state)])
    return splat(u, amount, extent, shape, r)


def total_pigment(state: State) -> Float[Array, " p"]:
    """Fluid plus deposited pigment (kg; kg/m in 2D): what :func:`density_image` integrates to."""
    return jnp.sum(fluid_pigment_mass(state), 0) + jnp.sum(paper_pigment(state), 0)


def liquid_volume(state: State, rest_density=None) -> Float[Array, " n"]:
    """Remaining (non-absorbed) liquid volume per particle (m³; m² in 2D): ``(1 − a) m / ρ0``.

    ``rest_density`` is ρ0 per material (``[n_materials]``, e.g. ``scene.params.rest_density``)
    or a scalar (kg/m³); ``None`` uses each particle's current SPH density ``fluid.rho``.
    """
    f = state.fluid
    if rest_density is None:
        rho = f.rho
    else:
        rd = jnp.asarray(rest_density, f.mass.dtype)
        rho = rd[f.material] if rd.ndim else rd
    return (1.0 - f.absorbed) * f.mass / rho


def height_map(state: State, extent: Extent, shape: tuple[int, int], radius: float | None = None,
               rest_density=None) -> Float[Array, "h w"]:
    """Thickness of the liquid still on the paper (m), ``[H, W]`` (``[1, W]`` in 2D): the
    non-absorbed particle volumes (:func:`liquid_volume`) splatted like the pigment, so
    ``Σ height × pixel_area`` is the remaining liquid volume (m³; m² per unit depth in 2D)."""
    r = _radius(state, radius)
    vol = liquid_volume(state, rest_density)[:, None]
    return splat(plane_coordinates(state.fluid.x), vol, extent, shape, r)[..., 0]


# ---------------------------------------------------------------------------------------------
# The picture at the resolution of the physics (docs/model.md §9, Eq. 16b)
# ---------------------------------------------------------------------------------------------

PICTURE_SMOOTHING = 1.0  # ℓ / d_p: the width of the picture's reconstruction of the liquid (Eq. 16b)


def _smoothing_matrix(n: int, step: float, length: float) -> np.ndarray:
    """``[n, n]`` column-stochastic Gaussian matrix along one image axis (host side, float64):
    ``G[i, s] ∝ exp(−((i − s) step)² / 2ℓ²)`` for ``|i − s| step ≤ 4ℓ``, each column divided by
    its sum over the n pixels, so that a pixel's content is moved, never lost or created."""
    i = np.arange(n)
    d = (i[:, None] - i[None, :]) * float(step)
    g = np.where(np.abs(d) <= 4.0 * length, np.exp(-0.5 * (d / length) ** 2), 0.0)
    return g / g.sum(0, keepdims=True)


def smooth_image(img: Float[Array, "h w c"], extent: Extent, length: float) -> Float[Array, "h w c"]:
    """The picture's smooth reconstruction of an areal field ``img [H, W, C]`` (docs/model.md
    Eq. 16b): ``σ̃ = G_y σ G_xᵀ`` with the column-stochastic Gaussians of standard deviation
    ``length`` ℓ (m) of :func:`_smoothing_matrix`, truncated at 4ℓ. Linear, so differentiable;
    exact in the total (``Σ σ̃ = Σ σ``, to round-off: content near the border is kept inside);
    zero wherever no content lies within 4ℓ. A single row (2D scenes, ``H = 1``) is smoothed
    along x only. ``length <= 0`` returns ``img`` unchanged."""
    if length <= 0:
        return img
    img = jnp.asarray(img)
    x0, x1, y0, y1 = map(float, extent)
    h, w = img.shape[0], img.shape[1]
    gx = jnp.asarray(_smoothing_matrix(w, (x1 - x0) / w, length), img.dtype)
    if h == 1:
        return jnp.einsum("jkc,lk->jlc", img, gx)
    gy = jnp.asarray(_smoothing_matrix(h, (y1 - y0) / h, length), img.dtype)
    return jnp.einsum("ij,jkc,lk->ilc", gy, img, gx)


# ---------------------------------------------------------------------------------------------
# Drying (jaxpaint.film.drying): the picture once the volatile liquid has evaporated
# ---------------------------------------------------------------------------------------------

def drying_for(scene, params=None, **overrides) -> tuple[Drying, tuple[float, ...]] | None:
    """The drying settings a scene asks for (its :class:`~jaxpaint.scene.DryingSpec`,
    ``scene.drying``: the volatile materials and :class:`~jaxpaint.film.drying.Drying` fields),
    as ``(Drying, volatile fraction per material)``; ``None`` if the scene does not dry and no
    ``overrides`` are given. ``overrides`` replace fields (a bad name is an error). With
    ``params`` (the scene's :class:`~jaxpaint.params.Materials`) the quasi-static check uses the
    largest viscosity and the smallest surface tension of the volatile materials. ``scene`` is
    anything with ``drying`` and ``materials`` (names, in index order)."""
    if scene.drying is None and not overrides:
        return None
    return (scene.drying or DryingSpec()).resolve(scene.materials, params, **overrides)


def dried_layers(state: State, extent: Extent, shape: tuple[int, int], drying: Drying, volatile=None,
                 radius: float | None = None, rest_density=None, paper_deposit=None, texture=None,
                 smoothing: float = 0.0) -> dict:
    """The paper once the volatile liquid has dried (:func:`jaxpaint.film.drying.dry`).

    ``volatile`` is the evaporating fraction per material (``[n_materials]``, default all 1):
    the liquid thickness and suspended pigment of that part dry on the pixel grid, the rest stays
    wet. Returns ``deposited`` (kg/m², SPH deposit plus the dried deposit), ``wet`` (pigment in
    the liquid that stays), ``height`` (m, that liquid's thickness) and ``result`` (the
    :class:`~jaxpaint.film.drying.DryingResult`). Pigment is conserved: Σ (deposited + wet)
    equals :func:`density_image`'s sum to round-off. ``paper_deposit`` is the SPH deposit
    already splatted on this grid (the first of :func:`density_layers`), if the caller has it.

    ``texture`` [H, W] is the paper's height on this grid (:func:`paper_layers`, the field its
    picture shows): granulation (docs/model.md Eq. 26) then runs down it, so the pigment settles
    in the valleys the picture shows darker, instead of down the drying stage's own texture of
    ``drying.paper_grain`` and ``drying.paper_seed`` (used when ``texture`` is None).

    ``smoothing`` ℓ (m) > 0 reconstructs the liquid's layers (thickness and suspended pigment)
    smoothly (:func:`smooth_image`, docs/model.md Eq. 16b) before they dry, as
    :func:`render_state` does for its pictures; 0 (the default) dries the splats as they are."""
    r = _radius(state, radius)
    f = state.fluid
    if volatile is None:
        share = jnp.ones_like(f.mass)[:, None]
    else:
        share = jnp.asarray(volatile, f.mass.dtype)[f.material][:, None]
    u = plane_coordinates(f.x)
    pig = fluid_pigment_mass(state)
    vol = liquid_volume(state, rest_density)[:, None]
    if paper_deposit is None:
        paper_deposit = splat(plane_coordinates(state.boundary.x), paper_pigment(state), extent, shape, r)
    # one splat of [volatile volume, staying volume, volatile pigment, staying pigment]
    layers = splat(u, jnp.concatenate([vol * share, vol * (1 - share), pig * share, pig * (1 - share)], axis=1),
                   extent, shape, r)
    layers = smooth_image(layers, extent, float(smoothing))
    n_pig = pig.shape[1]
    film, height = layers[..., 0], layers[..., 1]
    suspended, staying = layers[..., 2:2 + n_pig], layers[..., 2 + n_pig:]
    if texture is None:
        res = _dry(film, suspended, tuple(map(float, extent)), drying)
    else:  # dry without granulation (a traced 0 passes through exactly), then granulate down the paper's height
        g = drying.granulation
        res = _dry(film, suspended, tuple(map(float, extent)), eqx.tree_at(lambda d: d.granulation, drying, 0.0 * g))
        tex = jnp.asarray(texture, res.deposited.dtype).reshape(res.deposited.shape[:2])
        res = res._replace(deposited=_granulate(res.deposited, tex, res.wet, g, drying.granulation_steps))
    return {"deposited": paper_deposit + res.deposited, "wet": staying, "height": height, "result": res}


@functools.partial(jax.jit, static_argnums=(2,))
def _dry(film, suspended, extent, drying):
    return dry(film, suspended, extent, drying)


_granulate = jax.jit(granulate, static_argnums=(4,))


def drying_summary(result) -> dict:
    """summary.json's ``"drying"`` diagnostics of a :class:`~jaxpaint.film.drying.DryingResult`."""
    return {"regions": int(result.regions), "drying_time_s": float(result.drying_time),
            "max_courant": float(result.courant), "shape_residual": float(result.shape_residual),
            "flow_residual": float(result.flow_residual), "wet_pixels": int(np.asarray(result.wet).sum()),
            "relaxation_ratio": float(result.relaxation_ratio),
            "quasi_static": bool(float(result.relaxation_ratio) < 0.1)}


# ---------------------------------------------------------------------------------------------
# The paper under the paint (docs/model.md §9.3)
# ---------------------------------------------------------------------------------------------

def paper_layers(paper: km.Paper, extent: Extent, shape: tuple[int, int], dim: int = 3
                 ) -> tuple[np.ndarray, np.ndarray]:
    """The paper on an image grid: its height texture τ ``[H, W]`` (dimensionless, zero mean,
    unit variance before pixel averaging; :func:`jaxpaint.colour.paper_height`, Eqs. 9.3a–b) and its
    linear colour ``[H, W, 3]`` (:func:`jaxpaint.colour.paper_reflectance`, Eq. 9.3c). The one
    row of a 2D scene (an x–z slice) is the paper along the line y = 0. Host side: a constant
    of the image (no gradient flows into it), the same for the same paper and grid."""
    extent, shape = _check(extent, shape, dim)
    x0, x1, y0, y1 = extent
    h, w = shape
    xs, ys = pixel_centres(extent, shape)
    dx = (x1 - x0) / w
    if dim == 2:
        ys, dy = np.zeros(1), 0.0
    else:
        dy = (y1 - y0) / h
    tau = km.paper_height(paper, xs, ys, dx, dy)
    return tau, km.paper_reflectance(paper, tau)


# ---------------------------------------------------------------------------------------------
# Shading and a one-call render
# ---------------------------------------------------------------------------------------------

def shade(rgb: Float[Array, "h w 3"], height: Float[Array, "h w"], extent: Extent, light=(-1.0, 1.0, 1.5),
          relief: float = 1.0, ambient: float = 0.45, gloss: float = 0.15, coverage=None) -> Float[Array, "h w 3"]:
    """Impasto-style shading of a linear colour image by its height map (m): Lambert lighting
    of the surface z = relief · height from direction ``light`` (x right, y up the image,
    z towards the viewer), plus a small specular term; flat areas keep their colour exactly
    (the shading factor is normalised to 1 for a flat surface). ``coverage`` [H, W] in [0, 1]
    blends the shading in (1 = fully shaded, 0 = untouched), so that only the paint is lit."""
    return _shade(rgb, height, tuple(map(float, extent)), tuple(map(float, light)), float(relief), float(ambient),
                  float(gloss), coverage)


@functools.partial(jax.jit, static_argnums=(2, 3, 4, 5, 6))
def _shade(rgb, height, extent, light, relief, ambient, gloss, coverage):
    h, w = height.shape
    x0, x1, y0, y1 = extent
    dx = (x1 - x0) / w
    dy = (y1 - y0) / h if h > 1 else dx
    z = relief * height
    zx = (jnp.roll(z, -1, 1) - jnp.roll(z, 1, 1)) / (2 * dx)
    zx = zx.at[:, 0].set((z[:, 1] - z[:, 0]) / dx if w > 1 else 0.0).at[:, -1].set((z[:, -1] - z[:, -2]) / dx if w > 1 else 0.0)
    zy = -(jnp.roll(z, -1, 0) - jnp.roll(z, 1, 0)) / (2 * dy)  # rows run down, y up
    if h > 1:
        zy = zy.at[0].set(-(z[1] - z[0]) / dy).at[-1].set(-(z[-1] - z[-2]) / dy)
    else:
        zy = jnp.zeros_like(z)
    nrm = jnp.sqrt(1.0 + zx * zx + zy * zy)
    lx, ly, lz = (np.asarray(light, np.float64) / np.linalg.norm(light)).tolist()
    lam = (-zx * lx - zy * ly + lz) / nrm
    flat = lz
    # Blinn–Phong highlight with the viewer along +z
    hx, hy, hz = lx, ly, lz + 1.0
    hn = math.sqrt(hx * hx + hy * hy + hz * hz)
    spec = jnp.maximum((-zx * hx - zy * hy + hz) / (hn * nrm), 0.0) ** 40
    spec0 = (hz / hn) ** 40
    factor = (ambient + (1 - ambient) * jnp.maximum(lam, 0.0) / flat)
    if coverage is not None:  # light the paint, not the paper around it
        factor = 1.0 + coverage * (factor - 1.0)
    lit = (height > 0) if coverage is None else coverage
    out = rgb * factor[..., None] + gloss * (spec - spec0)[..., None] * lit[..., None]
    return jnp.clip(out, 0.0, 1.0)


def _pigments_for(pigments, npig: int, reference) -> km.Pigments:
    """The :class:`~jaxpaint.colour.Pigments` of a picture with ``npig`` pigment columns: ``pigments``
    itself if it is one, else its library names (one per column) or, if none, the library's
    defaults, at the reference density ``reference()`` (kg/m², computed only when needed)."""
    if isinstance(pigments, km.Pigments):
        return pigments
    if pigments:  # library names, one per column
        if len(pigments) != npig:
            raise ValueError(f"{len(pigments)} pigment names {tuple(pigments)} for a state with {npig} "
                             "pigment columns")
        return km.pigments(*pigments, reference_density=reference())
    return km.default_pigments(npig, reference())


def render_state(state: State, pigments: km.Pigments | Sequence[str] | None = None, extent: Extent | None = None,
                 shape: tuple[int, int] | None = None, radius: float | None = None, resolution: float | None = None,
                 paper_reflectance=km.DEFAULT_PAPER_REFLECTANCE, rest_density=None, relief: float = 0.0,
                 drying: Drying | None = None, volatile=None, paper: km.Paper | None = None,
                 min_size: int = 0, smoothing: float | None = None) -> dict:
    """Everything the CLI writes for one state (host side): ``density`` [H, W, P] (kg/m²),
    ``deposited``, ``wet``, ``height`` [H, W] (m), ``linear`` and ``srgb`` [H, W, 3], the
    ``extent`` (m) and ``shape``. Colour: paper, deposited layer, wet layer (docs/model.md §9.1).

    Defaults: ``extent`` from :func:`image_extent`; ``shape`` from ``resolution`` (pixels per
    metre; default 4 pixels per particle spacing, raised so that the long side has at least
    ``min_size`` pixels (the CLI's :data:`DEFAULT_IMAGE_SIZE`), at most 1024 a side); ``pigments`` a
    :class:`~jaxpaint.colour.Pigments`, or library names, one per pigment column (a scene's
    ``scene.view.pigments``), at a reference density suggested by the image
    (:func:`~jaxpaint.colour.suggest_reference_density`); None or empty: the library's
    :func:`~jaxpaint.colour.default_pigments`. ``relief`` > 0 adds :func:`shade` (impasto view) of the liquid height map.

    With ``drying`` (a :class:`~jaxpaint.film.drying.Drying`; ``volatile`` per material as in
    :func:`dried_layers`) the picture is the paper after the volatile liquid has evaporated:
    ``density``/``deposited``/``wet``/``height``/colour describe the dried paper, the state at
    the end of the SPH phase is kept under ``"before_drying"`` (``density``, ``linear``,
    ``srgb``) and the solver's diagnostics under ``"drying"`` (:func:`drying_summary`).

    With ``paper`` (a :class:`~jaxpaint.colour.Paper`, e.g. a scene's ``scene.view.paper``) the
    ground is that paper's textured colour (:func:`paper_layers`, docs/model.md §9.3) instead of
    the uniform ``paper_reflectance``, its height is returned as ``"paper_height"`` [H, W], and
    granulation runs down that same height (:func:`dried_layers`' ``texture``). The texture is a
    constant: gradients through the picture are those of the paint over a fixed ground.

    The liquid is drawn at the resolution of the physics, not as particle splats
    (docs/model.md Eq. 16b): its splatted layers (``wet`` and ``height``, and what dries) are
    reconstructed by :func:`smooth_image` with ℓ = ``smoothing`` × d_p (default
    :data:`PICTURE_SMOOTHING` = 1 in 3D; 0 in 2D, whose one row keeps the splat; 0 gives the
    bare splats of :func:`density_layers`), and so is the paper particles' deposit (their
    lattice is regular, but what each particle holds varies from one to the next). The totals
    are unchanged (Σ ``density`` × pixel area is still the state's pigment). ``"smoothing"``
    in the result is ℓ (m).
    """
    dim = state.fluid.x.shape[-1]
    r = _radius(state, radius)
    if smoothing is None:
        smoothing = PICTURE_SMOOTHING if dim == 3 else 0.0
    ell = float(smoothing) * estimate_spacing(state) if smoothing > 0 else 0.0
    if extent is None:
        extent = image_extent(state)
    if shape is None:
        if resolution is not None:
            res = resolution
        else:
            long_side = max(extent[1] - extent[0], extent[3] - extent[2] if dim == 3 else 0.0)
            res = max(4.0 / estimate_spacing(state), min_size / long_side)
        shape = image_shape(extent, res, dim, max_pixels=1024)
    extent, shape = _check(extent, shape, dim)
    dep, wet = density_layers(state, extent, shape, r)
    dep, wet = smooth_image(dep, extent, ell), smooth_image(wet, extent, ell)
    dens = dep + wet
    npig = dens.shape[-1]
    texture = None
    if paper is not None:
        texture, ground = paper_layers(paper, extent, shape, dim)
        paper_reflectance = jnp.asarray(ground, dens.dtype)
    height = smooth_image(height_map(state, extent, shape, r, rest_density)[..., None], extent, ell)[..., 0]
    if npig:
        pigments = _pigments_for(pigments, npig, lambda: km.suggest_reference_density(dens))

    def colour(dep, wet):
        if npig == 0:
            ground = jnp.asarray(paper_reflectance, dep.dtype)
            return jnp.broadcast_to(ground if ground.ndim >= 2 else jnp.broadcast_to(ground, (3,)),
                                    dep.shape[:2] + (3,))
        return km.render_layers(dep, wet, pigments, paper_reflectance)

    lin = colour(dep, wet)
    extra = {}
    if drying is not None and npig:
        before = {"density": dens, "linear": lin, "srgb": km.to_srgb(lin)}
        dried = dried_layers(state, extent, shape, drying, volatile, r, rest_density, paper_deposit=dep,
                             texture=texture, smoothing=ell)
        dep, wet, height = dried["deposited"], dried["wet"], dried["height"]
        dens = dep + wet
        lin = colour(dep, wet)
        extra = {"before_drying": before, "drying": drying_summary(dried["result"])}
    if relief > 0:
        # shade a smooth height field: the reconstructed one (Eq. 16b), or without it a wider
        # splat (1.75 r), since the r = 2 d_p splat keeps a ~1 % lattice ripple that lighting
        # would turn into a visible grid
        smooth = height if ell > 0 else height_map(state, extent, shape, 1.75 * r, rest_density)
        coverage = jnp.clip(height / (0.2 * jnp.maximum(jnp.max(height), 1e-30)), 0.0, 1.0)
        lin = shade(lin, smooth, extent, relief=relief, coverage=coverage)
    return {"density": dens, "deposited": dep, "wet": wet, "height": height, "linear": lin,
            "srgb": km.to_srgb(lin), "extent": list(extent), "shape": list(shape), "radius": r, "smoothing": ell,
            "pigments": None if npig == 0 else list(pigments.names), **extra,
            **({} if texture is None else {"paper_height": texture})}


# ---------------------------------------------------------------------------------------------
# The side view of a 2D scene (docs/model.md §9, "Two-dimensional scenes")
# ---------------------------------------------------------------------------------------------

SIDE_BACKGROUND = (0.93, 0.94, 0.95)  # linear reflectance of the air behind a side view
SIDE_WATER = (0.6, 0.76, 0.9)  # the tint of liquid without pigment in a side view
SIDE_WALL = 0.35  # container walls and other non-paper boundary particles


def _coverage(fraction):
    """Smooth step of a splatted area fraction, 0 below 0.25 and 1 above 0.55."""
    t = jnp.clip((fraction - 0.25) / 0.3, 0.0, 1.0)
    return t * t * (3.0 - 2.0 * t)


def side_picture(state: State, pigments: km.Pigments | Sequence[str] | None = None, size: int = DEFAULT_IMAGE_SIZE,
                 x_range: tuple[float, float] | None = None, paper: km.Paper | None = None,
                 paper_row=None, liquid: bool = True, min_aspect: float = 0.25, radius: float | None = None) -> dict:
    """The picture of a 2D scene (an x–z slice) seen from the side (host side): the liquid
    coloured by its pigment, over the paper and the walls, ``size`` pixels on the long side.

    Fields on the x–z image (splats of radius r_g, Eq. 16, in the x–z plane): the liquid's area
    fraction φ_l = splat of (1 − a_j) m_j/ρ_j, its pigment per unit area q = splat of
    m_j (1 − a_j) C_j (kg/m³), the boundary's area fraction from d_p² per particle (paper and
    walls apart). Colour: the liquid is a slice of depth d_p of concentration q/φ_l, i.e. the
    Kubelka–Munk layer σ = d_p q/φ_l (kg/m², §9.1) over the water tint ``SIDE_WATER``; the paper
    is its colour (``paper``'s mean, or the default reflectance) under its pigment, either the
    paper particles' own (splatted like the liquid's) or ``paper_row`` [W_row, P] (kg/m², e.g.
    the top view's ``deposited[0]`` after drying, smoothed at ℓ = d_p by :func:`smooth_image`)
    read along x across the whole paper band;
    each is laid over ``SIDE_BACKGROUND`` by a smooth step of its area fraction.

    ``x_range`` (m) defaults to :func:`image_extent`'s; the z range covers the liquid and the
    boundary inside it, with a margin of 1.5 r_g. When the picture would be flatter than
    ``min_aspect`` the z axis is stretched (``"z_exaggeration"`` ≥ 1 says by how much).
    ``liquid=False`` leaves the liquid out (a dried picture). Returns ``linear``, ``srgb``
    ``[H, W, 3]``, ``extent`` (x0, x1, z0, z1; m), ``shape``, ``z_exaggeration``.
    """
    x = np.asarray(state.fluid.x, np.float64)
    if x.shape[-1] != 2:
        raise ValueError("side_picture draws a 2D scene (an x-z slice); a 3D state has top views (render_state)")
    dp = estimate_spacing(state)
    r = 2.0 * dp if radius is None else float(radius)
    margin = 1.5 * r
    if x_range is None:
        x_range = image_extent(state)[:2]
    x0, x1 = map(float, x_range)
    xb = np.asarray(state.boundary.x, np.float64)
    inb = (xb[:, 0] >= x0) & (xb[:, 0] <= x1) if xb.shape[0] else np.zeros(0, bool)
    zs = np.concatenate([x[:, 1], xb[inb, 1]]) if xb.shape[0] else x[:, 1]
    z0, z1 = float(zs.min() - margin), float(zs.max() + margin)
    xspan, zspan = x1 - x0, z1 - z0
    if xspan >= zspan:
        w = int(size)
        h_true = w * zspan / xspan
        h = int(max(round(h_true), round(min_aspect * w), 1))
    else:
        h = int(size)
        w = int(max(round(h * xspan / zspan), 1))
        h_true = h
    exaggeration = h / max(h_true, 1e-300)
    extent, shape = (x0, x1, z0, z1), (h, w)
    f = state.fluid
    dt = f.x.dtype
    vol = (1.0 - f.absorbed) * f.mass / f.rho
    pig = fluid_pigment_mass(state)
    npig = pig.shape[-1]
    lay = splat(f.x, jnp.concatenate([vol[:, None], pig], 1), extent, shape, r)
    phi_l, q = lay[..., 0], lay[..., 1:]
    conc = q / jnp.where(phi_l > 0, phi_l, 1.0)[..., None]
    bx = jnp.asarray(xb, dt)
    is_paper = np.asarray(state.boundary.paper, bool) if xb.shape[0] else np.zeros(0, bool)
    bvol = jnp.full((xb.shape[0], 1), dp * dp, dt)
    bpig = paper_pigment(state)
    blay = splat(bx, jnp.concatenate([bvol * is_paper[:, None], bvol * (~is_paper)[:, None], bpig], 1),
                 extent, shape, r) if xb.shape[0] else jnp.zeros(shape + (2 + npig,), dt)
    phi_p, phi_w = blay[..., 0], blay[..., 1]
    if npig:
        pigments = _pigments_for(pigments, npig, lambda: km.suggest_reference_density(dp * conc)
                                 if float(jnp.max(q)) > 0 else km.DEFAULT_REFERENCE_DENSITY)
    ground = jnp.asarray(paper.colour if paper is not None else (km.DEFAULT_PAPER_REFLECTANCE,) * 3, dt)
    bg = jnp.broadcast_to(jnp.asarray(SIDE_BACKGROUND, dt), shape + (3,))
    water = jnp.asarray(SIDE_WATER, dt)
    if npig:
        if paper_row is None:
            pdens = dp * blay[..., 2:] / jnp.where(phi_p > 0, phi_p, 1.0)[..., None]
        else:
            row = np.asarray(paper_row, np.float64).reshape(1, -1, npig)  # drawn at ℓ = d_p (Eq. 16b)
            row = np.asarray(smooth_image(jnp.asarray(row, dt), (x0, x1, -0.5, 0.5), dp), np.float64)[0]
            xr = x0 + (np.arange(row.shape[0]) + 0.5) * (x1 - x0) / row.shape[0]
            xc = pixel_centres(extent, shape)[0]
            pdens = jnp.asarray(np.stack([np.interp(xc, xr, row[:, k]) for k in range(npig)], -1), dt)
            pdens = jnp.broadcast_to(pdens[None], shape + (npig,))
        zero = jnp.zeros(shape + (npig,), dt)
        paper_rgb = km.render_layers(pdens, zero, pigments, ground)
        liquid_rgb = km.render_layers(zero, dp * conc, pigments, water)
    else:
        paper_rgb = jnp.broadcast_to(ground, shape + (3,))
        liquid_rgb = jnp.broadcast_to(water, shape + (3,))

    def over(under, top, alpha):
        return under + alpha[..., None] * (top - under)

    lin = over(bg, jnp.full(shape + (3,), SIDE_WALL, dt), _coverage(phi_w))
    lin = over(lin, paper_rgb, _coverage(phi_p))
    if liquid:
        lin = over(lin, liquid_rgb, _coverage(phi_l))
    return {"linear": lin, "srgb": km.to_srgb(lin), "extent": [x0, x1, z0, z1], "shape": [h, w],
            "z_exaggeration": float(exaggeration),
            "pigments": None if npig == 0 else list(pigments.names)}


def batch_density_images(states: State, extent: Extent, shape: tuple[int, int], radius: float) -> Float[Array, "b h w p"]:
    """``vmap`` of :func:`density_image` over a batch of states (leaves stacked on axis 0)."""
    return jax.vmap(lambda s: density_image(s, extent, shape, radius))(states)


__all__: Sequence[str] = ("density_image", "density_layers", "height_map", "image_extent", "image_shape", "pixel_area",
                          "pixel_centres", "splat", "shade", "render_state", "total_pigment", "fluid_pigment_mass",
                          "liquid_volume", "default_radius", "estimate_spacing", "batch_density_images", "dried_layers",
                          "drying_for", "drying_summary", "plane_coordinates", "paper_layers", "smooth_image",
                          "PICTURE_SMOOTHING", "side_picture")
