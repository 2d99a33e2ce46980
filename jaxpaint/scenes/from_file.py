"""Scenes from a TOML file (README "Scenes from a file"): ``jaxpaint simulate my_scene.toml`` or
``jaxpaint.make_scene("my_scene.toml")``.

A file names its materials (any parameter of :data:`jaxpaint.params.PARAMS`, by material, and
the library pigment that colours it, ``pigment = "burnt sienna"``: :mod:`jaxpaint.colour`),
its fluid as ``[[blocks]]``, ``[[balls]]``, ``[[drops]]`` and ``[[strokes]]`` (each with its
material, pigment mass fraction and initial velocity), what the fluid stands on (a ``[paper]``,
absorbent or not, a non-absorbing ``[plate]``, or a ``[tank]``), the particle ``spacing`` (m),
``dt`` (s), ``steps`` or ``time`` (s), ``dim`` and, optionally, how the scene dries
(``[drying]``). The ``[paper]`` or ``[plate]`` table also says how the pictures show it
(``kind`` = "watercolour" | "canvas", ``colour``, ``grain``, ``seed``, ``contrast``:
:class:`jaxpaint.colour.Paper`, docs/model.md §9.3). Lengths are metres, the last axis is
vertical, and the paper's or plate's surface is the plane z = 0.

:func:`read_scene_file` reads and checks the whole file before any particle is built: every
unknown key and every bad value is a :class:`SceneFileError` naming the file and the key's path
(e.g. ``balls[1].radius``); TOML syntax errors name the line. :meth:`SceneFile.build` lays the
shapes on the lattice (:mod:`jaxpaint.scenes.geometry`) and assembles the scene with
:func:`jaxpaint.scenes.paint.paint_scene`.
"""

from __future__ import annotations

import difflib
import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable

import numpy as np

from ..colour import PAPER_KEYS, PAPER_KINDS, Paper, pigment_key
from ..params import PARAMS, Materials
from ..physics.boundary import box_walls
from ..film.drying import Drying
from ..scene import DRYING_WHOLE_NUMBERS, DryingSpec, Scene, View
from . import geometry as geo
from .paint import paint_scene

DEFAULT_TIME = 0.3  # s simulated when the file gives neither steps nor time (as the watercolour presets)
SOLVERS = ("implicit", "explicit")  # the viscosity solver (jaxpaint.config.Features.viscosity)
PAPER_MARGIN = 8  # spacings of paper beyond the fluid's footprint when the file gives no size
SHAPE_KINDS = ("blocks", "balls", "drops", "strokes")
TOP_KEYS = ("name", "dim", "spacing", "dt", "steps", "time", "solver", "materials", *SHAPE_KINDS,
            "paper", "plate", "tank", "drying")
SHAPE_KEYS = ("material", "pigment", "velocity")
MATERIAL_COLOUR_KEY = "pigment"  # [materials.NAME] pigment = "LIBRARY NAME": the material's colour
_MISSING = object()


class SceneFileError(ValueError):
    """A scene file that cannot be read: the message names the file and the key's path."""


