"""The fitting target: a density image with its extent; reading one from a photo, a scan or a file.

:func:`load_target` reads the ``[target]`` table of ``fit.toml`` (keys :data:`TARGET_KEYS`, see
docs/targets.md); :func:`stroke_from_sheet` cuts one numbered cell's stroke out of a scanned
sheet; :func:`save_target` writes a target as ``.npz``.
"""

from __future__ import annotations

import json
import math
import os
import warnings
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from .density import photo_density
from .geometry import Extent, centroid_and_axis, check_extent, image_extent
from .photo import Photo, load_image, pixel_size_m
from .resample import resample
from .segmentation import check_box, crop_box, largest_dark_region
from .sheet import grid_cells, remove_cell_label, resolve_scale, scale_from_bar

__all__ = ["Target", "load_target", "save_target", "TARGET_KEYS", "stroke_from_sheet",
           "strokes_from_sheet", "summary_extent"]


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
        y0, y1, x0, x1 = check_box(box, self.density.shape)
        X0, X1, Y0, Y1 = self.extent
        h, w = self.density.shape
        dx, dy = (X1 - X0) / w, (Y1 - Y0) / h
        ext = (X0 + x0 * dx, X0 + x1 * dx, Y1 - y1 * dy, Y1 - y0 * dy)
        lay = None if self.layers is None else self.layers[y0:y1, x0:x1]
        return replace(self, density=self.density[y0:y1, x0:x1].copy(), extent=ext, layers=lay)

    def at_pixel_size(self, pixel_size: float) -> "Target":
        """This whole target resampled to square pixels of ``pixel_size`` (m): what statistics
        losses compare with a simulated image of that pixel size."""
        x0, x1, y0, y1 = self.extent
        shape = (max(1, int(round((y1 - y0) / pixel_size))), max(1, int(round((x1 - x0) / pixel_size))))
        return self.resampled(self.extent, shape)

    def resampled(self, extent: Sequence[float], shape: Sequence[int]) -> "Target":
        """This target on another grid (:func:`resample`)."""
        ext = check_extent(extent)
        d = resample(self.density, self.extent, ext, shape)
        lay = None if self.layers is None else resample(self.layers, self.extent, ext, shape)
        h, w = d.shape
        px = math.sqrt((ext[1] - ext[0]) / w * (ext[3] - ext[2]) / h)
        return replace(self, density=d, extent=ext, pixel_size=px, layers=lay)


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
    px = resolve_scale(scale, photo, dens, rows, cols)
    cells = grid_cells(dens, rows, cols)
    bridge = max(1, int(round(bridge_m / px)))
    margin = int(round(margin_m / px))
    H = photo.shape[0]
    out = []
    for index in idx:
        cell_box = cells[int(index) - 1]
        cell = remove_cell_label(crop_box(dens, cell_box).astype(np.float64),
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
                    hint: str = "", **extra) -> Target:
    dens, layers = _validate_density(arr, name)
    if layers_in is not None:
        layers = _validate_density(layers_in, f"{name} layers")[1]
    h, w = dens.shape
    if extent is not None:
        ext = check_extent(extent)
        px = math.sqrt((ext[1] - ext[0]) / w * (ext[3] - ext[2]) / h)
        if pixel_size is not None and abs(float(pixel_size) - px) > 1e-3 * px:
            raise ValueError(f"pixel_size {pixel_size!r} m disagrees with extent {ext} for shape {dens.shape}")
    elif pixel_size is not None:
        px = float(pixel_size)
        if not math.isfinite(px) or px <= 0:
            raise ValueError(f"pixel_size must be positive and finite (m), got {pixel_size!r}")
        ext = image_extent(dens.shape, px)
    else:
        raise ValueError(f"density {name} has no physical scale: give pixel_size (m) or extent{hint}")
    return Target(density=dens, extent=ext, pixel_size=px, source=name, kind=kind, layers=layers, **extra)


def summary_extent(path: str | os.PathLike, shape: Sequence[int]) -> tuple[Extent | None, str]:
    """The extent (m) of an image that ``jaxpaint simulate`` wrote (``density.npy``,
    ``height.npy``), from the ``summary.json`` next to it: its ``"image"`` entry holds
    ``"extent": [x0, x1, y0, y1]`` (m) and ``"shape": [H, W]`` (px) of the rendered images.

    Returns ``(extent, "")``, or ``(None, why)`` when there is no ``summary.json`` (``why`` is
    then empty) or it has no usable image extent (``why`` says what is missing, for the caller's
    error). An image whose ``[H, W]`` differs from the recorded ``"shape"`` is a ``ValueError``:
    the summary describes another image.
    """
    p = Path(path)
    s = p.parent / "summary.json"
    if not s.is_file():
        return None, ""
    try:
        summary = json.loads(s.read_text())
    except (OSError, UnicodeDecodeError, ValueError) as e:
        return None, f" ({str(s)!r} next to it is not readable JSON: {e})"
    image = summary.get("image") if isinstance(summary, dict) else None
    if not isinstance(image, dict) or image.get("extent") is None:
        return None, f" ({str(s)!r} next to it has no image extent, \"image\": {{\"extent\": [...]}})"
    try:
        ext = check_extent(image["extent"], f"{s} image extent")
    except ValueError as e:
        return None, f" ({e})"
    try:
        rec = [int(v) for v in image["shape"]][:2] if image.get("shape") is not None else None
    except (TypeError, ValueError):
        rec = None  # a shape that is not a list of integers: the extent alone
    if rec is not None and rec != [int(v) for v in shape[:2]]:
        raise ValueError(f"{str(s)!r} records images of shape {rec} but {str(p)!r} has shape "
                         f"{[int(v) for v in shape[:2]]}: give pixel_size (m) or extent")
    return ext, ""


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
    ``pixel_size`` (m) or ``extent`` (m) — required for a bare density (except a ``.npy`` that
    ``jaxpaint simulate`` wrote, whose extent is read from the ``summary.json`` next to it,
    :func:`summary_extent`), and for a photo they override the metadata; ``dpi`` (a photo's
    resolution when the file has none);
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
                extra, hint = {}, ""
                if pixel_size is None and extent is None:
                    extent, hint = summary_extent(p, np.shape(arr)[:2])
                    if extent is not None:
                        extra["meta"] = {"extent_from": str(p.parent / "summary.json")}
                t = _density_target(arr, str(p), pixel_size, extent, hint=hint, **extra)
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
        ext = check_extent(extent)
        px = math.sqrt((ext[1] - ext[0]) / dens.shape[1] * (ext[3] - ext[2]) / dens.shape[0])
    elif pixel_size is not None:
        px = resolve_scale(float(pixel_size), photo, dens)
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
        box = check_box(crop, t.density.shape)
    out = t.crop(box)
    return replace(out, meta={**t.meta, "box": list(map(int, box))})
