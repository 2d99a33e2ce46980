"""Scanned stroke sheets: the grid of cells, the scale bars, the printed cell numbers.

``shared/data/strokes/sheet-0N.jpg`` are 400 dpi scans with 20 strokes in a 4 × 5 grid of 2-inch
cells drawn as thin lines, numbered 01–20 row by row from the top left, the number printed in
each cell's bottom-right corner, and a 2-inch scale bar above and below the grid.
:func:`grid_cells` finds the grid lines (thin dark lines, projected on rows and columns); when
it cannot find a regular grid it splits evenly inside the measured margins of those sheets
(:data:`SHEET_MARGINS`). :func:`remove_cell_label` blanks the cell number;
:func:`jaxpaint.inverse.targets.stroke_from_sheet` puts these together into one stroke's target.
"""

from __future__ import annotations

import math
import warnings
from typing import Sequence

import numpy as np
from scipy import ndimage

from .density import as_density
from .photo import INCH, Photo, pixel_size_m
from .segmentation import Box, label_components

__all__ = ["SHEET_MARGINS", "LABEL_CORNER", "grid_lines", "grid_cells", "scale_from_bar",
           "sheet_scale", "remove_cell_label", "resolve_scale"]

# Fractions of the sheet height (top, bottom) and width (left, right) outside the grid on the
# stroke scans, measured on sheet-01/02 (grid lines at rows 130–4136 of 4347, columns 22–3235
# of 3275); used only when the grid lines are not found.
SHEET_MARGINS = (0.0305, 0.0495, 0.0095, 0.0125)
# The cell number occupies (height, width) at most this fraction of a cell in its bottom-right
# corner (measured: ≤ 70 × 85 px of 800 × 800 px cells).
LABEL_CORNER = (0.11, 0.13)


def _line_profile(dark: np.ndarray, axis: int, k: int) -> tuple[np.ndarray, np.ndarray]:
    """Fraction of the image length covered by *thin* dark lines along ``axis`` (0: horizontal
    lines, a profile over rows), summed over a window of 2k+1 rows (tolerates skew), and the
    per-row fraction itself."""
    d = dark if axis == 0 else dark.T
    thin = np.zeros_like(d)
    thin[k:-k] = d[k:-k] & ~d[:-2 * k] & ~d[2 * k:]
    p = thin.mean(1)
    return ndimage.uniform_filter1d(p, 2 * k + 1, mode="constant") * (2 * k + 1), p


def _pick_lines(profiles: tuple[np.ndarray, np.ndarray], n: int, min_cover: float, k: int
                ) -> np.ndarray | None:
    p, raw = profiles
    sep = max(3, int(0.3 * p.size / max(n - 1, 1)))
    q = p.copy()
    peaks = []
    for _ in range(n):
        i = int(np.argmax(q))
        if q[i] < min_cover:
            return None
        lo = max(0, i - k)
        peaks.append(lo + int(np.argmax(raw[lo:i + k + 1])))  # the line itself, inside the window
        q[max(0, i - sep):i + sep + 1] = -1.0
    peaks = np.sort(np.asarray(peaks))
    gaps = np.diff(peaks)
    if gaps.min() <= 0 or gaps.max() > 1.15 * gaps.min():
        return None
    return peaks


def grid_lines(image, rows: int = 5, cols: int = 4, threshold: float = 0.2,
               half_width: int | None = None, min_cover: float = 0.3):
    """Positions (pixels) of the ``rows + 1`` horizontal and ``cols + 1`` vertical grid lines
    of a stroke sheet, or ``None`` when no regular grid is found.

    A pixel belongs to a thin line when its density exceeds ``threshold`` and the pixels
    ``half_width`` away on both sides across the line do not (so paint, which is thick, does not
    count); the fraction of each row (column) covered by such pixels, summed over a window of
    ±``half_width`` rows to allow for a slightly skewed scan, peaks at the grid lines. The
    strongest peaks at least 30 % of a cell apart are taken; they must cover ``min_cover`` of the
    image length and be evenly spaced (within 15 %). ``image``: a density ``[H, W]`` (optical
    density; ``threshold`` in its units) or display sRGB ``[H, W, 3]``.
    """
    d = as_density(image)
    h, w = d.shape
    k = half_width if half_width is not None else max(3, int(round(min(h, w) / 330)))
    if min(h, w) < 8 * k:
        return None
    dark = d > threshold
    ys = _pick_lines(_line_profile(dark, 0, k), rows + 1, min_cover, k)
    xs = _pick_lines(_line_profile(dark, 1, k), cols + 1, min_cover, k)
    if ys is None or xs is None:
        return None
    return ys, xs


