"""Segmentation: pixel boxes, connected components, the paint/paper threshold, the stroke's box.

Boxes are integer pixel boxes ``(y0, y1, x0, x1)``, half-open (NumPy slicing ``[y0:y1, x0:x1]``).
Components are 8-connected (:func:`scipy.ndimage.label`).
"""

from __future__ import annotations

from typing import Sequence

import numpy as np
from scipy import ndimage

__all__ = ["Box", "check_box", "crop_box", "label_components", "auto_threshold",
           "largest_dark_region"]

Box = tuple[int, int, int, int]            # (y0, y1, x0, x1) pixels, half-open


def check_box(box, shape) -> Box:
    """A pixel box ``(y0, y1, x0, x1)`` as ints, clipped to an image of ``shape``; empty after
    clipping (or not four integers) → ``ValueError``."""
    try:
        y0, y1, x0, x1 = (int(v) for v in box)
    except (TypeError, ValueError):
        raise ValueError(f"a box is (y0, y1, x0, x1) in pixels, got {box!r}") from None
    h, w = shape[:2]
    y0, y1, x0, x1 = max(y0, 0), min(y1, h), max(x0, 0), min(x1, w)
    if y1 <= y0 or x1 <= x0:
        raise ValueError(f"box {tuple(box)!r} (y0, y1, x0, x1) is empty inside an image of {h} × {w} px")
    return y0, y1, x0, x1


def crop_box(img: np.ndarray, box: Sequence[int]) -> np.ndarray:
    """``img[y0:y1, x0:x1]`` for ``box = (y0, y1, x0, x1)`` (pixels, half-open), clipped to the
    image; works on ``[H, W]`` and ``[H, W, C]``. An empty box is a ``ValueError``."""
    a = np.asarray(img)
    y0, y1, x0, x1 = check_box(box, a.shape)
    return a[y0:y1, x0:x1]


def _label_numpy(mask: np.ndarray) -> tuple[np.ndarray, int]:
    """8-connected components by vectorised union–find (hook roots to the smaller root along
    every edge, then full path compression; repeated until no edge joins two roots)."""
    h, w = mask.shape
    flat = mask.ravel()
    fg = np.flatnonzero(flat)
    n = fg.size
    labels = np.zeros(h * w, np.int32)
    if n == 0:
        return labels.reshape(h, w), 0
    ids = np.full(h * w, -1, np.int64)
    ids[fg] = np.arange(n)
    grid = ids.reshape(h, w)
    # horizontal runs are joined up front: each pixel points at its run's first pixel
    left = np.zeros_like(mask)
    left[:, 1:] = mask[:, 1:] & mask[:, :-1]
    starts = ~left.ravel()[fg]  # first pixel of each run
    parent = np.maximum.accumulate(np.where(starts, np.arange(n), 0))
    edges = []
    for da, db in (((slice(1, None), slice(None)), (slice(None, -1), slice(None))),          # up
                   ((slice(1, None), slice(1, None)), (slice(None, -1), slice(None, -1))),   # up-left
                   ((slice(1, None), slice(None, -1)), (slice(None, -1), slice(1, None)))):  # up-right
        a, b = grid[da], grid[db]
        ok = (a >= 0) & (b >= 0)
        edges.append((a[ok], b[ok]))
    ea = np.concatenate([e[0] for e in edges])
    eb = np.concatenate([e[1] for e in edges])
    while ea.size:
        ra, rb = parent[ea], parent[eb]
        diff = ra != rb
        if not diff.any():
            break
        ea, eb, ra, rb = ea[diff], eb[diff], ra[diff], rb[diff]
        lo, hi = np.minimum(ra, rb), np.maximum(ra, rb)
        np.minimum.at(parent, hi, lo)
        while True:  # full path compression
            pp = parent[parent]
            if np.array_equal(pp, parent):
                break
            parent = pp
    _, comp = np.unique(parent, return_inverse=True)
    labels[fg] = comp.astype(np.int32) + 1
    return labels.reshape(h, w), int(comp.max()) + 1


def label_components(mask: np.ndarray, backend: str = "auto") -> tuple[np.ndarray, int]:
    """8-connected components of a boolean image: (labels ``[H, W]`` int32, 0 = background,
    1..n; count n). ``backend``: ``"auto"`` or ``"scipy"`` (:func:`scipy.ndimage.label` with a
    3 × 3 structure), or ``"numpy"`` (the vectorised union–find above, kept as an independent
    check of SciPy's labelling)."""
    m = np.asarray(mask, bool)
    if m.ndim != 2:
        raise ValueError(f"label_components expects a 2D mask, got shape {m.shape}")
    if backend not in ("auto", "scipy", "numpy"):
        raise ValueError(f"unknown backend {backend!r}: use 'auto', 'scipy' or 'numpy'")
    if backend == "numpy":
        return _label_numpy(m)
    lab, n = ndimage.label(m, structure=np.ones((3, 3), bool))
    return lab.astype(np.int32, copy=False), int(n)


