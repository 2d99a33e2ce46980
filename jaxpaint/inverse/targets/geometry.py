"""Geometry of a density image: its frame on the paper, image moments, a stroke's brush geometry.

Images are arrays ``[row, col]`` with row 0 at the top. The physical frame is the paper plane
with x to the right and y **up**, in metres, as in :mod:`jaxpaint.render`: an image covering
``extent = (x0, x1, y0, y1)`` with shape ``(H, W)`` has pixel (i, j) centred at
``x = x0 + (j + ½) Δx``, ``y = y1 − (i + ½) Δy`` with Δx = (x1 − x0)/W, Δy = (y1 − y0)/H
(:func:`pixel_centres`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Sequence

import numpy as np

__all__ = ["Extent", "image_extent", "pixel_centres", "check_extent", "centroid_and_axis",
           "StrokeGeometry", "stroke_geometry"]

Extent = tuple[float, float, float, float]  # (x0, x1, y0, y1) metres


def image_extent(shape: Sequence[int], pixel_size: float, origin=(0.0, 0.0)) -> Extent:
    """Extent (m) of an ``(H, W)`` image of square pixels of ``pixel_size`` (m) whose
    bottom-left corner is at ``origin`` (m)."""
    h, w = int(shape[0]), int(shape[1])
    ox, oy = float(origin[0]), float(origin[1])
    return (ox, ox + w * pixel_size, oy, oy + h * pixel_size)


def pixel_centres(extent, shape) -> tuple[np.ndarray, np.ndarray]:
    """Pixel centres (m) of an ``(H, W)`` image over ``extent``: x ``[W]`` left to right,
    y ``[H]`` top to bottom (row 0 at y1)."""
    x0, x1, y0, y1 = (float(v) for v in extent)
    h, w = shape
    dx, dy = (x1 - x0) / w, (y1 - y0) / h
    return x0 + (np.arange(w) + 0.5) * dx, y1 - (np.arange(h) + 0.5) * dy


def check_extent(extent, name="extent") -> Extent:
    """``extent`` as four floats ``(x0, x1, y0, y1)`` (m), finite with x1 > x0 and y1 > y0, else a
    ``ValueError`` naming ``name``."""
    try:
        x0, x1, y0, y1 = (float(v) for v in extent)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be (x0, x1, y0, y1) in metres, got {extent!r}") from None
    if not all(map(math.isfinite, (x0, x1, y0, y1))) or x1 <= x0 or y1 <= y0:
        raise ValueError(f"{name} must be finite with x1 > x0 and y1 > y0, got {extent!r}")
    return x0, x1, y0, y1


def centroid_and_axis(density: np.ndarray, pixel_size: float | None = None,
                      extent: Sequence[float] | None = None):
    """Image moments of a density ``[H, W]`` (negative values count as 0):
    ``(centroid_m [2] = (x, y), angle_rad, length_m, width_m)``.

    Coordinates: from ``extent`` (m) when given, else an image of square ``pixel_size`` (m)
    pixels with its bottom-left corner at the origin; y points up (row 0 is the top).
    ``angle_rad`` is the direction of the principal (major) axis, counter-clockwise from +x, in
    (−π/2, π/2] (a stroke rising to the right has a positive angle). ``length_m`` and
    ``width_m`` are those of the uniform rectangle with the same second moments, √(12 λ) for the
    eigenvalues λ_max, λ_min of the density-weighted covariance (an ellipse of semi-axes a, b
    gives √3·a and √3·b).
    """
    d = np.asarray(density, np.float64)
    if d.ndim != 2:
        raise ValueError(f"centroid_and_axis expects a 2D density, got shape {d.shape}")
    if extent is None:
        if pixel_size is None:
            raise ValueError("centroid_and_axis needs pixel_size or extent")
        extent = image_extent(d.shape, float(pixel_size))
    extent = check_extent(extent)
    wgt = np.where(np.isfinite(d), np.maximum(d, 0.0), 0.0)
    m = wgt.sum()
    if not m > 0:
        raise ValueError("centroid_and_axis: the density is zero everywhere (no paint)")
    xc, yc = pixel_centres(extent, d.shape)
    wx, wy = wgt.sum(0), wgt.sum(1)
    cx, cy = (wx @ xc) / m, (wy @ yc) / m
    dxv, dyv = xc - cx, yc - cy
    sxx = (wx @ dxv ** 2) / m
    syy = (wy @ dyv ** 2) / m
    sxy = (dyv @ wgt @ dxv) / m
    # a pixel is a uniform square, not a point: add its own variance Δ²/12
    pdx = (extent[1] - extent[0]) / d.shape[1]
    pdy = (extent[3] - extent[2]) / d.shape[0]
    sxx += pdx ** 2 / 12.0
    syy += pdy ** 2 / 12.0
    ang = 0.5 * math.atan2(2.0 * sxy, sxx - syy)
    tr, det = sxx + syy, sxx * syy - sxy ** 2
    disc = math.sqrt(max(0.25 * tr * tr - det, 0.0))
    lmax, lmin = 0.5 * tr + disc, max(0.5 * tr - disc, 0.0)
    if ang <= -math.pi / 2:
        ang += math.pi
    return np.array([cx, cy]), float(ang), math.sqrt(12.0 * lmax), math.sqrt(12.0 * lmin)


@dataclass(frozen=True)
class StrokeGeometry:
    """The brush geometry of one stroke in the ``watercolor_stroke`` preset's terms, from
    :func:`stroke_geometry`. ``centroid`` (m, y up), ``angle`` (rad, counter-clockwise from +x:
    the direction from the stroke's start to its end, so in (−π, π] when ``load`` turned it),
    ``length`` and ``moments_width`` (m) from :func:`centroid_and_axis`; ``width`` (m) is
    ``moments_width`` less the part of the across-axis spread that the bend explains (equal to it
    when ``bend`` is ``None``). ``bend``: the preset's signed bend (sagitta / width), ``None``
    when the estimate is not confident; ``bend_se`` its standard error. ``load``: the preset's
    dry-brush load in (0, 1), ``None`` for a fully loaded stroke or an unsure estimate."""

    centroid: np.ndarray
    angle: float
    length: float
    width: float
    moments_width: float
    bend: float | None = None
    bend_se: float | None = None
    load: float | None = None


def _stroke_frame(d, extent, centroid, angle):
    """Density weights, along (x') and across (y') coordinates of every pixel, m."""
    xc, yc = pixel_centres(extent, d.shape)
    X, Y = np.meshgrid(xc - centroid[0], yc - centroid[1])
    c, s = math.cos(angle), math.sin(angle)
    return X * c + Y * s, -X * s + Y * c


def _stroke_load(wgt, xp, length, max_tail=0.5, max_load=0.9, bins=48, smooth=3):
    """(direction ±1, load or None): the dry-brush load of a stroke from its mass per unit
    length p(s) along the principal axis (``bins`` bins over the painted span, a moving average
    over ``smooth`` bins). The painted span is that of the middle 99 % of the mass (specks and
    ragged tips left out). The start is the end whose third of the span has the larger median
    p; the other third's median is the tail level p_t. A tail above ``max_tail`` of the peak p_max
    is no tail: a fully loaded stroke (None). Else the paint runs out where p, from its peak
    towards the tail, first falls below (p_max + p_t) / 2 (a step's half height), at s_out. In
    the preset the stroke of ``length`` L is centred on the centroid and keeps paint over its
    first ``load`` × L, so load = (s_out + L/2) / L in the frame turned so that the start is at
    −L/2 (direction −1: turned by π). A load of ``max_load`` or more (a taper, not a dry brush)
    is taken as a full load. A full load has direction +1 (the principal axis's angle kept)."""
    w, s = wgt.ravel(), xp.ravel()
    keep = w > 0
    w, s = w[keep], s[keep]
    order = np.argsort(s)
    cum = np.cumsum(w[order]) / w.sum()
    lo, hi = np.interp([0.005, 0.995], cum, s[order])
    if not hi > lo:
        return 1, None
    edges = np.linspace(lo, hi, bins + 1)
    inside = (s >= lo) & (s <= hi)
    idx = np.clip(np.searchsorted(edges, s[inside], side="right") - 1, 0, bins - 1)
    p = np.bincount(idx, w[inside], bins)
    ker = np.ones(smooth)
    p = np.convolve(p, ker, "same") / np.convolve(np.ones(bins), ker, "same")
    ctr = 0.5 * (edges[1:] + edges[:-1])
    third = bins // 3
    head, tail = float(np.median(p[:third])), float(np.median(p[-third:]))
    sign = 1 if head >= tail else -1
    if sign < 0:  # the start at the +s end: walk the other way, in the turned frame
        p, ctr = p[::-1], -ctr[::-1]
    p_t, k = min(head, tail), int(np.argmax(p[:bins - third]))  # the peak, outside the tail's third
    if not p_t <= max_tail * p[k]:  # no weak tail: a full stroke keeps the principal axis's angle
        return 1, None
    thr = 0.5 * (p[k] + p_t)
    j = k + int(np.argmax(p[k:] < thr))  # first bin below (there is one: the tail's median is below)
    s_out = ctr[j - 1] + (p[j - 1] - thr) / (p[j - 1] - p[j]) * (ctr[j] - ctr[j - 1])
    load = (s_out + 0.5 * length) / length
    if not load < max_load:
        return 1, None
    return sign, float(max(load, 0.05))


def _stroke_bend(wgt, xp, yp, length, moments_width, bins=24, min_bins=8, max_se=0.1, max_bend=1.0):
    """(bend, bend_se, width) or (None, se, moments width): the preset's arc
    y' = bend · w · (cos(π x'/L) − 2/π) fitted to the stroke's centre line. Over ``bins`` bins of
    the along-axis coordinate x' in [−L/2, L/2], the density-weighted centroid of y' is regressed
    (weights: the bins' mass; bins under 20 % of the heaviest left out) on 1, x' and
    cos(π x'/L) − 2/π; the coefficient of the last is the sagitta β (m). The bend's across-axis
    spread, 12 β² var(cos(π x'/L)) in the moments width², is taken out of the width, w² =
    W² − 12 β² var, and bend = β / w. Not confident (None): fewer than ``min_bins`` bins, a
    standard error (from the bins' scatter about the fit) above ``max_se``, or |bend| above
    ``max_bend`` (beyond a gentle bend the moments' length and width no longer describe the
    stroke)."""
    inside = np.abs(xp) <= 0.5 * length
    edges = np.linspace(-0.5 * length, 0.5 * length, bins + 1)
    idx = np.clip(np.searchsorted(edges, xp[inside], side="right") - 1, 0, bins - 1)
    w = wgt[inside]
    m = np.bincount(idx, w, bins)
    my = np.bincount(idx, w * yp[inside], bins)
    mx = np.bincount(idx, w * xp[inside], bins)
    ok = m >= 0.2 * m.max() if m.max() > 0 else np.zeros(bins, bool)
    if ok.sum() < min_bins:
        return None, None, moments_width
    m, x, y = m[ok], mx[ok] / m[ok], my[ok] / m[ok]
    f = np.cos(np.pi * x / length) - 2.0 / np.pi
    A = np.stack([np.ones_like(x), x, f], 1)
    wn = m / m.mean()
    AtWA = A.T @ (A * wn[:, None])
    try:
        cov = np.linalg.inv(AtWA)
    except np.linalg.LinAlgError:
        return None, None, moments_width
    coef = cov @ (A.T @ (wn * y))
    r = y - A @ coef
    sigma2 = float(wn @ r ** 2) / max(len(y) - 3, 1)
    beta, beta_se = float(coef[2]), math.sqrt(max(sigma2 * cov[2, 2], 0.0))
    var_f = float(m @ (f - (m @ f) / m.sum()) ** 2 / m.sum())
    w2 = moments_width ** 2 - 12.0 * beta ** 2 * var_f
    if not w2 > 0.25 * moments_width ** 2:
        return None, beta_se / moments_width, moments_width
    width = math.sqrt(w2)
    bend, se = beta / width, beta_se / width
    if not (se <= max_se and abs(bend) <= max_bend):
        return None, se, moments_width
    return bend, se, width


def stroke_geometry(density: np.ndarray, pixel_size: float | None = None,
                    extent: Sequence[float] | None = None, min_elongation: float = 1.5) -> StrokeGeometry:
    """The ``watercolor_stroke`` preset's brush geometry (docs/model.md §10b) read off a stroke's
    density ``[H, W]`` (negative values count as 0), in the frame of :func:`centroid_and_axis`
    (y up; ``extent`` or ``pixel_size`` as there): centroid, angle, length and width from the
    image moments; the dry-brush ``load`` from the mass per unit length along the axis, which
    also says which end is the start (:func:`_stroke_load`; the angle is turned by π when the
    paint is at the +x' end, since the preset keeps the paint from −L/2); and the signed
    ``bend`` of the centre line in the frame of that angle (:func:`_stroke_bend`), with the
    width corrected for it. ``bend`` and ``load`` are ``None`` when not confident (or when the
    stroke is less than ``min_elongation`` times as long as wide, so that it has no clear
    axis): the preset's defaults are then the fallback."""
    d = np.asarray(density, np.float64)
    centroid, angle, length, width = centroid_and_axis(d, pixel_size=pixel_size, extent=extent)
    geo = StrokeGeometry(centroid=centroid, angle=angle, length=length, width=width, moments_width=width)
    if not length >= min_elongation * width:
        return geo
    if extent is None:
        extent = image_extent(d.shape, float(pixel_size))
    wgt = np.where(np.isfinite(d), np.maximum(d, 0.0), 0.0)
    xp, _ = _stroke_frame(d, extent, centroid, angle)
    sign, load = _stroke_load(wgt, xp, length)
    if sign < 0:
        angle = angle - math.pi if angle > 0 else angle + math.pi
    xp, yp = _stroke_frame(d, extent, centroid, angle)
    bend, se, w = _stroke_bend(wgt, xp, yp, length, width)
    return replace(geo, angle=float(angle), width=float(w), bend=bend, bend_se=se, load=load)