def grid_cells(image, rows: int = 5, cols: int = 4, inset: float = 0.025,
               detect: bool = True, margins: Sequence[float] = SHEET_MARGINS) -> list[Box]:
    """The ``rows × cols`` cell boxes ``(y0, y1, x0, x1)`` of a stroke sheet, numbered row by row
    from the top left (list index 0 is cell 01, as printed on the sheets).

    With ``detect`` the grid lines are found by :func:`grid_lines`; otherwise, or when none are
    found, the region inside ``margins`` (fractions of the height at the top and bottom and of
    the width at the left and right, by default those measured on the two scans,
    :data:`SHEET_MARGINS`, which leave out the scale bars) is split evenly. Each cell is shrunk
    by ``inset`` × its size on every side so that the grid lines themselves are left out.
    """
    d = as_density(image)
    h, w = d.shape
    found = grid_lines(d, rows, cols) if detect else None
    if found is None:
        top, bottom, left, right = (float(m) for m in margins)
        ys = np.linspace(top * h, (1.0 - bottom) * h, rows + 1)
        xs = np.linspace(left * w, (1.0 - right) * w, cols + 1)
    else:
        ys, xs = (np.asarray(v, np.float64) for v in found)
    boxes = []
    for r in range(rows):
        for c in range(cols):
            dy, dx = ys[r + 1] - ys[r], xs[c + 1] - xs[c]
            iy, ix = max(2.0, inset * dy), max(2.0, inset * dx)
            boxes.append((int(math.ceil(ys[r] + iy)), int(math.floor(ys[r + 1] - iy)),
                          int(math.ceil(xs[c] + ix)), int(math.floor(xs[c + 1] - ix))))
    return boxes


def scale_from_bar(density: np.ndarray, bar_length_m: float = 2 * INCH,
                   rows: tuple[int, int] | None = None, threshold: float = 0.3,
                   min_thickness: int = 5) -> float:
    """Pixel size (m) from a printed horizontal scale bar of known length ``bar_length_m``
    (default 2 inch, the full bar on the stroke sheets).

    In the band of image ``rows`` (``(r0, r1)``, default all), paint pixels (density >
    ``threshold``) that are part of a vertical run of at least ``min_thickness`` pixels are
    kept (this removes thin lines, ticks and lettering); the bar is the longest horizontal run
    of such pixels (the median of the three rows with the longest runs, for robustness), and
    the pixel size is ``bar_length_m`` / that length. The band must not contain longer thick
    features than the bar (on the sheets: the margin above or below the grid). Raises
    ``ValueError`` when no bar of at least 20 px is found.
    """
    d = np.asarray(density)
    if d.ndim != 2:
        raise ValueError(f"scale_from_bar expects a 2D density, got shape {d.shape}")
    r0, r1 = (0, d.shape[0]) if rows is None else (max(int(rows[0]), 0), min(int(rows[1]), d.shape[0]))
    band = d[r0:r1] > threshold
    t = int(min_thickness)
    if band.shape[0] < t:
        raise ValueError(f"scale bar band of {band.shape[0]} rows is thinner than min_thickness={t}")
    # keep pixels inside a vertical run of >= t pixels (inside the band): an opening by a t × 1 column
    thick = ndimage.binary_opening(band, structure=np.ones((t, 1), bool))
    runs = _longest_runs(thick)
    best = np.sort(runs)[-3:]
    length = float(np.median(best))
    if length < 20:
        raise ValueError(f"no scale bar found in rows {r0}–{r1}: the longest thick dark run is "
                         f"{int(runs.max()) if runs.size else 0} px")
    return float(bar_length_m) / length


