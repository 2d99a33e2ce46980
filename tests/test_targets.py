"""Targets from photos and scans (issue 5, item 2): reading, density, cropping, scale, alignment.

Small synthetic images are written with Pillow into tmp_path; one test reads the real 400 dpi
stroke scan in ``../shared/data/strokes`` (skipped when it is not there).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from jaxpaint.inverse import targets as T

DATA = Path(__file__).parents[1].parent / "shared" / "data"


def _srgb8(linear) -> np.ndarray:
    """Linear [0, 1] → 8-bit sRGB (the forward OETF, rounded)."""
    x = np.clip(np.asarray(linear, np.float64), 0, 1)
    s = np.where(x <= 0.0031308, 12.92 * x, 1.055 * x ** (1 / 2.4) - 0.055)
    return np.clip(np.rint(s * 255), 0, 255).astype(np.uint8)


def _save(tmp_path, name, arr, **kw) -> Path:
    p = tmp_path / name
    Image.fromarray(arr).save(p, **kw)
    return p


def _ellipse(shape, centre, a, b, angle_deg, value=1.0):
    """Filled ellipse (semi-axes a, b px) rotated angle_deg counter-clockwise with y up."""
    h, w = shape
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)
    x, y = xx + 0.5 - centre[0], -(yy + 0.5 - centre[1])  # y up
    t = math.radians(angle_deg)
    u, v = x * math.cos(t) + y * math.sin(t), -x * math.sin(t) + y * math.cos(t)
    return np.where((u / a) ** 2 + (v / b) ** 2 <= 1.0, value, 0.0)


def _rect(shape, centre, length, width, angle_deg, value=1.0, ss=4):
    """Rotated rectangle, anti-aliased by ss×ss supersampling (area coverage)."""
    h, w = shape
    off = (np.arange(ss) + 0.5) / ss
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)
    t = math.radians(angle_deg)
    acc = np.zeros(shape)
    for oy in off:
        for ox in off:
            x, y = xx + ox - centre[0], -(yy + oy - centre[1])
            u, v = x * math.cos(t) + y * math.sin(t), -x * math.sin(t) + y * math.cos(t)
            acc += (np.abs(u) <= length / 2) & (np.abs(v) <= width / 2)
    return value * acc / ss ** 2


# --- reading ----------------------------------------------------------------------------------

def test_missing_file_is_file_not_found_naming_the_path(tmp_path):
    p = tmp_path / "nope" / "stroke.jpg"
    with pytest.raises(FileNotFoundError, match="stroke.jpg"):
        T.load_image(p)
    with pytest.raises(FileNotFoundError, match="stroke.jpg"):
        T.load_target({"image": str(p)})


def test_corrupt_and_non_image_files_are_value_errors_naming_the_file(tmp_path):
    good = _save(tmp_path, "good.jpg", np.full((64, 64, 3), 200, np.uint8), quality=90)
    data = good.read_bytes()
    trunc = tmp_path / "truncated.jpg"
    trunc.write_bytes(data[: len(data) // 2])
    text = tmp_path / "notes.jpg"
    text.write_text("this is not a JPEG\n")
    empty = tmp_path / "empty.png"
    empty.write_bytes(b"")
    for p in (trunc, text, empty):
        with pytest.raises(ValueError, match=p.name):
            T.load_image(p)
        with pytest.raises(ValueError, match=p.name):
            T.load_target(p, pixel_size=1e-4)
    with pytest.raises(ValueError, match="directory"):
        T.load_image(tmp_path)
    assert T.load_image(good).rgb.shape == (64, 64, 3)


def test_modes_grey_rgba_palette_16bit(tmp_path):
    g = np.tile(np.arange(0, 256, 16, dtype=np.uint8), (8, 1))
    ph = T.load_image(_save(tmp_path, "grey.png", g))
    assert ph.rgb.shape == (8, 16, 3) and ph.rgb.dtype == np.float32
    assert np.array_equal(ph.rgb[..., 0], ph.rgb[..., 2]) and np.allclose(ph.rgb[..., 1], g / 255.0)

    rgba = np.zeros((4, 4, 4), np.uint8)  # black paint, alpha 0 | 128 | 255 → composited on white
    rgba[:, 1, 3] = 128
    rgba[:, 2:, 3] = 255
    ph = T.load_image(_save(tmp_path, "rgba.png", rgba))
    assert np.allclose(ph.rgb[:, 0], 1.0) and np.allclose(ph.rgb[:, 1], 1 - 128 / 255, atol=1e-6)
    assert np.allclose(ph.rgb[:, 2:], 0.0)

    pal = Image.fromarray(np.full((5, 5, 3), (10, 200, 30), np.uint8)).convert("P", palette=Image.Palette.ADAPTIVE)
    pal.save(tmp_path / "pal.png")
    assert np.allclose(T.load_image(tmp_path / "pal.png").rgb[2, 2], np.array([10, 200, 30]) / 255, atol=1e-6)

    g16 = (np.arange(12, dtype=np.uint16).reshape(3, 4) * 5000)
    Image.fromarray(g16).save(tmp_path / "g16.png")
    ph = T.load_image(tmp_path / "g16.png")
    assert np.allclose(ph.rgb[..., 1], g16 / 65535.0, atol=1e-6)


def test_dpi_metadata(tmp_path):
    img = np.full((20, 30, 3), 255, np.uint8)
    jpg = T.load_image(_save(tmp_path, "a.jpg", img, dpi=(400, 400)))
    png = T.load_image(_save(tmp_path, "a.png", img, dpi=(300, 300)))  # pHYs: pixels per metre
    bare = T.load_image(_save(tmp_path, "b.png", img))
    assert jpg.dpi == (400.0, 400.0) and png.dpi == (300.0, 300.0) and bare.dpi is None
    assert T.pixel_size_m(400) == pytest.approx(63.5e-6, rel=1e-12)
    assert jpg.pixel_size == pytest.approx(63.5e-6, rel=1e-12)
    with pytest.raises(ValueError, match="anisotropic"):
        T.pixel_size_m((300, 600))
    with pytest.raises(ValueError, match="positive"):
        T.pixel_size_m(0)


# --- colour → density ---------------------------------------------------------------------------

def test_srgb_to_linear_matches_colour_module():
    from jaxpaint.colour import from_srgb
    c = np.linspace(0, 1, 1001)
    assert np.allclose(T.srgb_to_linear(c), np.asarray(from_srgb(c)), atol=1e-6)
    assert T.srgb_to_linear(np.float32(0.5)).dtype == np.float32


def test_optical_density_recovers_reflectance_ratio(tmp_path):
    paper = np.array([0.86, 0.84, 0.80])
    lin = np.broadcast_to(paper, (60, 90, 3)).copy()
    lin[10:30, 10:40] *= 0.25  # a dark patch at a quarter of the paper's reflectance
    lin[35:55, 50:80] *= 0.5
    p = _save(tmp_path, "patch.png", _srgb8(lin))
    ph = T.load_image(p)
    rgb_lin = T.srgb_to_linear(ph.rgb)
    white = T.paper_white(rgb_lin)
    assert np.allclose(white, paper, atol=5e-3)  # 8-bit steps are 0.008 here
    od = T.optical_density(rgb_lin, white)
    assert od.shape == (60, 90) and od.min() >= 0.0
    assert np.median(od[12:28, 12:38]) == pytest.approx(-math.log10(0.25), abs=0.01)
    assert np.median(od[37:53, 52:78]) == pytest.approx(-math.log10(0.5), abs=0.01)
    assert np.median(od[:8]) == pytest.approx(0.0, abs=0.005)
    km = T.km_density(rgb_lin, white)
    assert np.median(km[12:28, 12:38]) == pytest.approx(0.75 ** 2 / 0.5, rel=0.03)
    assert np.median(km[37:53, 52:78]) == pytest.approx(0.25, rel=0.03)
    per_band = T.optical_density(rgb_lin, white, band="mean")
    assert np.median(per_band[12:28, 12:38]) == pytest.approx(-math.log10(0.25), abs=0.01)
    # the lean path for big scans gives the same density
    fast, w2 = T.photo_density(ph)
    assert np.allclose(w2, white, atol=1e-6) and np.allclose(fast, od, atol=1e-5)
    t = T.load_target(p, pixel_size=1e-4, crop="none", measure="km")
    assert t.kind == "km" and np.allclose(t.density, km, atol=1e-5)


def test_paper_white_robust_to_dark_pixels_and_noise():
    rng = np.random.default_rng(1)
    paper = np.array([0.82, 0.80, 0.76])
    img = paper + 0.02 * rng.standard_normal((200, 200, 3))
    dark = rng.random((200, 200)) < 0.05
    img[dark] = 0.05 + 0.01 * rng.random((int(dark.sum()), 3))
    img[0, :5] = 1.0  # a few specular specks
    w = T.paper_white(np.clip(img, 0, 1))
    assert np.allclose(w, paper, atol=4e-3), w
    assert abs(T.optical_density(img.clip(0, 1), w)[~dark].mean()) < 0.02
    with pytest.raises(ValueError, match="no paper"):
        T.paper_white(np.zeros((10, 10, 3)))


# --- regions ----------------------------------------------------------------------------------

def test_largest_region_finds_the_big_blob_among_two():
    d = np.zeros((120, 160))
    d[20:60, 30:90] = 1.2   # big: 40 × 60
    d[80:95, 120:135] = 1.5  # small but darker
    rng = np.random.default_rng(2)
    d += 0.01 * rng.standard_normal(d.shape)
    box, mask = T.largest_dark_region(d, margin=5, return_mask=True)
    assert box == (15, 65, 25, 95)
    assert mask.sum() == 40 * 60
    assert T.largest_dark_region(d, threshold=0.5, margin=0) == (20, 60, 30, 90)
    assert T.crop_box(d, box).shape == (50, 70)
    # automatic margin: 5 % of the longer side, at least 4 px
    assert T.largest_dark_region(d) == (16, 64, 26, 94)


def test_bridge_joins_dry_brush_streaks():
    d = np.zeros((60, 200))
    for k in range(6):  # six streaks, 3 px apart
        d[10 + 7 * k: 14 + 7 * k, 20:180] = 1.0
    assert T.largest_dark_region(d, threshold=0.5, margin=0)[:2] == (10, 14)
    assert T.largest_dark_region(d, threshold=0.5, margin=0, bridge=2) == (10, 49, 20, 180)


def test_numpy_labelling_matches_scipy():
    pytest.importorskip("scipy")
    rng = np.random.default_rng(3)
    for p in (0.35, 0.55, 0.6):
        m = rng.random((90, 130)) < p
        a, na = T.label_components(m, backend="numpy")
        b, nb = T.label_components(m, backend="scipy")
        assert na == nb
        assert len(set(zip(a[m].tolist(), b[m].tolist()))) == na  # the same partition
        assert (a[~m] == 0).all()
    snake = np.zeros((41, 41), bool)  # one long serpentine component
    snake[::2, 1:-1] = True
    for k, i in enumerate(range(1, 41, 2)):
        snake[i, 39 if k % 2 == 0 else 1] = True
    assert T.label_components(snake, backend="numpy")[1] == 1


def test_image_without_paint_is_an_error(tmp_path):
    rng = np.random.default_rng(4)
    blank = 0.9 + 0.004 * rng.standard_normal((80, 100, 3))
    lin = T.srgb_to_linear(np.clip(blank, 0, 1))
    od = T.optical_density(lin, T.paper_white(lin))
    with pytest.raises(ValueError, match="no paint found"):
        T.largest_dark_region(od)
    p = _save(tmp_path, "blank.jpg", _srgb8(lin), quality=92, dpi=(300, 300))
    with pytest.raises(ValueError, match="no paint found"):
        T.load_target(p)
    speck = np.zeros((50, 50))
    speck[10:12, 10:12] = 2.0  # 4 pixels: a speck, not a stroke
    with pytest.raises(ValueError, match="no paint found"):
        T.largest_dark_region(speck)


# --- alignment --------------------------------------------------------------------------------

@pytest.mark.parametrize("angle", [-60.0, -30.0, 0.0, 30.0, 75.0])
def test_principal_axis_of_rotated_ellipse(angle):
    d = _ellipse((160, 200), (110.0, 70.0), 60.0, 15.0, angle, value=0.8)
    px = 1e-4
    (cx, cy), a, length, width = T.centroid_and_axis(d, px)
    assert math.degrees(a) == pytest.approx(angle, abs=1.0)
    assert cx == pytest.approx(110.0 * px, abs=0.5 * px)
    assert cy == pytest.approx((160 - 70.0) * px, abs=0.5 * px)
    assert length == pytest.approx(math.sqrt(3) * 60 * px, rel=0.02)  # √(12 a²/4)
    assert width == pytest.approx(math.sqrt(3) * 15 * px, rel=0.05)


def test_rectangle_length_width_and_extent_frame():
    d = _rect((100, 160), (80.0, 50.0), 120.0, 30.0, 20.0)
    ext = (-0.01, 0.006, 0.002, 0.012)  # 1e-4 m pixels, origin elsewhere
    (cx, cy), a, length, width = T.centroid_and_axis(d, extent=ext)
    assert (cx, cy) == pytest.approx((-0.01 + 80e-4, 0.012 - 50e-4), abs=2e-6)
    assert math.degrees(a) == pytest.approx(20.0, abs=0.2)
    assert length == pytest.approx(120e-4, rel=0.01) and width == pytest.approx(30e-4, rel=0.02)
    with pytest.raises(ValueError, match="zero everywhere"):
        T.centroid_and_axis(np.zeros((4, 4)), 1e-4)


def test_resample_identity_shift_constant_and_mass():
    rng = np.random.default_rng(5)
    d = rng.random((40, 60))
    ext = (0.0, 0.06, 0.0, 0.04)
    assert np.allclose(T.resample(d, ext, ext, d.shape), d)
    # a whole-pixel shift of the destination window reads the neighbouring pixels
    sh = T.resample(d, ext, (0.001, 0.061, 0.0, 0.04), d.shape)
    assert np.allclose(sh[:, :-1], d[:, 1:]) and np.allclose(sh[:, -1], 0.0)  # outside: paper
    half = T.resample(d, ext, (0.0005, 0.0605, 0.0, 0.04), d.shape)  # half a pixel: the mean
    assert np.allclose(half[:, :-1], 0.5 * (d[:, :-1] + d[:, 1:])) and np.allclose(half[:, -1], 0.5 * d[:, -1])
    up = T.resample(d, ext, (0.0, 0.06, 0.0, 0.04), (40, 60))  # rows: y1 is row 0
    assert np.allclose(T.resample(d, ext, (0.0, 0.06, 0.001, 0.041), (40, 60))[1:], up[:-1])
    # a constant field stays constant inside; 3-channel images work
    c = T.resample(np.full((40, 60, 2), 3.0), ext, (0.01, 0.05, 0.01, 0.03), (17, 23))
    assert c.shape == (17, 23, 2) and np.allclose(c, 3.0)
    # down-sampling a blob by 4 keeps Σ density × area (anti-aliased)
    blob = _ellipse((200, 200), (100, 100), 40, 20, 30.0)
    e = (0.0, 0.02, 0.0, 0.02)
    small = T.resample(blob, e, e, (50, 50))
    assert small.sum() * 16 == pytest.approx(blob.sum(), rel=1e-3)
    with pytest.raises(ValueError, match="extent_dst"):
        T.resample(d, ext, (0.0, -1.0, 0.0, 1.0), (4, 4))


# --- targets ----------------------------------------------------------------------------------

def test_load_target_from_arrays_and_files(tmp_path):
    d = np.zeros((30, 40))
    d[10:20, 5:35] = 0.02
    np.save(tmp_path / "d.npy", d)
    t = T.load_target(tmp_path / "d.npy", pixel_size=2e-4)
    assert t.density.shape == (30, 40) and t.extent == pytest.approx((0, 8e-3, 0, 6e-3))
    assert t.total() == pytest.approx(0.02 * 300 * 4e-8)
    t2 = T.load_target({"image": "d.npy", "extent": [-4e-3, 4e-3, -3e-3, 3e-3]}, base_dir=tmp_path)
    assert t2.pixel_size == pytest.approx(2e-4) and t2.moments()[0] == pytest.approx([0.0, 0.0], abs=1e-12)
    lay = np.stack([d, 2 * d], -1)
    t3 = T.load_target(lay, pixel_size=1e-4, crop="auto", margin=2)
    assert t3.layers.shape[-1] == 2 and np.allclose(t3.density, t3.layers.sum(-1))
    assert t3.shape == (14, 34) and t3.extent == pytest.approx((3e-4, 3.7e-3, 0.8e-3, 2.2e-3))
    # npz round trip keeps the extent
    c = T.save_target(t.centred(), tmp_path / "t")
    back = T.load_target(c)
    assert np.array_equal(back.density, d) and back.extent == pytest.approx(t.centred().extent)

    for bad, msg in [(np.zeros(5), "shape"), (np.zeros((2, 3, 4, 5)), "shape"), (np.zeros((0, 4)), "empty"),
                     (np.array([[1.0, np.nan]]), "non-finite"), (np.ones((3, 3), bool), "dtype")]:
        np.save(tmp_path / "bad.npy", bad)
        with pytest.raises(ValueError, match=msg) as e:
            T.load_target(tmp_path / "bad.npy", pixel_size=1e-4)
        assert "bad.npy" in str(e.value)
    with pytest.raises(ValueError, match="pixel_size"):
        T.load_target(tmp_path / "d.npy")
    with pytest.raises(ValueError, match="'imgae'"):
        T.load_target({"imgae": "d.npy"})
    with pytest.raises(ValueError, match="'colour'"):
        T.load_target(tmp_path / "d.npy", pixel_size=1e-4, colour="red")
    (tmp_path / "junk.npy").write_bytes(b"\x93NUMPY garbage")
    with pytest.raises(ValueError, match="junk.npy"):
        T.load_target(tmp_path / "junk.npy", pixel_size=1e-4)


def test_simulate_output_is_a_target_with_the_summary_extent(tmp_path):
    """`jaxpaint simulate`'s density.npy loads as a fit target (``kind = "density"``, no scale
    given) on the extent that its summary.json records; the pigment mass it shows is the run's."""
    import json

    from jaxpaint.cli import main

    out = tmp_path / "run"
    assert main(["simulate", "watercolor_wash", "--dim", "2", "--steps", "1", "--drying", "off",
                 "--out", str(out), "--quiet"]) == 0
    summary = json.loads((out / "summary.json").read_text())
    t = T.load_target({"image": "run/density.npy", "kind": "density"}, base_dir=tmp_path)
    assert t.extent == pytest.approx(summary["image"]["extent"], rel=1e-12)
    assert list(t.shape) == summary["image"]["shape"] and t.kind == "density"
    assert t.meta["extent_from"] == str(out / "summary.json")
    pigment = sum(summary["conservation"]["final"]["pigment_total_kg"])
    assert pigment > 0 and t.total() == pytest.approx(pigment, rel=1e-5)  # kg (per metre in 2D)
    given = T.load_target(out / "density.npy", extent=[0.0, 0.04, 0.0, 1.0])  # a given scale wins
    assert given.extent == (0.0, 0.04, 0.0, 1.0) and "extent_from" not in given.meta
    # a 2D fit against it compares the same profile: the one-row target keeps its mass on the fitting grid
    from jaxpaint.inverse.fitdir import build_problem, read_fit_toml

    (tmp_path / "fit.toml").write_text('[scene]\npreset = "watercolor_wash"\ndim = 2\nsteps = 1\n'
                                       '[target]\nimage = "run/density.npy"\nkind = "density"\npixels = 24\n'
                                       '[fit]\nparams = ["binder.viscosity"]\n')
    problem, _, _ = build_problem(tmp_path, read_fit_toml(tmp_path))
    x0, x1 = t.extent[:2]
    fitted = np.asarray(problem.target)
    assert fitted.shape == (1, 24)
    # kg/m² × pixel width (m) summed over the row = kg per metre of depth, as the target holds
    assert fitted.sum() * (x1 - x0) / 24 == pytest.approx(t.total(), rel=1e-3)