@dataclass
class _Table:
    """One TOML table of the file being read, with the key path that leads to it."""

    file: str
    path: str
    data: dict

    def where(self, key: str | None = None) -> str:
        """The key path of ``key`` in this table (the table's own path for None)."""
        if key is None:
            return self.path or "(top level)"
        return f"{self.path}.{key}" if self.path else key

    def error(self, key: str | None, message: str) -> SceneFileError:
        """A :class:`SceneFileError` for ``key`` of this table."""
        return SceneFileError(f"{self.file}: {self.where(key)}: {message}")

    def only(self, allowed: Iterable[str]) -> None:
        """Raise for the first key of this table not in ``allowed`` (with the nearest known)."""
        allowed = tuple(allowed)
        for key in self.data:
            if key not in allowed:
                near = difflib.get_close_matches(key, allowed, n=1)
                hint = f"; did you mean {near[0]!r}?" if near else ""
                raise self.error(key, f"unknown key{hint} (known here: {', '.join(allowed)})")

    def raw(self, key: str, default=_MISSING, what: str = ""):
        """The value of ``key``; ``default`` when absent (an error when there is none)."""
        if key in self.data:
            return self.data[key]
        if default is _MISSING:
            raise self.error(key, f"missing{f' ({what})' if what else ''}")
        return default

    def number(self, key: str, default=_MISSING, what: str = "", lower: float | None = None,
               strict: bool = True, upper: float | None = None):
        """A finite real number, above ``lower`` (or at least it when not ``strict``), at most ``upper``."""
        if key not in self.data:
            return self.raw(key, default, what)
        v = self.data[key]
        return _number(self, key, v, lower, strict, upper)

    def integer(self, key: str, default=_MISSING, what: str = "", lower: int | None = None):
        """A whole number, at least ``lower``."""
        if key not in self.data:
            return self.raw(key, default, what)
        v = self.data[key]
        if isinstance(v, bool) or not isinstance(v, int):
            raise self.error(key, f"must be a whole number, got {v!r}")
        if lower is not None and v < lower:
            raise self.error(key, f"must be >= {lower}, got {v}")
        return v

    def string(self, key: str, default=_MISSING, what: str = "", choices: tuple[str, ...] | None = None):
        """A string, one of ``choices`` if given."""
        if key not in self.data:
            return self.raw(key, default, what)
        v = self.data[key]
        if not isinstance(v, str):
            raise self.error(key, f"must be a string, got {v!r}")
        if choices is not None and v not in choices:
            raise self.error(key, f"must be one of {', '.join(map(repr, choices))}, got {v!r}")
        return v

    def boolean(self, key: str, default: bool) -> bool:
        """``true`` or ``false``."""
        v = self.raw(key, default)
        if not isinstance(v, bool):
            raise self.error(key, f"must be true or false, got {v!r}")
        return v

    def vector(self, key: str, n: int, default=_MISSING, what: str = "") -> tuple[float, ...]:
        """A list of ``n`` finite numbers (a bare number when ``n`` is 1)."""
        if key not in self.data:
            return self.raw(key, default, what)
        v = self.data[key]
        if n == 1 and not isinstance(v, list):
            v = [v]
        if not isinstance(v, list) or len(v) != n:
            raise self.error(key, f"must be a list of {n} number{'s' if n > 1 else ''}{f' ({what})' if what else ''}, "
                                  f"got {v!r}")
        return tuple(_number(self, f"{key}[{i}]", x) for i, x in enumerate(v))

    def table(self, key: str) -> "_Table | None":
        """The sub-table ``key`` (None if absent)."""
        if key not in self.data:
            return None
        v = self.data[key]
        if not isinstance(v, dict):
            raise self.error(key, f"must be a table ([{self.where(key)}]), got {v!r}")
        return _Table(self.file, self.where(key), v)

    def tables(self, key: str) -> list["_Table"]:
        """The array of tables ``key`` ([[key]] entries; empty if absent)."""
        v = self.data.get(key, [])
        if not isinstance(v, list) or not all(isinstance(t, dict) for t in v):
            raise self.error(key, f"must be an array of tables ([[{self.where(key)}]] entries), got {v!r}")
        return [_Table(self.file, f"{self.where(key)}[{i}]", t) for i, t in enumerate(v)]


def _number(t: _Table, key: str, v, lower: float | None = None, strict: bool = True, upper: float | None = None):
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise t.error(key, f"must be a number, got {v!r}")
    v = float(v)
    if not math.isfinite(v):
        raise t.error(key, f"must be finite, got {v}")
    if lower is not None and (v <= lower if strict else v < lower):
        raise t.error(key, f"must be {'>' if strict else '>='} {lower:g}, got {v:g}")
    if upper is not None and v > upper:
        raise t.error(key, f"must be <= {upper:g}, got {v:g}")
    return v


