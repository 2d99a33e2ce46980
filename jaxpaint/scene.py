"""A :class:`Scene` bundles static configuration, parameters and initial state, and
:func:`build_scene` makes one from particle positions (host side, outside ``jit``). Its
settings beyond the simulation are typed: :class:`DryingSpec` (how it dries after the SPH
phase) and :class:`View` (how it is pictured)."""

from __future__ import annotations

import functools

from dataclasses import dataclass, field, replace
from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from .colour import Paper
from .config import SimConfig
from .params import Materials
from .physics.absorption import pore_layout
from .physics.boundary import akinci_volume
from .film.drying import Drying
from .sph.neighbors import NeighborSpec, allocate, build_cells, make_grid
from .state import Boundary, Fluid, Health, State
from .step import rebuild_neighbors


DRYING_WHOLE_NUMBERS = ("steps", "solver_iterations", "granulation_steps", "paper_seed")  # Drying's int fields


@dataclass(frozen=True)
class DryingSpec:
    """How a scene dries after its SPH phase (:mod:`jaxpaint.film.drying`): the names of the
    materials that evaporate (``volatile``; None = every material) and the
    :class:`~jaxpaint.film.drying.Drying` fields that differ from its defaults
    (``settings``, ``(name, value)`` pairs; build with :meth:`of`)."""

    volatile: tuple[str, ...] | None = None
    settings: tuple[tuple[str, float], ...] = ()

    def __post_init__(self):
        bad = sorted({k for k, _ in self.settings} - set(Drying.__dataclass_fields__))
        if bad:
            raise ValueError(f"drying: unknown setting(s) {bad}; known: {sorted(Drying.__dataclass_fields__)}")

    @classmethod
    def of(cls, volatile: Sequence[str] | None = None, **settings) -> "DryingSpec":
        """``DryingSpec.of(volatile=("binder", "solvent"), settling_velocity=2e-7)``."""
        return cls(volatile=None if volatile is None else tuple(volatile), settings=tuple(settings.items()))

    def resolve(self, materials: Sequence[str], params: Materials | None = None, **overrides
                ) -> tuple[Drying, tuple[float, ...]]:
        """``(Drying, volatile fraction per material)`` for a scene of ``materials`` (names, in
        order): these settings with ``overrides`` replacing fields (a bad name is an error).
        With ``params`` the quasi-static check uses the largest viscosity and the smallest
        surface tension of the volatile materials unless a setting gives them."""
        names = list(materials)
        volatile = list(names if self.volatile is None else self.volatile)
        unknown = [v for v in volatile if v not in names]
        if unknown:
            raise ValueError(f"drying: volatile material(s) {unknown} are not in the scene's materials {names}")
        spec = dict(self.settings)
        spec.update(overrides)
        if params is not None and volatile:
            spec.setdefault("viscosity", max(float(params.get(f"{n}.viscosity")) for n in volatile))
            spec.setdefault("surface_tension", min(float(params.get(f"{n}.surface_tension")) for n in volatile))
        fields = set(Drying.__dataclass_fields__)
        bad = sorted(set(spec) - fields)
        if bad:
            raise ValueError(f"drying: unknown setting(s) {bad}; known: {sorted(fields)}")
        return Drying(**spec), tuple(1.0 if n in volatile else 0.0 for n in names)


@dataclass(frozen=True)
class View:
    """How a scene is pictured: ``extent`` (x0, x1[, y0, y1], m) the painted region an image of
    it covers (None: the fluid's own extent), ``relief`` the impasto shading of its top view
    (times exaggerated; 0 = flat colour; :func:`jaxpaint.render.render_state`), ``pigments``
    the library names (:mod:`jaxpaint.colour`) of the pigment columns, in column order (empty:
    the library's default palette), ``paper`` the :class:`~jaxpaint.colour.Paper` the picture
    shows under the paint (kind, colour, grain, seed; docs/model.md §9.3), whose height the
    pigment granulates into."""

    extent: tuple[float, ...] | None = None
    relief: float = 0.0
    pigments: tuple[str, ...] = ()
    paper: Paper = field(default_factory=Paper)