def test_density_next_to_a_summary_without_extent_is_the_named_error(tmp_path):
    import json

    d = np.zeros((6, 8, 2))
    d[2:4, 3:6] = [0.01, 0.02]
    np.save(tmp_path / "density.npy", d)
    with pytest.raises(ValueError, match="has no physical scale: give pixel_size .m. or extent$"):
        T.load_target(tmp_path / "density.npy")  # no summary.json
    summary = tmp_path / "summary.json"
    for bad, why in [({"scene": "x"}, "no image extent"), ({"image": {"shape": [6, 8]}}, "no image extent"),
                     ({"image": {"extent": [1.0, 0.0, 0.0, 1.0]}}, "x1 > x0"), ([1, 2], "no image extent")]:
        summary.write_text(json.dumps(bad))
        with pytest.raises(ValueError, match="has no physical scale") as e:
            T.load_target({"image": "density.npy", "kind": "density"}, base_dir=tmp_path)
        assert "summary.json" in str(e.value) and why in str(e.value), str(e.value)
    summary.write_text("{not json")
    with pytest.raises(ValueError, match="has no physical scale.*not readable JSON"):
        T.load_target(tmp_path / "density.npy")
    summary.write_text(json.dumps({"image": {"extent": [-4e-3, 4e-3, -3e-3, 3e-3], "shape": [6, 9]}}))
    with pytest.raises(ValueError, match=r"shape \[6, 9\].*shape \[6, 8\]"):
        T.load_target(tmp_path / "density.npy")
    summary.write_text(json.dumps({"image": {"extent": [-4e-3, 4e-3, -3e-3, 3e-3], "shape": [6, 8]}}))
    t = T.load_target(tmp_path / "density.npy")
    assert t.extent == (-4e-3, 4e-3, -3e-3, 3e-3) and t.pixel_size == pytest.approx(1e-3)
    assert t.layers.shape == (6, 8, 2) and t.total() == pytest.approx(6 * 0.03 * 1e-6)


