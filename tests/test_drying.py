"""Drying (jaxpaint.film.drying): a pinned film that evaporates carries its pigment to the edge.

Specifications: the analytic tracer law of a drying disc; exact pigment budgets, region by region;
darker edges, and settling that controls how much darker; a one-row (2D scene) film; gradients
against central differences; bad settings named; the watercolour wash preset dries darker at
its edge through render_state and the CLI."""

from __future__ import annotations

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxpaint.film import drying as drying_stage
from jaxpaint.film.drying import Drying, capillary_length, edge_distance, region_labels, stokes_velocity

# one compilation per grid shape and static setting, shared by the tests (the float settings are traced)
dry = jax.jit(drying_stage.dry, static_argnums=2)

L = 0.02  # box side (m)
EXT = (-L / 2, L / 2, -L / 2, L / 2)
NO_GRAVITY = 1e3  # capillary length (m) ≫ the film: a paraboloid cap


def grid(n):
    c = -L / 2 + (np.arange(n) + 0.5) * L / n
    x, y = np.meshgrid(c, -c)
    return x, y


def disc(n, radius=0.4 * L, centre=(0.0, 0.0), thickness=1e-3):
    x, y = grid(n)
    r = np.hypot(x - centre[0], y - centre[1])
    return r, np.where(r < radius, thickness, 0.0)


@pytest.fixture(scope="module")
def x64():
    with jax.enable_x64(True):
        yield


def cumulative_share(dep, r, radius):
    return float(dep[r < radius].sum() / dep.sum())


def tracer_error(n):
    """Relative error of the pigment share within half the radius after drying to f = 0.1."""
    r, h0 = disc(n)
    sig = (h0 > 0).astype(float)[..., None]
    d = Drying(edge_exponent=0.0, capillary_length=NO_GRAVITY, settling_velocity=0.0, final_fraction=0.1, steps=200)
    dep = np.asarray(dry(h0, sig, EXT, d).deposited[..., 0])
    radius = np.sqrt((h0 > 0).sum() / np.pi) * L / n  # the staircase disc's equal-area radius
    return dep, r, radius


def test_disc_tracer_follows_r0_f_to_the_minus_quarter(x64):
    # uniform evaporation J, no gravity: s = (R² − r²)/4, q = J r (1 − r²/R²)/2 and a tracer
    # moves as r = r0 f^(−1/4); uniform initial pigment puts a share (x f^(1/4))² within x R
    f = 0.1
    dep, r, radius = tracer_error(96)
    for x in (0.3, 0.5, 0.7):
        expected = (x * f ** 0.25) ** 2
        got = cumulative_share(dep, r, x * radius)
        assert got == pytest.approx(expected, rel=0.08), (x, got, expected)
        assert abs(got - x * x) > 0.5 * x * x  # far from "no flow" (the initial share x²)


def test_disc_tracer_error_falls_with_resolution(x64):
    expected = (0.5 * 0.1 ** 0.25) ** 2
    errs = []
    for n in (48, 128):
        dep, r, radius = tracer_error(n)
        errs.append(abs(cumulative_share(dep, r, 0.5 * radius) - expected) / expected)
    assert errs[1] < 0.6 * errs[0], errs


@pytest.fixture(scope="module")
def two_drops(x64):
    n = 64
    _, a = disc(n, 0.22 * L, (-0.2 * L, 0.1 * L), 1.2e-3)
    _, b = disc(n, 0.12 * L, (0.28 * L, -0.2 * L), 0.6e-3)
    h0 = a + b
    rng = np.random.default_rng(0)
    sig = rng.uniform(0.5, 1.5, (n, n, 2)) * (h0 > 0)[..., None] * np.array([1.0, 0.3])
    sig += 1e-3 * rng.uniform(size=(n, n, 2)) * (h0 == 0)[..., None]  # a little pigment on dry paper
    return h0, sig, a > 0, b > 0