@dataclass(frozen=True)
class Shape:
    """One fluid shape of the file: its ``kind`` (``blocks``, ``balls``, ``drops``, ``strokes``)
    and index, material, pigment mass fraction, initial velocity (m/s) and its geometry
    (``geometry``: the checked keys of its table, lengths in m)."""

    kind: str
    index: int
    material: str
    pigment: float
    velocity: tuple[float, ...]
    geometry: dict[str, Any] = field(default_factory=dict)

    @property
    def label(self) -> str:
        """``kind[index]``, as the file's key path names it."""
        return f"{self.kind}[{self.index}]"

    def bounds(self, dim: int, floor: float, spacing: float) -> tuple[np.ndarray, np.ndarray]:
        """The shape's bounding box (lower, upper corners, m) over the surface at z = ``floor``."""
        g = self.geometry
        if self.kind == "blocks":
            return np.array(g["lower"]), np.array(g["upper"])
        if self.kind == "balls":
            c = np.array(g["centre"])
            return c - g["radius"], c + g["radius"]
        if self.kind == "drops":
            c = np.array(self.drop_centre(floor))
            return c - g["radius"], c + g["radius"]
        path = np.array(g["path"])
        half = 0.0 if dim == 2 else g["width"] / 2
        z0, z1 = self.stroke_height(floor, spacing)
        return np.append(path.min(0) - half, z0), np.append(path.max(0) + half, z1)

    def drop_centre(self, floor: float) -> tuple[float, ...]:
        """A drop's centre (m): above its ``at`` point, ``height`` + ``radius`` over the surface."""
        g = self.geometry
        return (*g["at"], floor + g["height"] + g["radius"])

    def stroke_height(self, floor: float, spacing: float) -> tuple[float, float]:
        """A stroke's bottom and top (m): from ``height`` over the surface, ``thickness`` thick
        (default two spacings)."""
        g = self.geometry
        z0 = floor + g["height"]
        return z0, z0 + (g["thickness"] if g["thickness"] is not None else 2 * spacing)

    def points(self, dim: int, floor: float, spacing: float) -> np.ndarray:
        """The shape's particles on the lattice of ``spacing`` (m), ``[n, dim]``."""
        g = self.geometry
        if self.kind == "blocks":
            lo, hi = g["lower"], g["upper"]
            return geo.layer(dim, lo[0], hi[0], lo[-1], hi[-1], spacing, *((lo[1], hi[1]) if dim == 3 else ()))
        if self.kind == "balls":
            return geo.ball(dim, g["centre"], g["radius"], spacing)
        if self.kind == "drops":
            return geo.ball(dim, self.drop_centre(floor), g["radius"], spacing)
        z0, z1 = self.stroke_height(floor, spacing)
        return geo.stroke(dim, g["path"], g["width"] or 0.0, z0, z1, spacing)


@dataclass(frozen=True)
class Surface:
    """The sheet the fluid lies on, top at z = 0: ``absorbent`` (paper) or not (plate), its
    ``size`` and ``centre`` (horizontal, m; None: the fluid's footprint plus 8 spacings on every
    side), with a low rim around it (``rim``); a paper's ``thickness`` (m) and ``porosity`` are
    its porous layer (docs/model.md §5.1); ``look`` what the picture shows of it (the table's
    ``kind``, ``colour``, ``grain``, ``seed``, ``contrast``: a :class:`~jaxpaint.colour.Paper`,
    docs/model.md §9.3)."""

    kind: str
    absorbent: bool
    size: tuple[float, ...] | None
    centre: tuple[float, ...] | None
    rim: bool
    thickness: float = 2e-4
    porosity: float = 0.5
    look: Paper = field(default_factory=Paper)


@dataclass(frozen=True)
class Tank:
    """A box of non-absorbing walls (two layers) around [lower, upper] (m), open at the top unless
    ``open_top`` is false."""

    lower: tuple[float, ...]
    upper: tuple[float, ...]
    open_top: bool


