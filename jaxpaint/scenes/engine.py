"""Engine scenes (water, no paint): ``hydrostatic`` (water at rest in a box), ``dam_break``
(Martin & Moyce 1952 geometry), ``db3d`` (the standard 3D comparison block).

Each builder takes ``dim`` (2 = x–z slice, 3 = slab or block), an optional particle
``spacing`` (m), ``dt`` (s) and ``full`` (the large size), and returns a
:class:`~jaxpaint.scene.Scene`; :mod:`jaxpaint.scenes.registry` lists them by name.
"""

from __future__ import annotations

import math

import equinox as eqx
import numpy as np

from ..config import Features, SimConfig
from ..params import Materials
from ..physics.boundary import box_walls
from ..scene import Scene, build_scene
from .geometry import embed, lattice_block, slab_depth

WATER = {"rest_density": 1000.0, "viscosity": 1e-3}
MATERIALS = {"water": WATER}  # the engine scenes' one material
DAM_A = 0.05715  # Martin & Moyce (1952) column width a, m


def _config(dim, spacing, dt, viscosity="explicit", periodic=None, **kw) -> SimConfig:
    return SimConfig(dim=dim, spacing=spacing, dt=dt, features=Features(viscosity=viscosity),
                     periodic_length=periodic or (), **kw)


def _water_in_open_tank(name: str, dim: int, spacing: float, dt: float, fluid: np.ndarray, tank_upper,
                        viscosity: str, default_steps: int, **cfg_kw) -> Scene:
    """Water ``fluid`` (x–z lattice points) in an open tank [0, tank_upper] with two wall layers;
    in 3D both are stacked across a periodic slab of :func:`slab_depth` in y."""
    walls = box_walls((0.0, 0.0), tank_upper, spacing, layers=2, open_top=True)
    slab = slab_depth(spacing)
    periodic = None if dim == 2 else (0.0, slab, 0.0)
    cfg = _config(dim, spacing, dt, viscosity=viscosity, periodic=periodic, **cfg_kw)
    x = embed(fluid, dim, slab, spacing)
    return build_scene(name, cfg, Materials.create(MATERIALS), x, np.zeros(len(x), np.int32),
                       boundary_x=embed(walls, dim, slab, spacing), boundary_volume="lattice",
                       default_steps=default_steps, periodic_origin=(0.0,) * dim)


# The pressure solve that keeps the tank at rest (docs/model.md §3.3, "the resting tank"): DFSPH
# with the Adami wall, the full last pressure as every particle's warm start, only compression
# corrected, and the warm-start error Shepard-averaged. ``hydrostatic(pressure_solver="pcisph")``
# (the accuracy bench, tests/test_engine.py) builds the plain PCISPH tank.
RESTING_TANK = {"pressure_solver": "dfsph", "wall_pressure": "adami", "dfsph_warm_start": 1.0,
                "dfsph_warm_everywhere": True, "dfsph_compression_only": True, "dfsph_error_filter": True}


def hydrostatic(dim: int = 2, spacing: float | None = None, dt: float | None = None, full: bool = False,
                depth: float = 0.2, width: float = 0.2, viscosity: str = "explicit", **cfg_kw) -> Scene:
    """Water at rest in an open box ``width`` × ``depth`` (m); 3D is a periodic slab in y.

    Without a ``pressure_solver`` it is solved with :data:`RESTING_TANK` (other ``cfg_kw`` may
    override single options) from the exact hydrostatic pressure p = ρ0 g (H − z) (Pa; H half a
    spacing above the top particles) as the first warm start, so that the lattice starts in
    balance (with the engine water's ρ0 = 1000 kg/m³: a rest density set after the build, e.g. by
    ``--set water.rest_density``, is not in it). It rests at 0.8–1.25× the default Δt and for
    about 1 s (docs/model.md §3.3). Naming a solver (``pressure_solver="pcisph"`` or ``"dfsph"``)
    builds the plain tank with that solver's defaults, starting from zero pressure."""
    spacing = spacing or (depth / (40 if full else 20))
    dt = dt or 0.25 * spacing / math.sqrt(9.81 * depth)
    nx, nz = int(round(width / spacing)), int(round(depth / spacing))
    fluid = lattice_block((0.0, 0.0), (nx, nz), spacing)
    resting = "pressure_solver" not in cfg_kw
    if resting:
        cfg_kw = {**RESTING_TANK, **cfg_kw}
    scene = _water_in_open_tank("hydrostatic", dim, spacing, dt, fluid, (nx * spacing, nz * spacing), viscosity,
                                int(round(0.5 / dt)), **cfg_kw)
    if not resting:
        return scene
    f = scene.state.fluid
    z = f.x[:, -1]
    surface = float(np.max(np.asarray(z))) + spacing / 2
    g = -float(scene.cfg.gravity[-1])
    p = (WATER["rest_density"] * g * (surface - z)).astype(f.x.dtype)
    return scene.with_state(eqx.tree_at(lambda s: (s.fluid.pressure, s.fluid.kappa_density), scene.state, (p, p)))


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
    t_end = 3.0 / math.sqrt(2 * 9.81 / a)
    return _water_in_open_tank("dam_break", dim, spacing, dt, fluid, (tank_nx * spacing, 1.5 * nz * spacing),
                               viscosity, int(math.ceil(t_end / dt)), **cfg_kw)


