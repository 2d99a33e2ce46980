"""A well-conditioned synthetic fitting scene for parameter-recovery tests (issue 5).

Why not the ``watercolor_stroke`` preset: its solvent is water (μ_v = 10⁻³ Pa·s) under a nearly
inviscid binder, so at d_p = 1 mm the particle motion is barely damped and the final image is a
chaotic function of the parameters (measured: a 100-step 2D image loss that jumps by 100× between
r_c = 0.5 and 0.7 of the truth). Its film carries no pigment, so absorption moves almost no pigment
and a total-density image cannot see r_c. This scene is the same physics in a regime where every
fitted parameter leaves a smooth, monotone mark on the picture:

- one liquid, ``paint`` (a pigmented watercolour medium), viscous enough to flow laminar
  (μ_v = 0.1 Pa·s; spreading speed ∝ 1/μ_v);
- a band of paint (C = 0.3, three layers, the bottom one touching the paper) in a clear film of the
  same liquid (one layer, C = 0): pigment diffuses sideways into the film at rate ω_D;
- absorbent paper with a wide absorbed-fraction window (w = l_abs = d_p) so that at the rollout's
  end the contact layer is partly absorbed over a factor-4 range of r_c (a(t) smooth in K ∝ r_c/μ_v).

:func:`recovery_scene` returns the scene; observe it with ``layer="layers"`` (deposited and wet
pigment as two channels, :class:`jaxpaint.inverse.fit.FitProblem`), since the total pigment is
conserved and only its split between paper and liquid shows how fast the paper drank.
"""

from __future__ import annotations

import math
from dataclasses import replace

import jax
import numpy as np

from ..paint_scenes import PAINT_C0, _diffusion_substeps, _layer, _paper, paint_scene
from ..scene import Scene

TRUTH = {"paint.diffusivity_weight": 1e-4, "paint.viscosity": 0.1, "paint.capillary_radius": 3e-5}


def recovery_scene(dim: int = 2, spacing: float = 1e-3, dt: float | None = None, band: int = 12, half: int = 14,
                   values: dict[str, float] | None = None, fitted=tuple(TRUTH)) -> Scene:
    """The scene described in the module docstring (2D x–z slice, or 3D with a y extent of 6 d_p).

    ``band`` and ``half`` are the paint band's width and the film's half width in spacings;
    ``values`` override :data:`TRUTH` (keys ``paint.PARAM``).
    """
    dp = spacing
    dt = dt or 0.25 * dp / math.sqrt(9.81 * 8 * dp)
    vals = dict(TRUTH, **(values or {}))
    mat = {"viscosity": 0.1, "diffusivity_weight": 1e-4, "capillary_radius": 3e-5, "surface_tension": 0.07275}
    for k, v in vals.items():
        name, param = k.split(".", 1)
        if name != "paint":
            raise ValueError(f"{k}: the recovery scene has one material, 'paint'")
        mat[param] = float(v)
    H, B = half * dp, band * dp / 2
    y = (-3 * dp, 3 * dp) if dim == 3 else (None, None)
    left = _layer(dim, -H, -B, 0.0, dp, dp, *y)
    right = _layer(dim, B, H, 0.0, dp, dp, *y)
    paint = _layer(dim, -B, B, 0.0, 3 * dp, dp, *y)
    paper = _paper(dim, -H - 4 * dp, H + 4 * dp, dp, y[0] and y[0] - 4 * dp, y[1] and y[1] + 4 * dp)
    scene = paint_scene("recovery", dim, dp, dt, {"paint": mat},
                        [(left, "paint", 0.0, 0.0), (right, "paint", 0.0, 0.0), (paint, "paint", PAINT_C0, 0.0)],
                        paper, steps=100, viscosity="explicit", fitted=fitted, absorb_width=dp)
    # diffusion sub-steps stable up to 4× the diffusivity the scene starts with (a fit visits more)
    sub = _diffusion_substeps(dt, 2 * dp, {"paint": {"diffusivity_weight": 4 * mat["diffusivity_weight"]}})
    return replace(scene, cfg=replace(scene.cfg, diffusion_substeps=max(sub, scene.cfg.diffusion_substeps)))




def blur_and_noise(target: np.ndarray, noise: float = 0.0, blur: bool = False, seed: int = 0,
                   rows: int = 1) -> np.ndarray:
    """A degraded copy of ``target``: each row blurred by [¼, ½, ¼] (``blur``), then Gaussian
    noise of standard deviation ``noise`` × max(target) added to every pixel (seeded).

    ``rows`` > 1 treats a one-row (2D-scene) target as the profile of a band photographed over
    ``rows`` pixel rows: noise is drawn for each of the rows × W pixels and the rows averaged, as
    :func:`jaxpaint.inverse.fitdir.build_problem` averages a photo over y for a 2D scene (the
    profile's noise is then ``noise``/√rows).
    """
    t = np.asarray(target, np.float64)
    if blur:
        k = np.array([0.25, 0.5, 0.25])
        t = np.apply_along_axis(lambda r: np.convolve(r, k, mode="same"), 1, t)
    if noise:
        rng = np.random.default_rng(seed)
        scale = noise * float(np.max(np.asarray(target)))
        t = t + scale * rng.standard_normal((rows,) + t.shape).mean(axis=0)
    return t


