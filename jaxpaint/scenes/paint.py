"""Paint presets: watercolour drops and strokes on absorbent paper, and the paper's scenes
(Pollock pour, flower, CASA logo drops, viscoelastic comparison) with Table 1 values, and
:func:`paint_scene`, which assembles any paint scene from blocks of particles and a paper.

Geometry is laid on the fluid lattice (:mod:`jaxpaint.scenes.geometry`): paper is two layers
of boundary particles whose top layer sits half a spacing below z = 0, fluid particles start
at z = (k + 1/2) d_p. In 2D the scene is an x–z slice, in 3D the paper is the x–y plane. Which
physics stages compile is derived from the materials (:func:`features_for`); a parameter named
in ``fitted`` keeps its stage even if its value is zero (docs/design.md decision 3).
:mod:`jaxpaint.scenes.registry` lists the presets by name.
"""

from __future__ import annotations

import math
from dataclasses import replace
from typing import Iterable, Mapping, Sequence

import numpy as np

from ..colour import Paper, pigment_key
from ..config import Features, SimConfig, free_fall_speed_limit
from ..params import PARAMS, Materials
from ..physics.diffusion import substep_bound, substeps_for
from ..physics.wicking import substep_bound as wicking_bound
from ..physics.wicking import wicking_diffusivity
from ..scene import DryingSpec, Scene, View, build_scene
from . import geometry as geo

# docs/model.md §8 Table 1 (flags resolved as docs/model.md says) and proposed defaults
TABLE1 = {
    "pollock_binder": {"viscosity": 80.0, "elasticity": 1000.0, "diffusivity_weight": 0.001,
                       "capillary_radius": 0.0, "surface_tension": 0.028},
    "flower_binder": {"viscosity": 10.0, "elasticity": 0.0, "diffusivity_weight": 0.038,
                      "capillary_radius": 0.0, "surface_tension": 0.028},
    "flower_solvent": {"viscosity": 5.0, "elasticity": 0.0, "diffusivity_weight": 0.05,
                       "capillary_radius": 2.5e-5, "surface_tension": 0.07275},
    "casa_binder": {"viscosity": 40.0, "elasticity": 0.0, "diffusivity_weight": 0.002,
                    "capillary_radius": 0.0, "surface_tension": 0.028},
    "casa_solvent": {"viscosity": 5.0, "elasticity": 0.0, "diffusivity_weight": 0.01,
                     "capillary_radius": 2.5e-4, "surface_tension": 0.07275},
}
PAINT_C0 = 0.3  # pigment mass fraction of paint (docs/model.md §8 proposed default)
# watercolour dries after the SPH phase (jaxpaint.film.drying): gum-arabic binder and water
# both evaporate; Stokes settling of ~0.3 µm pigment grains, which granulate in the paper's
# valleys (jaxpaint.render.drying_for)
WATERCOLOUR_DRYING = DryingSpec.of(volatile=("binder", "solvent"), settling_velocity=2e-7, granulation=0.7)
# what the pictures show under the paint (docs/model.md §9.3): the watercolour presets lie on
# cold-pressed paper (View's default Paper(), 0.7 mm grain); the acrylic scenes on primed
# canvas, its weave 3 mm apart (a coarse canvas, three times a cotton duck's 1 mm), and the
# paper's large flower and CASA scenes on a coarse-grained paper (3 mm, four times a real
# sheet's), so that the texture shows at these scenes' 5–10 mm particle scale and default image
# size (a finer grain fades below two pixels)
ACRYLIC_CANVAS = Paper("canvas", grain=3e-3)
COARSE_PAPER = Paper("watercolour", grain=3e-3)


# the pigment of paint whose block and material name none (the library's first default colour)
DEFAULT_PIGMENT = "ultramarine blue"


