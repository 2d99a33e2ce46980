"""Fitting targets from photos and scans of real paint (issue 5, item 2).

Everything here runs on the host in NumPy (Pillow reads the files; SciPy is used for connected
components when it is installed, else a pure-NumPy union–find does the same job). The output is
a :class:`Target`: a 2D pigment-density image with its physical extent, ready to be compared
with :func:`jaxpaint.render.density_image`.

The chain, and the units at each step
-------------------------------------
1. :func:`load_image` → :class:`Photo`: display sRGB in [0, 1] ``[H, W, 3]`` (float32), the
   resolution from the file's metadata (``dpi``, pixels per inch) when present, and the path.
   (:func:`photo_density` does steps 2–4 in one lean pass for a large scan.)
2. :func:`srgb_to_linear`: linear-light reflectance in [0, 1] (IEC 61966-2-1 inverse OETF).
3. :func:`paper_white`: the paper's linear RGB (robust: per-channel median of the bright mode).
4. :func:`optical_density` (−log10 R/R_paper, dimensionless, ≥ 0) or :func:`km_density`
   (Kubelka–Munk K/S of R/R_paper, dimensionless, ≥ 0). Either is a proxy for areal pigment
   density σ (kg/m²): optical density is proportional to σ for a non-scattering (Beer–Lambert)
   layer, K/S is proportional to σ for a scattering layer thick enough to hide the paper
   (MODEL.md §9.1). The fit's loss is scale-free in the target's amplitude or fits a scale.
5. :func:`largest_dark_region` / :func:`crop_box`: one stroke, cut out with a margin.
6. Scale: :func:`pixel_size_m` from the dpi (400 dpi → 63.5 µm), or :func:`scale_from_bar`
   from a printed scale bar, or a given pixel size.
7. Alignment: :func:`centroid_and_axis` (image moments: centroid, principal-axis angle, length
   and width of the equivalent uniform rectangle), :func:`stroke_geometry` (those in the
   ``watercolor_stroke`` preset's terms, with the signed bend of the centre line and the
   dry-brush load where the image shows them) and :func:`resample` (bilinear, optionally
   anti-aliased, onto another extent and shape).

Coordinates
-----------
Images are arrays ``[row, col]`` with row 0 at the top. The physical frame is the paper plane
with x to the right and y **up**, in metres, as in :mod:`jaxpaint.render`: an image covering
``extent = (x0, x1, y0, y1)`` with shape ``(H, W)`` has pixel (i, j) centred at
``x = x0 + (j + ½) Δx``, ``y = y1 − (i + ½) Δy`` with Δx = (x1 − x0)/W, Δy = (y1 − y0)/H.
A photo's own frame has its origin at the bottom-left corner of the whole image, so a crop
keeps its position on the sheet; :meth:`Target.centred` moves the origin to the centroid.
Boxes are integer pixel boxes ``(y0, y1, x0, x1)``, half-open (NumPy slicing ``[y0:y1, x0:x1]``).

Stroke sheets
-------------
``shared/data/strokes/sheet-0N.jpg`` are 400 dpi scans with 20 strokes in a 4 × 5 grid of 2-inch
cells drawn as thin lines, numbered 01–20 row by row from the top left, the number printed in
each cell's bottom-right corner, and a 2-inch scale bar above and below the grid.
:func:`grid_cells` finds the grid lines (thin dark lines, projected on rows and columns); when
it cannot find a regular grid it splits evenly inside the measured margins of those sheets
(:data:`SHEET_MARGINS`). :func:`stroke_from_sheet` crops one numbered cell, removes the cell
number, and cuts out the stroke.
"""

from __future__ import annotations

import math
import os
import warnings
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

__all__ = [
    "Photo", "Target", "Box", "Extent",
    "load_image", "srgb_to_linear", "luminance", "paper_white", "reflectance_ratio",
    "optical_density", "km_density", "to_density", "photo_density",
    "crop_box", "label_components", "largest_dark_region", "auto_threshold",
    "grid_lines", "grid_cells", "stroke_from_sheet", "strokes_from_sheet", "SHEET_MARGINS",
    "pixel_size_m", "scale_from_bar", "sheet_scale",
    "centroid_and_axis", "stroke_geometry", "StrokeGeometry", "resample", "image_extent",
    "load_target", "save_target", "TARGET_KEYS",
]

Box = tuple[int, int, int, int]            # (y0, y1, x0, x1) pixels, half-open
Extent = tuple[float, float, float, float]  # (x0, x1, y0, y1) metres

INCH = 0.0254  # m
LUMA = np.array([0.2126, 0.7152, 0.0722])  # Rec. 709 / sRGB luminance weights (linear light)
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".tif", ".tiff", ".bmp", ".gif", ".webp")

