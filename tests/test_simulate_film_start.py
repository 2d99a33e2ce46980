"""`jaxpaint simulate film_stroke | film_wash --film SECONDS` (issue 14 item 2, docs/model.md §12.3):
a scene that starts in the film phase from a brush deposit of physical thickness, no SPH run,
carried wet to dry by the film phase (Eqs. 31–41) with the deposit, paper and paint of
``--set KEY=VALUE``; it writes what a film phase after an SPH run writes, keeps the liquid and
the pigment it was given, and names a bad argument before anything runs.

Small grids (0.5 mm and 1 mm cells) keep the two compilations to a few seconds each.
"""

import json
import math

import numpy as np
import pytest
from PIL import Image

from jaxpaint.cli import (
    STROKE_MARGIN,
    _check_film_start,
    _film_start_grid,
    build_parser,
    main,
)
from jaxpaint.film import deposit as dep

# a 20 x 6 mm band of 50 µm of paint at 40 kg/m³ on a 0.15 mm paper, dried over 10 minutes
L, W, H0, C0 = 0.02, 0.006, 5e-5, 40.0
CELL = 5e-4  # --resolution 2000 px/m
STROKE = ["--set", f"length={L}", "--set", f"width={W}", "--set", f"thickness={H0}", "--set", f"concentration={C0}",
          "--set", "viscosity=0.1", "--set", "paper_thickness=1.5e-4"]


@pytest.fixture(scope="module")
def stroke(tmp_path_factory):
    out = tmp_path_factory.mktemp("film_stroke")
    # 30 frames: their times (k 600/29 s) are not float32 numbers, the film's time is
    code = main(["simulate", "film_stroke", "--film", "600", "--frames", "30", "--resolution", str(1 / CELL),
                 "--quiet", "--out", str(out), *STROKE])
    assert code == 0
    summary = json.loads((out / "summary.json").read_text())
    with np.load(out / "film.npz") as z:
        fields = {k: z[k] for k in z.files}
    return out, summary, fields


@pytest.fixture(scope="module")
def wash_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("film_wash")
    code = main(["simulate", "film_wash", "--film", "120", "--resolution", "1000", "--quiet", "--out", str(out),
                 "--set", "blobs=3", "--set", "seed=2"])
    assert code == 0
    return out, json.loads((out / "summary.json").read_text())


def test_a_stroke_writes_the_dried_paper_its_fields_an_animation_and_a_summary(stroke):
    out, summary, fields = stroke
    assert sorted(summary["film"]["files"]) == ["film.gif", "film.npz", "film_final.png"]
    for name in ("film.gif", "film.npz", "film_final.png", "summary.json"):
        assert (out / name).stat().st_size > 0
    assert not (out / "state.npz").exists()  # no SPH run
    assert summary["film"]["frame_times"] == pytest.approx(np.linspace(0.0, 600.0, 30), rel=1e-6)
    with Image.open(out / "film.gif") as gif:
        assert gif.size[0] == summary["grid"][1]
    assert summary["scene"] == "film_stroke" and summary["film_seconds"] == 600.0
    assert summary["film"]["seconds"] == pytest.approx(600.0, rel=1e-6)
    # the box around the band: 5 mm of paper on every side, in 0.5 mm cells
    assert summary["grid"] == [round((W + 2 * STROKE_MARGIN) / CELL), round((L + 2 * STROKE_MARGIN) / CELL)]
    assert summary["cell_m"] == pytest.approx(CELL)
    assert fields["dried"].shape == (*summary["grid"], 1)
    # the --set values reached the deposit, the paper and the paint that ran
    assert summary["deposit"]["length"] == L and summary["deposit"]["width"] == W
    assert summary["paper"]["paper_thickness"] == 1.5e-4 and float(fields["paper_thickness"]) == 1.5e-4
    assert summary["film"]["paint"]["viscosity"] == pytest.approx(0.1, rel=1e-6)
    assert summary["paint"]["evaporation_rate"] == dep.WATERCOLOUR_FILM["evaporation_rate"]  # an unset key's default
    assert summary["film_wall_time"] > 0 and summary["command_wall_time"] >= summary["film_wall_time"]


