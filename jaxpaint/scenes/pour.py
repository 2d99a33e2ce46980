"""The Pollock pour: viscoelastic acrylic poured from a nozzle that a hand carries over the
canvas (docs/model.md §10c), on the emitter stage :class:`jaxpaint.physics.emitter.Nozzle`.

All the paint exists from t = 0 as a column held in the nozzle above its exit, a few
centimetres over the canvas; the column flows out at the exit speed while the hand moves, so
the rope forms as it falls and is laid along the hand's path over the whole run (the painted
path grows with time). In 3D the hand traces a figure of eight (0.1 m loops); in 2D it moves
along x over the canvas line.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import replace

import numpy as np

from ..physics.emitter import Nozzle
from ..scene import Scene, View, reallocate
from ..sph.neighbors import allocate
from . import geometry as geo
from .paint import (
    ACRYLIC_CANVAS,
    PAINT_C0,
    POLLOCK_MATERIALS,
    PRESET_PIGMENTS,
    paint_scene,
)

POUR_TIME = 0.8  # s: how long the nozzle pours (the column runs out at the end)
LOOP_TIME = 0.7  # s: the hand's figure of eight takes this long, a little less than the pour, so that
# the rope, which lands some 0.1 s after it leaves the nozzle, closes the figure
SETTLE_TIME = 0.2  # s: the run goes on after the pour so that the last paint lands


def figure_of_eight(half_width: float, period: float, centre=(0.0, 0.0)) -> dict:
    """Eq. N1's settings for a figure of eight H(t) = c + A (sin Ωt, 0.4 sin 2Ωt) (m), Ω = 2π /
    ``period`` (s), A = ``half_width`` (m): two loops of A across, 0.8 A high."""
    om = 2 * math.pi / period
    return {"centre": tuple(float(c) for c in centre), "amplitude": (half_width, 0.4 * half_width),
            "frequency": (om, 2 * om)}


def _nozzle_column(nozzle: Nozzle, section: np.ndarray, layers: int, dp: float) -> np.ndarray:
    """The paint held in ``nozzle`` at t = 0: ``layers`` copies of the cross-section ``section``
    (offsets from the axis, m, [k, dim - 1]) stacked at z_e + (j + 1/2) d_p over the hand's start."""
    start = np.asarray(nozzle.hand(0.0), float)
    z = nozzle.exit_height + (np.arange(layers) + 0.5) * dp
    return np.concatenate([np.column_stack([section + start, np.full(len(section), zz)]) for zz in z])