@dataclass
class Scene:
    """What a run needs: ``cfg`` (static), ``params`` (differentiable), ``state`` (evolving),
    plus ``default_steps``, how it dries (``drying``, None if it does not), how it is pictured
    (``view``) and ``lists_sized_for``: the rollout length (steps) its neighbour capacities were
    sized for by :func:`jaxpaint.driver.sized_for` (0: not sized)."""

    name: str
    cfg: SimConfig
    params: Materials
    state: State
    default_steps: int = 100
    drying: DryingSpec | None = None
    view: View = field(default_factory=View)
    lists_sized_for: int = 0

    @property
    def materials(self) -> tuple[str, ...]:
        """The material names, in index order."""
        return self.params.names

    @property
    def n_fluid(self) -> int:
        """Number of fluid particles N."""
        return self.state.fluid.n

    @property
    def n_boundary(self) -> int:
        """Number of boundary (wall and paper) particles M."""
        return self.state.boundary.n

    def with_params(self, params: Materials) -> "Scene":
        """This scene with other material parameters (same materials)."""
        return replace(self, params=params)

    def with_state(self, state: State) -> "Scene":
        """This scene starting from another state."""
        return replace(self, state=state)


def _as_float(a, dtype):
    return jnp.asarray(np.asarray(a), dtype)


# Neighbour capacities sized at the build for the run, not for the lattice it starts on (allocate
# outside jit; overflow grows the lists and re-runs the chunk, which costs a second compilation).
# Measured on the 2D presets (watercolor_drop, watercolor_stroke, flower, hydrostatic; 40 steps):
# the liquid's largest neighbour count grows from the lattice's 12 to 16–18 as it disorders and
# its largest candidate row from 34 to 35; the fluid–wall count from the 4–7 of a drop above its
# paper to the 12 of liquid resting on it. With 1.25 × the start's counts every one of them
# compiled its chunk twice. 3D uses the same liquid rule: over the default runs of the 3D paint
# presets the liquid's largest count reached 1.0–1.53 × the start's (logo_drop 32 → 49,
# watercolor_drop 32 → 47, viscoelastic_compare 32 → 46) and its rows up to 1.26 × (158 → 199);
# the fluid–wall count reached 24–42 against a start of 0–10 (the paper's own count is 29, the
# liquid in the tray's corners sees up to 42 = 1.45 × that), so 3D's wall floor is 1.5 × the
# wall's own count. With the old 3D rule (1.25 ×, no wall floor) each of them compiled its chunk
# 2–4 times (10–20 s each) and then ran at the grown lists anyway, which are as large as these
# (measurements and ms/step in docs/model.md §6).
LIQUID_SLACK = {2: 1.6, 3: 1.6}      # the liquid's neighbour capacity: × the start's largest count
LIQUID_ROW_SLACK = {2: 1.3, 3: 1.3}  # its candidate rows: × the start's largest
WALL_SLACK = {2: 1.25, 3: 1.5}       # the fluid–wall list's floor: × the most wall particles a wall particle sees


