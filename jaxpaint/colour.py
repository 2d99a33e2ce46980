"""Kubelka–Munk colour of pigment layers on paper (docs/model.md §9.1).

Everything here is pure ``jax.numpy``: jittable, ``vmap``-able and differentiable with respect
to pigment densities and pigment optics. Three colour bands are used and treated directly as
*linear sRGB* reflectances (docs/model.md §9.1: "RGB bands are fine").

Units
-----
- Areal pigment density σ^k: kg/m² (the output of :func:`jaxpaint.render.density_image`).
- Pigment absorption k_k and scattering s_k: m²/kg per band, so the optical thicknesses
  τ_K = Σ_k σ^k k_k and τ_S = Σ_k σ^k s_k (+ τ_S of the binder) are dimensionless (Duncan 1940
  mixing; docs/model.md §9.1 "Mixing").
- Reflectances and transmittances are fractions in [0, 1].

The pipeline, bottom up (docs/model.md §9.1 "Compositing"): paper of reflectance R_g, then the
deposited layer σ_dep, then the wet layer σ_wet, each a Kubelka–Munk layer (:func:`layer`)
stacked with Kubelka's (1954) formulas (:func:`composite`, :func:`over`).

The layer formulas are evaluated in a form that has no 0/0 and no overflow anywhere in
τ_K, τ_S ≥ 0 (see :func:`layer`), so no floor on τ_S is needed: τ_S → 0 gives Beer–Lambert
(R = 0, T = e^{-τ_K}) with finite, continuous gradients, and σ = 0 gives exactly R = 0, T = 1,
i.e. exactly the paper's colour.
"""

from __future__ import annotations

import difflib
import math
from dataclasses import dataclass
from typing import Mapping, Sequence

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float

BANDS = ("R", "G", "B")  # linear-sRGB bands
DEFAULT_REFERENCE_DENSITY = 1e-2  # kg/m²: areal density at which a library pigment shows its swatch colour
DEFAULT_PAPER_REFLECTANCE = 0.88  # watercolour paper, docs/model.md §9.1 (R_g ≈ 0.85–0.9)

_SERIES_Q = 1e-4  # below |q| = |β²| the even functions of β are evaluated by their Taylor series


# ---------------------------------------------------------------------------------------------
# sRGB transfer functions (IEC 61966-2-1)
# ---------------------------------------------------------------------------------------------

def to_srgb(linear: Float[ArrayLike, "... 3"]) -> Float[Array, "... 3"]:
    """Linear sRGB in [0, 1] → display sRGB in [0, 1] (the sRGB OETF, IEC 61966-2-1).

    ``12.92 x`` for x ≤ 0.0031308, else ``1.055 x^(1/2.4) − 0.055``; input clipped to [0, 1].
    The power branch is evaluated on a guarded argument so gradients stay finite at 0.
    """
    x = jnp.clip(jnp.asarray(linear), 0.0, 1.0)
    lo = x <= 0.0031308
    xs = jnp.where(lo, 1.0, x)
    return jnp.where(lo, 12.92 * x, 1.055 * xs ** (1.0 / 2.4) - 0.055)


def from_srgb(srgb: Float[ArrayLike, "... 3"]) -> Float[Array, "... 3"]:
    """Display sRGB in [0, 1] → linear sRGB (inverse OETF): ``c/12.92`` for c ≤ 0.04045,
    else ``((c + 0.055)/1.055)^2.4``."""
    c = jnp.clip(jnp.asarray(srgb), 0.0, 1.0)
    lo = c <= 0.04045
    return jnp.where(lo, c / 12.92, ((jnp.where(lo, 0.0, c) + 0.055) / 1.055) ** 2.4)


def to_uint8(srgb: Float[ArrayLike, "... 3"]) -> np.ndarray:
    """Display sRGB in [0, 1] → 8-bit (host side, rounded)."""
    return np.clip(np.rint(np.asarray(srgb, np.float64) * 255.0), 0, 255).astype(np.uint8)


# ---------------------------------------------------------------------------------------------
# One Kubelka–Munk layer and Kubelka's compositing
# ---------------------------------------------------------------------------------------------

