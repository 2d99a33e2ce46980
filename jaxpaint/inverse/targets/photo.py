"""Reading photos and scans: pixels as display sRGB, the resolution from the file, linear light.

:func:`load_image` → :class:`Photo` (display sRGB in [0, 1], ``[H, W, 3]`` float32, and the dpi
from the file's metadata); :func:`srgb_to_linear` (IEC 61966-2-1 inverse OETF) and
:func:`luminance` (Rec. 709 weights); :func:`pixel_size_m` (m per pixel from dots per inch).
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

import numpy as np

__all__ = ["Photo", "load_image", "srgb_to_linear", "luminance", "pixel_size_m", "INCH", "LUMA"]

INCH = 0.0254  # m
LUMA = np.array([0.2126, 0.7152, 0.0722])  # Rec. 709 / sRGB luminance weights (linear light)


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
