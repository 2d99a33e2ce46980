"""Colour → pigment density: the paper's white, optical density and Kubelka–Munk K/S.

Optical density ``D = −log10(R / R_paper)`` (dimensionless, ≥ 0) is proportional to the areal
pigment density σ (kg/m²) of a non-scattering (Beer–Lambert) layer; the Kubelka–Munk ratio
``K/S = (1 − ρ)² / (2ρ)``, ρ = R / R_paper, is proportional to σ for a scattering layer thick
enough to hide the paper (docs/model.md §9.1). The fit's loss is scale-free in the target's
amplitude or fits a scale, so either proxy serves.
"""

from __future__ import annotations

import math

import numpy as np

from .photo import LUMA, Photo, luminance, srgb_to_linear

__all__ = ["paper_white", "reflectance_ratio", "optical_density", "km_density", "to_density",
           "photo_density", "as_density"]

def paper_white(rgb_linear: np.ndarray, percentile: float = 99.5, tolerance: float = 0.15,
                mask: np.ndarray | None = None) -> np.ndarray:
    """Robust linear-RGB colour of the paper, ``[3]``.

    The bright reference Y_hi is the ``percentile``-th percentile of luminance; the paper is
    taken to be every pixel with Y ≥ (1 − ``tolerance``) Y_hi (optical density below ≈ 0.07),
    and its colour is the per-channel **median** of those pixels. Paint (darker than that) is
    excluded however much of it there is, as long as some paper shows; the median is unbiased
    for symmetric noise and ignores specks and specular highlights. ``mask`` (bool ``[H, W]``)
    restricts the estimate to known paper. Assumes even illumination (a scanner; for a photo
    with a light fall-off, crop first or pass ``white`` explicitly to the density functions).
    A light wash that covers the whole image has no paper to find: pass the white explicitly.
    """
    a = np.asarray(rgb_linear)
    if a.ndim < 2 or a.shape[-1] != 3:
        raise ValueError(f"paper_white expects linear RGB [H, W, 3], got shape {a.shape}")
    px = a.reshape(-1, 3)
    if mask is not None:
        m = np.asarray(mask, bool).reshape(-1)
        if m.size != px.shape[0]:
            raise ValueError(f"mask has {m.size} pixels, the image {px.shape[0]}")
        px = px[m]
    if px.shape[0] == 0:
        raise ValueError("paper_white: no pixels to estimate the paper from")
    y = px @ LUMA.astype(px.dtype)
    y_hi = float(np.percentile(y, percentile))
    if not math.isfinite(y_hi) or y_hi <= 1e-4:
        raise ValueError(f"no paper found: the brightest pixels have luminance {y_hi:.3g} "
                         "(a black or empty image); pass the paper white explicitly")
    sel = px[y >= (1.0 - tolerance) * y_hi]
    return np.median(sel.astype(np.float64), axis=0)


def _band(x: np.ndarray, band: str | int | None) -> np.ndarray:
    """Reduce a per-channel array ``[..., 3]`` to ``[...]`` (band ``None`` keeps it)."""
    if band is None:
        return x
    if isinstance(band, (int, np.integer)):
        return x[..., int(band)]
    b = str(band).lower()
    if b in ("r", "g", "b"):
        return x[..., "rgb".index(b)]
    raise ValueError(f"unknown band {band!r}: use 'luminance', 'mean', 'max', 'r', 'g', 'b', "
                     "a channel index or None")


def _white_arr(white, dtype) -> np.ndarray:
    w = np.broadcast_to(np.asarray(white, dtype=np.float64), (3,)).astype(dtype)
    if not np.all(np.isfinite(w)) or np.any(w <= 0):
        raise ValueError(f"paper white must be positive and finite, got {np.asarray(white).tolist()}")
    return w


def reflectance_ratio(rgb_linear: np.ndarray, white=None, band: str | int | None = "luminance",
                      eps: float = 1e-3) -> np.ndarray:
    """R / R_paper, clipped to [eps, 1] (dimensionless). ``white``: paper linear RGB ``[3]`` or a
    scalar (``None``: :func:`paper_white`). ``band``: ``"luminance"`` (ratio of luminances,
    default), ``"mean"``/``"max"`` (reduced by the caller's density function), ``"r"``/``"g"``/
    ``"b"`` or an index, or ``None`` for ``[H, W, 3]`` per-channel ratios."""
    a = np.asarray(rgb_linear)
    if not np.issubdtype(a.dtype, np.floating):
        a = a.astype(np.float64)
    if a.ndim < 2 or a.shape[-1] != 3:
        raise ValueError(f"expected linear RGB [H, W, 3], got shape {a.shape}")
    w = paper_white(a) if white is None else white
    w = _white_arr(w, a.dtype)
    if band is not None and str(band).lower() == "luminance":
        r = luminance(a) / (w @ LUMA.astype(a.dtype))
    else:
        r = a / w
        if band is not None and str(band).lower() not in ("mean", "max"):
            r = _band(r, band)
    return np.clip(r, eps, 1.0)


def _reduce(d: np.ndarray, band) -> np.ndarray:
    if band is not None and not isinstance(band, (int, np.integer)) and str(band).lower() in ("mean", "max"):
        return d.mean(-1) if str(band).lower() == "mean" else d.max(-1)
    return d