def pigment_columns(blocks: Sequence, materials: Iterable[str], pigments: Mapping[str, str] | None = None
                    ) -> tuple[tuple[str, ...], list[int]]:
    """The library names of a scene's pigment columns and each block's column.

    A block ``(positions, material, C, velocity[, pigment])`` is coloured by ``pigments[material]``
    when the caller names one (a scene file, ``make_scene(..., pigments=)``, ``--set
    MATERIAL.pigment=``), else by its own fifth entry (the preset's choice), else by
    :data:`DEFAULT_PIGMENT`. The columns are the distinct pigments of the blocks holding pigment
    (C > 0), in order of first appearance (one column of :data:`DEFAULT_PIGMENT` if none does);
    a block with C = 0 gets column 0 (it adds nothing to it). Names are checked against the
    library (:func:`jaxpaint.colour.pigment_key`), and a named material must exist and hold
    pigment: each a ValueError naming it."""
    names = list(materials)
    chosen = {}
    for mat, pig in (pigments or {}).items():
        if mat not in names:
            raise ValueError(f"pigment for unknown material {mat!r}; the scene's materials: {', '.join(names)}")
        try:
            chosen[mat] = pigment_key(pig)
        except (ValueError, TypeError) as e:
            raise ValueError(f"{mat}.pigment: {e}") from None
        if not any(b[1] == mat and float(b[2]) > 0 for b in blocks):
            raise ValueError(f"{mat}.pigment = {pig!r}: {mat!r} holds no pigment in this scene (pigment mass "
                             "fraction 0), so its colour would not show")
    per_block = [chosen.get(b[1]) or pigment_key(b[4] if len(b) > 4 and b[4] else DEFAULT_PIGMENT) for b in blocks]
    columns = list(dict.fromkeys(p for p, b in zip(per_block, blocks) if float(b[2]) > 0)) or [DEFAULT_PIGMENT]
    return tuple(columns), [columns.index(p) if p in columns else 0 for p in per_block]


def water(**kw) -> dict[str, float]:
    """Water as a solvent (μ_v = 10⁻³ Pa s, γ_s = 0.07275 N/m, a little diffusivity and capillary
    radius), with ``kw`` replacing values."""
    return {"viscosity": 1e-3, "diffusivity_weight": 1e-6, "capillary_radius": 1e-7,
            "surface_tension": 0.07275, **kw}


# the material tables of the presets (name -> parameter values), read by the builders and, for
# the names known before a build, by jaxpaint.scenes.registry
WATERCOLOUR_MATERIALS = {"binder": {"viscosity": 0.05, "diffusivity_weight": 2e-7, "capillary_radius": 0.0,
                                    "surface_tension": 0.028},
                         "solvent": water()}
POLLOCK_MATERIALS = {"binder": TABLE1["pollock_binder"]}
FLOWER_MATERIALS = {"binder": TABLE1["flower_binder"], "solvent": TABLE1["flower_solvent"]}
CASA_MATERIALS = {"binder": TABLE1["casa_binder"], "solvent": TABLE1["casa_solvent"]}
VISCOELASTIC_MATERIALS = {
    "elastic_paint": {"viscosity": 5.0, "elasticity": 1000.0, "yield_point": 0.5, "plastic_decay": 1.0},
    "viscous_paint": {"viscosity": 5.0, "elasticity": 0.0},
    "plain_paint": {"viscosity": 0.05, "elasticity": 0.0},
}


# the presets' pigments (jaxpaint.colour library names): what each paint is coloured with unless
# the caller names another for its material (make_scene(..., pigments={"binder": "burnt sienna"}))
PRESET_PIGMENTS = {
    "watercolor_drop": "phthalo blue",
    "watercolor_stroke": "burnt sienna",
    "watercolor_wash": "quinacridone rose",
    "pollock_pour": ("black", "cadmium red"),  # the rope, and its last quarter (3D) / one side of the stream (2D)
    "flower": ("quinacridone rose", "hansa yellow"),  # 3D: rose petals round a yellow centre
    "logo_drop": ("cadmium red", "hansa yellow", "phthalo blue", "phthalo green"),  # one per drop
    "viscoelastic_compare": {"elastic_paint": "cadmium red", "viscous_paint": "ultramarine blue",
                             "plain_paint": "hansa yellow"},
}


