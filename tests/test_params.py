"""Specification tests for per-material parameters (jaxpaint/params.py).

Validation errors must be ``ValueError`` naming the offending material, parameter and value.
"""

from __future__ import annotations

import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxpaint.params import PARAM_NAMES, PARAMS, Materials, split_key

TWO = {"binder": {"viscosity": 5.0, "elasticity": 1000.0, "contact_angle": 0.5},
       "solvent": {"viscosity": 1e-3, "capillary_radius": 2e-6}}


@pytest.fixture(scope="module")
def two():
    return Materials.create(TWO)


# ---- construction -------------------------------------------------------------------------

def test_create_values_and_defaults(two):
    assert two.names == ("binder", "solvent")
    assert two.n == 2
    assert float(two.get("binder.viscosity")) == pytest.approx(5.0)
    assert float(two.get("solvent.viscosity")) == pytest.approx(1e-3)
    assert float(two.get("binder.elasticity")) == pytest.approx(1000.0)
    assert float(two.get("solvent.capillary_radius")) == pytest.approx(2e-6)
    assert float(two.get("binder.contact_angle")) == pytest.approx(0.5)
    # everything unspecified takes the documented default
    for k in PARAM_NAMES:
        if k not in TWO["solvent"]:
            assert float(two.get(f"solvent.{k}")) == pytest.approx(PARAMS[k].default)
    for k in PARAM_NAMES:
        arr = getattr(two, k)
        assert arr.shape == (2,)


def test_create_dtype():
    m = Materials.create({"water": {}}, dtype=jnp.float32)
    assert all(getattr(m, k).dtype == jnp.float32 for k in PARAM_NAMES)
    with jax.enable_x64(True):
        m64 = Materials.create({"water": {"viscosity": 0.1234567890123}}, dtype=jnp.float64)
        assert m64.viscosity.dtype == jnp.float64
        assert float(m64.viscosity[0]) == 0.1234567890123


def test_index_and_order(two):
    assert two.index("binder") == 0 and two.index("solvent") == 1
    m = Materials.create({"z": {}, "a": {}, "m": {}})
    assert m.names == ("z", "a", "m")  # insertion order, not sorted


def test_boundary_values_are_valid():
    m = Materials.create({"w": {"contact_angle": math.pi, "viscosity": 0.0, "capillary_radius": 0.0}})
    assert float(m.get("w.contact_angle")) == pytest.approx(math.pi)
    m = m.set("w.contact_angle", 0.0)
    assert float(m.get("w.contact_angle")) == 0.0


def test_numpy_and_int_values_accepted():
    m = Materials.create({"w": {"viscosity": np.float64(2.0), "elasticity": 3, "yield_point": np.float32(0.2)}})
    assert float(m.get("w.viscosity")) == 2.0
    assert float(m.get("w.elasticity")) == 3.0
    assert float(m.get("w.yield_point")) == pytest.approx(0.2)


# ---- validation in create -----------------------------------------------------------------

def test_create_unknown_parameter_names_it():
    with pytest.raises(ValueError) as e:
        Materials.create({"water": {"viscosty": 1e-3}})
    msg = str(e.value)
    assert "viscosty" in msg and "water" in msg


@pytest.mark.parametrize("param,value,fragment", [
    ("viscosity", -1.0, "-1"),
    ("viscosity", -1e-12, "-1e-12"),
    ("viscosity", float("nan"), "nan"),
    ("elasticity", float("inf"), "inf"),
    ("surface_tension", -float("inf"), "inf"),
    ("capillary_radius", -1e-6, "-1e-06"),
    ("contact_angle", math.pi + 1e-9, "3.14"),
    ("contact_angle", 4.0, "4"),
    ("contact_angle", -0.1, "-0.1"),
    ("rest_density", 0.0, "0"),
    ("plastic_decay", -5, "-5"),
])
def test_create_invalid_values_name_key_and_value(param, value, fragment):
    with pytest.raises(ValueError) as e:
        Materials.create({"paint": {"viscosity": 1.0}, "water": {param: value}})
    msg = str(e.value)
    assert f"water.{param}" in msg
    assert fragment in msg


@pytest.mark.parametrize("value", ["abc", None, [1.0, 2.0], {"a": 1}, "1 Pa s", object()])
def test_create_non_numeric_names_key_and_value(value):
    with pytest.raises(ValueError) as e:
        Materials.create({"water": {"viscosity": value}})
    msg = str(e.value)
    assert "water.viscosity" in msg
    assert repr(value) in msg


def test_create_needs_a_material():
    with pytest.raises(ValueError, match="material"):
        Materials.create({})


@pytest.mark.parametrize("name", ["my paint", "1st", "a.b", ""])
def test_create_bad_material_name_names_it(name):
    with pytest.raises(ValueError) as e:
        Materials.create({name: {}})
    assert repr(name) in str(e.value)


# ---- get / set ------------------------------------------------------------------------------

def test_get_unknown_material_names_it(two):
    with pytest.raises(ValueError) as e:
        two.get("oil.viscosity")
    msg = str(e.value)
    assert "oil" in msg and "binder" in msg and "solvent" in msg  # lists the known ones


def test_get_unknown_parameter_names_it(two):
    with pytest.raises(ValueError, match="viscocity"):
        two.get("binder.viscocity")


