"""Synthetic fitting scenes: the well-conditioned recovery band for parameter-recovery tests
(issue 5) and the mottled wash for fits on statistics (``fits/wash_*``); registered as
``recovery_band`` and ``mottled_wash`` in :mod:`jaxpaint.scenes.registry`.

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
conserved and only its split between paper and liquid shows how fast the paper drank
(:func:`jaxpaint.inverse.synthetic.recovery_problem` poses that fit).
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np

from ..scene import Scene, View
from . import geometry as geo
from .paint import PAINT_C0, diffusion_substeps, paint_scene

TRUTH = {"paint.diffusivity_weight": 1e-4, "paint.viscosity": 0.1, "paint.capillary_radius": 3e-5}


# a thick, blotting paper (0.8 mm, porosity 0.5): at the truth (K ≈ 5.5e-6 m²/s) it saturates
# after H²/2K ≈ 0.06 s, a fifth of the 100-step fit, so r_c stays visible. Measured: on 0.2 mm
# paper the noisy recovery found r_c at 0.13×, on 0.6 mm at 0.82×; on 1 mm the clean recovery
# found ω_D at 0.66× (2 mm: 0.33×); on 0.8 mm both recoveries pass (tests/test_fit.py)
RECOVERY_PAPER = 8e-4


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
    left = geo.layer(dim, -H, -B, 0.0, dp, dp, *y)
    right = geo.layer(dim, B, H, 0.0, dp, dp, *y)
    paint = geo.layer(dim, -B, B, 0.0, 3 * dp, dp, *y)
    paper = geo.paper(dim, -H - 4 * dp, H + 4 * dp, dp, y[0] and y[0] - 4 * dp, y[1] and y[1] + 4 * dp)
    scene = paint_scene("recovery", dim, dp, dt, {"paint": mat},
                        [(left, "paint", 0.0, 0.0), (right, "paint", 0.0, 0.0), (paint, "paint", PAINT_C0, 0.0)],
                        paper, steps=100, viscosity="explicit", fitted=fitted, paper_thickness=RECOVERY_PAPER)
    return _room_to_fit(scene, mat["diffusivity_weight"])


def recovery_band(dim: int = 2, spacing: float | None = None, dt: float | None = None, full: bool = False,
                  fitted=(), **kw) -> Scene:
    """:func:`recovery_scene` as a registered scene (d_p = 1 mm unless ``spacing``; ``full`` has
    no larger size; ``fitted`` defaults to the keys of :data:`TRUTH`)."""
    return recovery_scene(dim=dim, spacing=spacing or 1e-3, dt=dt, fitted=tuple(fitted) or tuple(TRUTH), **kw)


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
    film = geo.layer(3, -H, H, 0.0, dp, dp, -H, H)
    pts = []
    for _ in range(blobs):
        c = rng.uniform(-0.7 * H, 0.7 * H, 2)
        r = rng.uniform(2.5, 5.0) * dp
        layer = geo.layer(3, -H, H, dp, 3 * dp, dp, -H, H)
        pts.append(layer[np.hypot(layer[:, 0] - c[0], layer[:, 1] - c[1]) <= r])
    paint = np.unique(np.round(np.concatenate(pts) / (0.5 * dp)).astype(np.int64), axis=0) * (0.5 * dp)
    paper = geo.paper(3, -H - 4 * dp, H + 4 * dp, dp, -H - 4 * dp, H + 4 * dp)
    scene = paint_scene("mottled_wash", 3, dp, dt, {"paint": mat},
                        [(film, "paint", 0.0, 0.0), (paint, "paint", PAINT_C0, 0.0)], paper, steps=40,
                        viscosity="explicit", fitted=tuple(fitted) or tuple(TRUTH),
                        view=View(extent=(-H, H, -H, H)))
    return _room_to_fit(scene, mat["diffusivity_weight"])


def _room_to_fit(scene: Scene, diffusivity_weight: float) -> Scene:
    """``scene`` with diffusion sub-steps stable up to 4× the diffusivity weight (m²/s) it
    starts with (a fit visits more; :func:`~jaxpaint.scenes.paint.diffusion_substeps`)."""
    cfg = scene.cfg
    sub = diffusion_substeps(cfg.dt, cfg.support, {"paint": {"diffusivity_weight": 4 * diffusivity_weight}})
    return replace(scene, cfg=replace(cfg, diffusion_substeps=max(sub, cfg.diffusion_substeps)))