def features_for(materials: Mapping[str, Mapping[str, float]], n_pigments: int, has_paper: bool,
                 viscosity: str, fitted: Iterable[str] = (), surface_forces: bool = False) -> Features:
    """The stages a scene needs: elastic if any elasticity > 0, absorption if any capillary
    radius > 0 and there is paper (with wicking in the paper's pores), diffusion if there is
    pigment and any diffusivity > 0, surface tension and adhesion (:mod:`jaxpaint.physics.surface_tension`) only if
    ``surface_forces`` and any surface tension > 0 (opt-in: off in every preset).
    ``fitted`` (``"MATERIAL.PARAM"`` keys) forces the stage of each fitted parameter on."""
    fitted = {k.split(".", 1)[-1] for k in fitted}

    def any_positive(name):
        return any(float(m.get(name, PARAMS[name].default)) > 0 for m in materials.values())

    elastic = any_positive("elasticity") or bool(fitted & {"elasticity", "yield_point", "plastic_decay"})
    absorption = has_paper and (any_positive("capillary_radius") or
                                bool(fitted & {"capillary_radius", "surface_tension", "contact_angle"}))
    diffusion = n_pigments > 0 and (any_positive("diffusivity_weight") or "diffusivity_weight" in fitted)
    surface = bool(surface_forces) and any_positive("surface_tension")
    return Features(viscosity=viscosity, elastic=elastic, diffusion=diffusion, absorption=absorption,
                    surface_tension=surface, wicking=absorption, n_pigments=n_pigments)


def diffusion_substeps(dt: float, support: float, materials: Mapping[str, Mapping[str, float]],
                       curvature_coeff: float = 1.0, kappa_max: float = 3.0) -> int:
    """Sub-steps of the explicit pigment diffusion (Eq. 7) per time step ``dt`` (s): the
    smallest count n with dt / n ≤ 0.1 h² / (ω_D (1 + c_κ κ̂_max)) (docs/model.md §4), h =
    ``support`` (m), ω_D the largest ``diffusivity_weight`` of ``materials`` (m²/s), c_κ =
    ``curvature_coeff`` and κ̂_max = ``kappa_max`` the largest normalised curvature; 1 without
    diffusion."""
    w = max(float(m.get("diffusivity_weight", 0.0)) for m in materials.values())
    return substeps_for(dt, substep_bound(support, w, curvature_coeff, kappa_max))


def wicking_substeps(dt: float, dp: float, dim: int, params: Materials) -> int:
    """Sub-steps of the explicit wicking exchange (Eq. 9f) per time step ``dt`` (s) at the
    materials ``params``: Δt / n within 0.25 d_p² / ((dim − 1) D_w) (docs/model.md §5.2)."""
    d = float(np.max(np.asarray(wicking_diffusivity(params.capillary_radius, params.surface_tension,
                                                    params.contact_angle, params.viscosity))))
    return substeps_for(dt, wicking_bound(dp, dim, d))