def recovery_problem(keys=tuple(TRUTH), steps: int = 100, pixels: int = 64, noise: float = 0.0, blur: bool = False,
                     seed: int = 0, rows: int = 1, start: dict[str, float] | None = None, layer: str = "layers",
                     scene=None):
    """A :class:`~jaxpaint.inverse.fit.FitProblem` on :func:`recovery_scene` whose target is the
    scene's own image at :data:`TRUTH` (rendered by the problem's observation, so with the same
    neighbour capacities), optionally blurred and noisy (:func:`blur_and_noise`). Bounds are
    [start/100, start·100] around ``start`` (default :data:`TRUTH`). ``scene``: a differentiable
    recovery scene already :func:`~jaxpaint.inverse.fit.sized_for` ``steps`` (built when None).
    Returns (problem, truth)."""
    from ..render import image_extent
    from .fit import FitProblem, ParamSpace, differentiable

    from .fit import sized_for

    keys = tuple(keys)
    scene = sized_for(differentiable(recovery_scene()), steps) if scene is None else scene
    ext = image_extent(scene.state, margin=4 * scene.cfg.spacing)
    truth = {k: float(scene.params.get(k)) for k in keys}
    space = ParamSpace.create(keys, around=dict(truth, **(start or {})))
    rows = 2 if layer == "layers" else 1
    problem = FitProblem(scene=scene, space=space, steps=steps, target=np.zeros((rows, pixels)), extent=ext,
                         layer=layer, size_lists=False)
    clean = np.asarray(problem.jitted("observe")(jax.numpy.asarray(space.coords([truth[k] for k in keys]))))
    problem.target = blur_and_noise(clean, noise, blur, seed, rows)
    return problem, truth


def wash_scene(dim: int = 3, spacing: float | None = None, dt: float | None = None, full: bool = False,
               fitted=(), half: int = 12, blobs: int = 7, seed: int = 0, **kw) -> Scene:
    """A wet-in-wet watercolour wash for fitting on statistics (``fits/wash_*``): a square of
    paper (2·``half`` spacings a side) under a clear film of one liquid, ``paint`` (one layer),
    with ``blobs`` discs of pigmented paint (C = 0.3, two layers, radii 2.5–5 d_p, seeded)
    dropped in. Flow, diffusion and absorption turn the discs into a mottled wash whose
    density spectrum and edge profiles the fit compares with a scan. 3D only (an image needs
    two dimensions); d_p = 2 mm by default. ``kw``: material values ``viscosity``,
    ``diffusivity_weight``, ``capillary_radius`` of ``paint``."""
    if dim != 3:
        raise ValueError("the wash scene is 3D (its statistics need an image)")
    dp = spacing or 2e-3
    dt = dt or 0.25 * dp / math.sqrt(9.81 * 8 * dp)
    mat = {"viscosity": 0.1, "diffusivity_weight": 3e-5, "capillary_radius": 3e-5, "surface_tension": 0.07275}
    for k in list(kw):
        if k in mat:
            mat[k] = float(kw.pop(k))
    if kw:
        raise ValueError(f"wash scene: unknown option(s) {sorted(kw)}")
    H = half * dp
    rng = np.random.default_rng(seed)
    film = _layer(3, -H, H, 0.0, dp, dp, -H, H)
    pts = []
    for _ in range(blobs):
        c = rng.uniform(-0.7 * H, 0.7 * H, 2)
        r = rng.uniform(2.5, 5.0) * dp
        layer = _layer(3, -H, H, dp, 3 * dp, dp, -H, H)
        pts.append(layer[np.hypot(layer[:, 0] - c[0], layer[:, 1] - c[1]) <= r])
    paint = np.unique(np.round(np.concatenate(pts) / (0.5 * dp)).astype(np.int64), axis=0) * (0.5 * dp)
    paper = _paper(3, -H - 4 * dp, H + 4 * dp, dp, -H - 4 * dp, H + 4 * dp)
    scene = paint_scene("mottled_wash", 3, dp, dt, {"paint": mat},
                        [(film, "paint", 0.0, 0.0), (paint, "paint", PAINT_C0, 0.0)], paper, steps=40,
                        viscosity="explicit", fitted=tuple(fitted) or tuple(TRUTH), absorb_width=dp,
                        info={"extent": [-H, H, -H, H]})
    sub = _diffusion_substeps(dt, 2 * dp, {"paint": {"diffusivity_weight": 4 * mat["diffusivity_weight"]}})
    return replace(scene, cfg=replace(scene.cfg, diffusion_substeps=max(sub, scene.cfg.diffusion_substeps)))


# scenes that ``fit.toml`` may name besides the presets of jaxpaint.scenes
FIT_SCENES = {"mottled_wash": wash_scene,
              "recovery_band": lambda dim=2, spacing=None, dt=None, full=False, fitted=(), **kw:
              recovery_scene(dim=dim, spacing=spacing or 1e-3, dt=dt, fitted=tuple(fitted) or tuple(TRUTH), **kw)}


__all__ = ["TRUTH", "recovery_scene", "recovery_problem", "blur_and_noise", "wash_scene", "FIT_SCENES"]
