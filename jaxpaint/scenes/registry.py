"""The scene registry: every named scene (the engine scenes, the paint presets and the synthetic
fitting scenes), listed explicitly in :data:`PRESETS`, and :func:`make_scene`, which builds one
by name or from a TOML scene file (:mod:`jaxpaint.scenes.from_file`).

Each entry is a :class:`Preset`: its builder plus what is known before building it (the
material names, how it dries, its default dimension), so that command-line and ``fit.toml``
arguments can be checked without building the scene.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

from ..scene import DryingSpec, Scene
from . import engine, fitting, paint, pour
from .from_file import read_scene_file


@dataclass(frozen=True)
class Preset:
    """A named scene: ``build(dim=, spacing=, dt=, full=, **kw)`` returns it; ``materials`` are
    the names of the materials it creates (in order), ``drying`` how it dries (None: it does
    not), ``default_dim`` the dimension :func:`make_scene` builds when none is given."""

    build: Callable[..., Scene]
    materials: tuple[str, ...]
    drying: DryingSpec | None = None
    default_dim: int = 2

    def __call__(self, **kw) -> Scene:
        return self.build(**kw)


_WATERCOLOUR = dict(materials=tuple(paint.WATERCOLOUR_MATERIALS), drying=paint.WATERCOLOUR_DRYING)

PRESETS: dict[str, Preset] = {
    # engine scenes (water)
    "hydrostatic": Preset(engine.hydrostatic, tuple(engine.MATERIALS)),
    "dam_break": Preset(engine.dam_break, tuple(engine.MATERIALS)),
    "db3d": Preset(engine.db3d, tuple(engine.MATERIALS)),
    # paint presets
    "watercolor_drop": Preset(paint.watercolor_drop, **_WATERCOLOUR),
    "watercolor_stroke": Preset(paint.watercolor_stroke, **_WATERCOLOUR),
    "watercolor_wash": Preset(paint.watercolor_wash, **_WATERCOLOUR),
    "pollock_pour": Preset(pour.pollock_pour, tuple(paint.POLLOCK_MATERIALS)),
    "flower": Preset(paint.flower, tuple(paint.FLOWER_MATERIALS)),
    "logo_drop": Preset(paint.logo_drop, tuple(paint.CASA_MATERIALS)),
    "viscoelastic_compare": Preset(paint.viscoelastic_compare, tuple(paint.VISCOELASTIC_MATERIALS)),
    # synthetic fitting scenes (fit.toml's preset = "...")
    "mottled_wash": Preset(fitting.wash_scene, ("paint",), default_dim=3),
    "recovery_band": Preset(fitting.recovery_band, ("paint",)),
}


def preset_names() -> list[str]:
    """The registered scene names, sorted."""
    return sorted(PRESETS)


def is_scene_file(name: str) -> bool:
    """Whether ``name`` names a TOML scene file (it ends in ``.toml``) rather than a preset."""
    return str(name).lower().endswith(".toml")


def get_preset(name: str) -> Preset:
    """The :class:`Preset` registered as ``name``, or the one a TOML scene file describes (read
    and checked, nothing built); an unknown name is an error listing the known ones."""
    if is_scene_file(name):
        file = read_scene_file(Path(name))
        return Preset(file.build, tuple(file.materials), drying=file.drying, default_dim=file.dim)
    if name not in PRESETS:
        raise ValueError(f"unknown scene {name!r}; presets: {', '.join(preset_names())} (or a scene file NAME.toml)")
    return PRESETS[name]


def preset_materials(name: str) -> tuple[str, ...]:
    """The material names of scene ``name`` (preset or scene file), without building it."""
    return get_preset(name).materials


def check_build_args(dim: int | None = None, spacing: float | None = None, dt: float | None = None) -> None:
    """Raise a ValueError naming a bad ``dim`` (2 or 3), ``spacing`` (m) or ``dt`` (s)."""
    if dim is not None and dim not in (2, 3):
        raise ValueError(f"dim must be 2 or 3, got {dim}")
    if spacing is not None and not (spacing > 0 and math.isfinite(spacing)):
        raise ValueError(f"spacing must be a positive number of metres, got {spacing}")
    if dt is not None and not (dt > 0 and math.isfinite(dt)):
        raise ValueError(f"dt must be a positive number of seconds, got {dt}")


def make_scene(name: str, dim: int | None = None, spacing: float | None = None, dt: float | None = None,
               full: bool = False, **kw) -> Scene:
    """Build the scene ``name``: a preset of :data:`PRESETS` or a TOML scene file ``PATH.toml``
    (README "Scenes from a file"). ``dim`` defaults to the preset's (2 for all but
    ``mottled_wash``) or the file's; ``kw`` go to the builder."""
    check_build_args(dim, spacing, dt)
    preset = get_preset(name)
    scene = preset(dim=preset.default_dim if dim is None else dim, spacing=spacing, dt=dt, full=full, **kw)
    if scene.params.names != preset.materials:
        raise RuntimeError(f"scene {name!r} built materials {scene.params.names}, but its registry entry "
                           f"lists {preset.materials}: correct jaxpaint.scenes.registry")
    return scene