def paint_scene(name: str, dim: int, dp: float, dt: float, materials: Mapping[str, Mapping[str, float]],
                blocks: list, paper_x: np.ndarray | None, steps: int, viscosity: str = "implicit",
                fitted: Iterable[str] = (), drying: DryingSpec | None = None, view: View | None = None,
                absorbent: bool = True, rim: bool = True, walls: np.ndarray | None = None,
                surface_forces: bool = False, pigments: Mapping[str, str] | None = None, **cfg_kw) -> Scene:
    """Assemble a paint scene from ``blocks`` = [(positions, material name, pigment C, velocity[,
    pigment name])] (m, -, mass fraction, m/s, a :mod:`jaxpaint.colour` library name) of
    ``materials`` (name -> parameter values), coloured as :func:`pigment_columns` says
    (``pigments``: material -> pigment name, replacing the blocks' own), on the sheet
    ``paper_x`` (:func:`~jaxpaint.scenes.geometry.paper`; ``absorbent`` False makes it a plate
    that drinks nothing) in a rim 8 spacings high (``rim``), with extra non-absorbing ``walls``
    (e.g. a tank); ``surface_forces`` switches surface tension and adhesion on. The stages
    follow the materials (:func:`features_for`), the diffusion
    sub-steps :func:`diffusion_substeps`; the speed limit is 10 × (initial + free-fall speed from
    the top) unless ``cfg_kw`` gives one."""
    names = list(materials)
    x = np.concatenate([b[0] for b in blocks])
    mat = np.concatenate([np.full(len(b[0]), names.index(b[1]), np.int32) for b in blocks])
    colours, column = pigment_columns(blocks, names, pigments)
    pig = np.concatenate([np.tile(np.eye(len(colours))[c] * b[2], (len(b[0]), 1)) for b, c in zip(blocks, column)])
    v = np.concatenate([np.broadcast_to(np.asarray(b[3], float), b[0].shape) for b in blocks])
    has_paper = paper_x is not None and len(paper_x) > 0
    has_walls = walls is not None and len(walls) > 0
    feats = features_for(materials, len(colours), has_paper and absorbent, viscosity, fitted, surface_forces)
    substeps = diffusion_substeps(dt, 2 * dp, materials) if feats.diffusion else 1
    # loud failure on a blow-up: speed limit 10 x (initial + free-fall speed from the top)
    if "speed_limit" not in cfg_kw:
        floor = (float(np.min(np.asarray(paper_x)[:, -1])) if has_paper else
                 float(np.min(np.asarray(walls)[:, -1])) if has_walls else float(x[:, -1].min()))
        cfg_kw["speed_limit"] = free_fall_speed_limit(float(np.max(np.linalg.norm(v, axis=1), initial=0.0)),
                                                      max(float(x[:, -1].max()) - floor, dp))
    params = Materials.create(materials)
    if feats.wicking and "wicking_substeps" not in cfg_kw:
        cfg_kw["wicking_substeps"] = wicking_substeps(dt, dp, dim, params)
    cfg = SimConfig(dim=dim, spacing=dp, dt=dt, features=feats, diffusion_substeps=substeps, **cfg_kw)
    parts, drinks = [], []
    if has_paper:
        parts.append(np.asarray(paper_x))
        drinks.append(np.full(len(paper_x), bool(absorbent)))
        if rim:
            parts.append(geo.rim(np.asarray(paper_x), dp, height_layers=8))
    if has_walls:
        parts.append(np.asarray(walls))
    drinks += [np.zeros(len(b), bool) for b in parts[len(drinks):]]
    boundary = np.concatenate(parts) if parts else None
    paper = np.concatenate(drinks) if parts else None
    return build_scene(name, cfg, params, x, mat, boundary_x=boundary, paper=paper, pigment=pig, v=v,
                       default_steps=steps, drying=drying, view=replace(view or View(), pigments=colours))


def _binder_in_solvent(name: str, dim: int, dp: float, dt: float, materials, half: float, depth: float,
                       binder: list[np.ndarray], steps: int, pigment: str | Sequence[str] = DEFAULT_PIGMENT,
                       **kw) -> Scene:
    """Shapes of binder paint (pigment C0, of the library pigment ``pigment``, or one name per
    shape) in a solvent layer ``depth`` (m) deep over the square (band in 2D) of half-width
    ``half`` (m), on absorbent paper 4 spacings wider on every side."""
    y = (-half, half) if dim == 3 else (None, None)
    film = geo.layer(dim, -half, half, 0.0, depth, dp, *y)
    paper = geo.paper(dim, -half - 4 * dp, half + 4 * dp, dp, y[0] and y[0] - 4 * dp, y[1] and y[1] + 4 * dp)
    colours = [pigment] * len(binder) if isinstance(pigment, str) else list(pigment)
    blocks = [(film, "solvent", 0.0, 0.0)] + [(b, "binder", PAINT_C0, 0.0, c) for b, c in zip(binder, colours)]
    return paint_scene(name, dim, dp, dt, materials, blocks, paper, steps=steps, **kw)


def watercolor_drop(dim: int = 2, spacing: float | None = None, dt: float | None = None, full: bool = False,
                    fitted: Iterable[str] = (), **kw) -> Scene:
    """A drop of watercolour paint (binder + pigment, C0 = 0.3) resting on a thin solvent film
    (two particle layers) on absorbent paper; physical scale, d_p = 1 mm (0.5 mm full)."""
    dp = spacing or (0.5e-3 if full else 1e-3)
    dt = dt or 0.25 * dp / math.sqrt(9.81 * 8 * dp)
    half = (20 if dim == 2 else 10) * dp
    r = 4 * dp
    centre = (0.0, 2 * dp + r) if dim == 2 else (0.0, 0.0, 2 * dp + r)
    return _binder_in_solvent("watercolor_drop", dim, dp, dt, WATERCOLOUR_MATERIALS, half, 2 * dp,
                              [geo.ball(dim, centre, r, dp)], int(round(0.3 / dt)),
                              pigment=PRESET_PIGMENTS["watercolor_drop"], viscosity="explicit",
                              fitted=fitted, drying=WATERCOLOUR_DRYING,
                              view=View(extent=(-half - 4 * dp, half + 4 * dp) * (1 if dim == 2 else 2)), **kw)