def _even_functions(q):
    """tanh(β)/β and sech(β) as functions of q = β² (both even in β), smooth at q = 0.

    Series for |q| < ``_SERIES_Q`` (truncation error ≈ 0.04 q⁴ < 1e-17), closed form elsewhere
    with a guarded argument (the double-``where`` trick), and sech written as
    2e^{-β}/(1 + e^{-2β}) so it underflows to 0 instead of overflowing for large β.
    """
    small = jnp.abs(q) < _SERIES_Q
    tanhc_series = 1.0 + q * (-1.0 / 3.0 + q * (2.0 / 15.0 + q * (-17.0 / 315.0)))
    sech_series = 1.0 + q * (-0.5 + q * (5.0 / 24.0 + q * (-61.0 / 720.0)))
    beta = jnp.sqrt(jnp.where(small, 1.0, jnp.maximum(q, _SERIES_Q)))
    e = jnp.exp(-beta)
    tanhc = jnp.tanh(beta) / beta
    sech = 2.0 * e / (1.0 + e * e)
    return jnp.where(small, tanhc_series, tanhc), jnp.where(small, sech_series, sech)


def layer(tau_k: Float[ArrayLike, "..."], tau_s: Float[ArrayLike, "..."]
          ) -> tuple[Float[Array, "..."], Float[Array, "..."]]:
    """Reflectance R and transmittance T of one Kubelka–Munk layer (docs/model.md §9.1 "Layer").

    With a = 1 + τ_K/τ_S, b = √(a² − 1), c = a sinh(bτ_S) + b cosh(bτ_S):
    R = sinh(bτ_S)/c and T = b/c. Multiplying through by τ_S/cosh(β), with
    β = bτ_S = √(τ_K² + 2τ_Kτ_S) and α = aτ_S = τ_K + τ_S, gives the equivalent form

        R = τ_S tanhc(β) / (1 + α tanhc(β)),     T = sech(β) / (1 + α tanhc(β)),

    (tanhc(β) = tanh(β)/β) which is finite and smooth for all τ_K, τ_S ≥ 0: τ_S → 0 gives
    R = 0, T = e^{−τ_K} (Beer–Lambert); τ_K = τ_S = 0 gives R = 0, T = 1 exactly; τ → ∞ gives
    R → R_∞ = 1 + K/S − √((K/S)² + 2K/S). Both inputs are dimensionless optical thicknesses.
    """
    tk = jnp.asarray(tau_k)
    ts = jnp.asarray(tau_s)
    q = tk * (tk + 2.0 * ts)  # β²
    tanhc, sech = _even_functions(q)
    d = 1.0 + (tk + ts) * tanhc
    return ts * tanhc / d, sech / d


def composite(r1, t1, r2, t2):
    """Layer 1 on top of layer 2 (Kubelka 1954; Curtis et al. 1997):
    R = R1 + T1² R2/(1 − R1R2), T = T1T2/(1 − R1R2).

    R is the pair's reflectance seen from above. Seen from below the pair reflects
    R2 + T2² R1/(1 − R1R2), which differs unless the layers are equal, so stack layers on an
    opaque ground from the bottom up with :func:`over` (as :func:`glaze` does) rather than
    compositing a pair and then putting it over the ground."""
    den = 1.0 - r1 * r2
    return r1 + t1 * t1 * r2 / den, t1 * t2 / den


def over(r_layer, t_layer, r_below):
    """Reflectance of a layer (R, T) over an opaque substrate of reflectance ``r_below``."""
    return r_layer + t_layer * t_layer * r_below / (1.0 - r_layer * r_below)


# ---------------------------------------------------------------------------------------------
# Pigments
# ---------------------------------------------------------------------------------------------