def test_a_stroke_keeps_its_liquid_and_pigment_and_they_are_what_the_brush_laid(stroke):
    _, summary, _ = stroke
    b0, b1 = summary["film"]["budgets"]["hand_off"], summary["film"]["budgets"]["end"]
    assert abs(summary["film"]["liquid_drift"]) < 1e-5
    assert b1["pigment_total"][0] == pytest.approx(b0["pigment_total"][0], rel=1e-5)
    # the deposit, independently: a band of L x W x h0 of liquid at c0 (soft edges keep the area)
    assert b0["liquid_total"] == pytest.approx(L * W * H0, rel=1e-2)
    assert b0["pigment_total"][0] == pytest.approx(L * W * H0 * C0, rel=1e-2)
    assert b1["pigment_total"][0] == pytest.approx(L * W * H0 * C0, rel=1e-2)
    # dried: the film is gone (soaked in or evaporated), its pigment held by the paper
    assert b1["film_liquid"] < 1e-3 * b0["film_liquid"]
    assert b1["pigment_suspended"][0] < 1e-6 * b0["pigment_total"][0]


def test_the_dried_stroke_covers_the_laid_length_and_width(stroke):
    _, _, fields = stroke
    dried = fields["dried"][..., 0]
    painted = dried > 0.5 * C0 * H0  # half the laid areal density (kg/m²)
    cols, rows = np.flatnonzero(painted.any(axis=0)), np.flatnonzero(painted.any(axis=1))
    assert (cols[-1] - cols[0] + 1) * CELL == pytest.approx(L, abs=1e-3)
    assert (rows[-1] - rows[0] + 1) * CELL == pytest.approx(W, abs=1e-3)
    # centred on the grid, and no pigment out on the bare paper beyond the margin's first 2 mm
    assert (cols[0] + cols[-1] + 1) / 2 == pytest.approx(dried.shape[1] / 2, abs=1)
    far = np.ones_like(painted)
    far[rows[0] - 4:rows[-1] + 5, cols[0] - 4:cols[-1] + 5] = False
    assert dried[far].max(initial=0.0) < 1e-3 * C0 * H0


@pytest.mark.parametrize("angle", [0.0, math.pi / 2, 0.6])
def test_a_stroke_grid_is_the_box_around_its_band_with_a_margin(angle):
    """Turned, the box turns with it; bent, it grows by the arc: the band lies inside the grid
    with paper all around it."""
    settings = {"length": 0.03, "width": 0.008, "angle": angle, "bend": 0.5}
    grid = _film_start_grid("film_stroke", settings, dep.PAPER, 2.5e-4)
    assert grid.dx == pytest.approx(2.5e-4) and grid.dy == pytest.approx(2.5e-4)
    if angle == 0.0:  # 30 mm + 2 margins along; 8 mm, the arc's 2/π x bend x width, 2 margins across
        assert grid.shape[1] * grid.dx == pytest.approx(0.03 + 2 * STROKE_MARGIN, abs=2.5e-4)
        assert grid.shape[0] * grid.dy == pytest.approx(0.008 * (1 + 2 / math.pi) + 2 * STROKE_MARGIN, abs=2.5e-4)
    cover, _ = dep.stroke_profile(grid, **settings)
    assert cover.max() > 0.99
    border = np.concatenate([cover[0], cover[-1], cover[:, 0], cover[:, -1]])
    assert border.max() < 1e-6


def test_a_wash_is_its_square_of_paper_and_keeps_its_liquid_and_pigment(wash_run):
    out, summary = wash_run
    assert summary["grid"] == [48, 48] and summary["extent_m"] == pytest.approx([-0.024, 0.024, -0.024, 0.024])
    assert (out / "film_final.png").exists() and (out / "film.npz").exists()
    film = summary["film"]
    b0, b1 = film["budgets"]["hand_off"], film["budgets"]["end"]
    assert abs(film["liquid_drift"]) < 1e-5
    assert b1["pigment_total"][0] == pytest.approx(b0["pigment_total"][0], rel=1e-5)
    # what the wash of these settings lays on that square (jaxpaint.film.deposit.wash, Eq. 42f)
    grid = _film_start_grid("film_wash", {"size": 0.048}, dep.PAPER, 1e-3)
    laid = dep.wash(grid, blobs=3, seed=2, background=0.2)
    assert b0["pigment_total"][0] == pytest.approx(float(np.asarray(laid.suspended, np.float64).sum()) * 1e-6,
                                                   rel=1e-5)
    assert summary["deposit"]["blobs"] == 3 and summary["deposit"]["seed"] == 2


