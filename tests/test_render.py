"""Pigment-density and height images, the liquid surface mesh and figures (docs/model.md §9)."""

from __future__ import annotations

import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from PIL import Image

import jaxpaint as jp
from jaxpaint import colour as km
from jaxpaint import figures, render, surface
from jaxpaint.physics.boundary import plane
from jaxpaint.scenes.geometry import lattice_block

DP = 1e-3  # particle spacing, m
P = 2


def _scene(dim, x, paper_x, pigment):
    cfg = jp.SimConfig(dim=dim, spacing=DP, dt=1e-4, features=jp.Features(n_pigments=P))
    params = jp.Materials.create({"paint": {"rest_density": 1200.0}})
    return jp.build_scene("render-test", cfg, params, x, np.zeros(len(x), int), boundary_x=paper_x,
                          paper=np.ones(len(paper_x), bool), pigment=pigment)


@pytest.fixture(scope="module")
def wet3d():
    """A 3D paint puddle (6 × 5 × 3 particles, jittered) on a paper sheet, partly absorbed, with
    pigment already deposited on the paper under and beside it."""
    rng = np.random.default_rng(0)
    x = lattice_block(np.array([0.004, 0.005, 0.0]), (6, 5, 3), DP) + rng.uniform(-0.3, 0.3, (90, 3)) * DP
    paper = plane([0.0, 0.0], [0.016, 0.016], DP, height=-0.5 * DP)
    sc = _scene(3, x, paper, rng.uniform(0.0, 0.2, (90, P)))
    st = sc.state
    dep = np.where((paper[:, 0] < 0.012)[:, None], rng.uniform(0, 2e-7, (len(paper), P)), 0.0)
    st = eqx.tree_at(lambda s: (s.fluid.absorbed, s.boundary.pigment), st,
                     (jnp.asarray(rng.uniform(0.0, 0.6, 90), jnp.float32), jnp.asarray(dep, jnp.float32)))
    return sc.with_state(st)


@pytest.fixture(scope="module")
def wet2d():
    rng = np.random.default_rng(1)
    x = lattice_block(np.array([0.003, 0.0]), (8, 3), DP) + rng.uniform(-0.3, 0.3, (24, 2)) * DP
    paper = plane([0.0], [0.016], DP, height=-0.5 * DP)
    sc = _scene(2, x, paper, rng.uniform(0.0, 0.2, (24, P)))
    st = eqx.tree_at(lambda s: (s.fluid.absorbed, s.boundary.pigment), sc.state,
                     (jnp.asarray(rng.uniform(0.0, 0.6, 24), jnp.float32),
                      jnp.asarray(rng.uniform(0, 3e-7, (len(paper), P)), jnp.float32)))
    return sc.with_state(st)


def with_fluid(scene, x, absorbed=0.0, pigment=None):
    """``scene``'s state with its fluid replaced by particles at ``x`` (lattice masses; a fresh,
    self-consistent :class:`jaxpaint.Fluid`; only the neighbour lists, which rendering does
    not read, are left stale). Saves building and compiling a scene per test."""
    n = len(x)
    rho0 = float(scene.params.rest_density[0])
    z = jnp.zeros((n,), jnp.float32)
    fluid = jp.Fluid(x=jnp.asarray(x, jnp.float32), v=jnp.zeros((n, x.shape[1]), jnp.float32),
                     mass=jnp.full((n,), rho0 * scene.cfg.particle_volume, jnp.float32),
                     material=jnp.zeros((n,), jnp.int32), rho=jnp.full((n,), rho0, jnp.float32), pressure=z,
                     pigment=jnp.zeros((n, P), jnp.float32) if pigment is None else jnp.asarray(pigment, jnp.float32),
                     absorbed=jnp.full((n,), absorbed, jnp.float32), penetration=z)
    return eqx.tree_at(lambda s: s.fluid, scene.state, fluid)