def _longest_runs(mask: np.ndarray) -> np.ndarray:
    """Longest run of True per row of a 2D boolean array."""
    h, w = mask.shape
    out = np.zeros(h, np.int64)
    if w == 0:
        return out
    m = np.zeros((h, w + 2), bool)
    m[:, 1:-1] = mask
    dm = np.diff(m.astype(np.int8), axis=1)
    rs, cs = np.nonzero(dm == 1)
    re, ce = np.nonzero(dm == -1)
    if rs.size:
        np.maximum.at(out, rs, ce - cs)  # starts and ends pair up in order within each row
    return out


def sheet_scale(density: np.ndarray, rows: int = 5, cols: int = 4,
                bar_length_m: float = 2 * INCH) -> float:
    """Pixel size (m) of a stroke sheet from its two scale bars (above and below the grid; the
    mean of those found). ``ValueError`` when neither is found."""
    d = np.asarray(density)
    h = d.shape[0]
    found = grid_lines(d, rows, cols)
    if found is not None:
        ys = found[0]
        top, bottom = (0, int(ys[0]) - 5), (int(ys[-1]) + 5, h)
    else:
        top, bottom = (0, int(SHEET_MARGINS[0] * h)), (int((1 - SHEET_MARGINS[1]) * h), h)
    sizes = []
    for band in (top, bottom):
        try:
            sizes.append(scale_from_bar(d, bar_length_m, rows=band))
        except ValueError:
            pass
    if not sizes:
        raise ValueError("no scale bar found above or below the grid")
    if len(sizes) == 2 and abs(sizes[0] - sizes[1]) > 0.02 * max(sizes):
        warnings.warn(f"the two scale bars disagree: {sizes[0]*1e6:.2f} vs {sizes[1]*1e6:.2f} µm/px",
                      stacklevel=2)
    return float(np.mean(sizes))


def remove_cell_label(cell: np.ndarray, threshold: float) -> np.ndarray:
    """Zero the printed cell number: paint components lying wholly inside the bottom-right
    corner (:data:`LABEL_CORNER` of the cell) and covering less than 60 % of it."""
    h, w = cell.shape
    ch, cw = int(math.ceil(LABEL_CORNER[0] * h)), int(math.ceil(LABEL_CORNER[1] * w))
    lab, n = label_components(cell > threshold)
    if n == 0:
        return cell
    out = cell.copy()
    sub = lab[h - ch:, w - cw:]
    for k in np.unique(sub[sub > 0]):
        rr, cc = np.nonzero(lab == k)
        if rr.min() >= h - ch and cc.min() >= w - cw and rr.size < 0.6 * ch * cw:
            y0, y1 = max(rr.min() - 2, 0), rr.max() + 3
            x0, x1 = max(cc.min() - 2, 0), cc.max() + 3
            out[y0:y1, x0:x1] = 0.0
    return out


def resolve_scale(scale, photo: Photo, dens, rows=5, cols=4) -> float:
    """Pixel size (m) of a stroke sheet: ``scale`` ``"dpi"`` (the metadata; the scale bars,
    :func:`sheet_scale` of the density ``dens``, when there is none), ``"bar"`` (the scale bars)
    or a pixel size in metres (checked positive and finite)."""
    if isinstance(scale, str):
        if scale == "dpi":
            if photo.dpi is not None:
                return pixel_size_m(photo.dpi)
            return sheet_scale(dens, rows, cols)
        if scale == "bar":
            return sheet_scale(dens, rows, cols)
        raise ValueError(f"unknown scale {scale!r}: use 'dpi', 'bar' or a pixel size in metres")
    px = float(scale)
    if not math.isfinite(px) or px <= 0:
        raise ValueError(f"pixel size must be positive and finite (m), got {scale!r}")
    return px