# Fractions of the sheet height (top, bottom) and width (left, right) outside the grid on the
# stroke scans, measured on sheet-01/02 (grid lines at rows 130–4136 of 4347, columns 22–3235
# of 3275); used only when the grid lines are not found.
SHEET_MARGINS = (0.0305, 0.0495, 0.0095, 0.0125)
# The cell number occupies (height, width) at most this fraction of a cell in its bottom-right
# corner (measured: ≤ 70 × 85 px of 800 × 800 px cells).
LABEL_CORNER = (0.11, 0.13)


# ---------------------------------------------------------------------------------------------
# Reading images
# ---------------------------------------------------------------------------------------------

@dataclass(frozen=True, eq=False)
class Photo:
    """An image as read from a file.

    ``rgb``: display (encoded) sRGB in [0, 1], ``[H, W, 3]`` float32 (linearise with
    :func:`srgb_to_linear`). ``dpi``: ``(x, y)`` pixels per inch from the file's metadata
    (JFIF/EXIF for JPEG, pHYs for PNG, rounded to 0.01), or ``None`` when the file has none.
    ``path``: the file read.
    """

    rgb: np.ndarray
    dpi: tuple[float, float] | None
    path: Path
    raw8: np.ndarray | None = field(default=None, repr=False, compare=False)  # uint8 [H, W, 3] when 8-bit

    @property
    def shape(self) -> tuple[int, int]:
        return self.rgb.shape[:2]

    @property
    def pixel_size(self) -> float | None:
        """Pixel size in metres from the dpi metadata, or ``None``."""
        return None if self.dpi is None else pixel_size_m(self.dpi)


def _read_dpi(info: Mapping[str, Any]) -> tuple[float, float] | None:
    dpi = info.get("dpi")
    if dpi is None:
        return None
    try:
        dx, dy = (float(dpi[0]), float(dpi[1])) if isinstance(dpi, (tuple, list)) else (float(dpi),) * 2
    except (TypeError, ValueError, IndexError):
        return None
    if not (math.isfinite(dx) and math.isfinite(dy)) or dx <= 0 or dy <= 0:
        return None
    return round(dx, 2), round(dy, 2)


def load_image(path: str | os.PathLike) -> Photo:
    """Read a photo or scan (PNG, JPEG, TIFF, …) into a :class:`Photo`.

    Modes are normalised to RGB: grey (``L``, ``1``, 16-bit ``I;16``/``I``, float ``F``) is
    repeated in three channels; palette images are expanded; CMYK is converted; an alpha
    channel (``RGBA``, ``LA``, palette transparency) is composited **over white paper** in the
    encoded sRGB values (the convention of Pillow and of image editors). The EXIF orientation is
    applied. Values are float32 in [0, 1].

    Errors: a missing file → ``FileNotFoundError`` naming the path; a directory, a file that is
    not an image, or a corrupt or truncated image → ``ValueError`` naming the file.
    """
    from PIL import Image, ImageFile, ImageOps, UnidentifiedImageError

    p = Path(path)
    if not p.exists():
        raise FileNotFoundError(f"image file not found: {str(p)!r}")
    if p.is_dir():
        raise ValueError(f"{str(p)!r} is a directory, not an image file")
    try:
        with Image.open(p) as im:
            im.load()  # decode now: a truncated or corrupt file fails here, not later
            if im.format == "JPEG" and ImageFile.LOAD_TRUNCATED_IMAGES:
                # someone switched Pillow's truncation check off: check the end-of-image marker
                with open(p, "rb") as f:
                    f.seek(max(p.stat().st_size - 4096, 0))
                    if b"\xff\xd9" not in f.read():
                        raise OSError("no JPEG end-of-image marker")
            dpi = _read_dpi(im.info)
            try:
                im = ImageOps.exif_transpose(im)
            except Exception:  # a broken EXIF block does not make the pixels unusable
                pass
            arr, raw8 = _to_rgb(im)
    except UnidentifiedImageError as e:
        raise ValueError(f"{str(p)!r} is not an image file Pillow can read ({e})") from e
    except (OSError, SyntaxError, ValueError, EOFError, Image.DecompressionBombError) as e:
        raise ValueError(f"cannot read image {str(p)!r}: corrupt or truncated ({e})") from e
    if arr.ndim != 3 or arr.shape[0] == 0 or arr.shape[1] == 0:
        raise ValueError(f"image {str(p)!r} is empty (shape {arr.shape})")
    return Photo(rgb=arr, dpi=dpi, path=p, raw8=raw8)