def expected_total(st) -> np.ndarray:
    """Fluid pigment m (1 − a) C plus deposited pigment (README: state contract)."""
    f, b = st.fluid, st.boundary
    fl = np.asarray(f.mass, np.float64)[:, None] * (1 - np.asarray(f.absorbed, np.float64))[:, None] * np.asarray(f.pigment, np.float64)
    return fl.sum(0) + np.asarray(b.pigment, np.float64).sum(0)


def to64(tree):
    return jax.tree.map(lambda a: a.astype(jnp.float64) if jnp.issubdtype(a.dtype, jnp.floating) else a, tree)


# --------------------------------------------------------------------------------------------
# Conservation and shape of the density image
# --------------------------------------------------------------------------------------------

@pytest.mark.parametrize("shape,radius", [((64, 64), 2 * DP), ((37, 90), 2 * DP), ((8, 6), 1.5 * DP), ((120, 100), 0.6 * DP)])
def test_density_image_integrates_to_total_pigment_3d(wet3d, shape, radius):
    st = wet3d.state
    ext = render.image_extent(st, margin=2.5 * DP)
    img = render.density_image(st, ext, shape, radius)
    assert img.shape == shape + (P,)
    assert np.all(np.asarray(img) >= 0)
    total = np.asarray(img, np.float64).sum((0, 1)) * render.pixel_area(ext, shape)
    ref = expected_total(st)
    np.testing.assert_allclose(total, ref, rtol=1e-4)  # the specification asks for 1 %
    np.testing.assert_allclose(np.asarray(render.total_pigment(st)), ref, rtol=1e-5)
    dep, wet = render.density_layers(st, ext, shape, radius)
    np.testing.assert_allclose(np.asarray(dep + wet), np.asarray(img), rtol=1e-5, atol=1e-9 * float(np.max(img)))


def test_density_image_2d_is_one_row_of_areal_density(wet2d):
    st = wet2d.state
    ext = render.image_extent(st, margin=2.5 * DP)
    assert ext[2:] == (-0.5, 0.5)
    img = render.density_image(st, ext, (17, 50), 2 * DP)  # H is ignored in 2D
    assert img.shape == (1, 50, P)
    assert render.pixel_area(ext, (1, 50), dim=2) == pytest.approx((ext[1] - ext[0]) / 50)
    total = np.asarray(img, np.float64).sum((0, 1)) * render.pixel_area(ext, (1, 50), dim=2)
    np.testing.assert_allclose(total, expected_total(st), rtol=1e-4)


def test_single_particle_splat_is_the_poly6_profile():
    """On fine pixels the discretely normalised splat approaches the analytic 2D poly6
    W = 4/(π r⁸)(r² − s²)³ (and 35/(32 r⁷)(r² − s²)³ on a 2D scene's row)."""
    r = 2e-3
    m = 3e-6
    u = jnp.array([[0.2137e-3, -0.1411e-3]])
    ext = (-3e-3, 3e-3, -3e-3, 3e-3)
    img = np.asarray(render.splat(u, jnp.array([[m]]), ext, (240, 240), r))[..., 0]
    xs, ys = render.pixel_centres(ext, (240, 240))
    s2 = (xs[None, :] - 0.2137e-3) ** 2 + (ys[:, None] + 0.1411e-3) ** 2
    ref = m * 4 / (math.pi * r**8) * np.maximum(r * r - s2, 0) ** 3
    assert np.max(np.abs(img - ref)) < 2e-3 * ref.max()
    # the row of a 2D scene
    row = np.asarray(render.splat(u[:, :1], jnp.array([[m]]), ext, (1, 300), r))[0, :, 0]
    xs, _ = render.pixel_centres(ext, (1, 300))
    ref1 = m * 35 / (32 * r**7) * np.maximum(r * r - (xs - 0.2137e-3) ** 2, 0) ** 3
    assert np.max(np.abs(row - ref1)) < 2e-3 * ref1.max()


