"""The Pollock pour from a moving nozzle (issue 17 item 3; docs/model.md §10c).

- At t = 0 all the paint is in the nozzle, above its exit: nothing below the exit plane and no
  pigment on the canvas.
- While held, the column moves rigidly with the hand's documented figure of eight, H(t) =
  (A sin Ωt, 0.4 A sin 2Ωt), A = 0.1 m, Ω = 2π / 0.7 s, flowing out at 0.5 m/s for 0.8 s.
- The painted path (canvas area under landed pigment) grows through the whole run, and at the
  end covers most of the path the hand traced.
- Mass is conserved exactly; no paint leaves the canvas.

One 3D run of the preset at its default size and steps is shared by the module, its frames
recorded by ``simulate(..., on_frame=)``.
"""

from __future__ import annotations

import math

import equinox as eqx
import jax.numpy as jnp
import numpy as np
import pytest

import jaxpaint as jp
from jaxpaint.render import density_image, pixel_area, pixel_centres

# the preset's documented settings (jaxpaint.scenes.pour.pollock_pour's docstring)
A, PERIOD, POUR, EXIT_HEIGHT, EXIT_SPEED = 0.1, 0.7, 0.8, 0.04, 0.5
FRAMES = 11  # t = 0, 0.1, ..., 1.0 s
EXTENT, SHAPE = (-0.16, 0.16, -0.16, 0.16), (128, 128)  # the canvas, 2.5 mm pixels


def hand(t):
    """The hand's documented figure of eight (m) at times ``t`` (s)."""
    om = 2 * math.pi / PERIOD
    t = np.asarray(t, float)
    return np.stack([A * np.sin(om * t), 0.4 * A * np.sin(2 * om * t)], -1)


def painted(state, dp):
    """The canvas pixels under landed paint: pigment of the particles below half the exit
    height, above a quarter of one paint layer's areal pigment ρ0 C0 d_p (kg/m²)."""
    landed = state.fluid.x[:, 2] < 0.5 * EXIT_HEIGHT
    on_canvas = eqx.tree_at(lambda s: s.fluid.pigment, state,
                            jnp.where(landed[:, None], state.fluid.pigment, 0.0))
    dens = np.asarray(density_image(on_canvas, EXTENT, SHAPE, 2 * dp)).sum(-1)
    return dens > 0.25 * 1000.0 * 0.3 * dp


@pytest.fixture(scope="module")
def pour():
    scene = jp.make_scene("pollock_pour", dim=3)
    dp = scene.cfg.spacing
    frames = []

    def record(state):
        frames.append({"t": float(state.time), "x": np.asarray(state.fluid.x), "mask": painted(state, dp)})

    res = jp.simulate(scene, scene.default_steps, chunk=100, frames=FRAMES, on_frame=record)
    return scene, res, frames


def path_covered(mask, times, radius=0.01):
    """Share of the hand's path at ``times`` that has a painted pixel within ``radius`` (m)."""
    xs, ys = pixel_centres(EXTENT, SHAPE)
    px = np.stack(np.meshgrid(xs, ys), -1)[mask]
    if len(px) == 0:
        return 0.0
    pts = hand(times)
    near = np.min(np.linalg.norm(pts[:, None, :] - px[None, :, :], axis=-1), axis=1) < radius
    return float(np.mean(near))


def test_at_the_start_all_paint_is_held_above_the_exit(pour):
    scene, _, frames = pour
    x0 = np.asarray(scene.state.fluid.x)
    assert x0[:, 2].min() > EXIT_HEIGHT
    assert frames[0]["t"] == 0.0 and not frames[0]["mask"].any()
    # the column stands over the hand's start, the nozzle's radius (2 d_p) across
    assert np.max(np.linalg.norm(x0[:, :2] - hand(0.0), axis=1)) <= 2 * scene.cfg.spacing


def test_held_paint_moves_rigidly_with_the_hand(pour):
    scene, _, frames = pour
    x0 = np.asarray(scene.state.fluid.x)
    checked = 0
    for fr in frames[1:]:
        t = fr["t"]
        still_in = x0[:, 2] - EXIT_SPEED * t > EXIT_HEIGHT  # what has not reached the exit yet
        if not still_in.any():
            continue
        shift = np.concatenate([hand(t) - hand(0.0), [-EXIT_SPEED * t]])
        moved = fr["x"][still_in] - x0[still_in]
        # float32: at most one rounding of a position near 0.4 m (3e-8 m) per step, 700 steps
        np.testing.assert_allclose(moved, np.broadcast_to(shift, moved.shape), rtol=0, atol=2e-5)
        checked += 1
    assert checked >= 6  # the pour lasts 0.8 s: frames at 0.1 … 0.7 s hold paint


def test_paint_leaves_the_nozzle_and_falls_free(pour):
    scene, _, frames = pour
    x0 = np.asarray(scene.state.fluid.x)
    fr = frames[4]  # t = 0.4 s: the lower half of the column has left the nozzle
    out = x0[:, 2] - EXIT_SPEED * fr["t"] < EXIT_HEIGHT - 2 * scene.cfg.spacing
    assert 0.3 * len(x0) < out.sum() < 0.7 * len(x0)
    assert np.all(fr["x"][out, 2] < EXIT_HEIGHT)
    # … and not as the column would have carried it: it lies on or near the canvas
    assert np.median(fr["x"][out, 2]) < 0.25 * EXIT_HEIGHT


