"""``jaxpaint fit FIT_DIR``: read ``fit.toml``, fit, write ``results/`` (DESIGN.md CLI contract).

``fit.toml``::

    [scene]                 # a preset and its options
    preset = "watercolor_stroke"
    dim = 3
    steps = 60
    spacing = 2e-3          # optional: metres
    dt = 1e-3               # optional: seconds
    from_target = true      # strokes: length, width, angle, bend and dry-brush load from the target
    options = {}            # optional: further preset keywords

    [target]                # jaxpaint.inverse.targets.load_target keys
    image = "target.png"
    kind = "photo"          # "photo" | "density"
    pixels = 48             # optional: width of the fitting grid (default 48)

    [fit]
    params = ["solvent.capillary_radius"]
    iterations = 30
    lr = 0.1                # optional
    starts = 1              # optional: multi-start
    layer = "total"         # optional: "total" | "deposited" | "dried" (after evaporation)
    # drying = { settling_velocity = 1e-7 }  # with layer = "dried": jaxpaint.physics.drying.Drying fields
    loss = { l2 = 1.0 }     # optional: l2, sinkhorn, mass, spectrum, edge weights (see below)
    method = "adam"         # optional: "adam" | "lm" (Levenberg–Marquardt; sum-of-squares losses)
    [fit.init]              # optional start values (default: the preset's)
    "solvent.capillary_radius" = 5e-6
    [fit.bounds]            # optional [lower, upper] (default: start / 100 .. start * 100)
    "solvent.capillary_radius" = [1e-8, 1e-3]

A loss of statistics only (``loss = { spectrum = 1.0, edge = 1.0 }``, for targets such as the
tiling washes that share texture, not shape, with the simulation) needs a 3D scene: the simulated
image covers the scene's square (``scene.view.extent``) at ``pixels`` columns, the whole
target (``crop = "none"``, with its ``pixel_size``) is resampled to the same pixel size and its
statistics are averaged over tiles of the simulated image's size. ``preset`` may also name a
fitting scene of :mod:`jaxpaint.scenes.fitting` (``mottled_wash``,
``recovery_band``).

Results: ``params.json`` (value and std per parameter, correlation, final loss, wall time),
``history.jsonl`` and ``checkpoint.npz`` (resumable), ``compare.png`` and ``loss.png``.
"""

from __future__ import annotations

import math
import time
import tomllib
from pathlib import Path

import numpy as np

SCENE_KEYS = {"preset", "dim", "steps", "spacing", "dt", "from_target", "options"}
TARGET_EXTRA = {"pixels"}
FIT_KEYS = {"params", "iterations", "lr", "starts", "layer", "loss", "init", "bounds", "clip", "method", "drying"}
STAT_LOSSES = {"spectrum", "edge"}
TOP_KEYS = {"scene", "target", "fit"}


def _check_keys(table: dict, allowed: set, where: str):
    unknown = sorted(set(table) - allowed)
    if unknown:
        raise ValueError(f"fit.toml [{where}]: unknown key(s) {', '.join(map(repr, unknown))}; "
                         f"known: {', '.join(sorted(allowed))}")


def read_fit_toml(fit_dir: Path) -> dict:
    """Parse and validate ``fit_dir/fit.toml``; every unknown key or bad value is named."""
    path = Path(fit_dir) / "fit.toml"
    if not path.exists():
        raise FileNotFoundError(f"no fit.toml in {fit_dir}")
    try:
        cfg = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as e:
        raise ValueError(f"{path}: not valid TOML: {e}") from None
    _check_keys(cfg, TOP_KEYS, "top level")
    for t in TOP_KEYS:
        if t not in cfg:
            raise ValueError(f"fit.toml: missing [{t}] table")
    _check_keys(cfg["scene"], SCENE_KEYS, "scene")
    _check_keys(cfg["fit"], FIT_KEYS, "fit")
    if "preset" not in cfg["scene"]:
        raise ValueError("fit.toml [scene]: 'preset' is required")
    fit = cfg["fit"]
    if not fit.get("params"):
        raise ValueError("fit.toml [fit]: 'params' must list at least one MATERIAL.PARAM")
    it = fit.get("iterations", 30)
    if not isinstance(it, int) or it < 1:
        raise ValueError(f"fit.toml [fit]: iterations must be a positive integer, got {it!r}")
    from .losses import LOSSES

    loss = fit.get("loss", {"l2": 1.0})
    if not isinstance(loss, dict) or not loss:
        raise ValueError(f"fit.toml [fit]: loss must be a table of weights, e.g. {{ l2 = 1.0 }}, got {loss!r}")
    for name, wgt in loss.items():
        if name not in LOSSES:
            raise ValueError(f"fit.toml [fit] loss: unknown term {name!r}; known: {', '.join(LOSSES)}")
        if not (isinstance(wgt, (int, float)) and wgt >= 0 and math.isfinite(wgt)):
            raise ValueError(f"fit.toml [fit] loss: weight of {name!r} must be a number >= 0, got {wgt!r}")
    if fit.get("method", "adam") not in ("adam", "lm"):
        raise ValueError(f"fit.toml [fit]: method must be 'adam' or 'lm', got {fit.get('method')!r}")
    for name, (lo, hi) in fit.get("bounds", {}).items():
        if not (isinstance(lo, (int, float)) and isinstance(hi, (int, float)) and 0 < lo < hi):
            raise ValueError(f"fit.toml [fit.bounds] {name}: need 0 < lower < upper, got [{lo}, {hi}]")
    for name, v in fit.get("init", {}).items():
        if name not in fit["params"]:
            raise ValueError(f"fit.toml [fit.init] {name}: not among the fitted params {fit['params']}")
        if not (isinstance(v, (int, float)) and v > 0 and math.isfinite(v)):
            raise ValueError(f"fit.toml [fit.init] {name}: start value must be positive, got {v!r}")
    return cfg