def watercolor_stroke(dim: int = 2, spacing: float | None = None, dt: float | None = None, full: bool = False,
                      fitted: Iterable[str] = (), width: float | None = None, length: float | None = None,
                      load: float = 1.0, angle: float = 0.0, bend: float = 0.25, **kw) -> Scene:
    """A brush stroke of paint (two layers thick) laid along a gently curved path on wet paper
    (one solvent layer); docs/model.md §10b. In 2D the stroke is its centre-line section. In 3D the
    stroke of ``length`` × ``width`` (m) bends sideways by ``bend`` × width and is turned by
    ``angle`` (rad, counter-clockwise from x) about its centre; ``load`` < 1 leaves the tail dry."""
    dp = spacing or (0.5e-3 if full else 1e-3)
    dt = dt or 0.25 * dp / math.sqrt(9.81 * 8 * dp)
    L = length or 30 * dp
    w = width or 8 * dp
    half = max(L, w) / 2 + 8 * dp
    y = (-half, half) if dim == 3 and (angle or w > L / 2) else ((-half / 2, half / 2) if dim == 3 else (None, None))
    film = geo.layer(dim, -half, half, 0.0, dp, dp, *y)
    if dim == 2:
        stroke = geo.layer(2, -L / 2, L / 2, dp, 3 * dp, dp)
    else:
        raw = geo.layer(3, -L / 2, L / 2, dp, 3 * dp, dp, -w / 2, w / 2)
        along = raw[:, 0].copy()
        # gentle bend: an arc of sagitta bend × w, symmetric about the stroke's middle (even in
        # x, so the principal axis stays along x and ``angle`` is the principal-axis angle; an
        # odd offset would shear the stroke and turn its axis), less its mean (centroid kept)
        raw[:, 1] += bend * w * (np.cos(np.pi * along / L) - 2.0 / np.pi)
        c, sn = math.cos(angle), math.sin(angle)
        raw[:, :2] = raw[:, :2] @ np.array([[c, sn], [-sn, c]])
        stroke = raw
    keep = np.ones(len(stroke), bool)
    if load < 1.0:  # dry brush: drop paint where the load has run out along the stroke
        s = stroke[:, 0] if dim == 2 else along  # arc length along the stroke, before the turn
        keep = (s - s.min()) / L <= load
    paper = geo.paper(dim, -half - 4 * dp, half + 4 * dp, dp, y[0] and y[0] - 4 * dp, y[1] and y[1] + 4 * dp)
    return paint_scene("watercolor_stroke", dim, dp, dt, WATERCOLOUR_MATERIALS,
                       [(film, "solvent", 0.0, 0.0),
                        (stroke[keep], "binder", PAINT_C0, 0.0, PRESET_PIGMENTS["watercolor_stroke"])], paper,
                       steps=int(round(0.3 / dt)), viscosity="explicit", fitted=fitted,
                       drying=WATERCOLOUR_DRYING, **kw)


