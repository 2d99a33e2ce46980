"""Named scene presets. Each builder takes ``dim`` (2 = x–z slice, 3 = slab or block),
an optional particle ``spacing`` (m), ``dt`` (s) and ``full`` (the large size), and returns
a :class:`~jaxpaint.scene.Scene`.

Engine presets: ``hydrostatic`` (water at rest in a box), ``dam_break`` (Martin & Moyce 1952
geometry), ``db3d`` (the standard 3D comparison block). Paint presets live in
:mod:`jaxpaint.paint_scenes` and register themselves here.
"""

from __future__ import annotations

import math

from typing import Callable

import numpy as np

from .config import Features, SimConfig
from .params import Materials
from .physics.boundary import box_walls
from .scene import Scene, build_scene

PRESETS: dict[str, Callable[..., Scene]] = {}

WATER = {"rest_density": 1000.0, "viscosity": 1e-3}
DAM_A = 0.05715  # Martin & Moyce (1952) column width a, m


def preset(name: str):
    """Decorator registering a scene builder under ``name`` in :data:`PRESETS`."""
    def deco(fn):
        PRESETS[name] = fn
        return fn
    return deco


def get_preset(name: str) -> Callable[..., Scene]:
    """The builder registered as ``name``; an unknown name is an error listing the known ones."""
    if name not in PRESETS:
        raise ValueError(f"unknown scene {name!r}; presets: {', '.join(sorted(PRESETS))}")
    return PRESETS[name]


def lattice_block(lower, counts, spacing: float) -> np.ndarray:
    """Particles at ``lower + (k + 1/2) spacing`` for k < counts per axis (m)."""
    axes = [lower[d] + (np.arange(counts[d]) + 0.5) * spacing for d in range(len(counts))]
    g = np.meshgrid(*axes, indexing="ij")
    return np.stack([a.ravel() for a in g], -1)


def _slab(dim: int, spacing: float):
    """Periodic depth (y) of the 3D slab versions of 2D scenes: 8 particles, ≥ 3 search radii."""
    return 8 * spacing


def _embed(points_xz: np.ndarray, dim: int, depth: float, spacing: float) -> np.ndarray:
    """Turn x–z points into 3D (x, y, z) by stacking copies across a slab of ``depth``."""
    if dim == 2:
        return points_xz
    ny = int(round(depth / spacing))
    ys = (np.arange(ny) + 0.5) * spacing
    out = [np.column_stack([points_xz[:, 0], np.full(len(points_xz), y), points_xz[:, 1]]) for y in ys]
    return np.concatenate(out)


def _config(dim, spacing, dt, viscosity="explicit", periodic=None, **kw) -> SimConfig:
    return SimConfig(dim=dim, spacing=spacing, dt=dt, features=Features(viscosity=viscosity),
                     periodic_length=periodic or (), **kw)


@preset("hydrostatic")
def hydrostatic(dim: int = 2, spacing: float | None = None, dt: float | None = None, full: bool = False,
                depth: float = 0.2, width: float = 0.2, viscosity: str = "explicit", **cfg_kw) -> Scene:
    """Water at rest in an open box ``width`` × ``depth`` (m); 3D is a periodic slab in y."""
    spacing = spacing or (depth / (40 if full else 20))
    dt = dt or 0.25 * spacing / math.sqrt(9.81 * depth)
    nx, nz = int(round(width / spacing)), int(round(depth / spacing))
    fluid = lattice_block((0.0, 0.0), (nx, nz), spacing)
    walls = box_walls((0.0, 0.0), (nx * spacing, nz * spacing), spacing, layers=2, open_top=True)
    slab = _slab(dim, spacing)
    periodic = None if dim == 2 else (0.0, slab, 0.0)
    cfg = _config(dim, spacing, dt, viscosity=viscosity, periodic=periodic, **cfg_kw)
    return build_scene("hydrostatic", cfg, Materials.create({"water": WATER}),
                       _embed(fluid, dim, slab, spacing), np.zeros(len(fluid) * (1 if dim == 2 else 8), np.int32),
                       boundary_x=_embed(walls, dim, slab, spacing), boundary_volume="lattice",
                       default_steps=int(round(0.5 / dt)), info={"depth": nz * spacing, "periodic_origin": (0, 0, 0)[:dim]})