class Pigments(eqx.Module):
    """A set of P pigments: mass-specific absorption k and scattering s per band (m²/kg).

    ``absorption`` and ``scattering`` are ``[P, 3]`` arrays (differentiable leaves);
    ``names`` is static. Index k of a density image's last axis is pigment k here.
    """

    absorption: Float[Array, "p 3"]
    scattering: Float[Array, "p 3"]
    names: tuple[str, ...] = eqx.field(static=True, default=())

    @property
    def n(self) -> int:
        """Number of pigments P."""
        return self.absorption.shape[0]

    def __add__(self, other: "Pigments") -> "Pigments":
        return Pigments(jnp.concatenate([self.absorption, other.absorption]),
                        jnp.concatenate([self.scattering, other.scattering]), self.names + other.names)

    def select(self, names: Sequence[str]) -> "Pigments":
        """The named pigments, in the order given (a sub-library, same bands)."""
        idx = [self.names.index(n) for n in names]
        return Pigments(self.absorption[jnp.asarray(idx)], self.scattering[jnp.asarray(idx)], tuple(names))

    def swatch(self, density: float | None = None, paper_reflectance=1.0) -> Float[Array, "p 3"]:
        """Linear colour of each pigment alone at ``density`` (kg/m²) over ``paper_reflectance``."""
        dens = jnp.eye(self.n, dtype=self.absorption.dtype) * (DEFAULT_REFERENCE_DENSITY if density is None else density)
        return render_colour(dens, self, paper_reflectance)


def optical_thickness(density: Float[ArrayLike, "... p"], pigments: Pigments, binder_scattering=0.0
                      ) -> tuple[Float[Array, "... 3"], Float[Array, "... 3"]]:
    """Duncan (1940) mixing: τ_K = Σ_k σ^k k_k, τ_S = Σ_k σ^k s_k + τ_S,binder (dimensionless).

    ``density`` is the areal density σ^k (kg/m²) with pigments on the last axis.
    """
    density = jnp.asarray(density)
    tk = density @ pigments.absorption
    ts = density @ pigments.scattering + binder_scattering
    return tk, ts


def layer_rt(density, pigments: Pigments, binder_scattering=0.0):
    """(R, T) per band ``[..., 3]`` of a layer with pigment densities ``density`` (kg/m²)."""
    return layer(*optical_thickness(density, pigments, binder_scattering))


def _paper(paper_reflectance, dtype):
    """The ground's reflectance: a scalar or one value per band (broadcast to ``[3]``), or an
    image ``[H, W, 3]`` (a textured paper, :func:`paper_reflectance`), kept as it is."""
    p = jnp.asarray(paper_reflectance, dtype)
    return p if p.ndim >= 2 else jnp.broadcast_to(p, (3,))


def render_colour(density: Float[ArrayLike, "... p"], pigments: Pigments,
                  paper_reflectance: float | Float[ArrayLike, " 3"] = DEFAULT_PAPER_REFLECTANCE,
                  binder_scattering: float = 0.0) -> Float[Array, "... 3"]:
    """Linear-sRGB reflectance of one pigment layer (densities kg/m², e.g. ``[H, W, P]``) on
    paper of reflectance ``paper_reflectance`` (scalar, per band, or an ``[H, W, 3]`` image of a
    textured paper, :func:`paper_reflectance`). docs/model.md §9.1.

    Zero density gives exactly the paper colour. Use :func:`render_layers` to keep deposited
    and wet pigment as separate layers.
    """
    density = jnp.asarray(density)
    r, t = layer_rt(density, pigments, binder_scattering)
    return over(r, t, _paper(paper_reflectance, r.dtype))


def render_layers(deposited: Float[ArrayLike, "... p"], wet: Float[ArrayLike, "... p"], pigments: Pigments,
                  paper_reflectance: float | Float[ArrayLike, " 3"] = DEFAULT_PAPER_REFLECTANCE,
                  wet_binder_scattering: float = 0.0) -> Float[Array, "... 3"]:
    """Paper, then the deposited layer, then the wet layer on top (docs/model.md §9.1
    "Compositing", bottom up), as linear sRGB."""
    r_dep, t_dep = layer_rt(deposited, pigments)
    r_wet, t_wet = layer_rt(wet, pigments, wet_binder_scattering)
    ground = over(r_dep, t_dep, _paper(paper_reflectance, r_dep.dtype))
    return over(r_wet, t_wet, ground)


def glaze(layers: Sequence[Float[ArrayLike, "... p"]], pigments: Pigments,
          paper_reflectance=DEFAULT_PAPER_REFLECTANCE) -> Float[Array, "... 3"]:
    """Linear colour of a stack of dried layers, ``layers[0]`` at the bottom (glazing)."""
    rg = None
    for dens in layers:
        r, t = layer_rt(dens, pigments)
        rg = over(r, t, _paper(paper_reflectance, r.dtype) if rg is None else rg)
    return rg