def watercolor_wash(dim: int = 2, spacing: float | None = None, dt: float | None = None, full: bool = False,
                    fitted: Iterable[str] = (), **kw) -> Scene:
    """A wash of watercolour paint (binder + pigment, C0 = 0.3, two layers thick) laid on *dry*
    absorbent paper in an irregular patch, the union of three overlapping discs (in 2D a band),
    so that its edge is a contact line the paper pins. After the SPH phase the film dries
    (:mod:`jaxpaint.film.drying`): pigment carried to the pinned edge darkens it.
    d_p = 1 mm (0.5 mm full)."""
    dp = spacing or (0.5e-3 if full else 1e-3)
    dt = dt or 0.25 * dp / math.sqrt(9.81 * 8 * dp)
    if dim == 2:
        half = 24 * dp
        wash = geo.layer(2, -14 * dp, 14 * dp, 0.0, 2 * dp, dp)
    else:
        half = 20 * dp
        slab = geo.layer(3, -half, half, 0.0, 2 * dp, dp, -half, half)
        lobes = [((-5 * dp, -3 * dp), 9 * dp), ((6 * dp, 2 * dp), 8 * dp), ((-1 * dp, 8 * dp), 6 * dp)]
        inside = np.zeros(len(slab), bool)
        for (cx, cy), rad in lobes:
            inside |= np.hypot(slab[:, 0] - cx, slab[:, 1] - cy) <= rad
        wash = slab[inside]
    y = (-half - 4 * dp, half + 4 * dp) if dim == 3 else (None, None)
    paper = geo.paper(dim, -half - 4 * dp, half + 4 * dp, dp, *y)
    return paint_scene("watercolor_wash", dim, dp, dt, WATERCOLOUR_MATERIALS,
                       [(wash, "binder", PAINT_C0, 0.0, PRESET_PIGMENTS["watercolor_wash"])], paper,
                       steps=int(round(0.3 / dt)), viscosity="explicit", fitted=fitted,
                       drying=WATERCOLOUR_DRYING, **kw)


def pollock_pour(dim: int = 2, spacing: float | None = None, dt: float | None = None, full: bool = False,
                 fitted: Iterable[str] = (), **kw) -> Scene:
    """The Pollock pour from a moving nozzle: :func:`jaxpaint.scenes.pour.pollock_pour` (docs/model.md §10c)."""
    from .pour import pollock_pour as pour

    return pour(dim=dim, spacing=spacing, dt=dt, full=full, fitted=fitted, **kw)


def _flower_patch(dp: float, n_petals: int, length: float, width: float, inner: float, centre: float,
                  margin: float) -> tuple[np.ndarray, np.ndarray]:
    """The 3D flower's lattice patch on the paper (one layer, z from 0 to d_p): positions and
    the part each particle belongs to (k ≥ 0: petal k, −1: the centre disc, −2: a petal's solvent
    halo). Petal k is an ellipse of semi-axes ``length``/2 (radial) × ``width``/2 (m) whose inner
    tip is ``inner`` (m) from the flower's centre, at angle 2πk/n from x, in a halo ``margin``
    (m) wide; the centre disc has radius ``centre`` (m)."""
    a, b = length / 2, width / 2
    n = int(math.ceil((inner + length + margin) / dp))
    box = geo.layer(3, -n * dp, n * dp, 0.0, dp, dp, -n * dp, n * dp)
    x, y = box[:, 0], box[:, 1]
    owner = np.full(len(box), -3)
    for k in range(n_petals):
        ang = 2 * math.pi * k / n_petals
        c, s = math.cos(ang), math.sin(ang)
        along, across = x * c + y * s - (inner + a), -x * s + y * c
        owner[((along / (a + margin)) ** 2 + (across / (b + margin)) ** 2 <= 1.0) & (owner == -3)] = -2
        owner[(along / a) ** 2 + (across / b) ** 2 <= 1.0] = k
    owner[np.hypot(x, y) <= centre] = -1
    keep = owner > -3
    return box[keep], owner[keep]