def _wall_spec(x_fluid, x_wall, radius: float, grid, rows: float | None = None) -> NeighborSpec:
    """The fluid–wall list: room for what a fluid particle sees at the wall's surface — at least
    the most wall particles within ``radius`` of a wall particle (a fluid particle on a flat wall
    sees fewer), × ``WALL_SLACK`` (1.25 in 2D; 1.5 in 3D, where liquid in a tray's corner sees
    walls on two or three sides) — also for liquid that starts away from its walls (a drop above
    the paper). ``rows`` (``SimConfig.wall_rows``) makes it compact: rows for the fluid particles
    near a wall now times ``rows``, at least a tenth of the fluid."""
    at_wall = allocate(x_wall, x_wall, radius, grid, exclude_self=False, slack=WALL_SLACK[grid.dim])
    return allocate(x_fluid, x_wall, radius, grid, exclude_self=False, floor=at_wall.capacity,
                    target_slack=rows, target_floor=-(-len(x_fluid) // 10))


def build_scene(name: str, cfg: SimConfig, params: Materials, x, material, *, boundary_x=None,
                boundary_volume: str | np.ndarray = "lattice", paper=None, v=None, boundary_velocity=None,
                pigment=None, bounds=None, default_steps: int = 100, drying: DryingSpec | None = None,
                view: View | None = None, periodic_origin=None, dtype=None,
                liquid_slack: float | None = None) -> Scene:
    """Assemble a scene: masses from the lattice volume, neighbour capacities, initial lists.

    ``boundary_volume`` is ``"lattice"`` (walls that continue the fluid lattice), ``"akinci"``
    (single layers and irregular boundaries) or an array of volumes. ``bounds`` ((lower,
    upper) in metres) is the region the neighbour grid covers; it defaults to the bounding box
    of all particles plus two search radii. ``periodic_origin`` (m, per axis) is where the
    periodic axes of ``cfg.periodic_length`` start (default: the region's lower corner).
    ``drying`` and ``view`` are the scene's :class:`DryingSpec` and :class:`View`.
    ``liquid_slack`` (default :data:`LIQUID_SLACK`) is the liquid's neighbour capacity as a
    multiple of the start's largest count: every pair array of a step has that width, so a
    scene whose counts are known to grow less (a splash of water) runs faster with less.
    """
    dtype = dtype or jnp.zeros(()).dtype
    x = np.asarray(x, np.float64)
    n, dim = x.shape if x.ndim == 2 else (0, 0)
    if x.ndim != 2 or dim != cfg.dim:
        raise ValueError(f"fluid positions must be an [n, {cfg.dim}] array, got shape {x.shape}")
    if n == 0:
        raise ValueError("a scene needs at least one fluid particle")
    if not np.all(np.isfinite(x)):
        raise ValueError("fluid positions contain NaN or Inf")
    material = np.asarray(material, np.int32)
    if material.shape != (n,):
        raise ValueError(f"material must be an [n] int array, got shape {material.shape}")
    if material.min() < 0 or material.max() >= params.n:
        raise ValueError(f"material index out of range: scene has {params.n} materials {params.names}")
    xb = np.zeros((0, dim)) if boundary_x is None else np.asarray(boundary_x, np.float64).reshape(-1, dim)
    m = xb.shape[0]
    kern = cfg.kern
    vol = cfg.particle_volume
    if isinstance(boundary_volume, str):
        if boundary_volume == "lattice":
            vb = np.full((m,), vol)
        elif boundary_volume == "akinci":
            vb = akinci_volume(kern, xb)
        else:
            raise ValueError(f"boundary_volume must be 'lattice', 'akinci' or an array, got {boundary_volume!r}")
    else:
        vb = np.asarray(boundary_volume, np.float64).reshape(m)
    rho0 = np.asarray(params.rest_density)[material]
    mass = rho0 * vol
    n_pig = cfg.features.n_pigments
    pig = np.zeros((n, n_pig)) if pigment is None else np.asarray(pigment, np.float64).reshape(n, n_pig)

    # neighbour grid over the scene's region
    allx = np.concatenate([x, xb]) if m else x
    if bounds is None:
        lower, upper = allx.min(0) - 2 * cfg.search_radius, allx.max(0) + 2 * cfg.search_radius
    else:
        lower, upper = (np.asarray(b, np.float64) for b in bounds)
    plen = np.asarray(cfg.periodic_length, np.float64)
    if np.any(plen > 0):
        lower = np.where(plen > 0, np.asarray(lower if periodic_origin is None else periodic_origin), lower)
    grid = make_grid(lower, upper, cfg.search_radius, margin_cells=1, periodic_length=plen if np.any(plen > 0) else None)
    x32 = x.astype(np.float32)
    ff_spec = cfg.fluid_neighbors or allocate(x32, x32, cfg.search_radius, grid, exclude_self=True,
                                              slack=liquid_slack or LIQUID_SLACK[cfg.dim],
                                              row_slack=LIQUID_ROW_SLACK[cfg.dim])
    if m:
        fb_spec = cfg.boundary_neighbors or _wall_spec(x32, xb.astype(np.float32), cfg.search_radius, grid,
                                                      cfg.wall_rows)
    else:
        fb_spec = NeighborSpec(radius=cfg.search_radius, capacity=1, row_capacity=1, grid=grid, exclude_self=False)
    cfg = replace(cfg, fluid_neighbors=ff_spec, boundary_neighbors=fb_spec)

    xb_j = _as_float(xb, dtype)
    paper_mask = np.zeros((m,), bool) if paper is None else np.asarray(paper, bool).reshape(m)
    pore_volume, pore_neighbors = pore_layout(xb, paper_mask, cfg.spacing, cfg.paper_thickness, cfg.paper_porosity)
    boundary = Boundary(
        x=xb_j,
        volume=_as_float(vb, dtype),
        velocity=_as_float(np.zeros((m, dim)) if boundary_velocity is None else boundary_velocity, dtype),
        paper=jnp.asarray(paper_mask),
        pigment=jnp.zeros((m, n_pig), dtype),
        absorbed_mass=jnp.zeros((m,), dtype),
        cells=build_cells(xb_j, fb_spec.grid),
        pore_volume=_as_float(pore_volume, dtype),
        pore_liquid=jnp.zeros((m, params.n), dtype),
        pore_pigment=jnp.zeros((m, n_pig), dtype),
        pore_neighbors=jnp.asarray(pore_neighbors, jnp.int32),
    )
    xj = _as_float(x, dtype)
    fluid = Fluid(
        x=xj,
        v=_as_float(np.zeros((n, dim)) if v is None else v, dtype),
        mass=_as_float(mass, dtype),
        material=jnp.asarray(material),
        rho=_as_float(rho0, dtype),
        pressure=jnp.zeros((n,), dtype),
        pigment=_as_float(pig, dtype),
        absorbed=jnp.zeros((n,), dtype),
        penetration=jnp.zeros((n,), dtype),
        strain=jnp.zeros((n, dim, dim), dtype) if cfg.features.elastic else None,
        kappa_density=jnp.zeros((n,), dtype) if cfg.pressure_solver == "dfsph" else None,
        kappa_divergence=jnp.zeros((n,), dtype) if cfg.pressure_solver == "dfsph" else None,
    )
    state = fresh_state(cfg, fluid, boundary, n_pig, dtype)
    return Scene(name=name, cfg=cfg, params=params, state=state, default_steps=default_steps, drying=drying,
                 view=view or View())


@functools.partial(jax.jit, static_argnums=0)
def _built_neighbors(cfg: SimConfig, x, boundary):
    # one compilation per configuration and shape, instead of one per primitive op-by-op
    return rebuild_neighbors(cfg, x, boundary)


def fresh_state(cfg: SimConfig, fluid: Fluid, boundary: Boundary, n_pigments: int, dtype) -> State:
    """A state with neighbour lists built for ``cfg``'s specs at the fluid's positions."""
    ff, fb = _built_neighbors(cfg, fluid.x, boundary)
    return State(fluid=fluid, boundary=boundary, fluid_nbrs=ff, boundary_nbrs=fb, x_ref=fluid.x,
                 time=jnp.zeros((), dtype), step=jnp.zeros((), jnp.int32), health=Health.fresh(dtype),
                 pigment_internal=jnp.zeros((n_pigments,), dtype))


def reallocate(scene: Scene, state: State, needed: State | None = None) -> Scene:
    """Grow the neighbour capacities to what ``needed``'s lists reported (default ``state``)
    and rebuild the lists of ``state`` with them (the driver re-runs the chunk from there)."""
    cfg = scene.cfg
    needed = state if needed is None else needed
    ff = cfg.fluid_neighbors.grown_for(needed.fluid_nbrs)
    fb = cfg.boundary_neighbors.grown_for(needed.boundary_nbrs, n_targets=state.fluid.x.shape[0])
    cfg = replace(cfg, fluid_neighbors=ff, boundary_neighbors=fb)
    dtype = state.fluid.x.dtype
    new = fresh_state(cfg, state.fluid, state.boundary, state.pigment_internal.shape[0], dtype)
    new = State(fluid=new.fluid, boundary=new.boundary, fluid_nbrs=new.fluid_nbrs, boundary_nbrs=new.boundary_nbrs,
                x_ref=new.x_ref, time=state.time, step=state.step, health=state.health,
                pigment_internal=state.pigment_internal)
    return replace(scene, cfg=cfg, state=new)
