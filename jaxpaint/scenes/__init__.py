"""Scenes: the registry of named scenes and TOML scene files (:mod:`.registry`), the particle
geometry they are made of (:mod:`.geometry`), the engine scenes (:mod:`.engine`), the paint
presets (:mod:`.paint`), the synthetic fitting scenes (:mod:`.fitting`) and scenes read from a
file (:mod:`.from_file`)."""

from .registry import PRESETS, Preset, get_preset, make_scene, preset_materials, preset_names

__all__ = ["PRESETS", "Preset", "get_preset", "make_scene", "preset_materials", "preset_names"]