def pigment_from_colour(rgb_over_white: Float[ArrayLike, " 3"], rgb_over_black: Float[ArrayLike, " 3"],
                        reference_density: float = DEFAULT_REFERENCE_DENSITY, name: str = "custom",
                        srgb: bool = True, eps: float = 1e-4) -> Pigments:
    """A pigment from the colour of a reference layer σ_ref (kg/m²) over white (R_g = 1) and
    over black (R_g = 0), inverting Kubelka–Munk as Curtis et al. (1997) (docs/model.md §9.1):

        a = ½(R_w + (R_b − R_w + 1)/R_b),  b = √(a² − 1),
        S = (1/b) arccoth[(b² − (a − R_w)(a − 1)) / (b(1 − R_w))],  K = S(a − 1),

    then s = S/σ_ref, k = K/σ_ref (m²/kg). ``srgb``: the colours are display sRGB in [0, 1]
    (decoded with :func:`from_srgb`); otherwise linear reflectances. The reflectances are
    clamped to ``eps ≤ R_b ≤ R_w − eps``, ``R_w ≤ 1 − eps`` per band, as the inversion needs
    0 < R_b < R_w < 1. The result renders back to ``rgb_over_white`` at σ_ref over white.
    """
    rw = jnp.asarray(rgb_over_white, jnp.result_type(float))
    rb = jnp.asarray(rgb_over_black, rw.dtype)
    if srgb:
        rw, rb = from_srgb(rw), from_srgb(rb)
    rw = jnp.clip(rw, 2 * eps, 1.0 - eps)
    rb = jnp.clip(rb, eps, rw - eps)
    a = 0.5 * (rw + (rb - rw + 1.0) / rb)
    b = jnp.sqrt(a * a - 1.0)
    arg = (b * b - (a - rw) * (a - 1.0)) / (b * (1.0 - rw))
    s = jnp.arctanh(1.0 / arg) / b  # arccoth(x) = artanh(1/x)
    k = s * (a - 1.0)
    return Pigments(k[None, :] / reference_density, s[None, :] / reference_density, (name,))


def pigment_from_ks(k, s, reference_density: float = DEFAULT_REFERENCE_DENSITY, name: str = "custom") -> Pigments:
    """A pigment from dimensionless K, S per band *at* σ_ref (Curtis et al. 1997 style)."""
    k = jnp.asarray(k, jnp.result_type(float)) / reference_density
    s = jnp.asarray(s, k.dtype) / reference_density
    return Pigments(k[None, :], s[None, :], (name,))


