"""Resampling a density image from one extent onto another grid (bilinear, area-averaged)."""

from __future__ import annotations

from typing import Sequence

import numpy as np
from scipy import ndimage

from .geometry import check_extent, pixel_centres

__all__ = ["resample"]


def resample(density: np.ndarray, extent_src: Sequence[float], extent_dst: Sequence[float],
             shape_dst: Sequence[int], fill: float = 0.0, antialias: bool = True) -> np.ndarray:
    """Bilinear resampling of an image ``[H, W]`` or ``[H, W, C]`` covering ``extent_src``
    (m) onto the pixel centres of ``shape_dst = (H', W')`` over ``extent_dst`` (m).

    Outside the source the value is ``fill`` (bare paper: 0), blending linearly over the last
    half pixel. With ``antialias``, when a destination pixel is larger than a source pixel by a
    factor f > 1.5 along an axis the source is first averaged over round(f) pixels along it,
    so that a density (per unit area) is area-averaged rather than point-sampled: the total
    Σ density · pixel area is then kept to within the edge effects. Returns float64.
    """
    src = np.asarray(density, np.float64)
    if src.ndim not in (2, 3):
        raise ValueError(f"resample expects [H, W] or [H, W, C], got shape {src.shape}")
    es, ed = check_extent(extent_src, "extent_src"), check_extent(extent_dst, "extent_dst")
    try:
        hd, wd = (int(v) for v in shape_dst)
    except (TypeError, ValueError):
        raise ValueError(f"shape_dst must be (H, W), got {shape_dst!r}") from None
    if hd <= 0 or wd <= 0:
        raise ValueError(f"shape_dst must be positive, got {shape_dst!r}")
    hs, ws = src.shape[:2]
    dxs, dys = (es[1] - es[0]) / ws, (es[3] - es[2]) / hs
    dxd, dyd = (ed[1] - ed[0]) / wd, (ed[3] - ed[2]) / hd
    if antialias:
        fx, fy = dxd / dxs, dyd / dys
        wx = int(round(fx)) if fx > 1.5 else 1
        wy = int(round(fy)) if fy > 1.5 else 1
        if wx > 1 or wy > 1:  # mean over a wy × wx window, centred, the fill outside
            size = (wy, wx) + ((1,) if src.ndim == 3 else ())
            src = ndimage.uniform_filter(src - fill, size=size, mode="constant") + fill
    # destination pixel centres in source pixel coordinates (pixel k's centre at k); beyond the
    # edge the source is ``fill`` and still interpolated ("grid-constant"): from the last pixel
    # centre the value falls linearly to ``fill`` one pixel further out
    xc, yc = pixel_centres(ed, (hd, wd))
    rows, cols = np.meshgrid((es[3] - yc) / dys - 0.5, (xc - es[0]) / dxs - 0.5, indexing="ij")
    planes = src[..., None] if src.ndim == 2 else src
    out = np.stack([ndimage.map_coordinates(planes[..., c], [rows, cols], order=1, mode="grid-constant",
                                            cval=fill) for c in range(planes.shape[-1])], axis=-1)
    return out[..., 0] if src.ndim == 2 else out