def test_load_target_from_photo_crops_and_scales(tmp_path):
    paper = 0.85
    lin = np.full((120, 200), paper)
    lin -= (paper - 0.1) * _rect((120, 200), (90.0, 70.0), 100.0, 24.0, 15.0)
    p = _save(tmp_path, "stroke.png", _srgb8(np.repeat(lin[..., None], 3, -1)), dpi=(254, 254))
    t = T.load_target(p, margin=6)
    assert t.kind == "od" and t.pixel_size == pytest.approx(1e-4)
    (cx, cy), a, length, width = t.moments()
    assert (cx, cy) == pytest.approx((90e-4, 50e-4), abs=0.3e-4)  # on the photo's frame
    assert math.degrees(a) == pytest.approx(15.0, abs=1.0)
    assert t.density.max() == pytest.approx(-math.log10(0.1 / paper), abs=0.02)
    y0, y1, x0, x1 = t.meta["box"]
    assert t.extent == pytest.approx((x0 * 1e-4, x1 * 1e-4, (120 - y1) * 1e-4, (120 - y0) * 1e-4))
    assert T.load_target(p, crop="none").shape == (120, 200)
    assert T.load_target(p, box=(0, 60, 0, 100)).shape == (60, 100)
    nodpi = _save(tmp_path, "nodpi.png", _srgb8(np.repeat(lin[..., None], 3, -1)))
    with pytest.raises(ValueError, match="no resolution"):
        T.load_target(nodpi)
    assert T.load_target(nodpi, dpi=254).pixel_size == pytest.approx(1e-4)