def _to_rgb(im) -> tuple[np.ndarray, np.ndarray | None]:
    """Pillow image → (float32 [H, W, 3] display sRGB in [0, 1], alpha composited on white;
    the uint8 values when the image is plain 8-bit RGB/grey, else None)."""
    mode = im.mode
    if mode == "P":
        im = im.convert("RGBA" if "transparency" in im.info else "RGB")
        mode = im.mode
    if mode in ("I;16", "I;16B", "I;16L", "I;16N", "I"):
        a = np.asarray(im, dtype=np.float64)
        top = 65535.0 if (mode.startswith("I;16") or a.max() > 255) else 255.0
        g = np.clip(a / top, 0.0, 1.0).astype(np.float32)
        return np.repeat(g[..., None], 3, axis=-1), None
    if mode == "F":
        a = np.asarray(im, dtype=np.float64)
        top = 255.0 if a.max() > 1.0 else 1.0
        g = np.clip(a / top, 0.0, 1.0).astype(np.float32)
        return np.repeat(g[..., None], 3, axis=-1), None
    if mode in ("RGBA", "LA", "PA", "RGBa", "La"):
        a = np.asarray(im.convert("RGBA"), dtype=np.float32) / 255.0
        alpha = a[..., 3:4]
        return (a[..., :3] * alpha + (1.0 - alpha)).astype(np.float32), None
    if mode != "RGB":
        im = im.convert("RGB")  # 1, L, CMYK, YCbCr, LAB, HSV
    raw = np.asarray(im, dtype=np.uint8)
    return raw.astype(np.float32) / np.float32(255.0), raw


# ---------------------------------------------------------------------------------------------
# Colour → density
# ---------------------------------------------------------------------------------------------

def srgb_to_linear(srgb: np.ndarray) -> np.ndarray:
    """Display sRGB in [0, 1] → linear-light values in [0, 1] (IEC 61966-2-1):
    ``c / 12.92`` for c ≤ 0.04045, else ``((c + 0.055) / 1.055)^2.4``. Input is clipped to
    [0, 1]; the dtype is kept for float inputs (float64 otherwise)."""
    c = np.asarray(srgb)
    if not np.issubdtype(c.dtype, np.floating):
        c = c.astype(np.float64)
    c = np.clip(c, 0.0, 1.0)
    out = np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)
    return out.astype(c.dtype, copy=False)


def luminance(rgb_linear: np.ndarray) -> np.ndarray:
    """Relative luminance Y = 0.2126 R + 0.7152 G + 0.0722 B of linear RGB ``[..., 3]`` → ``[...]``."""
    a = np.asarray(rgb_linear)
    if a.shape[-1] != 3:
        raise ValueError(f"expected linear RGB with a last axis of 3, got shape {a.shape}")
    return a @ LUMA.astype(a.dtype if np.issubdtype(a.dtype, np.floating) else np.float64)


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
    and JPEG noise dominates there; the black paint of the stroke scans is at D ≈ 1.9). ``band`` as in :func:`reflectance_ratio`; ``"mean"`` and
    ``"max"`` reduce the per-channel densities."""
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


# ---------------------------------------------------------------------------------------------
# Boxes and connected components
# ---------------------------------------------------------------------------------------------

def _check_box(box, shape) -> Box:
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
    y0, y1, x0, x1 = _check_box(box, a.shape)
    return a[y0:y1, x0:x1]


def _dilate(mask: np.ndarray, r: int) -> np.ndarray:
    """Square dilation by ``r`` pixels (a (2r+1)² box) via a summed-area table."""
    if r <= 0:
        return mask
    h, w = mask.shape
    s = np.zeros((h + 1, w + 1), np.int64)
    s[1:, 1:] = np.cumsum(np.cumsum(mask, 0, dtype=np.int64), 1)
    i = np.arange(h)
    j = np.arange(w)
    i0, i1 = np.clip(i - r, 0, h), np.clip(i + r + 1, 0, h)
    j0, j1 = np.clip(j - r, 0, w), np.clip(j + r + 1, 0, w)
    tot = s[i1][:, j1] - s[i0][:, j1] - s[i1][:, j0] + s[i0][:, j0]
    return tot > 0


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
    1..n; count n). ``backend``: ``"scipy"`` (``scipy.ndimage.label``), ``"numpy"`` (the
    built-in union–find) or ``"auto"`` (SciPy when importable)."""
    m = np.asarray(mask, bool)
    if m.ndim != 2:
        raise ValueError(f"label_components expects a 2D mask, got shape {m.shape}")
    if backend not in ("auto", "scipy", "numpy"):
        raise ValueError(f"unknown backend {backend!r}: use 'auto', 'scipy' or 'numpy'")
    if backend in ("auto", "scipy"):
        try:
            from scipy import ndimage
        except ImportError:
            if backend == "scipy":
                raise
        else:
            lab, n = ndimage.label(m, structure=np.ones((3, 3), bool))
            return lab.astype(np.int32, copy=False), int(n)
    return _label_numpy(m)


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
    lab, n = label_components(_dilate(paint, int(bridge)) if bridge > 0 else paint)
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


