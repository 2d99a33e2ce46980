"""Brush deposits: a stroke that starts in the film phase (docs/model.md §12.3, Eqs. 42a–e) has
the geometry it was given, the liquid and pigment it was given, and a fit.toml that starts a
stroke in the film phase is checked before anything runs and fits the film's paint."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from jaxpaint.cli import main
from jaxpaint.film import deposit, phase
from jaxpaint.inverse.fitdir import build_problem, read_fit_toml
from jaxpaint.inverse.targets import stroke_geometry

GRID = phase.FilmGrid(extent=(-20e-3, 20e-3, -15e-3, 15e-3), shape=(120, 160), paper_thickness=1e-4)


def test_a_band_has_the_length_width_angle_and_bend_it_was_laid_with():
    # read back by the target package's stroke geometry (image moments, an arc fit): independent code
    state = deposit.brush_stroke(GRID, length=24e-3, width=5e-3, angle=0.5, bend=0.3, edge=0.25e-3)
    geo = stroke_geometry(np.asarray(state.suspended[..., 0]), extent=GRID.extent)
    assert geo.length == pytest.approx(24e-3, rel=0.04)
    assert geo.width == pytest.approx(5e-3, rel=0.08)
    assert abs(math.remainder(geo.angle - 0.5, math.pi)) < 0.02  # y up: counter-clockwise as laid
    assert geo.bend == pytest.approx(0.3, abs=0.06)
    assert np.allclose(geo.centroid, 0.0, atol=GRID.dx)


def test_a_band_holds_thickness_times_its_area_of_liquid_and_concentration_times_that_of_pigment():
    state = deposit.brush_stroke(GRID, length=24e-3, width=6e-3, thickness=1e-4, concentration=40.0, angle=0.2)
    liquid = float(np.sum(np.asarray(state.height, np.float64) - GRID.precursor)) * GRID.cell_area
    pigment = float(np.sum(np.asarray(state.suspended, np.float64))) * GRID.cell_area
    assert liquid == pytest.approx(1e-4 * 24e-3 * 6e-3, rel=0.01)
    assert pigment == pytest.approx(40.0 * liquid, rel=1e-5)
    assert float(np.abs(state.deposited).max()) == 0 and float(np.abs(state.depth).max()) == 0


def test_bristle_streaks_change_the_pigment_load_across_the_stroke_not_the_film():
    state = deposit.brush_stroke(GRID, length=30e-3, width=14e-3, streaks=0.8, streak_period=2e-3)
    middle = slice(44, 76), slice(60, 100)  # inside the band, 3 mm from its edges
    h = np.asarray(state.height)[middle]
    c = (np.asarray(state.suspended[..., 0]) / np.maximum(np.asarray(state.height) - GRID.precursor, 1e-12))[middle]
    assert h.max() / h.min() - 1 < 1e-3
    y = 15e-3 - (np.arange(44, 76) + 0.5) * GRID.dy  # the rows' centres (row 0 at the top)
    expected = 50.0 * (1 + 0.8 * np.sin(2 * np.pi * y / 2e-3))  # Eq. 42c at c0 = 50 kg/m³
    assert np.abs(c - expected[:, None]).max() < 1e-3 * 50.0


def test_a_dry_brush_runs_out_of_paint_at_its_load():
    state = deposit.brush_stroke(GRID, length=30e-3, width=6e-3, load=0.6, edge=0.25e-3)
    row = np.asarray(state.height[60]) - GRID.precursor
    x = GRID.extent[0] + (np.arange(160) + 0.5) * GRID.dx
    painted = x[row > 0.5e-4]
    assert painted.min() == pytest.approx(-15e-3, abs=GRID.dx)
    assert painted.max() == pytest.approx(-15e-3 + 0.6 * 30e-3, abs=GRID.dx)


def test_a_footprint_covers_the_painted_region_and_its_edge_is_the_half_density_contour():
    y, x = np.mgrid[0:80, 0:80] + 0.5
    r = np.hypot(x - 40, y - 40)
    disc = 0.5 * (1 - np.tanh((r - 20) / 1.5)) * 2.0  # density 2, edge at r = 20 cells
    cover = deposit.footprint(disc, cell=1e-4, smoothing=1e-4)
    assert cover[r < 15].min() > 0.99 and cover[r > 25].max() < 0.01
    edge = r[(cover > 0.4) & (cover < 0.6)]
    assert edge.mean() == pytest.approx(20.0, abs=0.7)
    with pytest.raises(ValueError, match="no paint"):
        deposit.footprint(np.zeros((8, 8)), cell=1e-4)


def test_a_uniform_stroke_has_a_uniform_load_up_to_its_edge_and_the_mean_load_is_one():
    y, x = np.mgrid[0:60, 0:90] + 0.5
    cover = ((np.abs(x - 45) < 30) & (np.abs(y - 30) < 12)).astype(float)
    load = deposit.load_map(3.0 * cover, cover, cell=1e-4, smoothing=5e-4)
    assert np.abs(load[cover > 0] - 1.0).max() < 1e-6  # no darkening at the edge (normalised convolution)
    ramp = cover * (1 + (x - 15) / 60)  # heavier towards +x
    load = deposit.load_map(ramp, cover, cell=1e-4, smoothing=5e-4)
    assert np.sum(load * cover) / np.sum(cover) == pytest.approx(1.0, rel=1e-9)
    assert load[30, 70] > 1.2 > 0.8 > load[30, 20]


# ---- fit.toml: a stroke that starts in the film phase ----------------------------------------

FILM_FIT = """
[scene]
preset = "film_stroke"
from_target = true
options = { paper_thickness = 1e-4 }
[target]
image = "target.png"
kind = "photo"
crop = "none"
pixels = 24
[fit]
params = ["paint.viscosity", "paint.capillary_radius"]
method = "lm"
iterations = 2
film_seconds = 200
film_tries = 120
"""


def _case(tmp_path: Path, toml: str) -> Path:
    d = tmp_path / "case"
    d.mkdir(exist_ok=True)
    (d / "fit.toml").write_text(toml)
    img = np.full((32, 48, 3), 240, np.uint8)
    img[10:22, 6:42] = 40
    Image.fromarray(img).save(d / "target.png", dpi=(100, 100))  # 0.254 mm pixels: 12 × 9 mm
    return d


@pytest.mark.parametrize("change, fragment", [
    (("from_target = true", "from_target = true\nsteps = 40"), "starts in the film phase"),
    (("paper_thickness = 1e-4", "paper_thicknes = 1e-4"), "paper_thickness"),
    (("film_seconds = 200", 'film_seconds = 200\nlayer = "total"'), 'layer = "film"'),
    (('"paint.viscosity", ', '"binder.viscosity", '), "no material 'binder'"),
    (('"paint.viscosity", ', '"paint.elasticity", '), "not a film parameter"),
    (("from_target = true", 'from_target = true\ndeposit = "blob"'), "deposit must be one of"),
    (("from_target = true", 'from_target = "yes"'), "from_target must be true or false"),
    (("film_seconds = 200", "film_seconds = 200\ndrying = { settling_velocity = 1e-7 }"), "options"),
])
def test_a_bad_film_stroke_fit_toml_is_named_before_anything_runs(tmp_path, change, fragment):
    d = _case(tmp_path, FILM_FIT.replace(*change))
    with pytest.raises(ValueError, match=fragment):
        read_fit_toml(d)


def test_a_band_deposit_takes_its_geometry_from_the_target_and_an_unknown_option_is_named(tmp_path):
    d = _case(tmp_path, FILM_FIT.replace("from_target = true", 'from_target = true\ndeposit = "band"'))
    problem, start, _ = build_problem(d, read_fit_toml(d))
    geo = problem.about["deposit"]
    assert geo["kind"] == "band" and geo["length"] == pytest.approx(36 * 0.254e-3, rel=0.05)
    assert geo["width"] == pytest.approx(12 * 0.254e-3, rel=0.1)
    assert start == {"paint.viscosity": deposit.WATERCOLOUR_FILM["viscosity"],
                     "paint.capillary_radius": deposit.WATERCOLOUR_FILM["capillary_radius"]}
    d2 = _case(tmp_path, FILM_FIT.replace("paper_thickness = 1e-4", "load_smoothing = 1e-3").replace(
        "from_target = true", 'from_target = true\ndeposit = "band"'))
    with pytest.raises(ValueError, match="load_smoothing"):
        build_problem(d2, read_fit_toml(d2))


def test_a_film_stroke_fit_runs_from_the_cli_and_reports_its_deposit_paper_and_verdicts(tmp_path):
    # with the deposit's contour refined too: its key goes through the verdicts and bound notes
    d = _case(tmp_path, FILM_FIT.replace('"paint.capillary_radius"]', '"paint.capillary_radius", "deposit.level"]'))
    assert main(["fit", str(d), "--quiet"]) == 0
    out = json.loads((d / "results" / "params.json").read_text())
    assert out["film"]["deposit"]["kind"] == "footprint" and out["film"]["grid"] == [16, 24]
    assert out["film"]["paper"]["paper_thickness"] == pytest.approx(1e-4)
    assert out["deposit.level"]["bounds"] == [0.2, 0.8] and 0.2 <= out["deposit.level"]["value"] <= 0.8
    for k in ("paint.viscosity", "paint.capillary_radius", "deposit.level"):
        assert out[k]["verdict"] in ("determined", "weakly determined", "not determined")
        assert math.isfinite(out[k]["value"]) and out[k]["value"] > 0
    assert math.isfinite(out["loss"]) and (d / "results" / "compare.png").exists()


# ---- a wet-in-wet wash (Eq. 42f) --------------------------------------------------------------

WASH_GRID = phase.FilmGrid(extent=(-24e-3, 24e-3, -24e-3, 24e-3), shape=(96, 96), paper_thickness=1e-4)


def test_a_wash_is_a_film_over_the_whole_paper_with_discs_of_paint_dropped_into_it():
    # one disc: its liquid is h_b π R² (the soft edge is symmetric about R), its pigment c₀ times
    # that, and the film's own pigment b c₀ h_w over the whole square
    state = deposit.wash(WASH_GRID, thickness=5e-5, blobs=1, radius_min=6e-3, radius_max=6e-3, blob_thickness=1e-4,
                         concentration=40.0, background=0.25, edge=0.25e-3)
    area = 48e-3 ** 2
    liquid = float(np.sum(np.asarray(state.height, np.float64) - WASH_GRID.precursor)) * WASH_GRID.cell_area
    pigment = float(np.sum(np.asarray(state.suspended, np.float64))) * WASH_GRID.cell_area
    disc = 1e-4 * math.pi * 6e-3 ** 2
    assert liquid == pytest.approx(5e-5 * area + disc, rel=0.01)
    assert pigment == pytest.approx(40.0 * (0.25 * 5e-5 * area + disc), rel=0.01)
    h = np.asarray(state.height) - WASH_GRID.precursor
    assert h.min() == pytest.approx(5e-5, rel=1e-4)  # the film covers every cell
    assert h.max() == pytest.approx(1.5e-4, rel=1e-3)  # film + disc at the disc's centre


def test_a_wash_is_seeded_and_its_discs_are_centred_in_the_inner_part_of_the_paper():
    a, b = (np.asarray(deposit.wash(WASH_GRID, seed=s).suspended[..., 0]) for s in (3, 3))
    c = np.asarray(deposit.wash(WASH_GRID, seed=4).suspended[..., 0])
    assert np.array_equal(a, b) and not np.allclose(a, c)
    # sharp 2 mm discs centred within the inner 70 % (|x|, |y| ≤ 16.8 mm) leave 4 mm of the square clear
    small = np.asarray(deposit.wash(WASH_GRID, blobs=40, radius_min=2e-3, radius_max=2e-3, edge=0.1e-3).suspended[..., 0])
    ring = np.ones(WASH_GRID.shape, bool)
    ring[8:-8, 8:-8] = False  # the outer 4 mm (0.5 mm cells)
    assert small[ring].max() < 1e-6 * small.max() and small.max() > 0
    with pytest.raises(ValueError, match="blobs"):
        deposit.wash(WASH_GRID, blobs=2.5)


WASH_FIT = """
[scene]
preset = "film_wash"
options = { blobs = 3, size = 24e-3, radius_min = 3e-3, radius_max = 5e-3 }
[target]
image = "target.png"
kind = "photo"
crop = "none"
pixel_size = 6.35e-4
pixels = 16
[fit]
params = ["paint.viscosity", "paint.diffusivity_weight"]
method = "lm"
iterations = 1
film_seconds = 300
film_tries = 100
"""


def _wash_case(tmp_path: Path, toml: str) -> Path:
    d = tmp_path / "wash"
    d.mkdir(exist_ok=True)
    (d / "fit.toml").write_text(toml)
    rng = np.random.default_rng(0)
    img = (200 + 40 * rng.random((48, 48, 3))).astype(np.uint8)  # a mottled 30 mm tile (no pixel match)
    img[10:30, 5:25] -= 120
    Image.fromarray(img).save(d / "target.png", dpi=(40, 40))  # 0.635 mm pixels
    Image.fromarray(img[::-1]).save(d / "other.png", dpi=(40, 40))
    return d


@pytest.mark.parametrize("change, fragment", [
    (('preset = "film_wash"', 'preset = "film_wash"\nfrom_target = true'), "nothing taken from the target"),
    (("blobs = 3", "blob = 3"), "blobs"),
    (("film_seconds = 300", "film_seconds = 300\nloss = { l2 = 1.0 }"), "compares statistics"),
    (('image = "target.png"', 'images = ["target.png", "other.png"]'), "film_wash fits the statistics"),
])
def test_a_bad_film_wash_fit_toml_is_named_before_anything_runs(tmp_path, change, fragment):
    d = _wash_case(tmp_path, WASH_FIT.replace(*change))
    with pytest.raises(ValueError, match=fragment):
        read_fit_toml(d)


def test_a_film_wash_fit_compares_statistics_of_its_own_square_with_the_whole_scan(tmp_path):
    d = _wash_case(tmp_path, WASH_FIT)
    problem, start, _ = build_problem(d, read_fit_toml(d))
    assert problem.grid.shape == (16, 16) and problem.pixel_size == pytest.approx(1.5e-3)
    assert problem.target.shape == (20, 20)  # the 30.5 mm scan at the simulated 1.5 mm pixels
    assert problem.loss_weights == {"spectrum": 1.0, "edge": 1.0} and problem.film_seconds == 300
    assert problem.about["deposit"]["blobs"] == 3 and problem.about["deposit"]["kind"] == "wash"
    assert start["paint.viscosity"] == deposit.WATERCOLOUR_FILM["viscosity"]


# ---- the deposit's geometry refined with the paint (issue 15 item 4) -------------------------

def test_a_band_deposit_is_differentiable_in_its_geometry_and_thickness():
    import jax
    import jax.numpy as jnp

    def liquid(width, thickness):
        s = deposit.brush_stroke(GRID, length=24e-3, width=width, thickness=thickness, angle=0.2)
        return jnp.sum(s.height - GRID.precursor) * GRID.cell_area

    d_width, d_thickness = jax.grad(liquid, argnums=(0, 1))(jnp.float32(6e-3), jnp.float32(1e-4))
    # the band holds h₀ L w: ∂/∂w = h₀ L, ∂/∂h₀ = L w (to the 1 % the band holds h₀ L w)
    assert float(d_width) == pytest.approx(1e-4 * 24e-3, rel=0.02)
    assert float(d_thickness) == pytest.approx(24e-3 * 6e-3, rel=0.02)


def test_a_footprint_deposit_at_a_lower_contour_level_covers_more_and_is_differentiable_in_it():
    import jax
    import jax.numpy as jnp

    img = np.zeros((60, 80))
    img[20:40, 10:70] = 1.0
    share = deposit.density_share(img, cell=2.5e-4, smoothing=5e-4)
    cover = {lv: np.asarray(deposit.cover_at(share, lv)) for lv in (0.3, 0.5, 0.7)}
    assert cover[0.3].sum() > cover[0.5].sum() > cover[0.7].sum()
    np.testing.assert_array_equal(cover[0.5], deposit.footprint(img, 2.5e-4, 5e-4))  # the fixed contour
    area = jax.grad(lambda lv: jnp.sum(deposit.cover_at(share, lv)))(jnp.float32(0.5))
    fd = (cover[0.7].sum() - cover[0.3].sum()) / 0.4
    assert float(area) < 0 and float(area) == pytest.approx(fd, rel=0.2)


@pytest.mark.parametrize("params, fragment", [
    ('"paint.viscosity", "deposit.thikness"', "did you mean 'deposit.thickness'"),
    ('"paint.viscosity", "deposit.length"', "not a parameter of this scene"),  # a band's, not a footprint's
])
def test_the_deposit_geometry_a_film_stroke_fit_can_refine_is_named(tmp_path, params, fragment):
    d = _case(tmp_path, FILM_FIT.replace('"paint.viscosity", "paint.capillary_radius"', params))
    with pytest.raises(ValueError, match=fragment):
        read_fit_toml(d)


def test_a_film_stroke_fit_refines_the_deposit_thickness_and_contour_with_the_paint(tmp_path):
    d = _case(tmp_path, FILM_FIT.replace('"paint.viscosity", "paint.capillary_radius"',
                                         '"paint.viscosity", "deposit.thickness", "deposit.level"'))
    problem, start, _ = build_problem(d, read_fit_toml(d))
    assert start["deposit.thickness"] == 1e-4 and start["deposit.level"] == 0.5
    i = problem.space.keys.index("deposit.level")
    assert (problem.space.lower[i], problem.space.upper[i]) == (0.2, 0.8)
    u = np.asarray(problem.space.coords([start[k] for k in problem.space.keys]), np.float32)
    thick = u.copy()
    thick[problem.space.keys.index("deposit.thickness")] = problem.space.coords(
        [start["paint.viscosity"], 2e-4, 0.5])[1]
    import jax

    laid = jax.jit(problem.deposit_at)  # the traced path a fit takes
    h0, h1 = (np.asarray(laid(x).height) - problem.grid.precursor for x in (u, thick))
    np.testing.assert_allclose(h0, np.asarray(problem.deposit.height) - problem.grid.precursor, rtol=1e-5,
                               atol=1e-6 * h0.max())
    assert h1.sum() == pytest.approx(2 * h0.sum(), rel=1e-4)  # twice the film, the same footprint
    # a start given in [fit.init] is the deposit the problem holds and reports
    d2 = _case(tmp_path, FILM_FIT.replace('"paint.viscosity", "paint.capillary_radius"',
                                          '"paint.viscosity", "deposit.thickness"') + '[fit.init]\n"deposit.thickness" = 3e-4\n')
    p2, start2, _ = build_problem(d2, read_fit_toml(d2))
    assert p2.about["deposit"]["thickness"] == 3e-4 == start2["deposit.thickness"]
    assert float(np.max(np.asarray(p2.deposit.height))) == pytest.approx(3e-4 + p2.grid.precursor, rel=1e-3)


def test_a_full_band_can_refine_its_load_from_one_and_a_bad_value_beside_a_traced_one_is_still_named():
    import jax
    import jax.numpy as jnp

    full = deposit.brush_stroke(GRID, length=24e-3, width=6e-3)
    # the dry-brush cut at ℓ = 1 is the stroke's own end: traced and concrete ℓ = 1 give one stroke
    traced = jax.jit(lambda ld: deposit.brush_stroke(GRID, length=24e-3, width=6e-3, load=ld).height)(jnp.float32(1.0))
    np.testing.assert_allclose(np.asarray(traced), np.asarray(full.height), rtol=1e-5, atol=1e-12)
    with pytest.raises(ValueError, match="edge > 0"):
        jax.jit(lambda w: deposit.brush_stroke(GRID, length=24e-3, width=w, edge=-1e-3).height)(jnp.float32(6e-3))
    with pytest.raises(ValueError, match="concentration"):
        jax.jit(lambda h: deposit.brush_stroke(GRID, thickness=h, concentration=-5.0).height)(jnp.float32(1e-4))
    streaky = jax.jit(lambda a: deposit.brush_stroke(GRID, streaks=a).suspended)(jnp.float32(1.5))
    assert float(jnp.min(streaky)) >= 0.0  # a traced amplitude past 1 is held below it: no negative pigment