# The library. K, S per band of a reference layer (dimensionless, i.e. optical thickness at
# σ_ref) from Curtis et al. (1997), Table 1, where they give one; otherwise defined by the
# display-sRGB colour of the reference layer over white and over black (inverted as above), or
# by K, S derived here (_OWN_KS, each with its rationale).
_CURTIS_KS: dict[str, tuple[tuple[float, float, float], tuple[float, float, float]]] = {
    "ultramarine blue": ((0.86, 0.86, 0.06), (0.005, 0.005, 0.09)),  # Curtis: French Ultramarine
    "quinacridone rose": ((0.22, 1.47, 0.57), (0.05, 0.003, 0.03)),
    "cadmium red": ((0.14, 1.08, 1.68), (0.77, 0.015, 0.018)),
    "hansa yellow": ((0.06, 0.21, 1.78), (0.50, 0.88, 0.009)),
    "cadmium yellow": ((0.10, 0.36, 3.45), (0.97, 0.65, 0.007)),
    "burnt umber": ((0.74, 1.54, 2.10), (0.09, 0.09, 0.004)),
    "phthalo green": ((1.55, 0.47, 0.63), (0.01, 0.05, 0.035)),
    "cerulean blue": ((1.52, 0.32, 0.25), (0.06, 0.26, 0.40)),
    "indian red": ((0.46, 1.07, 1.50), (1.28, 0.38, 0.21)),
}
# K, S per band of a reference layer (dimensionless) defined here rather than by Curtis et al.
_OWN_KS: dict[str, tuple[tuple[float, float, float], tuple[float, float, float]]] = {
    # Titanium white (PW6, rutile TiO2): grains of ~0.25 µm with refractive index ≈ 2.7 in a
    # binder of ≈ 1.5 scatter strongly and absorb almost nothing in the visible, except towards
    # the blue, where rutile's absorption edge (≈ 410 nm) lies. Its K/S follows from the
    # reflectance R∞ of an opaque (hiding) layer by K/S = (1 − R∞)²/(2 R∞) (Kubelka & Munk 1931):
    # R∞ ≈ 0.94 in red and green and ≈ 0.88 in blue, the slightly warm white of rutile paint
    # drawdowns, gives K/S ≈ 0.002, 0.002, 0.008. S ≈ 1.5 makes the reference layer a thin,
    # half-hiding coat: over black it reflects S/(1 + S) ≈ 0.6 (a wash of white greys black
    # paper), over white it keeps ≈ 0.98 of the paper. Typical values, not a measurement of ours.
    "titanium white": ((0.003, 0.003, 0.013), (1.5, 1.5, 1.6)),
}
_SWATCHES: dict[str, tuple[tuple[float, float, float], tuple[float, float, float]]] = {
    # name: (sRGB over white, sRGB over black) of the reference layer
    "burnt sienna": ((0.72, 0.36, 0.18), (0.16, 0.07, 0.04)),
    "black": ((0.10, 0.10, 0.11), (0.03, 0.03, 0.03)),  # ivory/lamp black
    # Phthalo blue (PB15:3, green shade), which Curtis et al. do not list: a mid-strength wash
    # as manufacturers' swatch cards show it over white paper (a deep, slightly greenish blue,
    # no red), and the near-black a transparent, barely scattering pigment shows over black.
    # Read by eye from printed and on-screen swatches, not measured with a spectrophotometer.
    "phthalo blue": ((0.05, 0.33, 0.62), (0.02, 0.04, 0.08)),
}
LIBRARY_NAMES: tuple[str, ...] = tuple(_CURTIS_KS) + tuple(_SWATCHES) + tuple(_OWN_KS)
DEFAULT_ORDER = ("ultramarine blue", "cadmium red", "hansa yellow", "burnt sienna", "black")
ALIASES: Mapping[str, str] = {"blue": "ultramarine blue", "red": "cadmium red", "yellow": "hansa yellow",
                              "ultramarine": "ultramarine blue", "french ultramarine": "ultramarine blue",
                              "sienna": "burnt sienna", "rose": "quinacridone rose", "green": "phthalo green",
                              "umber": "burnt umber", "ivory black": "black", "lamp black": "black",
                              "white": "titanium white", "phthalo": "phthalo blue"}


def pigment_key(name: str) -> str:
    """The library name of pigment ``name`` (a library name or an alias, any case; spaces and
    underscores alike), or a ValueError naming the closest library name (host side)."""
    if not isinstance(name, str):
        raise TypeError(f"a pigment is named by a string, got {name!r}")
    low = " ".join(name.lower().replace("_", " ").split())
    key = ALIASES.get(low, low)
    if key in LIBRARY_NAMES:
        return key
    known = tuple(LIBRARY_NAMES) + tuple(ALIASES)
    near = difflib.get_close_matches(low, known, n=1, cutoff=0.0)
    hint = f"; did you mean {ALIASES.get(near[0], near[0])!r}?" if near else ""
    raise ValueError(f"unknown pigment {name!r}{hint} (library: {', '.join(LIBRARY_NAMES)})")


def pigment(name: str, reference_density: float = DEFAULT_REFERENCE_DENSITY) -> Pigments:
    """A named library pigment (see ``LIBRARY_NAMES``; ``ALIASES`` such as "blue", "red",
    "ivory black"); an unknown name is a ValueError naming the closest (:func:`pigment_key`).

    The library defines each pigment by its reference layer; ``reference_density`` (kg/m²) is
    the areal density that layer has, so k and s scale as 1/σ_ref. Pick it near the pigment
    densities a scene produces (e.g. :func:`suggest_reference_density`).
    """
    key = pigment_key(name)
    if key in _CURTIS_KS or key in _OWN_KS:
        k, s = _CURTIS_KS.get(key) or _OWN_KS[key]
        return pigment_from_ks(k, s, reference_density, key)
    w, b = _SWATCHES[key]
    return pigment_from_colour(w, b, reference_density, key)