def test_pigment_is_conserved_to_round_off_in_each_drop(two_drops):
    h0, sig, in_a, in_b = two_drops
    res = dry(h0, sig, EXT, Drying(settling_velocity=1e-7))
    dep = np.asarray(res.deposited)
    assert int(res.regions) == 2
    np.testing.assert_allclose(dep.sum((0, 1)), sig.sum((0, 1)), rtol=1e-12)
    for inside in (in_a, in_b):  # nothing crosses the dry paper between the drops
        np.testing.assert_allclose(dep[inside].sum(0), sig[inside].sum(0), rtol=1e-12)
    np.testing.assert_array_equal(dep[~(in_a | in_b)], sig[~(in_a | in_b)])  # dry paper keeps its pigment
    assert dep.min() >= 0.0
    assert float(res.flow_residual) < 1e-6 and float(res.shape_residual) < 1e-6
    assert float(res.courant) < 1.0  # the outflow cap never acted


def band_means(dep, wet, dx):
    """Mean deposit within 1.5 pixels of the contact line and deeper than a quarter of the depth."""
    d = np.asarray(edge_distance(jnp.asarray(wet), dx, dx))
    edge = wet & (d < 1.5 * dx)
    inner = wet & (d > 0.25 * d.max())
    return dep[edge].mean(), dep[inner].mean()


def test_edges_dry_darker_and_settling_sets_how_much(x64):
    n = 80
    _, h0 = disc(n)
    wet = h0 > 0
    sig = wet.astype(float)[..., None]
    ratios = []
    for v_s in (0.0, 1e-7, 1e-6):
        dep = np.asarray(dry(h0, sig, EXT, Drying(settling_velocity=v_s)).deposited[..., 0])
        edge, inner = band_means(dep, wet, L / n)
        ratios.append(edge / inner)
    assert ratios[0] > ratios[1] > ratios[2] > 1.0, ratios
    assert ratios[0] > 5.0  # a coffee ring when nothing settles
    fast = np.asarray(dry(h0, sig, EXT, Drying(settling_velocity=1e-2)).deposited[..., 0])
    np.testing.assert_allclose(fast, sig[..., 0], atol=1e-3)  # settles where it lies


def test_a_film_of_one_row_dries_like_a_2d_scene(x64):
    w = 120
    x = -L / 2 + (np.arange(w) + 0.5) * L / w
    h0 = np.where(np.abs(x) < 0.3 * L, 1e-3, 0.0)[None, :]
    sig = (h0 > 0).astype(float)[..., None]
    res = dry(h0, sig, (EXT[0], EXT[1], -0.5, 0.5), Drying(settling_velocity=1e-7))
    dep = np.asarray(res.deposited[0, :, 0])
    assert dep.sum() == pytest.approx(sig.sum(), rel=1e-12)
    wet = h0[0] > 0
    centre = dep[np.abs(x) < 0.1 * L].mean()
    ends = dep[wet][[0, -1]]
    assert np.all(ends > 2 * centre)
    np.testing.assert_allclose(dep, dep[::-1], rtol=1e-7, atol=1e-12)  # symmetric film, symmetric deposit


def test_gradients_match_central_differences(x64):
    n = 24
    _, h0 = disc(n, 0.35 * L)
    rng = np.random.default_rng(1)
    sig = rng.uniform(0.5, 1.5, (n, n, 1)) * (h0 > 0)[..., None]
    weights = rng.normal(size=(n, n, 1))

    def loss(v_s, l_c, scale):
        d = Drying(settling_velocity=v_s, capillary_length=l_c, steps=100)
        return jnp.sum(weights * dry(h0, sig * scale, EXT, d).deposited)

    args = (jnp.asarray(3e-7), jnp.asarray(2.7e-3), jnp.asarray(1.0))
    grads = jax.jit(jax.grad(loss, argnums=(0, 1, 2)))(*args)
    loss = jax.jit(loss)
    for i, g in enumerate(grads):
        step = 1e-4 * float(args[i])
        hi = list(args)
        lo = list(args)
        hi[i] = args[i] + step
        lo[i] = args[i] - step
        fd = (loss(*hi) - loss(*lo)) / (2 * step)
        assert np.isfinite(float(g)) and float(g) != 0.0
        assert float(g) == pytest.approx(float(fd), rel=1e-5), (i, float(g), float(fd))


