"""Writing states, frames and summaries (the `jaxpaint simulate` output contract, docs/design.md)."""

from __future__ import annotations

import json
import math
import os
from pathlib import Path

import numpy as np

from .state import State


def state_arrays(state: State) -> dict[str, np.ndarray]:
    """The fluid and paper arrays of a state, as numpy (keys of state.npz).

    The fluid pigment mass of particle i and pigment k is
    ``mass[i] * (1 - absorbed_fraction[i]) * pigment[i, k]`` (kg).
    """
    f, b = state.fluid, state.boundary
    paper = np.asarray(b.paper)
    return {
        "x": np.asarray(f.x), "v": np.asarray(f.v), "mass": np.asarray(f.mass),
        "material": np.asarray(f.material), "rho": np.asarray(f.rho), "pressure": np.asarray(f.pressure),
        "pigment": np.asarray(f.pigment), "absorbed_fraction": np.asarray(f.absorbed),
        "penetration_length": np.asarray(f.penetration),
        "paper_x": np.asarray(b.x)[paper], "paper_pigment": np.asarray(b.pigment)[paper],
        "absorbed_mass": np.asarray(b.absorbed_mass)[paper],
        "paper_saturation": np.asarray(b.saturation)[paper], "paper_pore_pigment": np.asarray(b.pore_pigment)[paper],
    }


def conservation(state: State) -> dict[str, object]:
    """Budgets of docs/model.md §10: fluid + absorbed mass, pigment in fluid + paper (surface and
    pores) + internal, the liquid volume in the paper's pores per material, momentum."""
    f, b = state.fluid, state.boundary
    m = np.asarray(f.mass, np.float64)
    a = np.asarray(f.absorbed, np.float64)
    pig = np.asarray(f.pigment, np.float64)
    fluid_mass = float(np.sum(m * (1 - a)))
    absorbed = float(np.sum(np.asarray(b.absorbed_mass, np.float64)))
    pig_fluid = (m * (1 - a)) @ pig if pig.size else np.zeros(pig.shape[1])
    pig_paper = np.asarray(b.pigment, np.float64).sum(0) + np.asarray(b.pore_pigment, np.float64).sum(0)
    pig_int = np.asarray(state.pigment_internal, np.float64)
    mom = (m[:, None] * (1 - a)[:, None] * np.asarray(f.v, np.float64)).sum(0)
    return {
        "fluid_mass_kg": fluid_mass, "absorbed_mass_kg": absorbed, "total_liquid_mass_kg": fluid_mass + absorbed,
        "pigment_fluid_kg": pig_fluid.tolist(), "pigment_paper_kg": pig_paper.tolist(),
        "pigment_internal_kg": pig_int.tolist(), "pigment_total_kg": (pig_fluid + pig_paper + pig_int).tolist(),
        "pore_liquid_m3": np.asarray(b.pore_liquid, np.float64).sum(0).tolist(),
        "momentum_kg_m_per_s": mom.tolist(),
    }


def _clean(v):
    if isinstance(v, float) and not math.isfinite(v):
        return None
    if isinstance(v, dict):
        return {k: _clean(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_clean(x) for x in v]
    if isinstance(v, (np.floating, np.integer)):
        return _clean(v.item())
    return v


def write_json(path: str | os.PathLike, data: dict) -> None:
    """Write JSON atomically (write then rename: an interrupted run never leaves half a file)."""
    path = Path(path)
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(json.dumps(_clean(data), indent=2))
    tmp.replace(path)


def write_npz(path: str | os.PathLike, **arrays) -> None:
    """Write arrays to ``path`` (.npz) atomically: to a temporary file, then renamed."""
    path = Path(path)
    tmp = path.with_name(path.stem + ".tmp.npz")
    np.savez_compressed(tmp, **arrays)
    tmp.replace(path)