def pigments(*names: str, reference_density: float = DEFAULT_REFERENCE_DENSITY) -> Pigments:
    """Several library pigments, in order: ``pigments("ultramarine blue", "burnt sienna")``."""
    if not names:
        raise ValueError("name at least one pigment")
    out = pigment(names[0], reference_density)
    for n in names[1:]:
        out = out + pigment(n, reference_density)
    return out


def default_pigments(n: int, reference_density: float = DEFAULT_REFERENCE_DENSITY) -> Pigments:
    """The first ``n`` of ``DEFAULT_ORDER`` (blue, red, yellow, burnt sienna, black, then the
    rest of the library): a palette for scenes that name none."""
    order = list(DEFAULT_ORDER) + [n_ for n_ in LIBRARY_NAMES if n_ not in DEFAULT_ORDER]
    if not 1 <= n <= len(order):
        raise ValueError(f"the library has {len(order)} pigments; asked for {n}")
    return pigments(*order[:n], reference_density=reference_density)


def suggest_reference_density(density, quantile: float = 0.9) -> float:
    """A σ_ref (kg/m²) at which a library palette shows its swatch colours for this image:
    the ``quantile`` of the per-pixel total density over the painted pixels (host side)."""
    d = np.asarray(density, np.float64)
    tot = d.sum(-1).ravel()
    tot = tot[tot > 1e-6 * max(tot.max(initial=0.0), 1e-300)]
    if tot.size == 0:
        return DEFAULT_REFERENCE_DENSITY
    return float(np.quantile(tot, quantile))


# ---------------------------------------------------------------------------------------------
# The paper: its colour and its surface texture (docs/model.md §9.3)
# ---------------------------------------------------------------------------------------------

PAPER_KINDS = ("watercolour", "canvas")
PAPER_KEYS = ("kind", "colour", "grain", "seed", "contrast")  # the settings of a Paper, by name
# per kind: linear reflectance (R, G, B), grain (m), contrast (relative reflectance std)
PAPER_DEFAULTS: Mapping[str, dict] = {
    # cold-pressed watercolour paper: a warm white (display sRGB ≈ 242, 238, 227; R as the
    # 0.88 of DEFAULT_PAPER_REFLECTANCE), bumps of ~0.7 mm (the peak of its height spectrum)
    "watercolour": {"colour": (0.88, 0.85, 0.76), "grain": 7e-4, "contrast": 0.05},
    # acrylic-primed cotton canvas: a greyer white (display sRGB ≈ 225, 225, 222), threads
    # 1 mm apart (10 threads per cm, a medium cotton duck) woven over and under
    "canvas": {"colour": (0.74, 0.74, 0.72), "grain": 1e-3, "contrast": 0.07},
}
_PAPER_WAVES = 384      # random plane waves of the watercolour paper's bumps
_PAPER_LOG_WIDTH = 0.35  # standard deviation of ln|k| of those waves
_CANVAS_NOISE = 0.35     # the canvas's irregularity: this share (in std) of bumpy noise at its thread pitch