def test_set_unknown_material_or_parameter(two):
    with pytest.raises(ValueError, match="oil"):
        two.set("oil.viscosity", 1.0)
    with pytest.raises(ValueError, match="stickiness"):
        two.set("binder.stickiness", 1.0)


@pytest.mark.parametrize("key,value,fragment", [
    ("binder.viscosity", -2.0, "-2"),
    ("solvent.viscosity", float("nan"), "nan"),
    ("solvent.capillary_radius", -1.0, "-1"),
    ("binder.contact_angle", 3.2, "3.2"),
    ("binder.viscosity", np.float64(-3.0), "-3"),
    ("binder.elasticity", -7, "-7"),
])
def test_set_validates_python_numbers(two, key, value, fragment):
    with pytest.raises(ValueError) as e:
        two.set(key, value)
    assert key in str(e.value) and fragment in str(e.value)


def test_set_returns_new_object_and_does_not_mutate(two):
    before = two.as_dict()
    visc_array = two.viscosity
    new = two.set("solvent.viscosity", 0.5)
    assert new is not two
    assert float(new.get("solvent.viscosity")) == 0.5
    assert two.as_dict() == before  # the old object is untouched
    assert two.viscosity is visc_array
    assert float(two.get("solvent.viscosity")) == pytest.approx(1e-3)
    # only that entry changed
    changed = {k for k, v in new.as_dict().items() if v != before[k]}
    assert changed == {"solvent.viscosity"}
    assert new.names == two.names


def test_set_traced_value_differentiable(two):
    def f(v):
        return two.set("binder.viscosity", v).get("binder.viscosity") * 3.0

    assert float(jax.grad(f)(2.0)) == pytest.approx(3.0)
    assert float(jax.jit(f)(2.0)) == pytest.approx(6.0)
    # a traced negative value cannot be checked while tracing (no error), but validate() catches it
    bad = jax.jit(lambda v: two.set("binder.viscosity", v))(-1.0)
    with pytest.raises(ValueError, match="binder.viscosity"):
        bad.validate()


@pytest.mark.parametrize("value", [jnp.asarray(-1.0), np.array(-1.0)], ids=["jax", "numpy0d"])
def test_set_validates_concrete_arrays(two, value):
    with pytest.raises(ValueError):
        two.set("binder.viscosity", value)


def test_validate_names_first_bad_value(two):
    two.validate()  # a valid set passes
    bad = eqx.tree_at(lambda m: m.contact_angle, two, jnp.asarray([0.5, 4.0]))
    with pytest.raises(ValueError, match=r"solvent\.contact_angle"):
        bad.validate()
    bad = eqx.tree_at(lambda m: m.viscosity, two, jnp.asarray([jnp.nan, 1.0]))
    with pytest.raises(ValueError, match=r"binder\.viscosity"):
        bad.validate()


# ---- as_dict and pytree behaviour -----------------------------------------------------------

def test_as_dict_keys_and_roundtrip(two):
    d = two.as_dict()
    assert set(d) == {f"{m}.{k}" for m in ("binder", "solvent") for k in PARAM_NAMES}
    assert all(isinstance(v, float) for v in d.values())
    # rebuild from the flat dict
    nested: dict[str, dict[str, float]] = {}
    for key, v in d.items():
        mat, name = split_key(key)
        nested.setdefault(mat, {})[name] = v
    again = Materials.create(nested)
    assert again.names == two.names
    assert again.as_dict() == d
    # and set() of every entry from the dict onto a default-valued object reproduces it
    m = Materials.create({"binder": {}, "solvent": {}})
    for key, v in d.items():
        m = m.set(key, v)
    assert m.as_dict() == d


def test_materials_is_a_pytree_with_static_names(two):
    leaves = jax.tree_util.tree_leaves(two)
    assert len(leaves) == len(PARAM_NAMES)
    doubled = jax.tree_util.tree_map(lambda a: 2 * a, two)
    assert doubled.names == two.names
    assert float(doubled.get("binder.viscosity")) == pytest.approx(10.0)
    g = jax.grad(lambda m: m.get("solvent.viscosity") + 2 * m.get("binder.elasticity"))(two)
    assert float(g.viscosity[1]) == 1.0 and float(g.viscosity[0]) == 0.0
    assert float(g.elasticity[0]) == 2.0


# ---- split_key ------------------------------------------------------------------------------

def test_split_key_ok():
    assert split_key("solvent.viscosity") == ("solvent", "viscosity")
    assert split_key("binder.contact_angle") == ("binder", "contact_angle")


@pytest.mark.parametrize("key,fragment", [
    ("solvent", "MATERIAL.PARAM"),
    ("solvent.viscosity.x", "MATERIAL.PARAM"),
    ("", "MATERIAL.PARAM"),
    ("solvent_viscosity", "MATERIAL.PARAM"),
    ("solvent.viscocity", "viscocity"),
    ("solvent.", "''"),
    (123, "123"),
    (None, "None"),
    (("solvent", "viscosity"), "solvent"),
])
def test_split_key_errors_name_the_key(key, fragment):
    with pytest.raises(ValueError) as e:
        split_key(key)
    assert fragment in str(e.value)