def test_splat_on_the_edge_keeps_exactly_the_inside_half():
    """A particle centred on the image's left edge: the pixel lattice is mirror-symmetric about
    it, so exactly half its amount falls on pixels inside the extent."""
    ext = (0.0, 0.01, 0.0, 0.008)
    shape = (40, 50)
    u = jnp.array([[0.0, 0.004 + 0.5 * 0.008 / 40]])  # on the edge x = x0, on a row centre
    img = render.splat(u, jnp.array([[1.0, 2.0]]), ext, shape, 1.3e-3)
    total = np.asarray(img, np.float64).sum((0, 1)) * render.pixel_area(ext, shape)
    np.testing.assert_allclose(total, [0.5, 1.0], rtol=1e-5)


def test_height_map_of_a_uniform_layer(wet3d):
    """Inside a layer of n_z lattice layers the height is the liquid volume per area,
    (1 − a) n_z V / d_p² (V = m/ρ0, the lattice volume: 0.967 d_p³ for Wendland at h = 2 d_p);
    the map integrates to the remaining liquid volume."""
    nz = 3
    x = lattice_block(np.zeros(3), (16, 16, nz), DP)
    sc = wet3d
    a = 0.25
    st = with_fluid(sc, x, absorbed=a)
    ext = (-0.004, 0.020, -0.004, 0.020)  # the layer spans 0..0.016 m; whole splats fit
    h = np.asarray(render.height_map(st, ext, (96, 96), 2 * DP, rest_density=sc.params.rest_density))
    centre = h[36:60, 36:60]  # 0.005..0.011 m
    np.testing.assert_allclose(centre, (1 - a) * nz * sc.cfg.particle_volume / DP**2, rtol=0.02)
    assert centre.std() < 0.01 * centre.mean()
    vol = float(render.liquid_volume(st, sc.params.rest_density).sum())
    assert vol == pytest.approx((1 - a) * len(x) * sc.cfg.particle_volume, rel=1e-5)
    assert h.sum() * render.pixel_area(ext, (96, 96)) == pytest.approx(vol, rel=1e-4)


# --------------------------------------------------------------------------------------------
# Differentiability, jit and vmap
# --------------------------------------------------------------------------------------------

def _fd_check(f, x0, directions, h):
    g = jax.grad(f)(x0)
    for d in directions:
        ad = float(jnp.vdot(g, d))
        fd = float((f(x0 + h * d) - f(x0 - h * d)) / (2 * h))
        assert abs(ad - fd) <= 1e-4 * abs(fd), (ad, fd)
    return g


def test_gradient_of_image_matches_central_differences(wet3d):
    with jax.enable_x64(True):
        st = to64(wet3d.state)
        ext = render.image_extent(st, margin=2.5 * DP)
        shape = (30, 34)
        rng = np.random.default_rng(5)
        wts = jnp.asarray(rng.normal(size=shape + (P,)))

        def loss_of(field):
            def f(v):
                s = eqx.tree_at(field, st, v)
                return jnp.sum(wts * render.density_image(s, ext, shape, 2 * DP)) * 1e3
            return jax.jit(f)

        n = st.fluid.n
        dirs = lambda shp: [jnp.asarray(rng.normal(size=shp)) for _ in range(3)] + [  # noqa: E731
            jnp.zeros(shp).at[(7,) + (0,) * (len(shp) - 1)].set(1.0)]
        g = _fd_check(loss_of(lambda s: s.fluid.x), st.fluid.x, dirs((n, 3)), 1e-7)
        assert np.all(np.isfinite(np.asarray(g))) and np.abs(np.asarray(g)[:, :2]).max() > 0
        assert np.abs(np.asarray(g)[:, 2]).max() == 0  # a top view does not see height
        _fd_check(loss_of(lambda s: s.fluid.pigment), st.fluid.pigment, dirs((n, P)), 1e-6)
        _fd_check(loss_of(lambda s: s.fluid.absorbed), st.fluid.absorbed, dirs((n,)), 1e-6)

        # through the colour model too: a scalar of the sRGB image w.r.t. positions
        pig = km.pigments("ultramarine blue", "burnt sienna", reference_density=2e-3)
        w3 = jnp.asarray(rng.normal(size=shape + (3,)))

        @jax.jit
        def colour_loss(x):
            s = eqx.tree_at(lambda s: s.fluid.x, st, x)
            dep, wet = render.density_layers(s, ext, shape, 2 * DP)
            return jnp.sum(w3 * km.to_srgb(km.render_layers(dep, wet, pig)))

        _fd_check(colour_loss, st.fluid.x, dirs((n, 3))[:2], 1e-7)


