"""Paint colours: every paint's pigment is chosen by name from the Kubelka–Munk library
(jaxpaint.colour, docs/model.md §9.1), per preset, in scene files (``[materials.NAME] pigment =
"..."``), from Python (``make_scene(..., pigments={MATERIAL: NAME})``) and on the command line
(``--set MATERIAL.pigment=NAME``); the picture shows the scene's own pigments, several of them
mixing by KM where they lie over one another.

The pictures are of initial states (no simulation): what is checked is which colour the paint
is given, not how it moves. Scenes of one geometry share their compilations.
"""

from __future__ import annotations

import colorsys

import numpy as np
import pytest

import jaxpaint as jp
from jaxpaint import colour as km
from jaxpaint import render
from jaxpaint.cli import main
from jaxpaint.scenes import registry

# two stacked blocks of paint, "under" and "over", on a plate: seen from above, their pigments
# lie in one column, so with two pigments the picture is their KM mixture
TWO_LAYERS = """
dim = 2
spacing = 0.001
steps = 1
[materials.under]
viscosity = 0.05
{under}
[materials.over]
viscosity = 0.05
{over}
[[blocks]]
material = "under"
lower = [-0.006, 0.0]
upper = [0.006, 0.002]
pigment = 0.3
[[blocks]]
material = "over"
lower = [-0.006, 0.002]
upper = [0.006, 0.004]
pigment = 0.3
[plate]
size = [0.03]
"""
EXTENT, SHAPE = (-0.01, 0.01, -0.5, 0.5), (1, 40)  # one image grid for every two-layer picture


def hue(rgb) -> float:
    """Hue of a display-sRGB colour, degrees."""
    return 360.0 * colorsys.rgb_to_hsv(*map(float, rgb))[0]


def hue_distance(a, b) -> float:
    """Angle between the hues of two colours, degrees (0–180)."""
    d = abs(hue(a) - hue(b)) % 360.0
    return min(d, 360.0 - d)


def painted_colour(scene, extent=None, shape=None, where=None) -> np.ndarray:
    """Mean display-sRGB colour of the painted pixels (pigment density above half its maximum,
    and inside ``where(x)`` if given) of the scene's initial state, pictured with its pigments."""
    img = render.render_state(scene.state, scene.view.pigments, extent=extent, shape=shape)
    dens = np.asarray(img["density"]).sum(-1)
    keep = dens > 0.5 * dens.max()
    if where is not None:
        x, _ = render.pixel_centres(tuple(img["extent"]), tuple(img["shape"]))
        keep &= where(x)[None, :]
    assert keep.any()
    return np.asarray(img["srgb"])[keep].mean(0)


def two_layer_scene(tmp_path, under: str = "", over: str = ""):
    text = TWO_LAYERS.format(under=under and f'pigment = "{under}"', over=over and f'pigment = "{over}"')
    path = tmp_path / f"two_layers_{under or 'none'}_{over or 'none'}.toml".replace(" ", "_")
    path.write_text(text)
    return jp.make_scene(str(path))


def two_layer_colour(tmp_path, under: str = "", over: str = "") -> np.ndarray:
    return painted_colour(two_layer_scene(tmp_path, under, over), EXTENT, SHAPE)


# --------------------------------------------------------------------------------------------
# Presets
# --------------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def drop():
    return jp.make_scene("watercolor_drop")


@pytest.fixture(scope="module")
def blobs():
    return jp.make_scene("viscoelastic_compare")


def test_two_presets_are_painted_in_different_colours(drop, blobs):
    a, b = painted_colour(drop), painted_colour(blobs)
    assert drop.view.pigments == ("phthalo blue",)
    assert hue(a) == pytest.approx(hue(km.to_srgb(km.pigment("phthalo blue").swatch(paper_reflectance=0.88))[0]),
                                   abs=15.0)
    assert hue_distance(a, b) > 60.0, (a, b)


def test_the_three_blobs_of_the_viscoelastic_comparison_can_be_told_apart(blobs):
    assert len(set(blobs.view.pigments)) == 3 and blobs.cfg.features.n_pigments == 3
    r = 5 * blobs.cfg.spacing  # the blobs' radius; their centres are 4r apart
    colours = [painted_colour(blobs, where=lambda x, c=c: np.abs(x - c) < r) for c in (-4 * r, 0.0, 4 * r)]
    for i in range(3):
        for j in range(i):
            assert hue_distance(colours[i], colours[j]) > 25.0, (i, j, colours)