def pollock_pour(dim: int = 2, spacing: float | None = None, dt: float | None = None, full: bool = False,
                 fitted: Iterable[str] = (), pour_time: float = POUR_TIME, **kw) -> Scene:
    """Viscoelastic acrylic (Table 1: μ_v = 80, μ_e = 1000, ω_D = 0.001) poured onto canvas (no
    absorption) from a moving nozzle (:class:`~jaxpaint.physics.emitter.Nozzle`, §10c).

    3D: a nozzle of radius 2 d_p (d_p = 5 mm), its exit 4 cm over the canvas, pours at 0.5 m/s
    for ``pour_time`` (s, default 0.8) while the hand traces a figure of eight (A = 0.1 m, 0.1 m
    loops, once in 0.7 s, going on along it to the pour's end); the rope is black and its last
    quarter red (a second paint poured over the first). ``--full`` in 3D has the paper's counts, 29,263
    paint over 20,716 canvas particles (d_p = 5 mm), through a nozzle of radius 8 d_p (exit 6 cm
    up, at the speed that empties it in ``pour_time``, 0.88 m/s) tracing a figure of eight of
    A = 0.16 m (0.16 m loops). 2D (d_p = 1 cm, 5 mm ``--full``): a nozzle 4 d_p wide, its exit 5 d_p over the
    canvas line, pours at 0.3 m/s while moving along x over 0.6 of the canvas (24 d_p) in
    ``pour_time``, black on one side, red on the other. The run lasts ``pour_time`` + 0.2 s
    (the last paint leaves the nozzle and lands)."""
    if not (pour_time > 0 and math.isfinite(pour_time)):
        raise ValueError(f"pour_time must be a positive number of seconds, got {pour_time}")
    dt = dt or 1e-3
    rope, streak = PRESET_PIGMENTS["pollock_pour"]
    if dim == 2:
        dp = spacing or (5e-3 if full else 1e-2)
        side = 40 * dp
        paper = geo.paper(2, -side / 2, side / 2, dp)
        speed, width = 0.3, 4 * dp
        travel = 0.6 * side
        nozzle = Nozzle(exit_height=5 * dp, exit_speed=speed, radius=0.5 * width + 0.25 * dp,
                        centre=(-travel / 2,), drift=(travel / pour_time,))
        section = ((np.arange(round(width / dp)) + 0.5) * dp - 0.5 * width)[:, None]
    else:
        dp = spacing or 5e-3
        if full and spacing is None:
            # the paper's counts: a 29,263-particle pour and a 20,716-particle two-layer canvas
            canvas_n = math.ceil(math.sqrt(20716 / 2))
            side = canvas_n * dp
            paper = geo.paper(3, -side / 2, side / 2, dp, -side / 2, side / 2)
            order = np.lexsort((paper[:, 0], paper[:, 1], -paper[:, 2]))  # trim the lower layer's edge
            paper = paper[np.sort(order[:20716])]
            section = geo.ball(2, (0.0, 0.0), 8 * dp, dp)
            # the exit speed that empties the column of 29,263 in the pour time
            speed = math.ceil(29263 / len(section)) * dp / pour_time
            r_n, half_width, exit_height = 8 * dp, 0.16, 0.06
        else:
            side = 0.32
            paper = geo.paper(3, -side / 2, side / 2, dp, -side / 2, side / 2)
            r_n, half_width, exit_height, speed = 2 * dp, 0.1, 0.04, 0.5
            section = geo.ball(2, (0.0, 0.0), r_n, dp)
        nozzle = Nozzle(exit_height=exit_height, exit_speed=speed, radius=r_n + 0.25 * dp,
                        **figure_of_eight(half_width, pour_time * LOOP_TIME / POUR_TIME))
    layers = round(speed * pour_time / dp)
    column = _nozzle_column(nozzle, section, layers, dp)
    if dim == 3 and full and spacing is None:
        column = column[:29263]  # the paper's count: the top layer of the column is partly filled
    v0 = np.asarray(nozzle.velocity(0.0, dt), float)
    # 3D: the last quarter of the paint red, poured over the black; 2D: black on one side, red on the other
    if dim == 3:
        red = column[:, 2] > np.quantile(column[:, 2], 0.75)
    else:
        red = column[:, 0] > np.asarray(nozzle.hand(0.0), float)[0]
    steps = round((pour_time + SETTLE_TIME) / dt)
    extra = tuple(kw.pop("extra_stages", ())) + (nozzle,)
    scene = paint_scene("pollock_pour", dim, dp, dt, POLLOCK_MATERIALS,
                        [(column[~red], "binder", PAINT_C0, v0, rope), (column[red], "binder", PAINT_C0, v0, streak)],
                        paper, steps=steps, viscosity="implicit", fitted=fitted,
                        view=View(relief=3.0, paper=ACRYLIC_CANVAS), extra_stages=extra, **kw)
    return _room_at_the_canvas(scene)


def _room_at_the_canvas(scene: Scene) -> Scene:
    """The scene with its neighbour lists sized for paint lying on the canvas, so that the driver
    need not grow them (and recompile) when the rope lands. At t = 0 all the paint is in the
    nozzle, away from the canvas. The fluid–canvas capacity already has the build's floor for
    paint touching the canvas (:func:`jaxpaint.scene._wall_spec`); its candidate rows get room for
    the most canvas particles a canvas particle's search sees. The fluid list gets room for twice
    the most neighbours in the column's lattice, and 1.5 × its search candidates (the rope piles
    where it lands and where it crosses itself: up to 46 neighbours against the lattice's 27 in
    the 3D preset, measured)."""
    cfg = scene.cfg
    fb, ff = cfg.boundary_neighbors, cfg.fluid_neighbors
    xb = np.asarray(scene.state.boundary.x, np.float32)
    at_wall = allocate(xb, xb, fb.radius, fb.grid, exclude_self=False, slack=1.25)
    fb = replace(fb, row_capacity=max(fb.row_capacity, at_wall.row_capacity))
    x = np.asarray(scene.state.fluid.x, np.float32)
    lattice = allocate(x, x, ff.radius, ff.grid, exclude_self=True, slack=1.0)
    ff = ff.grown(2 * lattice.capacity, int(1.5 * lattice.row_capacity), factor=1.0)
    return reallocate(replace(scene, cfg=replace(cfg, fluid_neighbors=ff, boundary_neighbors=fb)), scene.state)


def nozzle_of(scene: Scene) -> Nozzle:
    """The :class:`~jaxpaint.physics.emitter.Nozzle` stage of a pour scene."""
    return next(s for s in scene.cfg.extra_stages if isinstance(s, Nozzle))