def _synthetic_sheet(dpi=100):
    """A stroke sheet at ``dpi``: 2-inch cells in a 4 × 5 grid of thin lines, a cell number in
    each bottom-right corner, a 2-inch scale bar above the grid, one stroke per cell."""
    cell = 2 * dpi
    top, left = 40, 12
    h, w = top + 5 * cell + 60, left + 4 * cell + 12
    lin = np.full((h, w), 0.88)
    ys = [top + r * cell for r in range(6)]
    xs = [left + c * cell for c in range(5)]
    for y in ys:
        lin[y, left:xs[-1] + 1] = 0.02
    for x in xs:
        lin[top:ys[-1] + 1, x] = 0.02
    bar0 = w // 2 - dpi
    lin[15:25, bar0:bar0 + 2 * dpi] = 0.02  # 2 inch long, 10 px thick
    lin[5:10, bar0 + 20:bar0 + 23] = 0.02  # a tick of lettering
    truth = {}
    for r in range(5):
        for c in range(4):
            k = 4 * r + c + 1
            y, x = ys[r], xs[c]
            lin[y + cell - 16:y + cell - 6, x + cell - 20:x + cell - 5] = 0.05  # the number
            ang = -60 + 7 * k
            length = 0.6 * cell
            s = _rect((cell, cell), (cell / 2, cell / 2), length, 0.18 * cell, ang)
            lin[y:y + cell, x:x + cell] -= 0.8 * s
            truth[k] = (ang, length, (x + cell / 2, y + cell / 2))
    return np.repeat(np.clip(lin, 0, 1)[..., None], 3, -1), truth, ys, xs