@dataclass(frozen=True)
class Paper:
    """What the paint lies on, as the picture shows it (docs/model.md §9.3): ``kind``
    (``"watercolour"``, cold-pressed paper with isotropic bumps, or ``"canvas"``, a plain weave),
    ``colour`` (linear reflectance per band, R, G, B in (0, 1]; or one number, grey), ``grain``
    (m: the wavelength at which the watercolour paper's height spectrum peaks, or the canvas's
    thread pitch), ``seed`` (a whole number ≥ 0: which sheet) and ``contrast`` (the standard
    deviation of the reflectance relative to its mean, in [0, 0.5)). None takes the kind's
    default (:data:`PAPER_DEFAULTS`). Host-side configuration, hashable: the texture it gives is a
    constant of the image, not a parameter. A bad value is a ValueError naming the setting."""

    kind: str = "watercolour"
    colour: tuple[float, float, float] | None = None
    grain: float | None = None
    seed: int = 0
    contrast: float | None = None

    def __post_init__(self):
        kind = self.kind
        if not isinstance(kind, str) or kind.lower() not in PAPER_KINDS + ("watercolor",):
            near = difflib.get_close_matches(str(kind).lower(), PAPER_KINDS, n=1, cutoff=0.0)
            raise ValueError(f"paper.kind: unknown kind {kind!r}; known: {', '.join(PAPER_KINDS)}"
                             + (f" (did you mean {near[0]!r}?)" if near else ""))
        kind = "watercolour" if kind.lower() == "watercolor" else kind.lower()
        d = PAPER_DEFAULTS[kind]
        colour = d["colour"] if self.colour is None else self.colour
        try:
            colour = tuple(float(c) for c in np.broadcast_to(np.asarray(colour, np.float64), (3,)))
        except (TypeError, ValueError):
            raise ValueError(f"paper.colour: must be one number or three (linear reflectance R, G, B in (0, 1]), "
                             f"got {self.colour!r}") from None
        if not all(0.0 < c <= 1.0 for c in colour):
            raise ValueError(f"paper.colour: each band must be a linear reflectance in (0, 1], got {self.colour!r}")
        grain = d["grain"] if self.grain is None else self.grain
        if isinstance(grain, bool) or not isinstance(grain, (int, float, np.floating, np.integer)) or \
                not (np.isfinite(grain) and grain > 0):
            raise ValueError(f"paper.grain: must be a length > 0 in metres, got {self.grain!r}")
        seed = self.seed
        if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
            if isinstance(seed, float) and seed.is_integer() and seed >= 0:
                seed = int(seed)
            else:
                raise ValueError(f"paper.seed: must be a whole number >= 0, got {self.seed!r}")
        contrast = d["contrast"] if self.contrast is None else self.contrast
        if isinstance(contrast, bool) or not isinstance(contrast, (int, float, np.floating, np.integer)) or \
                not (0.0 <= contrast < 0.5):
            raise ValueError(f"paper.contrast: must be in [0, 0.5), got {self.contrast!r}")
        for name, value in (("kind", kind), ("colour", colour), ("grain", float(grain)), ("seed", int(seed)),
                            ("contrast", float(contrast))):
            object.__setattr__(self, name, value)

    def with_settings(self, **settings) -> Paper:
        """This paper with ``settings`` (names of :data:`PAPER_KEYS`) replaced; a new ``kind``
        takes that kind's colour, grain and contrast unless they are given too. An unknown name
        or a bad value is a ValueError naming it (``paper.NAME``)."""
        bad = [k for k in settings if k not in PAPER_KEYS]
        if bad:
            near = difflib.get_close_matches(bad[0], PAPER_KEYS, n=1)
            raise ValueError(f"paper.{bad[0]}: unknown paper setting{f'; did you mean {near[0]!r}?' if near else ''} "
                             f"(known: {', '.join(PAPER_KEYS)})")
        now = {k: getattr(self, k) for k in PAPER_KEYS}
        if "kind" in settings:
            now.update(colour=None, grain=None, contrast=None)
        now.update(settings)
        return Paper(**now)