# ---------------------------------------------------------------------------------------------
# Stroke sheets: grid, cells, scale bar
# ---------------------------------------------------------------------------------------------

def _as_density(image) -> np.ndarray:
    if isinstance(image, Photo):
        image = image.rgb
    a = np.asarray(image)
    if a.ndim == 3 and a.shape[-1] == 3:
        return to_density(a)[0]
    if a.ndim != 2:
        raise ValueError(f"expected a density [H, W] or display sRGB [H, W, 3], got shape {a.shape}")
    return a


def _line_profile(dark: np.ndarray, axis: int, k: int) -> np.ndarray:
    """Fraction of the image length covered by *thin* dark lines along ``axis`` (0: horizontal
    lines, a profile over rows), summed over a window of 2k+1 rows (tolerates skew)."""
    d = dark if axis == 0 else dark.T
    thin = np.zeros_like(d)
    thin[k:-k] = d[k:-k] & ~d[:-2 * k] & ~d[2 * k:]
    p = thin.mean(1)
    c = np.concatenate([[0.0], np.cumsum(p)])
    i = np.arange(p.size)
    return c[np.clip(i + k + 1, 0, p.size)] - c[np.clip(i - k, 0, p.size)], p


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
    d = _as_density(image)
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
    d = _as_density(image)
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


def pixel_size_m(dpi) -> float:
    """Pixel size in metres for a resolution in dots (pixels) per inch: 0.0254 / dpi
    (400 dpi → 63.5e-6 m). A pair ``(x, y)`` must agree to 1 %."""
    if isinstance(dpi, (tuple, list, np.ndarray)):
        vals = [float(v) for v in np.ravel(dpi)]
        if not vals:
            raise ValueError("dpi is empty")
        if max(vals) > 1.01 * min(vals):
            raise ValueError(f"anisotropic resolution {tuple(vals)} dpi is not supported; resample first")
        dpi = sum(vals) / len(vals)
    dpi = float(dpi)
    if not math.isfinite(dpi) or dpi <= 0:
        raise ValueError(f"dpi must be positive and finite, got {dpi!r}")
    return INCH / dpi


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
    # keep pixels inside a vertical run of >= t pixels: erode then dilate along the columns
    er = band[: band.shape[0] - t + 1].copy()
    for s in range(1, t):
        er &= band[s: band.shape[0] - t + 1 + s]
    thick = np.zeros_like(band)
    for s in range(t):
        thick[s: s + er.shape[0]] |= er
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


def _remove_cell_label(cell: np.ndarray, threshold: float) -> np.ndarray:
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


def stroke_from_sheet(sheet, index: int, rows: int = 5, cols: int = 4, measure: str = "od",
                      scale: str | float = "dpi", bridge_m: float = 0.5e-3,
                      margin_m: float = 2e-3) -> "Target":
    """The stroke in numbered cell ``index`` (1 … rows·cols, row by row from the top left, as
    printed) of a stroke sheet, as a :class:`Target` (see :func:`strokes_from_sheet`, which
    does several cells for the price of one)."""
    return strokes_from_sheet(sheet, [index], rows, cols, measure, scale, bridge_m, margin_m)[0]


def strokes_from_sheet(sheet, indices: Sequence[int] | None = None, rows: int = 5, cols: int = 4,
                       measure: str = "od", scale: str | float = "dpi", bridge_m: float = 0.5e-3,
                       margin_m: float = 2e-3) -> list["Target"]:
    """The strokes in the numbered cells ``indices`` (default all, 1 … rows·cols, row by row
    from the top left, as printed) of a stroke sheet, as :class:`Target` s.

    ``sheet``: a path or a :class:`Photo`. The paper white is estimated on the whole sheet and
    the density (``measure`` ``"od"`` or ``"km"``) computed once (:func:`photo_density`); each
    cell is cut out (:func:`grid_cells`), its printed number removed, and the stroke boxed by
    :func:`largest_dark_region` with gaps up to ≈ 2 ``bridge_m`` (m) bridged (dry-brush
    streaks) and a margin of ``margin_m`` (m). The density outside the box is not used; inside
    it, everything is kept (streaks, specks), except the cell number.
    ``scale``: ``"dpi"`` (metadata; the scale bars when there is none), ``"bar"``
    (:func:`sheet_scale`), or a pixel size in metres. The extent is in the sheet's frame
    (origin at its bottom-left corner, y up); ``meta`` has the ``box`` on the sheet, the
    ``cell_box`` and the ``dpi``.
    """
    photo = sheet if isinstance(sheet, Photo) else load_image(sheet)
    n = rows * cols
    idx = list(range(1, n + 1)) if indices is None else list(indices)
    for index in idx:
        if not isinstance(index, (int, np.integer)) or not 1 <= int(index) <= n:
            raise ValueError(f"stroke index must be an integer in 1..{n}, got {index!r}")
    dens, white = photo_density(photo, measure)
    px = _resolve_scale(scale, photo, dens, rows, cols)
    cells = grid_cells(dens, rows, cols)
    bridge = max(1, int(round(bridge_m / px)))
    margin = int(round(margin_m / px))
    H = photo.shape[0]
    out = []
    for index in idx:
        cell_box = cells[int(index) - 1]
        cell = _remove_cell_label(crop_box(dens, cell_box).astype(np.float64),
                                  0.3 if measure == "od" else 0.5)
        try:
            b = largest_dark_region(cell, bridge=bridge, margin=margin)
        except ValueError as e:
            raise ValueError(f"cell {index} of {str(photo.path)!r}: {e}") from None
        img = crop_box(cell, b)
        box = (cell_box[0] + b[0], cell_box[0] + b[1], cell_box[2] + b[2], cell_box[2] + b[3])
        extent = (box[2] * px, box[3] * px, (H - box[1]) * px, (H - box[0]) * px)
        out.append(Target(density=np.ascontiguousarray(img), extent=extent, pixel_size=px,
                          source=f"{photo.path}#{int(index):02d}", kind=measure, white=white,
                          meta={"box": list(box), "cell_box": list(cell_box), "dpi": photo.dpi}))
    return out