def test_synthetic_sheet_grid_scale_bar_and_strokes(tmp_path):
    img, truth, ys, xs = _synthetic_sheet(dpi=100)
    p = _save(tmp_path, "sheet.png", _srgb8(img), dpi=(100, 100))
    ph = T.load_image(p)
    dens, _ = T.photo_density(ph)
    gy, gx = T.grid_lines(dens)
    assert list(gy) == ys and list(gx) == xs
    cells = T.grid_cells(dens)
    assert len(cells) == 20 and cells[0][0] > ys[0] and cells[0][1] < ys[1] and cells[5][2] > xs[1]
    even = T.grid_cells(dens, detect=False)
    assert len(even) == 20
    assert T.scale_from_bar(dens, rows=(0, ys[0] - 3)) == pytest.approx(T.pixel_size_m(100), rel=0.01)
    assert T.sheet_scale(dens) == pytest.approx(T.pixel_size_m(100), rel=0.01)
    px = T.pixel_size_m(100)
    h = img.shape[0]
    for k, t in zip((1, 7, 20), T.strokes_from_sheet(ph, [1, 7, 20])):
        ang, length, (cxp, cyp) = truth[k]
        (cx, cy), a, L, _ = t.moments()
        assert math.degrees(a) == pytest.approx(ang, abs=1.0), k
        assert L == pytest.approx(length * px, rel=0.03), k
        assert (cx, cy) == pytest.approx((cxp * px, (h - cyp) * px), abs=px), k
        assert t.source.endswith(f"#{k:02d}")
    # the printed number is not part of the target, even when the crop reaches it
    t = T.stroke_from_sheet(p, 20, scale="bar", margin_m=0.015)
    y0, y1, x0, x1 = t.meta["box"]
    ny0, ny1, nx0, nx1 = ys[5] - 16, ys[5] - 6, xs[4] - 20, xs[4] - 5  # the number, on the sheet
    iy0, iy1, ix0, ix1 = max(ny0, y0), min(ny1, y1), max(nx0, x0), min(nx1, x1)
    assert iy1 - iy0 >= 5 and ix1 - ix0 >= 5  # the crop covers much of it
    assert float(t.density[iy0 - y0:iy1 - y0, ix0 - x0:ix1 - x0].max()) == 0.0
    assert t.pixel_size == pytest.approx(px, rel=0.01)
    with pytest.raises(ValueError, match="1..20"):
        T.stroke_from_sheet(ph, 21)