def paper_waves(paper: Paper) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The paper's height as a sum of plane waves ``Σ a cos(2π(k_x x + k_y y) + φ)``: returns
    ``(k_x, k_y, a, φ)`` (1/m, 1/m, -, rad), with ``Σ a²/2 = 1`` (unit variance). Eqs. (9.3a)/(9.3b)
    of docs/model.md §9.3; deterministic in ``paper`` (host side)."""
    g = paper.grain
    if paper.kind == "watercolour":
        return _bumps(g, paper.seed, 1.0)
    # canvas, Eq. (9.3b): a plain weave of pitch p, threads along x centred on y = n p and along y
    # on x = m p, the x-thread on top where m + n is even, shifted by the seed
    rng = np.random.default_rng([paper.seed, 1])
    ox, oy = rng.uniform(0.0, 2 * g, 2)
    f, h = 1.0 / g, 0.5 / g
    kx = np.array([f, 0.0, h, h, 3 * h, 3 * h])
    ky = np.array([0.0, f, 3 * h, -3 * h, h, -h])
    a = np.array([0.25, 0.25, 1 / 16, 1 / 16, -1 / 16, -1 / 16]) / math.sqrt(9 / 128)
    phase = -2 * np.pi * (kx * ox + ky * oy)
    e = _CANVAS_NOISE
    nkx, nky, na, nph = _bumps(g, paper.seed, 1.0, stream=2)
    return (np.concatenate([kx, nkx]), np.concatenate([ky, nky]),
            np.concatenate([a, e * na]) / math.sqrt(1 + e * e), np.concatenate([phase, nph]))


def _bumps(grain: float, seed: int, scale: float, stream: int = 0):
    """Eq. (9.3a): J random plane waves, directions uniform, ln|k| normal with standard deviation
    w = 0.35 about ln(1/grain) + 2w², so that the radially averaged power spectrum (the mean
    over an annulus, ∝ p(|k|)/|k|) peaks at |k| = 1/grain; amplitudes √(2/J) (unit variance)."""
    rng = np.random.default_rng([seed, stream])
    w = _PAPER_LOG_WIDTH
    k = np.exp(math.log(1.0 / grain) + 2 * w * w + w * rng.standard_normal(_PAPER_WAVES))
    theta = rng.uniform(0.0, 2 * np.pi, _PAPER_WAVES)
    phase = rng.uniform(0.0, 2 * np.pi, _PAPER_WAVES)
    a = np.full(_PAPER_WAVES, scale * math.sqrt(2.0 / _PAPER_WAVES))
    return k * np.cos(theta), k * np.sin(theta), a, phase


def paper_height(paper: Paper, xs, ys, dx: float, dy: float) -> np.ndarray:
    """The paper's height texture τ ``[H, W]`` (dimensionless: zero mean, unit variance before
    pixel averaging) at the pixels centred on ``xs`` [W] and ``ys`` [H] (m) of size ``dx`` × ``dy``
    (m; ``dy`` = 0 for a line, the one row of a 2D scene): each wave of :func:`paper_waves`
    averaged over the pixel (times sinc(k_x Δx) sinc(k_y Δy)) and dropped where the grid cannot
    hold it (|k_x| Δx > ½ or |k_y| Δy > ½), so a grain finer than two pixels fades instead of
    aliasing. The field lives in paper coordinates: another extent shows the same sheet. Eqs. 9.3a–b."""
    kx, ky, a, ph = paper_waves(paper)
    keep = (np.abs(kx) * dx <= 0.5) & (np.abs(ky) * dy <= 0.5)
    kx, ky, ph = kx[keep], ky[keep], ph[keep]
    amp = a[keep] * np.sinc(kx * dx) * np.sinc(ky * dy)
    ex = np.exp(2j * np.pi * np.outer(np.asarray(xs, np.float64), kx))              # [W, J]
    ey = np.exp(2j * np.pi * np.outer(np.asarray(ys, np.float64), ky) + 1j * ph) * amp  # [H, J]
    return np.real(ey @ ex.T)


def paper_reflectance(paper: Paper, height) -> np.ndarray:
    """The paper's linear colour ``[H, W, 3]`` over its height texture τ (:func:`paper_height`):
    ``R = clip(R̄ (1 + c τ), 0, 1)`` with R̄ = ``paper.colour`` and c = ``paper.contrast``, so the
    valleys (τ < 0), where granulating pigment settles, are the darker paper. Eq. (9.3c)."""
    tau = np.asarray(height, np.float64)[..., None]
    return np.clip(np.asarray(paper.colour) * (1.0 + paper.contrast * tau), 0.0, 1.0)


def parse_paper_setting(name: str, text: str):
    """The value of ``paper.NAME=TEXT`` (``--set``): ``kind`` a string, ``colour`` one number or
    three separated by commas, ``grain`` and ``contrast`` numbers, ``seed`` a whole number; an
    unknown NAME or a bad value is a ValueError naming ``paper.NAME`` (checked as :class:`Paper`
    checks it)."""
    text = text.strip().strip("\"'")
    try:
        if name == "kind":
            value = text
        elif name == "colour":
            value = tuple(float(c) for c in text.strip("()[]").split(","))
            value = value[0] if len(value) == 1 else value
        elif name == "seed":
            value = int(text)
        elif name in PAPER_KEYS:
            value = float(text)
        else:
            value = None
    except ValueError:
        raise ValueError(f"paper.{name}: {text!r} is not {'a whole number' if name == 'seed' else 'a number'}"
                         f"{' (or three, R,G,B)' if name == 'colour' else ''}") from None
    Paper().with_settings(**{name: value})  # an unknown name, or the value's range, named
    return value