@dataclass(frozen=True)
class SceneFile:
    """A checked scene file (:func:`read_scene_file`); :meth:`build` makes the scene."""

    path: Path
    name: str
    dim: int
    spacing: float
    dt: float | None
    steps: int | None
    time: float | None
    solver: str
    materials: dict[str, dict[str, float]]
    shapes: tuple[Shape, ...]
    surface: Surface | None
    tank: Tank | None
    drying: DryingSpec | None
    pigments: dict[str, str] = field(default_factory=dict)  # material -> library pigment name

    @property
    def floor(self) -> float:
        """Height (m) of what the fluid stands on: 0 for a paper or plate, the tank's floor."""
        return self.tank.lower[-1] if self.tank is not None else 0.0

    def build(self, dim: int | None = None, spacing: float | None = None, dt: float | None = None,
              full: bool = False, fitted: Iterable[str] = (), pigments: dict[str, str] | None = None) -> Scene:
        """The scene, at the file's spacing and Δt unless ``spacing`` (m) or ``dt`` (s) replace
        them; ``fitted`` keeps the stages of those parameters (``MATERIAL.PARAM``); ``pigments``
        (material -> library pigment name) replace the file's ``[materials.NAME] pigment``."""
        f = str(self.path)
        if full:
            raise SceneFileError(f"{f}: --full / full=True applies to the presets; a scene file has the size it "
                                 "describes (change its spacing)")
        if dim is not None and dim != self.dim:
            raise SceneFileError(f"{f}: dim: the file describes a {self.dim}D scene (dim = {self.dim}), "
                                 f"not {dim}D")
        dp = self.spacing if spacing is None else float(spacing)
        blocks = []
        for s in self.shapes:
            pts = s.points(self.dim, self.floor, dp)
            if len(pts) == 0:
                raise SceneFileError(f"{f}: {s.label}: holds no particle at spacing {dp:g} m (make it larger)")
            blocks.append((pts, s.material, s.pigment, np.asarray(s.velocity, float)))
        _check_overlaps(f, [s.label for s in self.shapes], [b[0] for b in blocks], dp)
        x = np.concatenate([b[0] for b in blocks])
        dt = dt or self.dt or default_dt(dp, x, np.concatenate([np.broadcast_to(b[3], b[0].shape) for b in blocks]),
                                         self.floor)
        steps = self.steps if self.steps is not None else int(math.ceil((self.time or DEFAULT_TIME) / dt - 1e-9))
        paper_x, walls, absorbent, rim, porous = None, None, True, True, {}
        if self.surface is not None:
            paper_x = self._sheet(x, dp)
            absorbent, rim = self.surface.absorbent, self.surface.rim
            porous = {"paper_thickness": self.surface.thickness, "paper_porosity": self.surface.porosity}
        if self.tank is not None:
            walls = box_walls(self.tank.lower, self.tank.upper, dp, layers=2, open_top=self.tank.open_top)
        look = self.surface.look if self.surface is not None else Paper()
        return paint_scene(self.name, self.dim, dp, dt, self.materials, blocks, paper_x, steps=steps,
                           viscosity=self.solver, fitted=fitted, drying=self.drying, absorbent=absorbent, rim=rim,
                           walls=walls, pigments={**self.pigments, **(pigments or {})}, view=View(paper=look),
                           **porous)

    def _sheet(self, x: np.ndarray, dp: float) -> np.ndarray:
        """The paper or plate particles: two layers, top half a spacing below z = 0."""
        s = self.surface
        lo, hi = x[:, :-1].min(0) - 0.5 * dp, x[:, :-1].max(0) + 0.5 * dp
        if s.size is None:
            c = np.array(s.centre) if s.centre is not None else (lo + hi) / 2
            half = np.maximum(np.abs(lo - c), np.abs(hi - c)) + PAPER_MARGIN * dp
        else:
            c = np.array(s.centre) if s.centre is not None else np.zeros(self.dim - 1)
            half = np.array(s.size) / 2
        a, b = c - half, c + half
        return geo.paper(self.dim, a[0], b[0], dp, *((a[1], b[1]) if self.dim == 3 else ()))


def default_dt(spacing: float, x: np.ndarray, v: np.ndarray, floor: float, g: float = 9.81) -> float:
    """Δt (s) when the file gives none: 0.25 d_p / u with u the largest initial speed plus the
    free-fall speed √(2 g H) from the top of the fluid (H above ``floor``), at least √(8 g d_p)
    (the watercolour presets' Δt = 0.25 d_p / √(8 g d_p))."""
    height = max(float(x[:, -1].max()) - floor, 0.0)
    u = float(np.max(np.linalg.norm(v, axis=1), initial=0.0)) + math.sqrt(2 * g * height)
    return 0.25 * spacing / max(u, math.sqrt(8 * g * spacing))