def test_real_scan_stroke_one():
    path = DATA / "strokes" / "sheet-01.jpg"
    if not path.exists():
        pytest.skip(f"{path} not present")
    ph = T.load_image(path)
    assert ph.shape == (4347, 3275) and ph.dpi == (400.0, 400.0)
    dens, white = T.photo_density(ph)
    assert 0.8 < white.mean() < 1.0
    assert T.sheet_scale(dens) == pytest.approx(63.5e-6, rel=0.01)  # the printed 2-inch bar
    # the even split inside SHEET_MARGINS (the fallback) is within 1 % of the detected cells
    found, even = np.array(T.grid_cells(dens)), np.array(T.grid_cells(dens, detect=False))
    assert np.abs(found - even).max() < 0.01 * 3275
    t = T.stroke_from_sheet(ph, 1)
    assert t.pixel_size == pytest.approx(63.5e-6)
    (cx, cy), a, length, width = t.moments()
    y0, y1, x0, x1 = t.meta["box"]
    cy0, cy1, cx0, cx1 = t.meta["cell_box"]
    assert cy0 <= y0 < y1 <= cy1 and cx0 <= x0 < x1 <= cx1 and cy1 < 1000 and cx1 < 900
    assert 0.02 < length < 0.06 and 0.005 < width < 0.025  # a few cm long
    assert 15 < math.degrees(a) < 45  # rises to the right
    assert 1.5 < np.percentile(t.density, 90) < 2.6  # dense black body, optical density ≈ 2


# --- a stroke fit's initial condition from the target's moments --------------------------------

STROKE_FIT = """
[scene]
preset = "watercolor_stroke"
dim = 3
steps = 5
spacing = 2e-3
from_target = true
[target]
image = "target.png"
kind = "photo"
crop = "auto"
margin = 12
pixels = 48
[fit]
params = ["binder.viscosity"]
iterations = 1
"""


@pytest.mark.parametrize("angle", [30.0, -60.0])
def test_stroke_fit_initial_condition_follows_target_axis(tmp_path, angle):
    """A fit directory with ``from_target`` lays the stroke along the target's principal axis,
    in the physical y-up frame: the rendered initial condition has the target's angle (within
    2°) and overlaps it. (The preset's bend used to be odd along the stroke, an S that sheared
    it and turned its axis ~10–15° counter-clockwise from the ``angle`` it was given.)"""
    from jaxpaint.inverse.fitdir import build_problem, read_fit_toml
    from jaxpaint.render import density_image

    # a 32 × 8 mm stroke at 254 dpi (0.1 mm pixels), drawn with y up, on white paper
    lin = 0.85 - 0.75 * _rect((400, 400), (200.0, 200.0), 320.0, 80.0, angle)
    _save(tmp_path, "target.png", _srgb8(np.repeat(lin[..., None], 3, -1)), dpi=(254, 254))
    (tmp_path / "fit.toml").write_text(STROKE_FIT)
    problem, _, target = build_problem(tmp_path, read_fit_toml(tmp_path))
    _, a_t, length, width = target.moments()
    assert math.degrees(a_t) == pytest.approx(angle, abs=1.0)
    assert length == pytest.approx(0.032, rel=0.03) and width == pytest.approx(0.008, rel=0.05)
    sim = np.asarray(density_image(problem.scene.state, problem.extent, problem.target.shape)).sum(-1)
    (cx, cy), a_s, L_s, _ = T.centroid_and_axis(sim, extent=problem.extent)
    assert math.degrees(a_s) == pytest.approx(angle, abs=2.0)
    assert math.hypot(cx, cy) < 1e-3 and L_s == pytest.approx(length, rel=0.05)
    tgt = problem.target
    assert float((sim * tgt).sum() / (np.linalg.norm(sim) * np.linalg.norm(tgt))) > 0.9