@preset("dam_break")
def dam_break(dim: int = 2, spacing: float | None = None, dt: float | None = None, full: bool = False,
              viscosity: str = "explicit", tank_length: float = 8 * DAM_A, **cfg_kw) -> Scene:
    """Martin & Moyce dam break: column 0 ≤ x ≤ a, height 2a (a = 0.05715 m), left wall at x = 0,
    floor at z = 0, tank ``tank_length`` ≥ 8a long; water; g = 9.81 m/s². 3D is a periodic slab."""
    a = DAM_A
    spacing = spacing or (a / (40 if full else 20))
    dt = dt or 0.2 * spacing / math.sqrt(2 * 9.81 * 2 * a)
    nx, nz = int(round(a / spacing)), int(round(2 * a / spacing))
    fluid = lattice_block((0.0, 0.0), (nx, nz), spacing)
    tank_nx = int(round(tank_length / spacing))
    walls = box_walls((0.0, 0.0), (tank_nx * spacing, 1.5 * nz * spacing), spacing, layers=2, open_top=True)
    slab = _slab(dim, spacing)
    periodic = None if dim == 2 else (0.0, slab, 0.0)
    cfg = _config(dim, spacing, dt, viscosity=viscosity, periodic=periodic, **cfg_kw)
    t_end = 3.0 / math.sqrt(2 * 9.81 / a)
    return build_scene("dam_break", cfg, Materials.create({"water": WATER}), _embed(fluid, dim, slab, spacing),
                       np.zeros(len(fluid) * (1 if dim == 2 else 8), np.int32),
                       boundary_x=_embed(walls, dim, slab, spacing), boundary_volume="lattice",
                       default_steps=int(math.ceil(t_end / dt)),
                       info={"a": a, "periodic_origin": (0, 0, 0)[:dim]})


@preset("db3d")
def db3d(dim: int = 3, spacing: float | None = None, dt: float | None = None, full: bool = False, n: int | None = None,
         viscosity: str = "explicit", **cfg_kw) -> Scene:
    """The comparison block: water 0.5 × 1.0 × 0.5 m (vertical 1.0) of n × 2n × n particles at
    spacing 0.5/n in a closed tank 1.6 × 1.2 × 0.6 m (vertical 1.2). n = 29 → 48,778 particles.
    In 2D: the x–z section (n × 2n particles in a 1.6 × 1.2 m tank)."""
    if n is None:
        n = int(round(0.5 / spacing)) if spacing else (29 if full else 17)
    spacing = 0.5 / n
    dt = dt or 0.2 * spacing / math.sqrt(2 * 9.81 * 1.0)
    if dim == 3:
        fluid = lattice_block((0.0, 0.0, 0.0), (n, n, 2 * n), spacing)
        walls = box_walls((0.0, 0.0, 0.0), (1.6, 0.6, 1.2), spacing, layers=2, open_top=False)
    else:
        fluid = lattice_block((0.0, 0.0), (n, 2 * n), spacing)
        walls = box_walls((0.0, 0.0), (1.6, 1.2), spacing, layers=2, open_top=False)
    cfg = _config(dim, spacing, dt, viscosity=viscosity, **cfg_kw)
    return build_scene("db3d", cfg, Materials.create({"water": WATER}), fluid, np.zeros(len(fluid), np.int32),
                       boundary_x=walls, boundary_volume="lattice", default_steps=int(round(1.0 / dt)),
                       info={"n": n})


def make_scene(name: str, dim: int = 2, spacing: float | None = None, dt: float | None = None,
               full: bool = False, **kw) -> Scene:
    """Build a named preset (see ``PRESETS``)."""
    if dim not in (2, 3):
        raise ValueError(f"dim must be 2 or 3, got {dim}")
    if spacing is not None and not (spacing > 0 and math.isfinite(spacing)):
        raise ValueError(f"spacing must be a positive number of metres, got {spacing}")
    if dt is not None and not (dt > 0 and math.isfinite(dt)):
        raise ValueError(f"dt must be a positive number of seconds, got {dt}")
    return get_preset(name)(dim=dim, spacing=spacing, dt=dt, full=full, **kw)





from . import paint_scenes as _paint_scenes  # noqa: E402,F401  (registers the paint presets)