def test_quasi_static_check_flags_a_paint_too_viscous_to_flow(x64):
    n = 48
    _, h0 = disc(n, thickness=2e-4)
    sig = (h0 > 0).astype(float)[..., None]
    water = dry(h0, sig, EXT, Drying(viscosity=1e-3))
    honey = dry(h0, sig, EXT, Drying(viscosity=10.0))
    # 3 μ ℓ⁴ / (γ h̄³) over t_dry = h̄ / J₀, with ℓ = ℓ_c here (the disc is wider)
    expected = 3 * 1e-3 * 2.7e-3 ** 4 / (0.072 * 2e-4 ** 3) / (2e-4 / 1e-7)
    assert float(water.relaxation_ratio) == pytest.approx(expected, rel=1e-6)
    assert float(water.relaxation_ratio) < 0.1 < float(honey.relaxation_ratio)
    assert float(honey.relaxation_ratio) == pytest.approx(1e4 * float(water.relaxation_ratio), rel=1e-9)


def test_regions_and_distances_are_discrete_geometry():
    wet = np.zeros((7, 9), bool)
    wet[1:4, 1:4] = True
    wet[5, 6:9] = True
    lab = np.asarray(region_labels(jnp.asarray(wet)))
    assert len(set(lab[wet].tolist())) == 2 and np.all(lab[~wet] == -1)
    d = np.asarray(edge_distance(jnp.asarray(wet), 1.0, 1.0))
    assert d[2, 2] == pytest.approx(1.5) and d[1, 1] == pytest.approx(0.5) and d[5, 8] == pytest.approx(0.5)


@pytest.mark.parametrize("kwargs, message", [
    ({"evaporation_rate": 0.0}, "evaporation_rate"),
    ({"capillary_length": -1.0}, "capillary_length"),
    ({"edge_exponent": 1.0}, "edge_exponent"),
    ({"settling_velocity": -1e-7}, "settling_velocity"),
    ({"wet_fraction": 1.5}, "wet_fraction"),
    ({"final_fraction": 0.0}, "final_fraction"),
    ({"steps": 0}, "steps"),
    ({"granulation": 1.5}, "granulation"),
])
def test_bad_settings_are_named(kwargs, message):
    with pytest.raises(ValueError, match=message):
        Drying(**kwargs)


def test_physical_helpers():
    assert capillary_length(0.07275) == pytest.approx(2.72e-3, rel=0.01)  # water
    assert stokes_velocity(0.5e-6, 2350.0) == pytest.approx(2 * 1350 * 9.81 * 0.25e-12 / 9e-3, rel=1e-12)
    with pytest.raises(ValueError, match="surface tension"):
        capillary_length(0.0)


def test_drying_settings_from_a_scene_name_their_errors():
    from jaxpaint.render import drying_for

    from types import SimpleNamespace

    from jaxpaint.scene import DryingSpec

    info = SimpleNamespace(materials=("binder", "solvent"),
                           drying=DryingSpec.of(volatile=["solvent"], settling_velocity=1e-7))
    d, volatile = drying_for(info)
    assert volatile == (0.0, 1.0) and float(d.settling_velocity) == 1e-7
    from jaxpaint.params import Materials

    params = Materials.create({"binder": {"viscosity": 2.0}, "solvent": {"viscosity": 1e-3, "surface_tension": 0.07}})
    d, _ = drying_for(info, params=params)  # the quasi-static check takes the volatile liquid's values
    assert float(d.viscosity) == pytest.approx(1e-3) and float(d.surface_tension) == pytest.approx(0.07)
    assert drying_for(SimpleNamespace(materials=("water",), drying=None)) is None  # a scene that does not dry
    with pytest.raises(ValueError, match="settling_velocty"):
        drying_for(info, settling_velocty=1.0)
    with pytest.raises(ValueError, match="ink"):
        drying_for(SimpleNamespace(materials=("water",), drying=DryingSpec.of(volatile=["ink"])))


@pytest.fixture(scope="module")
def wash_2d():
    import jaxpaint as jp

    scene = jp.make_scene("watercolor_wash", dim=2)
    return scene, jp.simulate(scene, 60, chunk=60, progress=False)