def _check_overlaps(file: str, labels: list[str], points: list[np.ndarray], dp: float) -> None:
    """Raise if particles of two shapes lie closer than half a spacing (they overlap)."""
    from scipy.spatial import cKDTree

    owner = np.concatenate([np.full(len(p), i) for i, p in enumerate(points)])
    pairs = cKDTree(np.concatenate(points)).query_pairs(0.5 * dp, output_type="ndarray")
    clash = pairs[owner[pairs[:, 0]] != owner[pairs[:, 1]]]
    if len(clash):
        a, b = sorted((owner[clash[0, 0]], owner[clash[0, 1]]))
        raise SceneFileError(f"{file}: {labels[b]} overlaps {labels[a]} ({len(clash)} pairs of particles closer than "
                             f"half a spacing): move one of them (a drop on a film needs height = the film's "
                             "thickness)")


def read_scene_file(path: str | Path) -> SceneFile:
    """Read and check a TOML scene file (README "Scenes from a file"); nothing is built. Every
    problem is a :class:`SceneFileError` naming the file and the key path."""
    path = Path(path)
    f = str(path)
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise SceneFileError(f"scene file {f} not found") from None
    except OSError as e:
        raise SceneFileError(f"scene file {f} cannot be read: {e}") from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:  # its message names the line and column
        raise SceneFileError(f"{f}: TOML syntax error: {e}") from None
    top = _Table(f, "", data)
    top.only(TOP_KEYS)
    dim = top.integer("dim", 2)
    if dim not in (2, 3):
        raise top.error("dim", f"must be 2 or 3, got {dim}")
    spacing = top.number("spacing", what="the particle spacing in metres", lower=0.0)
    dt = top.number("dt", None, lower=0.0)
    if "steps" in data and "time" in data:
        raise top.error("steps", "give steps or time, not both")
    steps = top.integer("steps", None, lower=1)
    time = top.number("time", None, lower=0.0)
    solver = top.string("solver", "implicit", choices=SOLVERS)
    name = top.string("name", path.stem)
    materials, pigments = _materials(top)
    surface, tank = _support(top, dim)
    shapes = tuple(s for kind in SHAPE_KINDS for s in _shapes(top, kind, dim, materials))
    if not shapes:
        raise SceneFileError(f"{f}: the scene has no fluid: give at least one of "
                             + ", ".join(f"[[{k}]]" for k in SHAPE_KINDS))
    scene = SceneFile(path=path, name=name, dim=dim, spacing=spacing, dt=dt, steps=steps, time=time, solver=solver,
                      materials=materials, shapes=shapes, surface=surface, tank=tank, drying=_drying(top, materials),
                      pigments=pigments)
    for s in shapes:
        _check_placement(top, scene, s)
    for mat in pigments:
        if not any(s.material == mat and s.pigment > 0 for s in shapes):
            raise _colour_error(top, mat, f"colours {mat!r}, but no shape of {mat!r} holds pigment (give a shape of it "
                                     "pigment = a mass fraction > 0)")
    return scene


def _colour_error(top: _Table, material: str, message: str) -> SceneFileError:
    """A :class:`SceneFileError` for ``materials.MATERIAL.pigment``."""
    return _Table(top.file, f"materials.{material}", {}).error(MATERIAL_COLOUR_KEY, message)


def _materials(top: _Table) -> tuple[dict[str, dict[str, float]], dict[str, str]]:
    """The materials' parameter values and the library pigments named for them."""
    mt = top.table("materials")
    if mt is None or not mt.data:
        raise top.error("materials", "missing: define at least one material, e.g. [materials.paint] viscosity = 0.05")
    out, colours = {}, {}
    for name in mt.data:
        t = mt.table(name)
        _as_materials(mt, name, {name: {}})  # the name, as jaxpaint.params checks it
        t.only((*PARAMS, MATERIAL_COLOUR_KEY))
        if MATERIAL_COLOUR_KEY in t.data:
            given = t.string(MATERIAL_COLOUR_KEY, what="a pigment of the library, e.g. \"burnt sienna\"")
            try:
                colours[name] = pigment_key(given)
            except ValueError as e:
                raise t.error(MATERIAL_COLOUR_KEY, str(e)) from None
        values = {k: _number(t, k, v) for k, v in t.data.items() if k != MATERIAL_COLOUR_KEY}
        for k, v in values.items():
            _as_materials(t, k, {name: {k: v}})  # the value's range
        out[name] = values
    return out, colours