def _resolve_scale(scale, photo: Photo, dens, rows=5, cols=4) -> float:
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


# ---------------------------------------------------------------------------------------------
# Alignment
# ---------------------------------------------------------------------------------------------

def image_extent(shape: Sequence[int], pixel_size: float, origin=(0.0, 0.0)) -> Extent:
    """Extent (m) of an ``(H, W)`` image of square pixels of ``pixel_size`` (m) whose
    bottom-left corner is at ``origin`` (m)."""
    h, w = int(shape[0]), int(shape[1])
    ox, oy = float(origin[0]), float(origin[1])
    return (ox, ox + w * pixel_size, oy, oy + h * pixel_size)


def _centres(extent, shape):
    x0, x1, y0, y1 = (float(v) for v in extent)
    h, w = shape
    dx, dy = (x1 - x0) / w, (y1 - y0) / h
    return x0 + (np.arange(w) + 0.5) * dx, y1 - (np.arange(h) + 0.5) * dy


def _check_extent(extent, name="extent") -> Extent:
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
    extent = _check_extent(extent)
    wgt = np.where(np.isfinite(d), np.maximum(d, 0.0), 0.0)
    m = wgt.sum()
    if not m > 0:
        raise ValueError("centroid_and_axis: the density is zero everywhere (no paint)")
    xc, yc = _centres(extent, d.shape)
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
    xc, yc = _centres(extent, d.shape)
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
    """The ``watercolor_stroke`` preset's brush geometry (MODEL.md §10b) read off a stroke's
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


def _box_blur(a: np.ndarray, wy: int, wx: int) -> np.ndarray:
    """Mean over a wy × wx window (zero outside), centred; separable via cumulative sums."""
    def along(x, w, axis):
        if w <= 1:
            return x
        n = x.shape[axis]
        c = np.cumsum(x, axis=axis)
        c = np.concatenate([np.zeros_like(np.take(c, [0], axis=axis)), c], axis=axis)
        lo = np.clip(np.arange(n) - w // 2, 0, n)
        hi = np.clip(np.arange(n) - w // 2 + w, 0, n)
        return (np.take(c, hi, axis=axis) - np.take(c, lo, axis=axis)) / w
    return along(along(a, wy, 0), wx, 1)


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
    es, ed = _check_extent(extent_src, "extent_src"), _check_extent(extent_dst, "extent_dst")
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
        if wx > 1 or wy > 1:
            src = _box_blur(src - fill, wy, wx) + fill
    xc, yc = _centres(ed, (hd, wd))
    fj = (xc - es[0]) / dxs - 0.5 + 1.0  # +1: index into the source padded by one ring of fill
    fi = (es[3] - yc) / dys - 0.5 + 1.0
    pad = [(1, 1), (1, 1)] + ([(0, 0)] if src.ndim == 3 else [])
    sp = np.pad(src, pad, constant_values=fill)
    fi = np.clip(fi, 0.0, hs + 1.0)
    fj = np.clip(fj, 0.0, ws + 1.0)
    i0 = np.minimum(np.floor(fi).astype(np.int64), hs)
    j0 = np.minimum(np.floor(fj).astype(np.int64), ws)
    ti, tj = fi - i0, fj - j0
    if src.ndim == 3:
        ti, tj = ti[:, None, None], tj[None, :, None]
    else:
        ti, tj = ti[:, None], tj[None, :]
    a = sp[i0][:, j0]
    b = sp[i0][:, j0 + 1]
    c = sp[i0 + 1][:, j0]
    e = sp[i0 + 1][:, j0 + 1]
    return (1 - ti) * ((1 - tj) * a + tj * b) + ti * ((1 - tj) * c + tj * e)


# ---------------------------------------------------------------------------------------------
# Targets
# ---------------------------------------------------------------------------------------------

@dataclass(frozen=True, eq=False)
class Target:
    """A fitting target: a pigment-density image on the paper plane.

    ``density``: ``[H, W]`` float64 — areal pigment density (kg/m²) for a simulated target, or
    its proxy from a photo (optical density or Kubelka–Munk K/S, dimensionless; ``kind`` says
    which). ``extent``: ``(x0, x1, y0, y1)`` in metres (row 0 at y1). ``pixel_size``: m (√(Δx Δy)
    when the pixels are not square; the extent is authoritative). ``source``: where it came
    from. ``layers``: per-pigment densities ``[H, W, P]`` when the input had them (``density``
    is then their sum). ``white``: the paper's linear RGB for a photo. ``meta``: boxes, dpi, …
    """

    density: np.ndarray
    extent: Extent
    pixel_size: float
    source: str
    kind: str = "density"  # "density" (kg/m²) | "od" | "km"
    layers: np.ndarray | None = None
    white: np.ndarray | None = None
    meta: dict = field(default_factory=dict)

    @property
    def shape(self) -> tuple[int, int]:
        return tuple(self.density.shape)

    @property
    def pixel_area(self) -> float:
        """Area of one pixel, m²."""
        x0, x1, y0, y1 = self.extent
        h, w = self.density.shape
        return (x1 - x0) / w * (y1 - y0) / h

    def total(self) -> float:
        """Σ density × pixel area (kg for a density in kg/m²; m² of "optical density" for a photo)."""
        return float(np.sum(self.density) * self.pixel_area)

    def moments(self):
        """:func:`centroid_and_axis` of this target in its extent."""
        return centroid_and_axis(self.density, extent=self.extent)

    def centred(self) -> "Target":
        """The same image with the extent shifted so that the density centroid is at (0, 0)."""
        (cx, cy), *_ = self.moments()
        x0, x1, y0, y1 = self.extent
        return replace(self, extent=(x0 - cx, x1 - cx, y0 - cy, y1 - cy))

    def crop(self, box: Sequence[int]) -> "Target":
        """Crop by a pixel box ``(y0, y1, x0, x1)``; the extent follows."""
        y0, y1, x0, x1 = _check_box(box, self.density.shape)
        X0, X1, Y0, Y1 = self.extent
        h, w = self.density.shape
        dx, dy = (X1 - X0) / w, (Y1 - Y0) / h
        ext = (X0 + x0 * dx, X0 + x1 * dx, Y1 - y1 * dy, Y1 - y0 * dy)
        lay = None if self.layers is None else self.layers[y0:y1, x0:x1]
        return replace(self, density=self.density[y0:y1, x0:x1].copy(), extent=ext, layers=lay)

    def resampled(self, extent: Sequence[float], shape: Sequence[int]) -> "Target":
        """This target on another grid (:func:`resample`)."""
        ext = _check_extent(extent)
        d = resample(self.density, self.extent, ext, shape)
        lay = None if self.layers is None else resample(self.layers, self.extent, ext, shape)
        h, w = d.shape
        px = math.sqrt((ext[1] - ext[0]) / w * (ext[3] - ext[2]) / h)
        return replace(self, density=d, extent=ext, pixel_size=px, layers=lay)


TARGET_KEYS = ("image", "kind", "pixel_size", "dpi", "extent", "box", "crop", "cell", "measure",
               "band", "white", "threshold", "margin", "bridge", "scale")


def _validate_density(arr, name: str) -> tuple[np.ndarray, np.ndarray | None]:
    a = np.asarray(arr)
    if a.dtype == object or not (np.issubdtype(a.dtype, np.floating) or np.issubdtype(a.dtype, np.integer)) \
            or a.dtype == bool:
        raise ValueError(f"density {name} must be a real float array, got dtype {a.dtype}")
    if a.ndim not in (2, 3):
        raise ValueError(f"density {name} must be 2D [H, W] or 3D [H, W, P], got shape {a.shape}")
    if a.size == 0 or a.shape[0] == 0 or a.shape[1] == 0:
        raise ValueError(f"density {name} is empty, shape {a.shape}")
    a = a.astype(np.float64)
    bad = int(np.size(a) - np.count_nonzero(np.isfinite(a)))
    if bad:
        raise ValueError(f"density {name} has {bad} non-finite value(s) (NaN/Inf)")
    if a.ndim == 3:
        return a.sum(-1), a
    return a, None


def save_target(target: Target, path: str | os.PathLike) -> Path:
    """Write a target as ``.npz`` (``density``, ``extent``, ``pixel_size``, ``kind``, ``source``
    and ``layers``/``white`` when present), readable by :func:`load_target`."""
    p = Path(path)
    if p.suffix != ".npz":
        p = p.with_suffix(".npz")
    data = {"density": target.density, "extent": np.asarray(target.extent, np.float64),
            "pixel_size": np.float64(target.pixel_size), "kind": np.str_(target.kind),
            "source": np.str_(target.source)}
    if target.layers is not None:
        data["layers"] = target.layers
    if target.white is not None:
        data["white"] = np.asarray(target.white, np.float64)
    np.savez_compressed(p, **data)
    return p


def _density_target(arr, name: str, pixel_size, extent, kind="density", layers_in=None,
                    **extra) -> Target:
    dens, layers = _validate_density(arr, name)
    if layers_in is not None:
        layers = _validate_density(layers_in, f"{name} layers")[1]
    h, w = dens.shape
    if extent is not None:
        ext = _check_extent(extent)
        px = math.sqrt((ext[1] - ext[0]) / w * (ext[3] - ext[2]) / h)
        if pixel_size is not None and abs(float(pixel_size) - px) > 1e-3 * px:
            raise ValueError(f"pixel_size {pixel_size!r} m disagrees with extent {ext} for shape {dens.shape}")
    elif pixel_size is not None:
        px = float(pixel_size)
        if not math.isfinite(px) or px <= 0:
            raise ValueError(f"pixel_size must be positive and finite (m), got {pixel_size!r}")
        ext = image_extent(dens.shape, px)
    else:
        raise ValueError(f"density {name} has no physical scale: give pixel_size (m) or extent")
    return Target(density=dens, extent=ext, pixel_size=px, source=name, kind=kind, layers=layers, **extra)


def load_target(spec, base_dir: str | os.PathLike | None = None, **options) -> Target:
    """A :class:`Target` from a density array, a density file or a photo.

    ``spec`` is one of
    - a NumPy array (a density, ``[H, W]`` or ``[H, W, P]``);
    - a path: ``.npy`` (a density array), ``.npz`` (written by :func:`save_target`: ``density``
      and ``extent``), or an image file (a photo or scan);
    - a mapping, e.g. the ``[target]`` table of ``fit.toml``, with ``image`` (the path) and any
      of the options below; an unknown key is a ``ValueError`` naming it.

    Options (keywords, or keys of the mapping; :data:`TARGET_KEYS`):
    ``kind`` ``"photo"`` | ``"density"`` (default: from the file suffix);
    ``pixel_size`` (m) or ``extent`` (m) — required for a bare density, and for a photo they
    override the metadata; ``dpi`` (a photo's resolution when the file has none);
    ``scale`` ``"dpi"`` (default) | ``"bar"`` (:func:`scale_from_bar` over the whole image);
    ``measure`` ``"od"`` (default) | ``"km"``; ``band`` (see :func:`optical_density`);
    ``white`` (paper linear RGB or a scalar; default :func:`paper_white`);
    ``crop`` ``"auto"`` (default: :func:`largest_dark_region`) | ``"none"`` | a box;
    ``box`` (a box, same as ``crop=box``); ``cell`` (a cell number 1–20 of a stroke sheet:
    :func:`stroke_from_sheet`); ``threshold``, ``margin`` (px), ``bridge`` (px) for the
    automatic crop.

    Relative paths are taken from ``base_dir`` (e.g. the fit directory). A photo's density is
    dimensionless (``kind`` ``"od"``/``"km"``) with the extent in the image's frame (origin at its
    bottom-left corner, y up). A photo with no resolution in its metadata and no
    ``pixel_size``/``dpi`` is a ``ValueError``.
    """
    if isinstance(spec, Mapping):
        opts = dict(spec)
        unknown = sorted(set(opts) - set(TARGET_KEYS) - {"path"})
        if unknown:
            raise ValueError(f"unknown target key(s) {', '.join(map(repr, unknown))}; "
                             f"known: {', '.join(TARGET_KEYS)}")
        if "image" not in opts and "path" not in opts:
            raise ValueError("target needs 'image' (a photo or .npy/.npz density path)")
        src = opts.pop("image", None) or opts.pop("path", None)
        opts.pop("path", None)
        opts.update(options)
        return load_target(src, base_dir=base_dir, **opts)
    unknown = sorted(set(options) - set(TARGET_KEYS))
    if unknown:
        raise ValueError(f"unknown target option(s) {', '.join(map(repr, unknown))}; "
                         f"known: {', '.join(TARGET_KEYS)}")
    kind = options.get("kind")
    if kind not in (None, "photo", "density"):
        raise ValueError(f"target kind must be 'photo' or 'density', got {kind!r}")
    pixel_size, extent = options.get("pixel_size"), options.get("extent")

    if isinstance(spec, np.ndarray):
        if kind == "photo":
            raise ValueError("target kind 'photo' needs an image path, not an array")
        t = _density_target(spec, "<array>", pixel_size, extent)
        return _crop_target(t, options, default="none")

    if not isinstance(spec, (str, os.PathLike)):
        raise ValueError(f"target must be a path, an array or a mapping, got {type(spec).__name__}")
    p = Path(spec)
    if base_dir is not None and not p.is_absolute():
        p = Path(base_dir) / p
    if not p.exists():
        raise FileNotFoundError(f"target file not found: {str(p)!r}")
    suffix = p.suffix.lower()
    is_density = suffix in (".npy", ".npz")
    if kind is None:
        kind = "density" if is_density else "photo"
    if kind == "density":
        if not is_density:
            raise ValueError(f"a density target must be a .npy or .npz file, got {str(p)!r}")
        try:
            if suffix == ".npy":
                arr = np.load(p, allow_pickle=False)
                t = _density_target(arr, str(p), pixel_size, extent)
            else:
                with np.load(p, allow_pickle=False) as z:
                    if "density" not in z:
                        raise ValueError(f"{str(p)!r} has no 'density' array (has {sorted(z.files)})")
                    ext = extent if extent is not None else (z["extent"] if "extent" in z else None)
                    px = pixel_size
                    if px is None and ext is None and "pixel_size" in z:
                        px = float(z["pixel_size"])
                    t = _density_target(z["density"], str(p), px, ext,
                                        kind=str(z["kind"]) if "kind" in z else "density",
                                        layers_in=z["layers"] if "layers" in z else None,
                                        white=z["white"] if "white" in z else None)
        except (OSError, EOFError) as e:
            raise ValueError(f"cannot read density file {str(p)!r}: {e}") from e
        except ValueError as e:
            if str(p) in str(e):
                raise
            raise ValueError(f"cannot read density file {str(p)!r}: {e}") from e
        return _crop_target(t, options, default="none")

    # a photo
    if is_density:
        raise ValueError(f"target kind 'photo' but {str(p)!r} is a density file")
    photo = load_image(p)
    if options.get("dpi") is not None:
        photo = replace(photo, dpi=(float(options["dpi"]),) * 2 if np.ndim(options["dpi"]) == 0
                        else tuple(float(v) for v in options["dpi"]))
    measure = options.get("measure", "od")
    if options.get("cell") is not None:
        scale = options.get("scale", "dpi") if pixel_size is None else float(pixel_size)
        return stroke_from_sheet(photo, int(options["cell"]), measure=measure, scale=scale)
    dens, white = photo_density(photo, measure, options.get("white"), options.get("band", "luminance"))
    dens = dens.astype(np.float64)
    scale = options.get("scale", "dpi")
    if extent is not None:
        ext = _check_extent(extent)
        px = math.sqrt((ext[1] - ext[0]) / dens.shape[1] * (ext[3] - ext[2]) / dens.shape[0])
    elif pixel_size is not None:
        px = _resolve_scale(float(pixel_size), photo, dens)
        ext = image_extent(dens.shape, px)
    elif scale == "bar":
        px = scale_from_bar(dens)
        ext = image_extent(dens.shape, px)
    elif scale == "dpi":
        if photo.dpi is None:
            raise ValueError(f"photo {str(p)!r} has no resolution in its metadata: give pixel_size "
                             "(m), dpi, extent, or scale='bar'")
        if max(photo.dpi) < 150:
            warnings.warn(f"photo {str(p)!r} reports {photo.dpi[0]:g} dpi, which is usually a software "
                          "default rather than a physical scale; check it or give pixel_size",
                          stacklevel=2)
        px = pixel_size_m(photo.dpi)
        ext = image_extent(dens.shape, px)
    else:
        raise ValueError(f"unknown scale {scale!r}: use 'dpi' or 'bar'")
    t = Target(density=dens, extent=ext, pixel_size=px, source=str(p), kind=measure, white=white,
               meta={"dpi": photo.dpi})
    return _crop_target(t, options, default="auto")


def _crop_target(t: Target, options: Mapping[str, Any], default: str) -> Target:
    crop = options.get("crop", default)
    if options.get("box") is not None:
        crop = options["box"]
    if isinstance(crop, str):
        if crop == "none":
            return t
        if crop != "auto":
            raise ValueError(f"crop must be 'auto', 'none' or a box (y0, y1, x0, x1), got {crop!r}")
        try:
            box = largest_dark_region(t.density, threshold=options.get("threshold"),
                                      margin=options.get("margin"), bridge=int(options.get("bridge", 0) or 0))
        except ValueError as e:
            raise ValueError(f"{t.source}: {e}") from None
    else:
        box = _check_box(crop, t.density.shape)
    out = t.crop(box)
    return replace(out, meta={**t.meta, "box": list(map(int, box))})