@pytest.mark.parametrize(("scene", "item", "named"), [
    ("film_stroke", "lenght=0.03", ["'lenght'", "did you mean 'length'"]),
    ("film_stroke", "viscosty=0.1", ["'viscosty'", "did you mean 'viscosity'"]),
    ("film_wash", "blob_thikness=1e-4", ["'blob_thikness'", "did you mean 'blob_thickness'"]),
    ("film_wash", "streaks=0.5", ["'streaks'", "film_wash has no setting"]),  # a stroke's key
    ("film_stroke", "width=wide", ["width", "'wide' is not a finite number"]),
    ("film_stroke", "paper_thickness=nan", ["paper_thickness", "not a finite number"]),
])
def test_a_bad_setting_is_named_before_anything_runs(scene, item, named, tmp_path, capsys):
    out = tmp_path / "never"
    assert main(["simulate", scene, "--film", "600", "--set", item, "--quiet", "--out", str(out)]) == 2
    err = capsys.readouterr().err
    for text in named:
        assert text in err
    assert not out.exists()


@pytest.mark.parametrize(("extra", "named"), [
    ([], "--film SECONDS"),
    (["--film", "60", "--time", "60"], "--time is its synonym"),
    (["--film", "60", "--steps", "10"], "--steps"),
    (["--film", "60", "--adaptive-dt"], "--adaptive-dt"),
    (["--film", "60", "--export", "vtk"], "--export"),
    (["--film", "60", "--dim", "2"], "--dim 2"),
    (["--film", "60", "--drying", "off"], "--drying off"),
    (["--film", "60", "--relief", "0"], "--relief"),
    (["--film", "60", "--animation", "mp4"], "DIR/film.gif"),
    (["--film", "60", "--film-tries", "0"], "--film-tries must be >= 1"),
])
def test_a_missing_duration_or_a_flag_of_an_sph_run_is_named(extra, named, tmp_path, capsys):
    out = tmp_path / "never"
    assert main(["simulate", "film_stroke", *extra, "--quiet", "--out", str(out)]) == 2
    assert named in capsys.readouterr().err
    assert not out.exists()


def test_a_film_start_run_out_of_its_film_tries_names_the_option(tmp_path, capsys):
    """--film-tries 3: the stroke's film, 3 tries from Δt = 1 ms (at most 7 ms of the 600 s), stops
    with exit 3 naming the 3 tries and --film-tries (the simulate option that raises them), not
    the Python keyword max_tries; with the default tries the same stroke dries (``stroke``)."""
    out = tmp_path / "short"
    code = main(["simulate", "film_stroke", "--film", "600", "--film-tries", "3", "--resolution", str(1 / CELL),
                 "--quiet", "--out", str(out), *STROKE])
    err = capsys.readouterr().err
    assert code == 3, err
    assert "in 3 tries" in err and "raise --film-tries" in err and "max_tries" not in err
    assert not (out / "summary.json").exists()


def test_simulate_help_names_the_film_start_scenes():
    sub = next(a for a in build_parser()._subparsers._group_actions[0].choices.values() if a.prog.endswith("simulate"))
    text = " ".join(sub.format_help().split())
    assert "film_stroke" in text and "film_wash" in text and "--film SECONDS" in text


def test_time_is_a_synonym_of_film_for_a_film_start_scene():
    args = build_parser().parse_args(["simulate", "film_wash", "--time", "90", "--set", "seed=4"])
    seconds, groups, pigment = _check_film_start(args)
    assert seconds == 90.0 and groups["deposit"]["seed"] == 4.0 and pigment is None
