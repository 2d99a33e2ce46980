"""Figures and animations (matplotlib's Agg canvas; GIFs through pillow, MP4 through
imageio-ffmpeg when installed).

Figures are drawn on ``matplotlib.figure.Figure`` objects with an Agg canvas, never through
``pyplot``, so they work headless and do not touch the backend of an interactive session.

Host-side helpers that take numpy or JAX arrays and write files:

- :func:`save_image`: an sRGB image as a plain PNG (e.g. ``DIR/final.png``);
- :func:`colour_figure`: the colour image with physical axes (m);
- :func:`density_figure`: one panel per pigment with its own colour bar (kg/m²);
- :func:`side_view`: particles seen from the side (x–z), coloured by material or by a value
  such as pigment concentration;
- :func:`animate`: side views of a rollout's frames written as a GIF or MP4;
  :func:`animate_images`: an animation of already rendered frames.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Sequence

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from PIL import Image

from .colour import to_uint8

MATERIAL_COLOURS = ("#1f5fa8", "#7fb7e6", "#c8553d", "#588b3a", "#8e6bb3", "#d4a017")


def subplots(nrows=1, ncols=1, figsize=(6, 4), dpi=100, squeeze=True, **kw):
    """``(fig, axes)`` like ``pyplot.subplots`` but on a standalone Agg canvas: nothing is
    registered with pyplot and the backend of an interactive session (Jupyter inline) is left
    alone. ``kw`` goes to ``Figure.subplots`` (e.g. ``gridspec_kw``, ``sharex``)."""
    fig = Figure(figsize=figsize, dpi=dpi)
    FigureCanvasAgg(fig)
    axes = fig.subplots(nrows, ncols, squeeze=squeeze, **kw)
    return fig, axes


_subplots = subplots


def _np(a) -> np.ndarray:
    return np.asarray(a)


def _mkdir(path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    return path


def _strip(img: np.ndarray, min_height: int) -> np.ndarray:
    """Repeat the rows of a short image (a 2D scene's [1, W] row) up to ``min_height``."""
    if img.shape[0] >= min_height:
        return img
    reps = int(np.ceil(min_height / img.shape[0]))
    return np.repeat(img, reps, axis=0)[:max(min_height, img.shape[0])]


def save_image(srgb, path, min_height: int = 1) -> Path:
    """Write a display-sRGB image ``[H, W, 3]`` in [0, 1] as an 8-bit PNG (no axes). Images
    shorter than ``min_height`` rows (2D scenes are one row) are stretched by repeating rows."""
    img = to_uint8(_np(srgb))
    if img.ndim == 2:
        img = np.repeat(img[..., None], 3, -1)
    img = _strip(img, int(min_height))
    path = _mkdir(path)
    Image.fromarray(img, "RGB").save(path)
    return path


def _unit(span: float) -> tuple[str, float]:
    """Axis unit for a length span (m): millimetres below half a metre."""
    return ("mm", 1e3) if span < 0.5 else ("m", 1.0)


def _imshow_extent(extent, rows: int = 2):
    x0, x1, y0, y1 = (float(e) for e in extent)
    # a 2D scene's single row spans a unit depth in y: choose the unit from x alone
    name, k = _unit(max(x1 - x0, y1 - y0 if (y1 > y0 and rows > 1) else 0.0))
    return [k * x0, k * x1, k * y0, k * y1], name


def colour_figure(srgb, extent, path, title: str | None = None, dpi: int = 120) -> Path:
    """The colour image with axes in metres (row 0 at the top = largest y)."""
    img = _np(srgb)
    fig, ax = _subplots(figsize=(6, max(6 * max(img.shape[0], 1) / max(img.shape[1], 1) + 0.8, 1.8)), dpi=dpi)
    ext, unit = _imshow_extent(extent, img.shape[0])
    ax.imshow(np.clip(img, 0, 1), extent=ext, origin="upper",
              aspect="auto" if img.shape[0] == 1 else "equal", interpolation="nearest")
    ax.set_xlabel(f"x ({unit})")
    ax.set_ylabel(f"y ({unit})" if img.shape[0] > 1 else "")
    if img.shape[0] == 1:
        ax.set_yticks([])
    if title:
        ax.set_title(title)
    fig.tight_layout()
    path = _mkdir(path)
    fig.savefig(path)
    return path


def density_figure(density, extent, path, names: Sequence[str] | None = None, cmap: str = "magma_r",
                   dpi: int = 110) -> Path:
    """One panel per pigment of an areal density image ``[H, W, P]`` (kg/m²), each with its own
    colour bar. A 2D scene's single row is drawn as a line plot of density against x."""
    d = _np(density)
    p = d.shape[-1]
    names = list(names) if names is not None else [f"pigment {k}" for k in range(p)]
    if p == 0:
        raise ValueError("the density image has no pigments")
    fig, axes = _subplots(1, p, figsize=(4.2 * p, 3.8), dpi=dpi, squeeze=False)
    (x0, x1, y0, y1), unit = _imshow_extent(extent, d.shape[0])
    for k, ax in enumerate(axes[0]):
        if d.shape[0] == 1:
            xs = x0 + (np.arange(d.shape[1]) + 0.5) * (x1 - x0) / d.shape[1]
            ax.plot(xs, d[0, :, k])
            ax.set_xlabel(f"x ({unit})")
            ax.set_ylabel("kg/m²")
        else:
            im = ax.imshow(d[..., k], extent=[x0, x1, y0, y1], origin="upper", cmap=cmap, interpolation="nearest")
            fig.colorbar(im, ax=ax, fraction=0.046, pad=0.04, label="kg/m²")
            ax.set_xlabel(f"x ({unit})")
            ax.set_ylabel(f"y ({unit})")
        ax.set_title(names[k] if k < len(names) else f"pigment {k}")
    fig.tight_layout()
    path = _mkdir(path)
    fig.savefig(path)
    return path


def _side_axes(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(horizontal, vertical) coordinates of a side view: x and z (the last axis)."""
    return x[:, 0], x[:, -1]


def _draw_side(ax, x, values=None, material=None, boundary_x=None, cmap="viridis", vmin=None, vmax=None,
               size=None, limits=None, unit=None):
    """Scatter a side view; ``unit`` = (name, metres→unit factor), chosen from the data if None."""
    if unit is None:
        allp = x if boundary_x is None or not len(boundary_x) else np.concatenate([x, _np(boundary_x)])
        unit = _unit(float(np.ptp(allp[:, 0])) if len(allp) else 1.0)
    uname, scale = unit
    x = x * scale
    boundary_x = None if boundary_x is None else _np(boundary_x) * scale
    h, v = _side_axes(x)
    s = size if size is not None else max(2.0, 6000.0 / max(len(x), 1))
    if boundary_x is not None and len(boundary_x):
        bh, bv = _side_axes(_np(boundary_x))
        ax.scatter(bh, bv, s=s * 0.5, c="0.7", marker="s", linewidths=0)
    art = None
    if values is not None:
        art = ax.scatter(h, v, s=s, c=values, cmap=cmap, vmin=vmin, vmax=vmax, linewidths=0)
    else:
        mat = np.zeros(len(x), int) if material is None else np.asarray(material, int)
        cols = np.asarray([MATERIAL_COLOURS[m % len(MATERIAL_COLOURS)] for m in mat])
        ax.scatter(h, v, s=s, c=cols, linewidths=0)
    ax.set_aspect("equal")
    if limits is not None:
        ax.set_xlim(*(scale * np.asarray(limits[0])))
        ax.set_ylim(*(scale * np.asarray(limits[1])))
    ax.set_xlabel(f"x ({uname})")
    ax.set_ylabel(f"z ({uname})")
    return art


def side_view(x, path, material=None, values=None, boundary_x=None, value_label: str = "concentration (kg/kg)",
              title: str | None = None, cmap: str = "viridis", dpi: int = 110, material_names=None) -> Path:
    """Particles seen from the side (x horizontal, z up; 3D states are projected along y),
    coloured by ``material`` (default) or by ``values`` [N] (e.g. ``pigment[:, k]`` or
    ``absorbed``) with a colour bar. Boundary particles, if given, are drawn in grey."""
    x = _np(x)
    allp = x if boundary_x is None or not len(boundary_x) else np.concatenate([x, _np(boundary_x)])
    aspect = float(np.ptp(allp[:, -1])) / max(float(np.ptp(allp[:, 0])), 1e-12)
    fig, ax = _subplots(figsize=(7, float(np.clip(5.5 * aspect + 1.2, 2.2, 8.0))), dpi=dpi)
    art = _draw_side(ax, x, None if values is None else _np(values), material, boundary_x, cmap)
    if art is not None:
        from mpl_toolkits.axes_grid1 import make_axes_locatable

        cax = make_axes_locatable(ax).append_axes("right", size="2.5%", pad=0.1)
        fig.colorbar(art, cax=cax, label=value_label)
    elif material is not None:
        mats = np.unique(np.asarray(material, int))
        for m in mats:
            label = material_names[m] if material_names is not None and m < len(material_names) else f"material {m}"
            ax.scatter([], [], c=MATERIAL_COLOURS[m % len(MATERIAL_COLOURS)], label=label)
        ax.legend(loc="best", fontsize=8)
    if title:
        ax.set_title(title)
    fig.tight_layout()
    path = _mkdir(path)
    fig.savefig(path)
    return path


def _fig_to_array(fig) -> np.ndarray:
    fig.canvas.draw()
    return np.asarray(fig.canvas.buffer_rgba())[..., :3].copy()


def _save_gif(frames: list[np.ndarray], path: Path, fps: float) -> Path:
    ims = [Image.fromarray(f) for f in frames]
    # one shared adaptive palette keeps colours stable from frame to frame
    pal = ims[0].quantize(colors=255, method=Image.Quantize.MEDIANCUT)
    ims = [im.quantize(palette=pal, dither=Image.Dither.NONE) for im in ims]
    ims[0].save(path, save_all=True, append_images=ims[1:], duration=int(round(1000.0 / fps)), loop=0,
                optimize=False)
    return path


def _save_mp4(frames: list[np.ndarray], path: Path, fps: float) -> Path:
    """H.264 in an MP4 container through the ffmpeg that ``imageio-ffmpeg`` ships (optional)."""
    try:
        import imageio_ffmpeg
    except ImportError:
        raise ValueError(f"writing {path.name!r} needs the optional package imageio-ffmpeg "
                         "(pip install 'jaxpaint[video]'), or write a .gif") from None
    import subprocess
    from fractions import Fraction

    h, w = frames[0].shape[:2]
    H, W = h + h % 2, w + w % 2  # yuv420p needs even sizes: pad with the last row/column
    tmp = path.with_name(path.stem + ".tmp" + path.suffix)
    # ffmpeg reads raw RGB frames on its stdin. It is started here rather than through
    # imageio_ffmpeg.write_frames, whose preexec_fn (os.setpgrp, to keep Ctrl-C from the child)
    # makes the child start by a plain fork() with Python's fork handlers, which JAX answers with
    # a deadlock warning; process_group=0 puts the child in its own group without them.
    cmd = [imageio_ffmpeg.get_ffmpeg_exe(), "-y", "-loglevel", "error", "-f", "rawvideo", "-vcodec", "rawvideo",
           "-s", f"{W}x{H}", "-pix_fmt", "rgb24", "-r", str(Fraction(float(fps)).limit_denominator()), "-i", "-",
           "-an", "-vcodec", "libx264", "-pix_fmt", "yuv420p", "-crf", "10", str(tmp)]  # crf 10: imageio's quality 8
    data = b"".join(np.ascontiguousarray(np.pad(f, ((0, H - h), (0, W - w), (0, 0)), mode="edge")).tobytes()
                    for f in frames)
    proc = subprocess.run(cmd, input=data, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, process_group=0)
    if proc.returncode != 0:
        tmp.unlink(missing_ok=True)
        raise RuntimeError(f"ffmpeg could not write {path.name}: {proc.stderr.decode(errors='replace')[-500:]}")
    tmp.replace(path)
    return path


def _save_animation(frames: list[np.ndarray], path, fps: float) -> Path:
    """Write ``frames`` (uint8 [H, W, 3], equal sizes) as ``path``'s kind: .gif or .mp4."""
    path = _mkdir(path)
    if not (fps > 0 and math.isfinite(fps)):
        raise ValueError(f"fps must be a positive number, got {fps}")
    kind = path.suffix.lower()
    if kind == ".gif":
        return _save_gif(frames, path, fps)
    if kind == ".mp4":
        return _save_mp4(frames, path, fps)
    raise ValueError(f"animations are written as .gif or .mp4; got {path.name!r}")


def animate(frames_x, path, material=None, values=None, boundary_x=None, times=None, fps: float = 10.0,
            cmap: str = "viridis", dpi: int = 80, title: str | None = None) -> Path:
    """A GIF or MP4 (by ``path``'s suffix) of a rollout seen from the side: ``frames_x`` [F, N, dim] positions (m), coloured
    by ``material`` [N] or ``values`` ([N] or [F, N]); ``times`` [F] (s) label the frames.
    Axes are fixed over the whole animation."""
    fx = _np(frames_x)
    if fx.ndim != 3 or fx.shape[0] < 1:
        raise ValueError(f"frames_x must be [F, N, dim], got shape {fx.shape}")
    allp = fx.reshape(-1, fx.shape[-1])
    if boundary_x is not None and len(boundary_x):
        allp = np.concatenate([allp, _np(boundary_x)])
    h, v = _side_axes(allp)
    pad = 0.03 * max(h.max() - h.min(), v.max() - v.min(), 1e-12)
    limits = ((h.min() - pad, h.max() + pad), (v.min() - pad, v.max() + pad))
    vals = None if values is None else _np(values)
    vmin = vmax = None
    if vals is not None:
        vmin, vmax = float(np.min(vals)), float(np.max(vals))
    aspect = (limits[1][1] - limits[1][0]) / (limits[0][1] - limits[0][0])
    unit = _unit(limits[0][1] - limits[0][0])
    frames = []
    for f in range(fx.shape[0]):
        fig, ax = _subplots(figsize=(6, max(1.5, min(6 * aspect, 8)) + 0.6), dpi=dpi)
        vf = None if vals is None else (vals[f] if vals.ndim == 2 else vals)
        _draw_side(ax, fx[f], vf, material, boundary_x, cmap, vmin, vmax, limits=limits, unit=unit)
        label = title or ""
        if times is not None:
            label = f"{label}  t = {float(_np(times)[f]):.4g} s".strip()
        if label:
            ax.set_title(label)
        fig.tight_layout()
        frames.append(_fig_to_array(fig))
    return _save_animation(frames, path, fps)


def animate_images(images, path, fps: float = 10.0, min_height: int = 1) -> Path:
    """A GIF or MP4 (by ``path``'s suffix) of rendered display-sRGB frames ``[F, H, W, 3]`` in [0, 1] (e.g. a rollout's
    colour images); short images are stretched to ``min_height`` rows as in :func:`save_image`."""
    frames = [_strip(to_uint8(_np(im)), int(min_height)) for im in images]
    if not frames:
        raise ValueError("no frames to animate")
    return _save_animation(frames, path, fps)