def test_batch_of_states_by_vmap_and_jit(wet3d):
    st = wet3d.state
    ext = render.image_extent(st, margin=3 * DP)
    shape = (24, 24)
    shifts = [0.0, 0.7e-3, -0.4e-3]
    states = [eqx.tree_at(lambda s: s.fluid.x, st, st.fluid.x + jnp.array([d, -d, 0.0])) for d in shifts]
    batch = jax.tree.map(lambda *a: jnp.stack(a), *states)
    imgs = render.batch_density_images(batch, ext, shape, 2 * DP)
    jitted = jax.jit(lambda s: render.density_image(s, ext, shape, 2 * DP))
    for i, s in enumerate(states):
        np.testing.assert_allclose(np.asarray(imgs[i]), np.asarray(jitted(s)), rtol=1e-5, atol=1e-6 * float(imgs.max()))
    assert float(jnp.max(jnp.abs(imgs[1] - imgs[0]))) > 0.05 * float(imgs.max())
    with pytest.raises(ValueError, match="radius"):
        jax.jit(lambda s: render.density_image(s, ext, shape))(st)


# --------------------------------------------------------------------------------------------
# Colour images from a state
# --------------------------------------------------------------------------------------------

def test_render_state_colour_and_empty_paper(wet3d):
    st = wet3d.state
    # the bare splats (smoothing=0): with the picture's reconstruction (Eq. 16b, 4 d_p wide) the
    # paper's deposit reaches every pixel of this small image; tests/test_render_smooth.py checks it
    out = render.render_state(st, km.pigments("ultramarine blue", "burnt sienna", reference_density=5e-4),
                              resolution=2000.0, paper_reflectance=0.88, smoothing=0.0)
    h, w = out["shape"]
    assert out["srgb"].shape == (h, w, 3) and out["density"].shape == (h, w, P) and out["height"].shape == (h, w)
    srgb = np.asarray(out["srgb"])
    assert srgb.std() > 0.05
    # the default extent (image_extent) covers the paint: nothing is lost
    total = np.asarray(out["density"], np.float64).sum((0, 1)) * render.pixel_area(out["extent"], out["shape"])
    np.testing.assert_allclose(total, expected_total(st), rtol=1e-4)
    # pixels no splat reaches are exactly the paper's colour
    empty = np.asarray(out["density"]).sum(-1) == 0
    assert empty.any()
    np.testing.assert_array_equal(np.asarray(out["linear"])[empty], np.float32(0.88))
    # a state with no pigment at all renders as blank paper
    blank = eqx.tree_at(lambda s: (s.fluid.pigment, s.boundary.pigment), st,
                        (jnp.zeros_like(st.fluid.pigment), jnp.zeros_like(st.boundary.pigment)))
    lin = np.asarray(render.render_state(blank, km.pigments("black", "cadmium red"), resolution=1000.0)["linear"])
    np.testing.assert_array_equal(lin, np.float32(km.DEFAULT_PAPER_REFLECTANCE))


def test_shading_keeps_flat_paint_and_lights_a_bump():
    rgb = jnp.full((32, 32, 3), 0.5)
    ext = (0.0, 0.032, 0.0, 0.032)
    flat = render.shade(rgb, jnp.full((32, 32), 1e-3), ext)
    np.testing.assert_allclose(np.asarray(flat), 0.5, rtol=1e-6)
    xs, ys = render.pixel_centres(ext, (32, 32))
    bump = 2e-3 * np.exp(-((xs[None] - 0.016) ** 2 + (ys[:, None] - 0.016) ** 2) / (2 * 0.004**2))
    out = np.asarray(render.shade(rgb, jnp.asarray(bump), ext, light=(-1.0, 0.0, 1.0)))
    assert out[16, 12, 0] > 0.5 > out[16, 20, 0]  # lit from the left (−x)
    # coverage: the paper (coverage 0) keeps its colour, the paint (coverage 1) is shaded as before
    cov = np.zeros((32, 32))
    cov[:, :16] = 1.0
    part = np.asarray(render.shade(rgb, jnp.asarray(bump), ext, light=(-1.0, 0.0, 1.0), coverage=jnp.asarray(cov)))
    np.testing.assert_allclose(part[:, 16:], 0.5, rtol=1e-6)
    np.testing.assert_allclose(part[:, :16], out[:, :16], rtol=1e-6)