def flower(dim: int = 2, spacing: float | None = None, dt: float | None = None, full: bool = False,
           fitted: Iterable[str] = (), **kw) -> Scene:
    """The paper's flower (Fig. 7): petals of binder paint in solvent on absorbent paper, Table 1
    values (binder μ_v 10, ω_D 0.038; solvent μ_v 5, ω_D 0.05, r_c 2.5e-5 m, γ_s 0.07275).

    In 3D (d_p = 1 cm; 0.5 cm ``full``, the same flower finer) five elongated petals of
    quinacridone rose (ellipses 12 × 4 cm, their inner tips 6 cm from the centre) radiate around
    a centre disc of hansa yellow (radius 2.5 cm), each painted into a wet halo of solvent 1 cm
    wide (wet in wet),
    with dry paper between the petals and around the centre; paint and halo are one layer thick
    (two layers ran out under their weight and filled the gaps; one layer still spreads by about
    one spacing in the run). With Table 1's ω_D ≈ 0.04–0.05 m²/s pigment diffuses √(2 ω_D t) ≈
    0.3 m in the run's 1 s (docs/model.md Eq. 7): any liquid joining two parts mixes their
    pigment, and a solvent layer under the petals (the earlier preset) carried it across the whole
    sheet, a uniform square. The dry gaps keep each petal's pigment in the petal and its halo.
    In 2D (an x–z section) three drops of binder sink into a solvent layer 2 d_p deep."""
    dp = spacing or ((2.5e-3 if full else 5e-3) * (1 if dim == 2 else 2))
    dt = dt or 2e-3
    rose, yellow = PRESET_PIGMENTS["flower"]
    if dim == 3:
        u = 1e-2  # the flower's size is set in units of the default spacing, so --full refines it
        x, owner = _flower_patch(dp, 5, length=12 * u, width=4 * u, inner=6 * u, centre=2.5 * u, margin=u)
        half = float(np.abs(x[:, :2]).max()) + 4.5 * dp
        paper = geo.paper(3, -half, half, dp, -half, half)
        blocks = [(x[owner == -2], "solvent", 0.0, 0.0), (x[owner >= 0], "binder", PAINT_C0, 0.0, rose),
                  (x[owner == -1], "binder", PAINT_C0, 0.0, yellow)]
        return paint_scene("flower", dim, dp, dt, FLOWER_MATERIALS, blocks, paper, steps=int(round(1.0 / dt)),
                           viscosity="implicit", fitted=fitted, view=View(paper=COARSE_PAPER), **kw)
    half = 24 * dp
    petals = []
    for k in range(3):
        petals.append(geo.ball(dim, ((k - 1) * 12 * dp, 2 * dp + 3 * dp), 3 * dp, dp))
    return _binder_in_solvent("flower", dim, dp, dt, FLOWER_MATERIALS, half, 2 * dp, petals, int(round(1.0 / dt)),
                              pigment=[yellow if k % 2 else rose for k in range(3)],
                              viscosity="implicit", fitted=fitted, view=View(paper=COARSE_PAPER), **kw)


# the 3D CASA drops: bottoms this high above the pool (m); falling freely they land
# √(2 h / g) ≈ 0.06, 0.12, 0.17 and 0.22 s after the start, one after another
CASA_DROP_HEIGHTS = (0.02, 0.07, 0.14, 0.23)


def logo_drop(dim: int = 2, spacing: float | None = None, dt: float | None = None, full: bool = False,
              fitted: Iterable[str] = (), **kw) -> Scene:
    """The paper's CASA scene (Fig. 8): drops of viscous paint (binder μ_v 40, ω_D 0.002) falling
    one after another into a solvent pool (μ_v 5, ω_D 0.01, r_c 2.5e-4 m) on paper.

    In 3D (d_p = 5 mm; 2.5 mm ``full``, the same scene finer) four round drops of radius 2 cm
    (4 d_p, spheres of 280 particles, where 2.5 d_p read as cubes), one pigment each, hang in a
    row 10 cm apart with their bottoms :data:`CASA_DROP_HEIGHTS` above a pool one layer deep
    (40 × 12 cm) and land one after another at separate spots. In 2D (an x–z section, d_p = 5 mm) four discs of radius
    2.5 d_p fall into a pool 4 d_p deep."""
    if dim == 3:
        dp = spacing or (2.5e-3 if full else 5e-3)
        dt = dt or 1e-3
        u = 5e-3  # sizes in units of the default spacing, so --full refines the same scene
        r = 4 * u
        pool = geo.layer(3, -40 * u, 40 * u, 0.0, dp, dp, -12 * u, 12 * u)
        blocks = [(pool, "solvent", 0.0, 0.0)]
        for k, (h, pig) in enumerate(zip(CASA_DROP_HEIGHTS, PRESET_PIGMENTS["logo_drop"])):
            centre = ((k - 1.5) * 20 * u, 0.0, dp + h + r)
            blocks.append((geo.ball(3, centre, r, dp), "binder", PAINT_C0, 0.0, pig))
        paper = geo.paper(3, -44 * u, 44 * u, dp, -16 * u, 16 * u)
        return paint_scene("logo_drop", dim, dp, dt, CASA_MATERIALS, blocks, paper, steps=int(round(0.6 / dt)),
                           viscosity="implicit", fitted=fitted, view=View(paper=COARSE_PAPER), **kw)
    dp = spacing or (2.5e-3 if full else 5e-3)
    dt = dt or 1e-3
    half = 20 * dp
    drops = []
    for k in range(4):
        xk = (k - 1.5) * 8 * dp
        zk = 4 * dp + 4 * dp + k * 10 * dp  # later drops start higher: they land one after another
        drops.append(geo.ball(dim, (xk, zk), 2.5 * dp, dp))
    return _binder_in_solvent("logo_drop", dim, dp, dt, CASA_MATERIALS, half, 4 * dp, drops, int(round(0.6 / dt)),
                              pigment=PRESET_PIGMENTS["logo_drop"], viscosity="implicit", fitted=fitted,
                              view=View(paper=COARSE_PAPER), **kw)