def test_watercolor_wash_dries_darker_at_its_pinned_edges(wash_2d):
    from jaxpaint.render import drying_for, render_state

    scene, res = wash_2d
    drying, volatile = drying_for(scene)
    img = render_state(res.state, rest_density=scene.params.rest_density, drying=drying, volatile=volatile)
    before = np.asarray(img["before_drying"]["density"])[0, :, 0]
    after = np.asarray(img["density"])[0, :, 0]
    assert after.sum() == pytest.approx(before.sum(), rel=1e-5)  # float32 budget
    assert img["drying"]["regions"] == 1
    wet = np.asarray(img["height"]).sum() == 0.0  # everything was volatile: no liquid is left
    assert wet
    idx = np.nonzero(after > 0.02 * after.max())[0]
    span = idx[-1] - idx[0]
    centre = after[idx[0] + span // 3: idx[-1] - span // 3].mean()
    assert after[idx[0]: idx[0] + 3].max() > 1.5 * centre and after[idx[-1] - 2: idx[-1] + 1].max() > 1.5 * centre
    # the picture is darker at the edges than in the middle in every colour band
    lin = np.asarray(img["linear"])[0]
    assert np.all(lin[idx[0]: idx[0] + 3].min(0) < lin[idx[0] + span // 3: idx[-1] - span // 3].mean(0))


def test_simulate_writes_the_dried_and_the_wet_picture(tmp_path, capsys):
    from PIL import Image

    from jaxpaint.cli import main

    out = tmp_path / "wash"
    rc = main(["simulate", "watercolor_wash", "--dim", "2", "--steps", "10", "--dry-set", "settling_velocity=1e-7",
               "--out", str(out), "--quiet"])
    assert rc == 0
    image = json.loads((out / "summary.json").read_text())["image"]
    assert image["wet_png"] == "wet.png" and image["drying"]["settings"]["settling_velocity"] == pytest.approx(1e-7)
    final = np.asarray(Image.open(out / "final.png").convert("RGB"), float)
    wet = np.asarray(Image.open(out / "wet.png").convert("RGB"), float)
    assert final.shape == wet.shape and np.abs(final - wet).max() > 10  # drying changed the picture
    rc = main(["simulate", "watercolor_wash", "--dim", "2", "--steps", "1", "--dry-set", "setling=1",
               "--out", str(tmp_path / "bad"), "--quiet"])
    assert rc == 2 and "setling" in capsys.readouterr().err
    rc = main(["simulate", "watercolor_wash", "--dim", "2", "--steps", "1", "--drying", "off",
               "--out", str(tmp_path / "off"), "--quiet"])
    assert rc == 0 and not (tmp_path / "off" / "wet.png").exists()


def test_granulation_moves_pigment_into_the_papers_valleys_and_conserves_it(x64):
    from jaxpaint.film.drying import granulate, paper_texture

    n = 64
    tex = paper_texture((n, n), L / n, L / n, 4e-4, seed=3)
    assert abs(tex.mean()) < 1e-12 and tex.std() == pytest.approx(1.0)
    np.testing.assert_array_equal(tex, paper_texture((n, n), L / n, L / n, 4e-4, seed=3))  # fixed per paper
    wet = np.zeros((n, n), bool)
    wet[8:56, 8:56] = True
    dep = np.where(wet, 1.0, 0.0)[..., None] * np.array([1.0, 2.0])
    same = np.asarray(granulate(dep, tex, wet, 0.0))
    np.testing.assert_array_equal(same, dep)  # none: untouched
    out = np.asarray(granulate(dep, tex, wet, 1.0))
    np.testing.assert_allclose(out.sum((0, 1)), dep.sum((0, 1)), rtol=1e-13)
    np.testing.assert_array_equal(out[~wet], 0.0)  # stays in the wet region
    assert out.min() >= 0.0
    corr = np.corrcoef(out[wet][:, 0], -tex[wet])[0, 1]
    assert corr > 0.3, corr  # valleys (low τ) hold more pigment
    weak = np.asarray(granulate(dep, tex, wet, 0.3))
    assert np.corrcoef(weak[wet][:, 0], -tex[wet])[0, 1] < corr


def test_readme_drying_example_runs_when_pasted(tmp_path):
    import re
    import subprocess
    import sys
    from pathlib import Path

    text = (Path(__file__).resolve().parents[1] / "README.md").read_text()
    section = text[text.index("### Drying"):]
    code = re.search(r"```python\n(.*?)```", section, re.S).group(1)
    proc = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert (tmp_path / "dried.png").stat().st_size > 1000 and "drying_time_s" in proc.stdout