# --------------------------------------------------------------------------------------------
# Liquid surface mesh (Eq. 11)
# --------------------------------------------------------------------------------------------

def test_surface_of_a_drop_is_closed_with_the_drops_volume(wet3d, tmp_path):
    n = 12
    x = lattice_block(np.full(3, -n / 2 * DP), (n, n, n), DP)
    x = x[np.linalg.norm(x, axis=1) <= 5.0 * DP]  # a spherical drop of radius 5 d_p
    drop3d = wet3d
    st = with_fluid(wet3d, x)
    v, f = surface.liquid_surface(st, spacing=DP)
    assert len(f) > 1000
    counts = surface.edge_face_counts(f)
    assert np.all(counts == 2)  # closed: every edge in exactly two faces
    n_edges = counts.size
    assert len(v) - n_edges + len(f) == 2  # one sphere-like component (Euler characteristic 2)
    particle_volume = st.fluid.n * drop3d.cfg.particle_volume
    vol = surface.mesh_volume(v, f)
    assert vol == pytest.approx(particle_volume, rel=0.10)
    assert vol == pytest.approx(4 / 3 * math.pi * (5.0 * DP) ** 3, rel=0.10)
    r = np.linalg.norm(v, axis=1)
    assert r.min() > 4.0 * DP and r.max() < 6.0 * DP
    # files Blender reads: binary/ASCII PLY and OBJ round-trip
    for binary in (True, False):
        path = surface.write_ply(tmp_path / f"drop_{binary}.ply", v, f, binary=binary)
        v2, f2 = surface.read_ply(path)
        np.testing.assert_allclose(v2, v, atol=1e-9)
        np.testing.assert_array_equal(f2, f)
    obj = surface.write_obj(tmp_path / "drop.obj", v, f).read_text().splitlines()
    assert sum(l.startswith("v ") for l in obj) == len(v) and sum(l.startswith("f ") for l in obj) == len(f)
    # chunked accumulation gives the same φ
    lo = np.asarray(st.fluid.x).min(0) - 3 * DP
    args = (st.fluid.x, jnp.ones(st.fluid.n), lo, DP / 2, (36, 36, 36), 2 * DP, DP / 2)
    np.testing.assert_allclose(np.asarray(surface.implicit_function(*args, chunk=97)),
                               np.asarray(surface.implicit_function(*args)), rtol=1e-5, atol=1e-9)
    # absorbed particles leave the surface: absorb the upper half of the drop
    upper = np.asarray(st.fluid.x[:, 2]) > 0
    half = eqx.tree_at(lambda s: s.fluid.absorbed, st, jnp.asarray(upper, jnp.float32))
    vh, fh = surface.liquid_surface(half, spacing=DP)
    assert np.all(surface.edge_face_counts(fh) == 2)
    assert surface.mesh_volume(vh, fh) == pytest.approx((~upper).sum() * drop3d.cfg.particle_volume, rel=0.15)
    assert vh[:, 2].max() < 1.5 * DP


# --------------------------------------------------------------------------------------------
# Figures
# --------------------------------------------------------------------------------------------

def _spread(path, fmt):
    im = Image.open(path)
    assert im.format == fmt
    im.load()
    a = np.asarray(im.convert("RGB"), np.float64)
    return a.std(), im