def _asymmetric_ball(centre, radius: float, dp: float, offset) -> np.ndarray:
    """Lattice particles (3D, the lattice of :func:`~jaxpaint.scenes.geometry.ball` about
    ``centre``) within ``radius`` (m) of ``centre + offset``: a sphere whose particle set has no
    mirror plane through its centre (an ``offset`` of unequal fractions of d_p per axis)."""
    c = np.asarray(centre, float)
    pts = geo.ball(3, c, radius + dp, dp)
    return pts[np.linalg.norm(pts - (c + np.asarray(offset, float)), axis=1) <= radius]


def viscoelastic_compare(dim: int = 2, spacing: float | None = None, dt: float | None = None, full: bool = False,
                         fitted: Iterable[str] = (), drop_height: float | None = None, **kw) -> Scene:
    """The paper's Fig. 5: three equal blobs dropped side by side onto canvas — viscoelastic
    (μ_v 5, μ_e 1000), viscous (μ_v 5, μ_e 0) and plain (μ_v 0.05) paint, coloured cadmium red,
    ultramarine blue and hansa yellow. The blobs' radius is r = 5 d_p; their bottoms start
    ``drop_height`` (default 2r, m) above the canvas.

    In 3D the blobs lie 5r apart on a plate 20r × 10r in a tray whose wall stands 24 d_p (12 cm) high, so
    that the plain paint, which runs out to a film a layer or two thick (~10 cm across) and throws
    single particles out on impact, stays on the plate; each sphere's particles are chosen about a
    point off the lattice's mirror planes (:func:`_asymmetric_ball`): a sphere cut symmetrically
    from the lattice cracked along its two vertical mirror planes on impact, into four lobes."""
    dp = spacing or (2.5e-3 if full else 5e-3)
    dt = dt or 5e-4
    r = 5 * dp
    z0 = drop_height if drop_height is not None else 2 * r
    blobs = []
    for k, name in enumerate(VISCOELASTIC_MATERIALS):
        if dim == 2:
            ball = geo.ball(2, ((k - 1) * 4 * r, z0 + r), r, dp)
        else:
            ball = _asymmetric_ball(((k - 1) * 5 * r, 0.0, z0 + r), r, dp, (0.31 * dp, 0.17 * dp, 0.0))
        blobs.append((ball, name, PAINT_C0, 0.0, PRESET_PIGMENTS["viscoelastic_compare"][name]))
    if dim == 2:
        side = 8 * r
        paper = geo.paper(2, -side, side, dp)
        tray = {}
    else:
        paper = geo.paper(3, -10 * r, 10 * r, dp, -5 * r, 5 * r)
        tray = {"rim": False, "walls": geo.rim(paper, dp, height_layers=24)}
    return paint_scene("viscoelastic_compare", dim, dp, dt, VISCOELASTIC_MATERIALS, blobs, paper,
                       steps=int(round(0.5 / dt)), viscosity="implicit", fitted=fitted,
                       view=View(relief=3.0, paper=ACRYLIC_CANVAS), **tray, **kw)
