"""The paper in the picture (docs/model.md §9.3, issue 17 item 2).

Specifications: the bare paper's colour varies (it is not one flat colour), at the grain the
paper was given; the same seed draws the same sheet and another seed another; canvas shows its
weave along both axes; the watercolour and canvas papers differ in colour; granulating pigment
collects in the valleys of the very height field the picture shows; the texture leaves the
picture's gradients finite; a bad paper setting in a scene file or in ``--set`` is an error
naming it; the presets put acrylic paint on canvas and watercolour on paper."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxpaint import colour as km
from jaxpaint import render
from jaxpaint.film.drying import Drying, paper_texture
from jaxpaint.physics.boundary import plane
from jaxpaint.scenes.geometry import lattice_block
from jaxpaint.state import Boundary, Fluid, State

N = 256  # pixels a side of the bare-paper images
PX_PER_GRAIN = 6  # the grain spans 6 pixels: well inside the grid's Nyquist limit (2 pixels)


def bare(paper: km.Paper, n: int = N, px_per_grain: float = PX_PER_GRAIN):
    """The paper alone on an n × n grid of grain / px_per_grain pixels: (height τ, linear colour, dx)."""
    side = n * paper.grain / px_per_grain
    tau, lin = render.paper_layers(paper, (0.0, side, 0.0, side), (n, n))
    return tau, lin, side / n


def radial_spectrum(field: np.ndarray, dx: float, bins_per_octave: int = 6):
    """The radially averaged power spectrum of a square image: the mean |FFT|² over annuli
    2^(1/6) wide in |k| (1/m), from 2 cycles per image to the Nyquist limit; empty annuli left out.
    Returns (annulus centres |k|, mean power)."""
    n = field.shape[0]
    power = np.abs(np.fft.fft2(field - field.mean())) ** 2
    k = np.fft.fftfreq(n, dx)
    kk = np.hypot(k[None, :], k[:, None]).ravel()
    kmin, kmax = 2.0 / (n * dx), 0.5 / dx
    edges = kmin * 2.0 ** (np.arange(int(np.log2(kmax / kmin) * bins_per_octave) + 1) / bins_per_octave)
    idx = np.digitize(kk, edges)
    count = np.bincount(idx, minlength=len(edges) + 1)[1:len(edges)]
    total = np.bincount(idx, weights=power.ravel(), minlength=len(edges) + 1)[1:len(edges)]
    ok = count > 0
    return np.sqrt(edges[1:] * edges[:-1])[ok], total[ok] / count[ok]


def spectral_peak(field: np.ndarray, dx: float) -> float:
    """The |k| (1/m) at which the radially averaged spectrum peaks: the power-weighted mean of
    ln|k| over the annuli holding more than a quarter of the largest power. (A centroid, not the
    arg-max: the peak is broad, a log-normal in |k|, and on 256² pixels the arg-max of single
    annuli scatters by ±20 % from seed to seed while the centroid stays within ±8 %.)"""
    kc, pw = radial_spectrum(field, dx)
    top = pw > 0.25 * pw.max()
    return float(np.exp(np.sum(pw[top] * np.log(kc[top])) / np.sum(pw[top])))


# --------------------------------------------------------------------------------------------
# The bare paper
# --------------------------------------------------------------------------------------------

@pytest.mark.parametrize("kind", ["watercolour", "canvas"])
def test_bare_paper_is_not_one_flat_colour(kind):
    _, lin, _ = bare(km.Paper(kind))
    srgb = np.asarray(km.to_uint8(km.to_srgb(lin)), np.float64)
    # at least 2 levels of the 8-bit PNG (a uniform paper has std 0; 2/255 is the smallest
    # spread that is texture rather than one rounding step): measured 5.2 (watercolour) and
    # 6.8 (canvas) levels
    assert srgb.std(axis=(0, 1)).min() > 2.0
    # and it is the paper's colour on average: within 2 % of the set reflectance per band
    np.testing.assert_allclose(lin.mean((0, 1)), km.Paper(kind).colour, rtol=0.02)


@pytest.mark.parametrize("grain", [7e-4, 2e-3])
def test_watercolour_grain_is_the_peak_of_its_spectrum(grain):
    tau, _, dx = bare(km.Paper("watercolour", grain=grain, seed=5))
    # within a factor 1.15: over seeds 0–11 at this size the estimate fell within 0.92–1.05 of
    # 1/grain; a paper √2 coarser or finer (a different paper) falls outside
    assert spectral_peak(tau, dx) * grain == pytest.approx(1.0, rel=0.15)
    # the colour carries the same grain (it is the height, shaded)
    _, lin, _ = bare(km.Paper("watercolour", grain=grain, seed=5))
    assert spectral_peak(lin[..., 1], dx) * grain == pytest.approx(1.0, rel=0.15)


def test_same_seed_same_sheet_other_seed_other_sheet():
    a = bare(km.Paper(seed=3))[1]
    np.testing.assert_array_equal(a, bare(km.Paper(seed=3))[1])
    b = bare(km.Paper(seed=4))[1]
    assert np.abs(a - b).mean() > 0.5 * a.std()  # not a shade of the same sheet: nearly independent
    # the sheet lives in paper coordinates: a window onto part of it shows that part
    paper = km.Paper(seed=3)
    side = N * paper.grain / PX_PER_GRAIN
    dx = side / N
    part, _ = render.paper_layers(paper, (64 * dx, 192 * dx, 64 * dx, 192 * dx), (128, 128))
    whole = bare(paper)[0]
    np.testing.assert_allclose(part, whole[64:192, 64:192], atol=1e-9)


def test_canvas_has_its_weave_period_along_both_axes():
    pitch = 1e-3
    paper = km.Paper("canvas", grain=pitch, seed=2)
    n = 240  # 40 thread pitches of 6 pixels: the pitch falls on an FFT bin
    tau, _, dx = bare(paper, n=n)
    power = np.abs(np.fft.fft2(tau - tau.mean())) ** 2
    k = np.fft.fftfreq(n, dx)
    half = n // 2
    along_x = k[1 + np.argmax(power[0, 1:half])]  # ky = 0
    along_y = k[1 + np.argmax(power[1:half, 0])]  # kx = 0
    assert along_x == pytest.approx(1 / pitch, rel=1e-9)
    assert along_y == pytest.approx(1 / pitch, rel=1e-9)
    # a weave, not isotropic bumps: along the axes the power at |k| = 1/pitch is far above
    # that of the diagonal at the same |k| (isotropic paper: equal on average)
    j = round((1 / pitch) / np.sqrt(2) * n * dx)
    assert power[0, 40] > 30 * power[j, j]
    bumps, _, _ = bare(km.Paper("watercolour", grain=pitch, seed=2), n=n)
    pb = np.abs(np.fft.fft2(bumps)) ** 2
    assert pb[0, 40] < 30 * pb[j - 2:j + 3, j - 2:j + 3].mean()


def test_canvas_is_a_greyer_white_than_watercolour_paper():
    def look(kind):
        return np.asarray(km.to_srgb(bare(km.Paper(kind))[1].mean((0, 1))))

    water, canvas = look("watercolour"), look("canvas")
    assert water[0] - water[2] > 0.04  # warm: red above blue by > 10 levels of 255
    assert abs(canvas[0] - canvas[2]) < abs(water[0] - water[2]) / 2  # greyer
    assert canvas.mean() < water.mean()


def test_a_grain_below_two_pixels_fades_instead_of_aliasing():
    fine, _, _ = bare(km.Paper(grain=1e-4), px_per_grain=0.8)  # 0.8 pixels per grain
    assert fine.std() < 0.3  # the resolved paper has std ≈ 0.93 (pixel averaging)
    assert bare(km.Paper())[0].std() > 0.8


def test_a_2d_scenes_row_is_the_sheet_along_y_0():
    paper = km.Paper(seed=1)
    row, lin = render.paper_layers(paper, (0.0, 0.03, -0.5, 0.5), (1, 400), dim=2)
    thin, _ = render.paper_layers(paper, (0.0, 0.03, -5e-9, 5e-9), (1, 400))  # a 3D strip 10 nm wide
    np.testing.assert_allclose(row, thin, atol=1e-6)
    assert row.shape == (1, 400) and lin.shape == (1, 400, 3) and row.std() > 0.5


# --------------------------------------------------------------------------------------------
# Granulation into the valleys the picture shows
# --------------------------------------------------------------------------------------------

DP = 1e-3
PAPER = km.Paper(grain=1.5e-3, seed=4)
EXTENT = (0.0, 0.024, 0.0, 0.024)
SHAPE = (96, 96)


RHO = 1000.0  # kg/m³


def picture_state(x: np.ndarray, paper_x: np.ndarray, pigment: float) -> State:
    """A state holding what the picture reads (fluid positions, masses, pigment; the paper's
    particles and deposit), without the neighbour lists a simulation needs (building those
    compiles the neighbour search, which this file does not test)."""
    n, m = len(x), len(paper_x)
    f32 = jnp.float32
    zeros = jnp.zeros((n,), f32)
    fluid = Fluid(x=jnp.asarray(x, f32), v=jnp.zeros_like(jnp.asarray(x, f32)), mass=jnp.full((n,), RHO * DP ** 3, f32),
                  material=jnp.zeros((n,), jnp.int32), rho=jnp.full((n,), RHO, f32), pressure=zeros,
                  pigment=jnp.full((n, 1), pigment, f32), absorbed=zeros, penetration=zeros)
    mz = jnp.zeros((m,), f32)
    boundary = Boundary(x=jnp.asarray(paper_x, f32), volume=mz + DP ** 3, velocity=jnp.zeros((m, 3), f32),
                        paper=jnp.ones((m,), bool), pigment=jnp.zeros((m, 1), f32), absorbed_mass=mz, cells=None,
                        pore_volume=mz, pore_liquid=jnp.zeros((m, 1), f32), pore_pigment=jnp.zeros((m, 1), f32),
                        pore_neighbors=jnp.zeros((m, 0), jnp.int32))
    return State(fluid=fluid, boundary=boundary, fluid_nbrs=None, boundary_nbrs=None, x_ref=fluid.x,
                 time=jnp.zeros((), f32), step=jnp.zeros((), jnp.int32), health=None,
                 pigment_internal=jnp.zeros((1,), f32))


@pytest.fixture(scope="module")
def dried():
    """A 16 × 16 × 2-particle film of pigmented liquid on a 24 mm sheet, dried on PAPER with
    granulation 0.7 and with none (pigment settling fast, so the deposit is even before it
    granulates)."""
    st = picture_state(lattice_block(np.array([0.004, 0.004, 0.0]), (16, 16, 2), DP),
                       plane([0.0, 0.0], [0.024, 0.024], DP, height=-0.5 * DP), 0.3)
    out = {}
    for g in (0.7, 0.0):
        drying = Drying(granulation=g, settling_velocity=1e-3, steps=100)
        out[g] = render.render_state(st, ["burnt sienna"], extent=EXTENT, shape=SHAPE, rest_density=RHO,
                                     drying=drying, paper=PAPER)
    return out


def test_granulating_pigment_collects_in_the_valleys_the_picture_shows(dried):
    tau = dried[0.7]["paper_height"]
    np.testing.assert_array_equal(tau, render.paper_layers(PAPER, EXTENT, SHAPE)[0])
    dep = np.asarray(dried[0.7]["deposited"])[..., 0]
    flat = np.asarray(dried[0.0]["deposited"])[..., 0]
    inside = flat > 0.5 * flat.max()
    assert inside.sum() > 2000
    # more pigment where the paper is low: measured correlation 0.53 with granulation, −0.007 without
    assert np.corrcoef(dep[inside], -tau[inside])[0, 1] > 0.3
    assert abs(np.corrcoef(flat[inside], -tau[inside])[0, 1]) < 0.1
    # it is the picture's own height field that pigment follows, not the drying stage's
    # separate texture (Drying.paper_grain / paper_seed): measured 0.87 against ≈ 0
    gain = dep[inside] / flat[inside] - 1
    own = paper_texture(SHAPE, 0.024 / 96, 0.024 / 96, Drying().paper_grain, Drying().paper_seed)
    assert np.corrcoef(gain, -tau[inside])[0, 1] > 0.6
    assert abs(np.corrcoef(gain, -own[inside])[0, 1]) < 0.1
    # granulation only moves pigment: the budget is kept (float32)
    assert dep.sum() == pytest.approx(flat.sum(), rel=1e-5)
    # and the valleys are the darker paper in the picture
    ground = render.paper_layers(PAPER, EXTENT, SHAPE)[1]
    assert np.corrcoef(ground[..., 1].ravel(), tau.ravel())[0, 1] > 0.99


def test_gradients_through_the_picture_on_a_textured_paper_stay_finite():
    _, ground = render.paper_layers(PAPER, EXTENT, (24, 24))
    pig = km.pigments("burnt sienna", "phthalo blue", reference_density=1e-3)
    dens = jnp.asarray(np.random.default_rng(0).uniform(0, 2e-3, (24, 24, 2)))

    def brightness(d):
        return jnp.sum(km.render_layers(d, 0.5 * d, pig, jnp.asarray(ground, d.dtype)))

    brightness = jax.jit(brightness)
    g = np.asarray(jax.jit(jax.grad(brightness))(dens))
    assert np.all(np.isfinite(g)) and np.abs(g).max() > 0
    e = jnp.zeros_like(dens).at[5, 7, 1].set(1e-5)
    fd = (brightness(dens + e) - brightness(dens - e)) / 2e-5
    assert g[5, 7, 1] == pytest.approx(float(fd), rel=2e-2)


def test_default_picture_size_has_a_long_side_of_at_least_min_size():
    st = picture_state(lattice_block(np.array([0.004, 0.004, 0.0]), (16, 16, 2), DP),
                       plane([0.0, 0.0], [0.024, 0.024], DP, height=-0.5 * DP), 0.3)
    big = render.render_state(st, ["burnt sienna"], paper=PAPER, min_size=render.DEFAULT_IMAGE_SIZE)
    assert max(big["shape"]) == 512 and big["srgb"].shape[:2] == tuple(big["shape"])
    assert big["extent"] == list(render.image_extent(st))  # the same paper area, in finer pixels
    assert max(render.image_shape(big["extent"], 4 / DP)) < 100  # what 4 pixels per spacing would give
    # an explicit resolution is what it says, whatever min_size asks
    fixed = render.render_state(st, ["burnt sienna"], resolution=2000.0, min_size=512)
    x0, x1, y0, y1 = fixed["extent"]
    assert fixed["shape"] == [round((y1 - y0) * 2000), round((x1 - x0) * 2000)]


# --------------------------------------------------------------------------------------------
# Settings: scene files, --set, presets
# --------------------------------------------------------------------------------------------

SCENE = """
dim = 2
spacing = 0.001
steps = 1
[materials.paint]
viscosity = 0.05
[[blocks]]
material = "paint"
pigment = 0.3
lower = [-0.004, 0.0]
upper = [0.004, 0.002]
[paper]
{paper}
"""


def test_scene_file_paper_settings_and_errors_naming_the_key(tmp_path):
    from jaxpaint.scenes.from_file import SceneFileError, read_scene_file

    def read(paper: str):
        path = tmp_path / "paper.toml"
        path.write_text(SCENE.format(paper=paper))
        return read_scene_file(path)

    look = read('kind = "canvas"\ngrain = 0.002\nseed = 7\ncolour = [0.7, 0.7, 0.68]').surface.look
    assert look == km.Paper("canvas", grain=2e-3, seed=7, colour=(0.7, 0.7, 0.68))
    assert read("").surface.look == km.Paper()
    for text, named in [('kind = "linen"', "paper.kind"), ("grian = 0.001", "paper.grian"),
                        ("grain = -0.001", "paper.grain"), ("seed = 1.5", "paper.seed"),
                        ("colour = [1.2, 0.9, 0.9]", "paper.colour"), ('colour = "white"', "paper.colour"),
                        ("contrast = 0.7", "paper.contrast")]:
        with pytest.raises(SceneFileError, match=named.replace(".", r"\.")):
            read(text)
    with pytest.raises(SceneFileError, match="did you mean 'grain'"):
        read("grian = 0.001")


def test_set_paper_settings_and_errors_naming_the_key(capsys):
    from jaxpaint.cli import _parse_set, main

    sets = _parse_set(["paper.kind=canvas", "paper.grain=2e-3", "paper.seed=9", "paper.colour=0.7,0.7,0.65"])
    assert km.Paper().with_settings(**{k.split(".", 1)[1]: v for k, v in sets.items()}) == \
        km.Paper("canvas", grain=2e-3, seed=9, colour=(0.7, 0.7, 0.65))
    for item, named in [("paper.kind=linen", "paper.kind"), ("paper.grian=1e-3", "paper.grian"),
                        ("paper.grain=big", "paper.grain"), ("paper.seed=-1", "paper.seed"),
                        ("paper.colour=0.9,0.9", "paper.colour")]:
        assert main(["simulate", "watercolor_drop", "--set", item, "--out", "/nonexistent/never-written"]) == 2
        err = capsys.readouterr().err
        assert f"--set {named}" in err, err


def test_presets_put_acrylic_on_canvas_and_watercolour_on_paper(monkeypatch):
    from jaxpaint.scene import View
    from jaxpaint.scenes import paint

    assert View().paper == km.Paper("watercolour")  # every scene's picture has a paper
    # what each preset asks the scene to show, without building it (no neighbour lists)
    monkeypatch.setattr(paint, "build_scene", lambda *a, **kw: kw["view"])
    from jaxpaint.scenes import pour

    monkeypatch.setattr(pour, "_room_at_the_canvas", lambda view: view)  # (it sizes the built scene's lists)
    looks = {name: getattr(paint, name)(dim=2).paper for name in
             ("pollock_pour", "viscoelastic_compare", "watercolor_drop", "watercolor_wash", "flower", "logo_drop")}
    assert {n for n, p in looks.items() if p.kind == "canvas"} == {"pollock_pour", "viscoelastic_compare"}
    assert looks["pollock_pour"] == km.Paper("canvas", grain=3e-3)
    assert looks["watercolor_drop"] == km.Paper("watercolour")  # cold-pressed, 0.7 mm
    assert looks["flower"] == looks["logo_drop"] == km.Paper("watercolour", grain=3e-3)  # coarse, for 5–10 mm particles