def _as_materials(t: _Table, key: str, materials: dict) -> None:
    """Check ``materials`` as :meth:`jaxpaint.params.Materials.create` does, naming ``key`` of ``t``."""
    try:
        Materials.create(materials)
    except ValueError as e:
        raise t.error(key, str(e)) from None


def _support(top: _Table, dim: int) -> tuple[Surface | None, Tank | None]:
    given = [k for k in ("paper", "plate", "tank") if k in top.data]
    if not given:
        raise top.error(None, "the fluid needs something to stand on: give a [paper], a [plate] or a [tank]")
    if len(given) > 1:
        raise top.error(given[1], f"a scene stands on one of [paper], [plate], [tank]; this one gives "
                                  f"{' and '.join(given)}")
    t = top.table(given[0])
    if given[0] == "tank":
        t.only(("lower", "upper", "open_top"))
        return None, Tank(*_box(t, dim), t.boolean("open_top", True))
    keys = ("size", "centre", "rim") + (("absorbent", "thickness", "porosity") if given[0] == "paper" else ())
    t.only(keys + PAPER_KEYS)
    size = t.vector("size", dim - 1, None, what="horizontal size, m")
    if size is not None and min(size) <= 0:
        raise t.error("size", f"must be > 0, got {size}")
    centre = t.vector("centre", dim - 1, None, what="horizontal centre, m")
    absorbent = t.boolean("absorbent", True) if given[0] == "paper" else False
    porous = {}
    if given[0] == "paper":
        porous = {"thickness": t.number("thickness", 2e-4, "paper thickness H, m", lower=0.0),
                  "porosity": t.number("porosity", 0.5, "pore volume per paper volume", lower=0.0, upper=1.0)}
    return Surface(given[0], absorbent, size, centre, t.boolean("rim", True), **porous, look=_look(t)), None


def _look(t: _Table) -> Paper:
    """The [paper] / [plate] table's picture of itself: kind, colour, grain, seed, contrast."""
    given = {}
    if "kind" in t.data:
        given["kind"] = t.string("kind", choices=PAPER_KINDS + ("watercolor",))
    if "colour" in t.data:
        v = t.raw("colour")
        ok = isinstance(v, (int, float)) and not isinstance(v, bool) or \
            isinstance(v, list) and len(v) == 3 and all(isinstance(c, (int, float)) and not isinstance(c, bool) for c in v)
        if not ok:
            raise t.error("colour", f"must be one number or a list of three (linear reflectance R, G, B in (0, 1]), "
                                    f"got {v!r}")
        given["colour"] = v
    if "grain" in t.data:
        given["grain"] = t.number("grain", what="the paper's grain, m", lower=0.0)
    if "seed" in t.data:
        given["seed"] = t.integer("seed", lower=0)
    if "contrast" in t.data:
        given["contrast"] = t.number("contrast", what="relative reflectance std, in [0, 0.5)", lower=0.0,
                                     strict=False)  # the upper bound: Paper's own check
    try:
        return Paper(**given)
    except ValueError as e:  # "paper.KEY: message"
        key, _, message = str(e).partition(": ")
        raise t.error(key.rsplit(".", 1)[-1], message) from None


_GEOMETRY = {"blocks": ("lower", "upper"), "balls": ("centre", "radius"), "drops": ("at", "radius", "height"),
             "strokes": ("path", "width", "thickness", "height")}


def _shapes(top: _Table, kind: str, dim: int, materials: dict) -> list[Shape]:
    out = []
    for i, t in enumerate(top.tables(kind)):
        t.only(SHAPE_KEYS + _GEOMETRY[kind])
        mat = t.string("material", what=f"one of the [materials]: {', '.join(materials)}")
        if mat not in materials:
            raise t.error("material", f"{mat!r} is not defined under [materials] (defined: {', '.join(materials)})")
        pigment = t.number("pigment", 0.0, lower=0.0, strict=False, upper=1.0)
        velocity = t.vector("velocity", dim, (0.0,) * dim, what="m/s")
        out.append(Shape(kind, i, mat, pigment, velocity, _geometry(t, kind, dim)))
    return out