def test_make_scene_takes_a_pigment_per_material(drop):
    sienna = jp.make_scene("watercolor_drop", pigments={"binder": "burnt sienna"})
    assert sienna.view.pigments == ("burnt sienna",)
    red, _, blue = painted_colour(sienna)
    assert red > 1.5 * blue  # burnt sienna: an earth red
    b = painted_colour(drop)
    assert b[2] > 1.5 * b[0]  # the preset's own phthalo blue, for contrast
    np.testing.assert_array_equal(np.asarray(sienna.state.fluid.pigment), np.asarray(drop.state.fluid.pigment))


# --------------------------------------------------------------------------------------------
# Scene files
# --------------------------------------------------------------------------------------------

def test_a_scene_file_paints_in_the_pigment_it_names(tmp_path):
    red, _, blue = two_layer_colour(tmp_path, "burnt sienna", "burnt sienna")
    assert red > 1.5 * blue
    plain = two_layer_colour(tmp_path)  # naming none: the library's first colour, ultramarine
    assert plain[2] > 1.5 * plain[0]


def test_two_pigments_in_one_scene_mix_between_their_single_colours(tmp_path):
    rose = two_layer_colour(tmp_path, "quinacridone rose", "quinacridone rose")
    yellow = two_layer_colour(tmp_path, "hansa yellow", "hansa yellow")
    scene = two_layer_scene(tmp_path, "quinacridone rose", "hansa yellow")
    assert scene.view.pigments == ("quinacridone rose", "hansa yellow") and scene.cfg.features.n_pigments == 2
    mixed = painted_colour(scene, EXTENT, SHAPE)
    lo, hi = np.minimum(rose, yellow), np.maximum(rose, yellow)
    assert np.all(mixed >= lo) and np.all(mixed <= hi), (rose, mixed, yellow)
    # a mixture, not one of the two: the green band sits well inside the span it has
    assert lo[1] + 0.2 * (hi[1] - lo[1]) < mixed[1] < hi[1] - 0.2 * (hi[1] - lo[1])
    # rose and yellow make an orange: its hue lies between theirs (rose ~323°, yellow ~53°)
    assert hue_distance(mixed, rose) < hue_distance(rose, yellow)
    assert hue_distance(mixed, yellow) < hue_distance(rose, yellow)


# --------------------------------------------------------------------------------------------
# Unknown names, wherever they are given
# --------------------------------------------------------------------------------------------

def test_a_misspelt_pigment_is_an_error_naming_the_closest(tmp_path):
    with pytest.raises(ValueError, match="'burnt sienna'"):
        km.pigment("burnt siena")
    with pytest.raises(ValueError, match="'phthalo blue'"):
        km.pigment("Phtalo Blue")
    with pytest.raises(ValueError, match="'burnt sienna'"):
        jp.make_scene("watercolor_drop", pigments={"binder": "burnt siena"})
    path = tmp_path / "typo.toml"
    path.write_text(TWO_LAYERS.format(under='pigment = "quinacridone rse"', over=""))
    with pytest.raises(ValueError, match=r"materials\.under\.pigment.*'quinacridone rose'"):
        jp.make_scene(str(path))


def test_the_command_line_checks_and_passes_the_pigment_before_building(tmp_path, capsys, monkeypatch):
    from dataclasses import replace

    built = {}

    def capture(**kw):
        built.update(kw)
        raise ValueError("captured")

    monkeypatch.setitem(registry.PRESETS, "watercolor_drop",
                        replace(registry.PRESETS["watercolor_drop"], build=capture))
    rc = main(["simulate", "watercolor_drop", "--set", "binder.pigment=burnt siena", "--out", str(tmp_path), "--quiet"])
    assert rc == 2 and not built  # refused before the scene was built
    assert "'burnt sienna'" in capsys.readouterr().err
    rc = main(["simulate", "watercolor_drop", "--set", 'binder.pigment="burnt sienna"', "--out", str(tmp_path),
               "--quiet"])
    assert rc == 2 and built["pigments"] == {"binder": "burnt sienna"}


# --------------------------------------------------------------------------------------------
# The library's white
# --------------------------------------------------------------------------------------------

def test_titanium_white_hides_black_paper_and_leaves_white_paper_white():
    white = km.pigment("titanium white")
    layer = np.array([km.DEFAULT_REFERENCE_DENSITY])
    on_black = np.asarray(km.render_colour(layer, white, 0.03))
    on_white = np.asarray(km.render_colour(layer, white, 0.95))
    assert np.all(on_black > 0.4)  # a thin coat of white greys black paper from 0.03 ...
    assert np.all(np.abs(on_white - 0.95) < 0.03)  # ... and barely touches white paper
    # a transparent pigment of the same density does not lighten black paper: the white's
    # scattering does it
    blue = np.asarray(km.render_colour(layer, km.pigment("phthalo blue"), 0.03))
    assert np.all(blue < 0.1)
    assert km.pigment("ivory black").names == ("black",)