def test_the_painted_path_grows_through_the_run_and_covers_the_figure_of_eight(pour):
    frames = pour[2]
    area = np.array([f["mask"].sum() for f in frames]) * pixel_area(EXTENT, SHAPE)
    times = np.array([f["t"] for f in frames])
    assert np.all(np.diff(area) >= 0)
    during = (times > 0.05) & (times < POUR + 0.05)
    assert np.all(np.diff(area)[during[1:]] > 0)  # it grows at every frame of the pour
    path_t = np.linspace(0, PERIOD, 401)
    share = [path_covered(f["mask"], path_t) for f in frames]
    # half-way through the pour about half the figure is painted, at the end nearly all of it
    half = int(np.argmin(abs(times - 0.5 * POUR)))
    assert 0.25 < share[half] < 0.75
    assert share[-1] > 0.9
    # the painted area is a rope along the path, not a sheet: within 2 cm of the path
    xs, ys = pixel_centres(EXTENT, SHAPE)
    px = np.stack(np.meshgrid(xs, ys), -1)[frames[-1]["mask"]]
    dist = np.min(np.linalg.norm(px[:, None, :] - hand(path_t)[None, :, :], axis=-1), axis=1)
    assert np.mean(dist < 0.02) > 0.9


def test_mass_is_conserved_and_the_paint_stays_on_the_canvas(pour):
    scene, res, _ = pour
    f0, f1 = scene.state.fluid, res.state.fluid
    assert f1.n == f0.n
    np.testing.assert_array_equal(np.asarray(f1.mass), np.asarray(f0.mass))
    x = np.asarray(f1.x)
    assert x[:, 2].max() < EXIT_HEIGHT  # all poured
    assert x[:, 2].min() > -0.5 * scene.cfg.spacing  # none through the canvas
    assert np.all(np.abs(x[:, :2]) < 0.16)
    p0 = np.sum(np.asarray(f0.mass)[:, None] * np.asarray(f0.pigment), 0)
    p1 = np.sum(np.asarray(f1.mass)[:, None] * np.asarray(f1.pigment), 0)
    np.testing.assert_allclose(p1, p0, rtol=1e-5)


def test_the_nozzle_stage_holds_only_paint_above_its_exit_and_within_its_radius():
    """The Nozzle stage alone (Eq. N1, N2) on lone particles (farther apart than the kernel
    support, no walls): one held under the nozzle follows the hand's drift c + w t and the exit
    speed; one above the exit but outside the nozzle's radius, and one under the nozzle but below
    its exit, fall freely (symplectic Euler under g)."""
    from jaxpaint.config import SimConfig
    from jaxpaint.physics.emitter import Nozzle
    from jaxpaint.scene import build_scene

    nozzle = Nozzle(exit_height=0.0, exit_speed=0.2, radius=0.02, centre=(0.0,), drift=(0.5,))
    cfg = SimConfig(dim=2, spacing=0.01, dt=1e-3, extra_stages=(nozzle,))
    x = np.array([[0.0, 0.3], [0.5, 0.3], [0.0, -0.3]])
    v = np.array([[0.5, -0.2], [0.0, 0.0], [0.0, 0.0]])
    scene = build_scene("lone", cfg, jp.Materials.create({"paint": {"viscosity": 1.0}}), x, np.zeros(3, np.int32), v=v)
    n = 100
    state, _ = jp.rollout(scene.cfg, scene.params, scene.state, n)
    t = n * cfg.dt
    got = np.asarray(state.fluid.x)
    np.testing.assert_allclose(got[0], [0.5 * t, 0.3 - 0.2 * t], rtol=0, atol=1e-6)
    fall = 9.81 * cfg.dt ** 2 * n * (n + 1) / 2  # symplectic Euler: z_n = z_0 − g Δt² n(n+1)/2
    np.testing.assert_allclose(got[1], [0.5, 0.3 - fall], rtol=0, atol=1e-6)
    np.testing.assert_allclose(got[2], [0.0, -0.3 - fall], rtol=0, atol=1e-6)


def test_the_laid_rope_shows_no_particle_splats_in_its_surface(pour):
    """The end of the default run (1 s), as final.png draws it (picture_checks.splat_pictures):
    inside the laid rope (2 spacings from its edge; 3, the 40-step check of test_presets, leaves
    too little of a rope 4 particles across) the height of the liquid that the relief lights has
    a contrast at 1-3 spacings below 1 % and below 0.3 of the bare splats' (measured 0.0068 vs
    0.065). The colour's contrast there is larger (0.040 vs the splats' 0.110: the red and black
    streaks of its two paints and the gloss lines lie in the same band) and is not judged."""
    from picture_checks import band_contrast, paint_interior, spacing_pixels, splat_pictures

    scene, res, _ = pour
    img, bare = splat_pictures(res.state, res.scene)
    spx = spacing_pixels(res.state, img)
    inside = paint_interior(img, spx, 2.0)
    assert inside.sum() >= 10 * spx * spx  # the rope's interior: about 2,600 px at 4 px per spacing
    height = [band_contrast(np.asarray(i["height"], np.float64), inside, spx) for i in (img, bare)]
    assert height[0] < 0.01 and height[0] < 0.3 * height[1], height