def build_problem(fit_dir: Path, cfg: dict):
    """The :class:`FitProblem` and start values that ``fit.toml`` describes."""
    from .fit import FitProblem
    from .targets import load_target

    sc, tg, ft = cfg["scene"], dict(cfg["target"]), cfg["fit"]
    pixels = int(tg.pop("pixels", 48))
    target = load_target(tg, base_dir=fit_dir).centred()
    kw = dict(sc.get("options", {}))
    dim = int(sc.get("dim", 3))
    weights = {k: float(v) for k, v in ft.get("loss", {"l2": 1.0}).items()}
    if {k for k, v in weights.items() if v} <= STAT_LOSSES:
        return _statistics_problem(sc, ft, target, pixels, kw, dim, weights)
    if sc.get("from_target"):
        _stroke_options(kw, target, dim)
    scene = _make(sc, dim, ft, kw)
    # the fitting grid: the target's extent at ``pixels`` columns (square pixels)
    x0, x1, y0, y1 = target.extent
    w = min(pixels, target.density.shape[1])
    h = max(1, int(round(w * (y1 - y0) / (x1 - x0))))
    if dim == 2:  # a 2D scene sees one row: the target's profile along x, averaged over y
        row = target.resampled(target.extent, (h, w)).density.mean(axis=0, keepdims=True)
        image, extent = row, (x0, x1, -0.5, 0.5)
    else:
        image, extent = target.resampled(target.extent, (h, w)).density, target.extent
    start, space = _start_and_space(scene, ft)
    problem = FitProblem(scene=scene, space=space, steps=int(sc.get("steps", 60)), target=np.asarray(image),
                         extent=tuple(extent), loss_weights=dict(ft.get("loss", {"l2": 1.0})),
                         layer=ft.get("layer", "total"), normalise=target.kind != "density",
                         drying=_drying(scene, ft))
    return problem, start, target


def _stroke_options(kw: dict, target, dim: int) -> dict:
    """``from_target``: the stroke preset's geometry from the target
    (:func:`jaxpaint.inverse.targets.stroke_geometry`), for the keywords [scene] ``options``
    does not set: length, width and (3D) angle from the moments; in 3D also the signed bend and
    the dry-brush load where the target shows them clearly (else the preset's defaults: bend
    0.25, full load). With the estimated bend the width is the moments width less the bend's
    spread; the angle points from the stroke's start (the end with the paint) to its end. An
    ``angle`` given in ``options`` keeps the preset's bend and load (they are measured in the
    estimated frame) unless ``options`` gives them too."""
    from .targets import stroke_geometry

    geo = stroke_geometry(target.density, extent=target.extent)
    own_frame = dim == 3 and "angle" not in kw  # bend and load are measured in the estimated frame
    use_bend = own_frame and geo.bend is not None and "bend" not in kw
    kw.setdefault("length", float(geo.length))
    kw.setdefault("width", float(geo.width if use_bend else geo.moments_width))
    if own_frame:
        kw["angle"] = float(geo.angle)
        if use_bend:
            kw["bend"] = float(geo.bend)
        if geo.load is not None:
            kw.setdefault("load", float(geo.load))
    return kw