@pytest.mark.parametrize("angle", [30.0, -60.0])
def test_dry_brush_load_runs_out_along_the_turned_stroke(angle):
    """``load`` < 1 keeps the first part of the stroke measured along its own axis, not along
    x after the turn: with ``load = 0.5`` the paint left runs from the stroke's start to its
    middle, centred on the axis."""
    import jaxpaint as jp

    L, w, t, dp = 0.04, 0.01, math.radians(angle), 2e-3
    s = jp.make_scene("watercolor_stroke", dim=3, spacing=dp, length=L, width=w, angle=t, bend=0.0, load=0.5)
    x = np.asarray(s.state.fluid.x)[np.asarray(s.state.fluid.pigment).sum(-1) > 0, :2]
    along, across = x @ [math.cos(t), math.sin(t)], x @ [-math.sin(t), math.cos(t)]
    assert along.min() == pytest.approx(-L / 2, abs=dp) and along.max() == pytest.approx(0.0, abs=dp)
    assert abs(across.mean()) < 0.5 * dp and np.abs(across).max() < w / 2 + 0.5 * dp


# --- the stroke's bend and dry-brush load from the target ---------------------------------------

def _stroke(shape, length, width, angle_deg, bend=0.0, load=1.0, streaks=3, streak_width=0.12, ss=4):
    """A stroke drawn as the watercolor_stroke preset lays it (y up, centred in the image; sizes
    in px): in the frame turned by angle_deg, |u| ≤ length/2 and |v − bend·width·(cos(πu/length)
    − 2/π)| ≤ width/2, anti-aliased by ss×ss supersampling. Past the first ``load`` of its length
    (u from −length/2) only ``streaks`` bristle streaks, ``streak_width`` × width each, carry
    paint: a dry-brush tail at the same density, covering 36 % of the width by default."""
    h, w = shape
    off = (np.arange(ss) + 0.5) / ss
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)
    t = math.radians(angle_deg)
    centres = (np.arange(streaks) + 0.5) / streaks - 0.5
    acc = np.zeros(shape)
    for oy in off:
        for ox in off:
            x, y = xx + ox - w / 2, -(yy + oy - h / 2)
            u, v = x * math.cos(t) + y * math.sin(t), -x * math.sin(t) + y * math.cos(t)
            v = v - bend * width * (np.cos(np.pi * u / length) - 2 / np.pi)
            streak = np.zeros(shape, bool)
            for c in centres:
                streak |= np.abs(v / width - c) <= streak_width / 2
            acc += (np.abs(u) <= length / 2) & (np.abs(v) <= width / 2) & ((u + length / 2 <= load * length) | streak)
    return acc / ss ** 2


@pytest.mark.parametrize("angle", [30.0, -60.0])
@pytest.mark.parametrize("bend", [-0.4, 0.0, 0.4])
def test_stroke_geometry_recovers_the_signed_bend(angle, bend):
    """The preset's bend (sagitta / width, signed in the frame turned by the angle, y up) is read
    off the centre line of a synthetic stroke, and the width is that of the stroke, not of its
    bent moments. Tolerance 0.03 in bend: the estimate is within 0.002 here (0.1 mm pixels); 0.03
    is a sagitta error of 0.24 mm on an 8 mm stroke, against 0.15–0.65 for the fixed default
    0.25 of either sign. A fully loaded stroke has no load."""
    px = 1e-4
    g = T.stroke_geometry(_stroke((400, 400), 320.0, 80.0, angle, bend=bend), pixel_size=px)
    assert math.degrees(g.angle) == pytest.approx(angle, abs=0.5)
    assert g.bend == pytest.approx(bend, abs=0.03) and g.bend_se < 0.01
    assert g.width == pytest.approx(80 * px, rel=0.01) and g.length == pytest.approx(320 * px, rel=0.01)
    assert g.moments_width >= g.width and g.load is None