def test_figures_write_valid_nontrivial_files(wet3d, wet2d, tmp_path):
    st = wet3d.state
    out = render.render_state(st, km.pigments("ultramarine blue", "burnt sienna", reference_density=5e-4), resolution=2000.0)
    p = figures.save_image(out["srgb"], tmp_path / "final.png")
    s, im = _spread(p, "PNG")
    assert im.size == (out["shape"][1], out["shape"][0]) and s > 10
    s, _ = _spread(figures.colour_figure(out["srgb"], out["extent"], tmp_path / "colour.png", title="t"), "PNG")
    assert s > 10
    s, _ = _spread(figures.density_figure(out["density"], out["extent"], tmp_path / "density.png",
                                          names=["ultramarine blue", "burnt sienna"]), "PNG")
    assert s > 10
    s, _ = _spread(figures.side_view(st.fluid.x, tmp_path / "side_mat.png", material=st.fluid.material,
                                     boundary_x=st.boundary.x), "PNG")
    assert s > 10
    s, _ = _spread(figures.side_view(st.fluid.x, tmp_path / "side_c.png", values=st.fluid.pigment[:, 0]), "PNG")
    assert s > 10
    # a 2D scene's one-row image is stretched into a strip
    out2 = render.render_state(wet2d.state, km.pigments("black", "cadmium red", reference_density=5e-4), resolution=3000.0)
    s, im = _spread(figures.save_image(out2["srgb"], tmp_path / "final2d.png", min_height=16), "PNG")
    assert im.size[1] == 16 and s > 10
    # animation of a (made-up) rollout: the puddle drifting and sinking
    frames = np.stack([np.asarray(st.fluid.x) + np.array([1e-3 * k, 0.0, -2e-4 * k]) for k in range(4)])
    gif = figures.animate(frames, tmp_path / "rollout.gif", material=st.fluid.material, boundary_x=st.boundary.x,
                          times=np.arange(4) * 0.01)
    s, im = _spread(gif, "GIF")
    assert im.n_frames == 4 and s > 10
    seen = []
    for k in range(im.n_frames):
        im.seek(k)
        seen.append(np.asarray(im.convert("RGB"), np.float64))
    assert np.abs(seen[3] - seen[0]).mean() > 0.1  # frames differ
    gif2 = figures.animate_images([out["srgb"], out["srgb"] * 0.5], tmp_path / "colour.gif")
    s, im = _spread(gif2, "GIF")
    assert im.n_frames == 2 and s > 10


def test_animation_as_mp4_reads_back_frame_by_frame(tmp_path, monkeypatch):
    imageio_ffmpeg = pytest.importorskip("imageio_ffmpeg")  # in the test extra, so CI runs this
    # the reader below starts ffmpeg through a preexec_fn unless told not to, and JAX warns of the fork
    monkeypatch.setenv("IMAGEIO_FFMPEG_NO_PREVENT_SIGINT", "1")
    # three flat frames of odd size (exercises the even-size padding): dark, mid, light grey
    frames = [np.full((15, 21, 3), v, np.float64) for v in (0.1, 0.5, 0.9)]
    path = figures.animate_images(frames, tmp_path / "grey.mp4", fps=5.0)
    assert path.read_bytes()[4:8] == b"ftyp"  # an MP4 container
    reader = imageio_ffmpeg.read_frames(str(path))
    meta = reader.__next__()
    assert tuple(meta["size"]) == (22, 16)
    got = [np.frombuffer(f, np.uint8).reshape(16, 22, 3).astype(float) for f in reader]
    assert len(got) == 3
    # each frame's mean grey is its input's (within codec error), in order
    means = [g.mean() for g in got]
    want = [float(figures.to_uint8(np.full((1, 1, 3), v))[0, 0, 0]) for v in (0.1, 0.5, 0.9)]
    np.testing.assert_allclose(means, want, atol=6.0)
    with pytest.raises(ValueError, match=r"\.gif or \.mp4"):
        figures.animate_images(frames, tmp_path / "grey.avi")
    with pytest.raises(ValueError, match="fps"):
        figures.animate_images(frames, tmp_path / "grey.gif", fps=0.0)