def _drying(scene, ft: dict):
    """[fit] ``drying`` (Drying fields) for layer "dried": the scene's settings with these changed."""
    table = ft.get("drying")
    if table is None:
        return None
    if ft.get("layer") != "dried":
        raise ValueError('fit.toml [fit]: drying settings need layer = "dried"')
    if not isinstance(table, dict):
        raise ValueError(f"fit.toml [fit]: drying must be a table of Drying settings, got {table!r}")
    from ..scene import DryingSpec

    try:
        return (scene.drying or DryingSpec()).resolve(scene.materials, params=scene.params, **table)
    except TypeError as e:  # a wrong type for a field
        raise ValueError(f"fit.toml [fit] drying: {e}") from None


def _make(sc: dict, dim: int, ft: dict, kw: dict):
    from ..scenes import make_scene
    from .fit import differentiable

    scene = make_scene(sc["preset"], dim=dim, spacing=sc.get("spacing"), dt=sc.get("dt"), fitted=ft["params"], **kw)
    return differentiable(scene)


def _start_and_space(scene, ft: dict):
    from .fit import ParamSpace

    start = {k: float(ft.get("init", {}).get(k, float(scene.params.get(k)))) for k in ft["params"]}
    for k, v in start.items():
        if not v > 0:
            raise ValueError(f"{k}: the preset's value is {v}; give a positive start in [fit.init] "
                             "(parameters are fitted in log space)")
    bounds = {k: tuple(v) for k, v in ft.get("bounds", {}).items()}
    return start, ParamSpace.create(ft["params"], bounds=bounds, around=start)


def _statistics_problem(sc: dict, ft: dict, target, pixels: int, kw: dict, dim: int, weights: dict):
    """A fit on statistics (``loss`` terms ``spectrum``/``edge`` only): the simulated image covers
    the scene's painted square (``scene.view.extent``, else the fluid's extent) at ``pixels``
    columns; the whole target is resampled to the same pixel size and compared through its
    tile-averaged statistics (:mod:`jaxpaint.inverse.losses`), not pixel by pixel."""
    from ..render import image_extent
    from .fit import FitProblem

    if dim != 3:
        raise ValueError("fit.toml: a fit on statistics (spectrum/edge) needs a 3D scene (an image)")
    scene = _make(sc, dim, ft, kw)
    ext = scene.view.extent or image_extent(scene.state, margin=0.0)
    x0, x1, y0, y1 = map(float, ext)
    w = int(pixels)
    px = (x1 - x0) / w
    h = max(2, int(round((y1 - y0) / px)))
    tx0, tx1, ty0, ty1 = target.extent
    shape_t = (max(1, int(round((ty1 - ty0) / px))), max(1, int(round((tx1 - tx0) / px))))
    big = target.resampled(target.extent, shape_t).density
    start, space = _start_and_space(scene, ft)
    problem = FitProblem(scene=scene, space=space, steps=int(sc.get("steps", 40)), target=np.asarray(big),
                         extent=(x0, x0 + w * px, y0, y0 + h * px), loss_weights=weights,
                         layer=ft.get("layer", "total"), image_shape=(h, w), drying=_drying(scene, ft))
    return problem, start, target


def run_fit_dir(fit_dir, out: str | None = None, resume: bool = False, progress: bool = True) -> dict:
    """Run the fit of ``fit_dir`` and write its results; returns the params.json content."""
    from .fit import run_fit

    fit_dir = Path(fit_dir)
    cfg = read_fit_toml(fit_dir)
    out_dir = Path(out) if out else fit_dir / "results"
    t0 = time.perf_counter()
    problem, start, target = build_problem(fit_dir, cfg)
    ft = cfg["fit"]
    res = run_fit(problem, start, int(ft.get("iterations", 30)), lr=float(ft.get("lr", 0.1)),
                  clip=float(ft.get("clip", 1.0)), out_dir=out_dir, resume=resume, starts=int(ft.get("starts", 1)),
                  progress=progress, method=ft.get("method", "adam"))
    return write_results(problem, res, start, target, out_dir, time.perf_counter() - t0)


def write_results(problem, res, start: dict, target, out_dir: Path, wall: float) -> dict:
    """``out_dir/params.json``, ``compare.png`` and ``loss.png`` of a finished fit ``res``."""
    from ..io import write_json

    keys = problem.space.keys
    out = {k: {"value": res.values[k], "std": res.std[k], "start": start[k]} for k in keys}
    out["loss"] = res.loss
    out["iterations"] = res.iterations
    out["correlation"] = {"params": list(keys), "matrix": np.asarray(res.correlation).tolist()}
    out["wall_time_s"] = wall
    out["target"] = {"source": str(target.source), "kind": target.kind, "extent_m": list(target.extent)}
    Path(out_dir).mkdir(parents=True, exist_ok=True)
    write_json(Path(out_dir) / "params.json", out)
    _figures(problem, res, Path(out_dir))
    return out