def _geometry(t: _Table, kind: str, dim: int) -> dict[str, Any]:
    if kind == "blocks":
        lower, upper = _box(t, dim)
        return {"lower": lower, "upper": upper}
    if kind == "balls":
        return {"centre": t.vector("centre", dim, what="m"), "radius": t.number("radius", what="m", lower=0.0)}
    if kind == "drops":
        return {"at": t.vector("at", dim - 1, (0.0,) * (dim - 1), what="horizontal position, m"),
                "radius": t.number("radius", what="m", lower=0.0),
                "height": t.number("height", 0.0, lower=0.0, strict=False)}
    raw = t.raw("path", what="a list of at least two points on the paper")
    if not isinstance(raw, list) or len(raw) < 2:
        raise t.error("path", f"must be a list of at least two points, got {raw!r}")
    sub = _Table(t.file, t.path, {f"path[{k}]": p for k, p in enumerate(raw)})
    path = tuple(sub.vector(f"path[{k}]", dim - 1, what="horizontal point, m") for k in range(len(raw)))
    if dim == 2 and "width" in t.data:
        raise t.error("width", "a 2D stroke is its centre-line section and has no width")
    width = t.number("width", None if dim == 2 else _MISSING, what="m", lower=0.0)
    return {"path": path, "width": width, "thickness": t.number("thickness", None, what="m", lower=0.0),
            "height": t.number("height", 0.0, lower=0.0, strict=False)}


def _box(t: _Table, dim: int) -> tuple[tuple[float, ...], tuple[float, ...]]:
    """``lower`` and ``upper`` corners (m) of a box, upper above lower on every axis."""
    lower, upper = t.vector("lower", dim, what="corner, m"), t.vector("upper", dim, what="corner, m")
    if any(u <= lo for lo, u in zip(lower, upper)):
        raise t.error("upper", f"must be above lower on every axis, got lower {lower}, upper {upper}")
    return lower, upper


def _check_placement(top: _Table, scene: SceneFile, s: Shape) -> None:
    """The shape lies above the surface, on the paper (when its size is given) or in the tank."""
    lo, hi = s.bounds(scene.dim, scene.floor, scene.spacing)
    tol = 1e-9 * max(1.0, float(np.max(np.abs(np.concatenate([lo, hi])))))
    if scene.tank is not None:
        a, b = np.array(scene.tank.lower), np.array(scene.tank.upper)
        if np.any(lo < a - tol) or np.any(hi > b + tol):
            raise top.error(s.label, f"reaches outside the tank (lower {tuple(a)}, upper {tuple(b)}): it spans "
                                     f"{tuple(np.round(lo, 9))} to {tuple(np.round(hi, 9))}")
        return
    if lo[-1] < -tol:
        raise top.error(s.label, f"reaches below the {scene.surface.kind}'s surface (z = 0): its bottom is at "
                                 f"z = {lo[-1]:g} m")
    if scene.surface.size is not None:
        c = np.array(scene.surface.centre or (0.0,) * (scene.dim - 1))
        half = np.array(scene.surface.size) / 2
        if np.any(lo[:-1] < c - half - tol) or np.any(hi[:-1] > c + half + tol):
            raise top.error(s.label, f"reaches beyond the {scene.surface.kind}'s edge (size {scene.surface.size} "
                                     f"about {tuple(c)})")


def _drying(top: _Table, materials: dict) -> DryingSpec | None:
    t = top.table("drying")
    if t is None:
        return None
    fields = tuple(Drying.__dataclass_fields__)
    t.only(("volatile",) + fields)
    volatile = t.raw("volatile", None)
    if volatile is not None:
        if not isinstance(volatile, list) or not all(isinstance(v, str) for v in volatile):
            raise t.error("volatile", f"must be a list of material names, got {volatile!r}")
        for v in volatile:
            if v not in materials:
                raise t.error("volatile", f"{v!r} is not defined under [materials] (defined: {', '.join(materials)})")
    settings = {}
    for k in t.data:
        if k != "volatile":
            settings[k] = t.integer(k) if k in DRYING_WHOLE_NUMBERS else t.number(k)
    spec = DryingSpec.of(volatile=volatile, **settings)
    try:
        spec.resolve(tuple(materials))  # Drying's own range checks, before anything is built
    except (ValueError, TypeError) as e:
        raise t.error(None, str(e)) from None
    return spec


__all__ = ["SceneFile", "SceneFileError", "Shape", "Surface", "Tank", "read_scene_file", "default_dt"]
