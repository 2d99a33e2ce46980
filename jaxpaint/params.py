"""Per-material physical parameters: the differentiable leaves (docs/design.md, docs/model.md §8).

A :class:`Materials` holds one array entry per material for every physical parameter, plus
the material names (static). Values are validated when built from Python numbers
(:meth:`Materials.create`): a negative viscosity, a NaN or an unknown material or parameter
name is an error that names it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Mapping

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float


@dataclass(frozen=True)
class ParamInfo:
    """A physical parameter's unit, default, valid range and meaning (docs/model.md §8)."""
    unit: str
    default: float
    lower: float  # inclusive lower bound of valid values
    upper: float = math.inf
    doc: str = ""


PARAMS: dict[str, ParamInfo] = {
    "rest_density": ParamInfo("kg/m^3", 1000.0, 1e-6, doc="rest density rho0"),
    "viscosity": ParamInfo("Pa s", 1e-3, 0.0, doc="dynamic viscosity mu_v (Eq. 4)"),
    "elasticity": ParamInfo("Pa", 0.0, 0.0, doc="elastic modulus mu_e (Eq. 5)"),
    "yield_point": ParamInfo("-", 0.1, 0.0, doc="von Mises yield point gamma_Y (A.6)"),
    "plastic_decay": ParamInfo("1/s", 25.0, 0.0, doc="elastic decay rate alpha (A.6)"),
    "diffusivity_weight": ParamInfo("m^2/s", 0.0, 0.0, doc="diffusivity weight omega_D (Eq. 8)"),
    "capillary_radius": ParamInfo("m", 0.0, 0.0, doc="capillary radius r_c (Eqs. 9-10)"),
    "surface_tension": ParamInfo("N/m", 0.07275, 0.0, doc="surface tension gamma_s (Eq. 10)"),
    "contact_angle": ParamInfo("rad", 0.0, 0.0, math.pi, doc="contact angle theta (Eq. 10)"),
}

PARAM_NAMES = tuple(PARAMS)


def _check_value(material: str, name: str, value) -> float:
    info = PARAMS[name]
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{material}.{name} must be a number, got {value!r}") from None
    if not math.isfinite(v):
        raise ValueError(f"{material}.{name} must be finite, got {v}")
    if v < info.lower or v > info.upper:
        rng = f">= {info.lower}" if info.upper == math.inf else f"in [{info.lower}, {info.upper}]"
        raise ValueError(f"{material}.{name} = {v} is out of range: it must be {rng} ({info.unit})")
    return v


class Materials(eqx.Module):
    """Physical parameters, one entry per material (arrays ``[n_materials]``; SI units).

    Fields are named after the physics (see ``PARAMS`` for units and meaning).
    """

    names: tuple[str, ...] = eqx.field(static=True)
    rest_density: Float[Array, " m"]
    viscosity: Float[Array, " m"]
    elasticity: Float[Array, " m"]
    yield_point: Float[Array, " m"]
    plastic_decay: Float[Array, " m"]
    diffusivity_weight: Float[Array, " m"]
    capillary_radius: Float[Array, " m"]
    surface_tension: Float[Array, " m"]
    contact_angle: Float[Array, " m"]

    @classmethod
    def create(cls, materials: Mapping[str, Mapping[str, float]], dtype=None) -> "Materials":
        """Build from ``{"water": {"viscosity": 1e-3, ...}, ...}``; unspecified values take defaults."""
        if not materials:
            raise ValueError("a scene needs at least one material")
        names = tuple(materials)
        cols: dict[str, list[float]] = {k: [] for k in PARAM_NAMES}
        for mat, values in materials.items():
            if not isinstance(mat, str) or not mat.isidentifier():
                raise ValueError(f"material name {mat!r} must be an identifier")
            unknown = set(values) - set(PARAM_NAMES)
            if unknown:
                raise ValueError(f"unknown parameter(s) {sorted(unknown)} for material {mat!r}; "
                                 f"known: {', '.join(PARAM_NAMES)}")
            for k in PARAM_NAMES:
                cols[k].append(_check_value(mat, k, values.get(k, PARAMS[k].default)))
        dtype = dtype or jnp.zeros(()).dtype
        return cls(names=names, **{k: jnp.asarray(v, dtype) for k, v in cols.items()})

    @property
    def n(self) -> int:
        """Number of materials."""
        return len(self.names)

    def index(self, material: str) -> int:
        """Index of a material by name; unknown names are an error listing the known ones."""
        if material not in self.names:
            raise ValueError(f"unknown material {material!r}; this scene has {', '.join(self.names)}")
        return self.names.index(material)

    def get(self, key: str) -> Float[Array, ""]:
        """Value of ``"MATERIAL.PARAM"``."""
        mat, name = split_key(key)
        return getattr(self, name)[self.index(mat)]

    def set(self, key: str, value) -> "Materials":
        """A copy with ``"MATERIAL.PARAM"`` set to ``value`` (validated unless traced)."""
        mat, name = split_key(key)
        i = self.index(mat)
        if not isinstance(value, jax.core.Tracer):
            if np.ndim(value) != 0:
                raise ValueError(f"{key} must be a scalar, got shape {np.shape(value)}")
            value = _check_value(mat, name, value)
        arr = getattr(self, name).at[i].set(value)
        return eqx.tree_at(lambda m: getattr(m, name), self, arr)

    def as_dict(self) -> dict[str, float]:
        """Every value as ``{"MATERIAL.PARAM": float}`` (for summary.json)."""
        return {f"{m}.{k}": float(getattr(self, k)[i]) for i, m in enumerate(self.names) for k in PARAM_NAMES}

    def validate(self) -> None:
        """Check every (concrete) value; raises naming the first bad one."""
        for key, v in self.as_dict().items():
            mat, name = split_key(key)
            _check_value(mat, name, v)


def split_key(key: str) -> tuple[str, str]:
    """``"solvent.viscosity"`` → ``("solvent", "viscosity")`` with a clear error otherwise."""
    if not isinstance(key, str) or key.count(".") != 1:
        raise ValueError(f"parameter key {key!r} must look like MATERIAL.PARAM, e.g. solvent.viscosity")
    mat, name = key.split(".")
    if name not in PARAMS:
        raise ValueError(f"unknown parameter {name!r} in {key!r}; known: {', '.join(PARAM_NAMES)}")
    return mat, name