def test_stroke_geometry_is_conservative():
    """No bend or load where the target cannot tell them: a blob with no clear axis, or a
    stroke drowned in noise, keeps the preset's defaults (None); a full stroke whose paint thins
    gently along it (a taper, not a dry brush) keeps a full load."""
    px = 1e-4
    blob = T.stroke_geometry(_ellipse((200, 200), (100, 100), 60, 50, 20.0), pixel_size=px)
    assert blob.bend is None and blob.load is None
    rng = np.random.default_rng(0)
    noisy = _stroke((200, 240), 100.0, 40.0, 30.0, bend=0.3) + rng.normal(0.0, 3.0, (200, 240))
    assert T.stroke_geometry(noisy, pixel_size=px).bend is None
    yy, xx = np.mgrid[0:200, 0:400]
    taper = _stroke((200, 400), 320.0, 80.0, 0.0) * (1.0 - 0.5 * xx / 400)
    g = T.stroke_geometry(taper, pixel_size=px)
    assert g.load is None and g.bend == pytest.approx(0.0, abs=0.03)


@pytest.mark.parametrize("angle", [30.0, -60.0, 150.0])
@pytest.mark.parametrize("load", [0.4, 0.6])
def test_stroke_geometry_recovers_the_dry_brush_load(angle, load):
    """A dry-brush stroke: the start is the end with the paint, so the angle points from it
    along the stroke (150°, not the principal axis's −30°), and ``load`` is where the preset,
    which keeps paint over the first load × L of its stroke of the moments' length L centred on
    the centroid, has the dense paint run out: (s_out + L/2) / L with s_out the true end of the
    dense part from the centroid along the axis. Within 0.03 (≈ 1 mm of a 32 mm stroke)."""
    px = 1e-4
    img = _stroke((400, 400), 320.0, 80.0, angle, bend=0.2, load=load)
    g = T.stroke_geometry(img, pixel_size=px)
    t = math.radians(angle)
    assert math.cos(g.angle - t) > math.cos(math.radians(2.0))
    end = np.array([200.0, 200.0]) * px + (-0.5 + load) * 320 * px * np.array([math.cos(t), math.sin(t)])
    s_out = float((end - g.centroid) @ [math.cos(g.angle), math.sin(g.angle)])
    assert g.load == pytest.approx((s_out + g.length / 2) / g.length, abs=0.03)
    assert g.bend is not None and g.bend > 0  # bent the same side, seen from the start


def _laid_paint(problem):
    x = np.asarray(problem.scene.state.fluid.x)
    return x[np.asarray(problem.scene.state.fluid.pigment).sum(-1) > 0, :2]


def test_stroke_fit_initial_condition_takes_the_target_bend(tmp_path):
    """``from_target`` lays the stroke bent as the target is: the laid paint's centre line,
    regressed on cos(π u/L) − 2/π in the target's principal frame, has the target's sagitta /
    width (within 0.05; the lattice is 2 mm on a 10 mm stroke). (The preset's bend used to be
    the fixed 0.25, bulging the other side from this target's; both signs of the estimate are
    checked above, without a scene.)"""
    from jaxpaint.inverse.fitdir import build_problem, read_fit_toml

    bend = -0.5

    lin = 0.85 - 0.75 * _stroke((500, 500), 360.0, 100.0, 30.0, bend=bend)
    _save(tmp_path, "target.png", _srgb8(np.repeat(lin[..., None], 3, -1)), dpi=(254, 254))
    (tmp_path / "fit.toml").write_text(STROKE_FIT)
    problem, _, target = build_problem(tmp_path, read_fit_toml(tmp_path))
    _, a, length, _ = target.moments()
    x = _laid_paint(problem)
    u, v = x @ [math.cos(a), math.sin(a)], x @ [-math.sin(a), math.cos(a)]
    A = np.stack([np.ones_like(u), u, np.cos(np.pi * u / length) - 2 / np.pi], 1)
    sagitta = np.linalg.lstsq(A, v, rcond=None)[0][2]
    assert sagitta / 0.010 == pytest.approx(bend, abs=0.05)


def test_dry_brush_fit_initial_condition_takes_the_target_load(tmp_path):
    """``from_target`` on a dry-brush target lays paint from the stroke's loaded end to where
    its dense part runs out (within one 2 mm lattice spacing), not over the streaky tail; the
    loaded end is the lower right here (the stroke runs at 150°), so the scene's angle is turned
    by π from the principal axis's −30°."""
    from jaxpaint.inverse.fitdir import build_problem, read_fit_toml

    angle, L0, load, px = 150.0, 360.0, 0.5, 1e-4
    dens = _stroke((500, 500), L0, 100.0, angle, load=load)
    lin = 0.85 - 0.75 * dens
    _save(tmp_path, "target.png", _srgb8(np.repeat(lin[..., None], 3, -1)), dpi=(254, 254))
    (tmp_path / "fit.toml").write_text(STROKE_FIT)
    problem, _, _ = build_problem(tmp_path, read_fit_toml(tmp_path))
    # the image centre in the centred target's frame (origin at the density centroid)
    centroid, *_ = T.centroid_and_axis(dens, pixel_size=px)
    centre = np.array([250.0, 250.0]) * px - centroid
    t = math.radians(angle)
    along = (_laid_paint(problem) - centre) @ [math.cos(t), math.sin(t)]
    dense_end = (-0.5 + load) * L0 * px
    assert along.max() == pytest.approx(dense_end, abs=2e-3)
    assert along.min() < -0.4 * L0 * px  # from the loaded end