def _otsu(x: np.ndarray, bins: int = 256) -> float:
    lo, hi = float(x.min()), float(x.max())
    if hi <= lo:
        return hi
    hist, edges = np.histogram(x, bins=bins, range=(lo, hi))
    c = 0.5 * (edges[1:] + edges[:-1])
    w0 = np.cumsum(hist).astype(np.float64)
    w1 = w0[-1] - w0
    m0 = np.cumsum(hist * c)
    mt = m0[-1]
    with np.errstate(divide="ignore", invalid="ignore"):
        between = (mt * w0 / w0[-1] - m0) ** 2 / (w0 * w1)
    between[~np.isfinite(between)] = -1.0
    return float(edges[int(np.argmax(between)) + 1])


def auto_threshold(density: np.ndarray, floor: float = 0.05, noise_sigmas: float = 6.0) -> float:
    """Threshold separating paint from paper in a density image:
    ``max(Otsu, median + noise_sigmas · 1.4826 · MAD, floor)``. Otsu splits paint from paper
    when both are present; the robust noise bound and ``floor`` (same units as the density; 0.05
    in optical density is 11 % darker than the paper) keep a blank, noisy sheet from yielding
    "paint". The median/MAD describe the paper when it is the majority of the image."""
    d = np.asarray(density, np.float64)
    d = d[np.isfinite(d)]
    if d.size == 0:
        raise ValueError("auto_threshold: the density image has no finite values")
    sub = d if d.size <= 1_000_000 else d[:: d.size // 1_000_000 + 1]
    med = float(np.median(sub))
    mad = float(np.median(np.abs(sub - med)))
    return max(_otsu(sub), med + noise_sigmas * 1.4826 * mad, floor)


def largest_dark_region(density: np.ndarray, threshold: float | None = None,
                        margin: int | None = None, bridge: int = 0, min_area: int = 16,
                        return_mask: bool = False):
    """Box ``(y0, y1, x0, x1)`` (pixels, half-open) around the largest connected region of
    paint (``density > threshold``, 8-connected), grown by ``margin`` pixels and clipped to the
    image.

    - ``threshold``: in the density's units; ``None`` → :func:`auto_threshold`.
    - ``bridge``: gaps of up to about 2·``bridge`` pixels are bridged (the mask is dilated by
      ``bridge`` before labelling), so the separate streaks of a dry-brush tail count as one
      stroke; the box is that of the paint pixels themselves, not of the dilation.
    - ``margin``: ``None`` → 5 % of the region's longer side, at least 4 px.
    - ``min_area``: regions of fewer paint pixels are specks, not paint.

    No region of at least ``min_area`` pixels above the threshold → ``ValueError("no paint
    found ...")``. With ``return_mask`` the component's paint pixels (bool ``[H, W]``) are
    returned too.
    """
    d = np.asarray(density)
    if d.ndim != 2:
        raise ValueError(f"largest_dark_region expects a 2D density [H, W], got shape {d.shape}")
    t = auto_threshold(d) if threshold is None else float(threshold)
    paint = np.isfinite(d) & (d > t)
    n_paint = int(paint.sum())
    if n_paint < max(int(min_area), 1):
        raise ValueError(f"no paint found in the image: {n_paint} pixel(s) above the density "
                         f"threshold {t:.3g} (need a region of at least {min_area}); "
                         f"max density {float(np.nanmax(d)) if d.size else float('nan'):.3g}")
    # bridge gaps: a square dilation by ``bridge`` px, a (2·bridge + 1)² window
    joined = ndimage.maximum_filter(paint, size=2 * int(bridge) + 1, mode="constant") if bridge > 0 else paint
    lab, n = label_components(joined)
    areas = np.bincount(lab[paint], minlength=n + 1)
    areas[0] = 0
    k = int(np.argmax(areas))
    if areas[k] < min_area:
        raise ValueError(f"no paint found in the image: the largest region above the density "
                         f"threshold {t:.3g} has {int(areas[k])} pixel(s) (< min_area = {min_area})")
    comp = paint & (lab == k)
    rows = np.flatnonzero(comp.any(1))
    cols = np.flatnonzero(comp.any(0))
    y0, y1, x0, x1 = int(rows[0]), int(rows[-1]) + 1, int(cols[0]), int(cols[-1]) + 1
    if margin is None:
        margin = max(4, int(round(0.05 * max(y1 - y0, x1 - x0))))
    m = int(margin)
    h, w = d.shape
    box = (max(y0 - m, 0), min(y1 + m, h), max(x0 - m, 0), min(x1 + m, w))
    return (box, comp) if return_mask else box