def optical_density(rgb_linear: np.ndarray, white=None, band: str | int | None = "luminance",
                    eps: float = 1e-3) -> np.ndarray:
    """Optical density relative to the paper, ``D = −log10(R / R_paper)`` ≥ 0, ``[H, W]``
    (dimensionless; D = 1 lets 10 % of the paper's light through, twice). Proportional to the
    areal pigment density of a non-scattering layer (Beer–Lambert). ``eps`` bounds the ratio
    from below, so D ≤ −log10(eps) = 3 (8-bit sRGB cannot resolve much darker, ≈ 3e-4 linear,
    and JPEG noise dominates there; the black paint of the stroke scans is at D ≈ 1.9).
    ``band`` as in :func:`reflectance_ratio`; ``"mean"`` and ``"max"`` reduce the per-channel
    densities."""
    inner = None if (band is not None and not isinstance(band, (int, np.integer))
                     and str(band).lower() in ("mean", "max")) else band
    d = -np.log10(reflectance_ratio(rgb_linear, white, inner, eps))
    return np.maximum(_reduce(d, band), 0.0)


def km_density(rgb_linear: np.ndarray, white=None, band: str | int | None = "luminance",
               eps: float = 1e-3) -> np.ndarray:
    """Kubelka–Munk inversion against the paper: ``K/S = (1 − ρ)² / (2ρ)`` with ρ = R / R_paper
    in [eps, 1], ``[H, W]`` (dimensionless, 0 on bare paper). Proportional to the pigment
    density of a scattering layer thick enough to hide the paper (the infinite-thickness KM
    relation); it weights dark, dense paint far more than optical density does."""
    inner = None if (band is not None and not isinstance(band, (int, np.integer))
                     and str(band).lower() in ("mean", "max")) else band
    rho = reflectance_ratio(rgb_linear, white, inner, eps)
    return np.maximum(_reduce((1.0 - rho) ** 2 / (2.0 * rho), band), 0.0)


def to_density(rgb_srgb: np.ndarray, measure: str = "od", white=None,
               band: str | int | None = "luminance") -> tuple[np.ndarray, np.ndarray]:
    """Display sRGB ``[H, W, 3]`` → (density ``[H, W]``, paper white linear RGB ``[3]``).
    ``measure``: ``"od"`` (:func:`optical_density`) or ``"km"`` (:func:`km_density`)."""
    if measure not in ("od", "km"):
        raise ValueError(f"unknown density measure {measure!r}: use 'od' or 'km'")
    lin = srgb_to_linear(rgb_srgb)
    w = paper_white(lin) if white is None else _white_arr(white, np.float64)
    f = optical_density if measure == "od" else km_density
    return f(lin, w, band), np.asarray(w, np.float64)


_LUT8 = None


def _lut8() -> np.ndarray:
    global _LUT8
    if _LUT8 is None:
        _LUT8 = srgb_to_linear(np.arange(256, dtype=np.float64) / 255.0).astype(np.float32)
    return _LUT8


def photo_density(photo: Photo, measure: str = "od", white=None, band: str | int | None = "luminance",
                  eps: float = 1e-3, max_white_pixels: int = 4_000_000) -> tuple[np.ndarray, np.ndarray]:
    """:func:`to_density` of a :class:`Photo`, fast and lean for large scans: (density
    ``[H, W]`` float32, paper white linear RGB ``[3]``).

    8-bit images are linearised by a 256-entry table, and the paper white is estimated on a
    regular subsample of at most ``max_white_pixels`` pixels (every k-th row and column). Same
    result as :func:`to_density` up to float32 round-off."""
    if measure not in ("od", "km"):
        raise ValueError(f"unknown density measure {measure!r}: use 'od' or 'km'")
    h, w = photo.shape
    k = max(1, int(math.ceil(math.sqrt(h * w / max_white_pixels))))
    raw = photo.raw8
    lut = _lut8()
    lin_sub = lut[raw[::k, ::k]] if raw is not None else srgb_to_linear(photo.rgb[::k, ::k])
    wt = paper_white(lin_sub) if white is None else white
    wt = _white_arr(wt, np.float64)
    lum = band is not None and not isinstance(band, (int, np.integer)) and str(band).lower() == "luminance"
    if raw is None or not lum:
        f = optical_density if measure == "od" else km_density
        return f(srgb_to_linear(photo.rgb), wt, band, eps).astype(np.float32), wt
    # luminance ratio straight from the table, channel by channel (no [H, W, 3] float copy)
    yw = float(wt @ LUMA)
    rho = np.zeros((h, w), np.float32)
    for c in range(3):
        rho += (LUMA[c] / yw * lut).astype(np.float32)[raw[..., c]]
    np.clip(rho, eps, 1.0, out=rho)
    if measure == "od":
        d = np.log10(rho)
        np.negative(d, out=d)
    else:
        d = (1.0 - rho) ** 2 / (2.0 * rho)
    return np.maximum(d, 0.0, out=d), wt


def as_density(image) -> np.ndarray:
    """A density ``[H, W]`` as given, or the optical density (:func:`to_density`) of display sRGB
    ``[H, W, 3]`` or of a :class:`~jaxpaint.inverse.targets.photo.Photo`."""
    if isinstance(image, Photo):
        image = image.rgb
    a = np.asarray(image)
    if a.ndim == 3 and a.shape[-1] == 3:
        return to_density(a)[0]
    if a.ndim != 2:
        raise ValueError(f"expected a density [H, W] or display sRGB [H, W, 3], got shape {a.shape}")
    return a