SPLASH_SKIN = 0.02  # db3d's Verlet skin, a share of the support radius (its lists are rebuilt every step)
SPLASH_WALL_ROWS = 1.5  # db3d's compact fluid–wall list: rows for 1.5 × the fluid near a wall at the start
SPLASH_LIQUID_SLACK = 1.4  # db3d's liquid neighbour capacity: × the lattice's 32 = 45 (the collapse reaches 41-44 by 0.3 s)


def db3d(dim: int = 3, spacing: float | None = None, dt: float | None = None, full: bool = False, n: int | None = None,
         viscosity: str = "explicit", **cfg_kw) -> Scene:
    """The comparison block: water 0.5 × 1.0 × 0.5 m (vertical 1.0) of n × 2n × n particles at
    spacing 0.5/n in a closed tank 1.6 × 1.2 × 0.6 m (vertical 1.2). n = 29 → 48,778 particles.
    In 2D: the x–z section (n × 2n particles in a 1.6 × 1.2 m tank).

    Its Verlet skin is :data:`SPLASH_SKIN` of the support radius (not the engine's 0.1): the
    collapse moves its fastest particles (4–9 m/s) more than half the default skin in most steps
    (measured at n = 29 over 0.3 s at the adaptive Δt: 488 rebuilds in 525 steps at 0.1 h), so the
    skin saves few rebuilds, while it widens the search (cells and candidate rows) and, once the
    block is disordered, the lists (at 0.15 s: 62 fluid and 40 wall slots per particle at 0.1 h,
    52 and 32 at 0.02 h; one rebuild 54 against 44 ms). Pass ``skin=`` to choose another.
    Its fluid–wall list is compact (``SimConfig.wall_rows`` = :data:`SPLASH_WALL_ROWS`; pass
    ``wall_rows=None`` for a row per particle)."""
    if n is None:
        n = int(round(0.5 / spacing)) if spacing else (29 if full else 17)
    spacing = 0.5 / n
    cfg_kw.setdefault("skin", SPLASH_SKIN * (cfg_kw.get("support") or 2 * spacing))
    cfg_kw.setdefault("wall_rows", SPLASH_WALL_ROWS)
    dt = dt or 0.2 * spacing / math.sqrt(2 * 9.81 * 1.0)
    if dim == 3:
        fluid = lattice_block((0.0, 0.0, 0.0), (n, n, 2 * n), spacing)
        walls = box_walls((0.0, 0.0, 0.0), (1.6, 0.6, 1.2), spacing, layers=2, open_top=False)
    else:
        fluid = lattice_block((0.0, 0.0), (n, 2 * n), spacing)
        walls = box_walls((0.0, 0.0), (1.6, 1.2), spacing, layers=2, open_top=False)
    cfg = _config(dim, spacing, dt, viscosity=viscosity, **cfg_kw)
    return build_scene("db3d", cfg, Materials.create(MATERIALS), fluid, np.zeros(len(fluid), np.int32),
                       boundary_x=walls, boundary_volume="lattice", default_steps=int(round(1.0 / dt)),
                       liquid_slack=SPLASH_LIQUID_SLACK)