def _figures(problem, res, out_dir: Path):
    import jax.numpy as jnp
    from ..figures import subplots

    sim = np.asarray(problem.compared(jnp.asarray(res.u)))
    tgt = np.asarray(problem.target)
    if tgt.shape != sim.shape:
        return _figures_statistics(problem, res, out_dir, sim, tgt)
    ext = [v * 1e3 for v in problem.extent]
    two_d = sim.shape[0] == 1
    fig, axs = subplots(1, 3, figsize=(12, 3.6))
    vmax = max(float(tgt.max()), float(sim.max()), 1e-30)
    for ax, img, title in zip(axs, [tgt, sim, sim - tgt], ["target", "fit", "fit − target"]):
        if two_d:
            xs = np.linspace(ext[0], ext[1], img.shape[1])
            ax.plot(xs, img[0])
            ax.set_xlabel("x (mm)")
        else:
            lim = vmax if title != "fit − target" else float(np.abs(img).max()) or 1.0
            cmap = "magma_r" if title != "fit − target" else "RdBu_r"
            im = ax.imshow(img, extent=ext, cmap=cmap, vmin=0 if title != "fit − target" else -lim, vmax=lim)
            fig.colorbar(im, ax=ax, shrink=0.8)
            ax.set_xlabel("x (mm)")
            ax.set_ylabel("y (mm)")
        ax.set_title(title)
    fig.tight_layout()
    fig.savefig(out_dir / "compare.png", dpi=110)
    _loss_figure(res, out_dir)


def _loss_figure(res, out_dir: Path):
    """loss.png: the accepted iterations' loss on a log axis."""
    from ..figures import subplots

    hist = [h for h in res.history if h.get("loss") is not None]
    fig, ax = subplots(figsize=(5, 3.4))
    ax.semilogy([h["iteration"] for h in hist], [h["loss"] for h in hist], "o-", ms=3)
    ax.set_xlabel("iteration")
    ax.set_ylabel("loss")
    fig.tight_layout()
    fig.savefig(out_dir / "loss.png", dpi=110)


def _figures_statistics(problem, res, out_dir: Path, sim: np.ndarray, tgt: np.ndarray):
    """compare.png for a fit on statistics: a target tile, the fit, and the two statistics."""
    from ..figures import subplots

    from .losses import _tiles, edge_bins, radial_spectrum, spectrum_bins, target_statistic, edge_profile

    px = problem.pixel_size
    edges = spectrum_bins(sim.shape, px)
    fc = np.sqrt(edges[:-1] * edges[1:])
    ps = np.asarray(radial_spectrum(sim, px, edges))
    pt = np.asarray(target_statistic("spectrum", tgt, sim.shape, px))
    e_edges = edge_bins(px)
    ec = 0.5 * (e_edges[:-1] + e_edges[1:]) * 1e3
    es = np.asarray(edge_profile(sim, px, e_edges))
    et = np.asarray(target_statistic("edge", tgt, sim.shape, px))
    fig, axs = subplots(1, 4, figsize=(16, 3.8))
    ext = [v * 1e3 for v in problem.extent]
    tile = _tiles(tgt, sim.shape)[0]
    for ax, img, title in zip(axs[:2], [tile, sim], ["target (one tile)", "fit"]):
        im = ax.imshow(img / img.mean(), extent=ext, cmap="magma_r", origin="lower")
        fig.colorbar(im, ax=ax, shrink=0.8, label="density / mean")
        ax.set_title(title)
        ax.set_xlabel("x (mm)")
    axs[2].loglog(fc, pt, "o-", label="target (tile mean)")
    axs[2].loglog(fc, ps, "s-", label="fit")
    axs[2].set_xlabel("frequency (cycles/m)")
    axs[2].set_title("radial power spectrum of d/mean − 1")
    axs[2].legend()
    axs[3].plot(ec, et, "o-", label="target")
    axs[3].plot(ec, es, "s-", label="fit")
    axs[3].set_xlabel("signed distance to the median contour (mm, dark side +)")
    axs[3].set_title("edge profile (d/mean)")
    axs[3].legend()
    fig.tight_layout()
    fig.savefig(out_dir / "compare.png", dpi=100)
    _loss_figure(res, out_dir)
