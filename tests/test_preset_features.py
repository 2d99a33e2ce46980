"""Presets that show what their names promise (issue 17, item 3), in 3D at their default size:
the flower has five petals after its run, the CASA drops are four round drops that land one
after another at separate spots.

What is measured is the pigment on the sheet seen from above: the pigment mass (kg) of the
fluid (m_i C_i, docs/model.md §4) and of the paper (filtered at its surface and carried into its
pores, §5) summed into square cells one particle spacing wide (:func:`pigment_image`), not the
renderer's picture, so that the shapes are those of the simulated paint.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import ndimage

import jaxpaint as jp


def pigment_image(state, cell: float, half: float) -> np.ndarray:
    """Pigment mass (kg) per square cell of side ``cell`` (m) over −half..half in x and y,
    [nx, ny, P]: fluid m_i C_i plus the paper's surface and pore pigment, by the x–y position."""
    f, b = state.fluid, state.boundary
    pts = np.concatenate([np.asarray(f.x)[:, :2], np.asarray(b.x)[:, :2]])
    mass = np.concatenate([np.asarray(f.mass)[:, None] * np.asarray(f.pigment),
                           np.asarray(b.pigment) + np.asarray(b.pore_pigment)])
    n = int(round(2 * half / cell))
    return np.stack([np.histogram2d(pts[:, 0], pts[:, 1], bins=n, range=[[-half, half]] * 2, weights=mass[:, k])[0]
                     for k in range(mass.shape[1])], -1)


def circular_runs(profile: np.ndarray, level: float) -> int:
    """Number of separate runs of a periodic profile above ``level`` (a run across the end joins
    the start)."""
    above = profile > level
    if above.all():
        return 1
    return int(np.sum(above & ~np.roll(above, 1)))


# ---------------------------------------------------------------- flower
@pytest.fixture(scope="module")
def flower():
    scene = jp.make_scene("flower", dim=3)
    return scene, jp.simulate(scene, scene.default_steps, chunk=scene.default_steps)


def test_flower_has_five_petals_after_its_default_run(flower):
    """Around the flower's centre the petals' pigment (quinacridone rose) is five lobes: in the
    ring 9–15 d_p from the centre (the petals' middle) the angular profile in 10° sectors rises
    above half its peak in five separate runs, and between the petals it falls below a fifth of
    the peak (the petals keep their shape; they do not dissolve into one disc)."""
    scene, res = flower
    dp = scene.cfg.spacing
    assert scene.default_steps * scene.cfg.dt == pytest.approx(1.0)  # the whole default run
    assert scene.view.pigments == ("quinacridone rose", "hansa yellow")
    f, b = res.state.fluid, res.state.boundary
    pts = np.concatenate([np.asarray(f.x)[:, :2], np.asarray(b.x)[:, :2]])
    rose = np.concatenate([np.asarray(f.mass) * np.asarray(f.pigment)[:, 0],
                           np.asarray(b.pigment)[:, 0] + np.asarray(b.pore_pigment)[:, 0]])
    r, theta = np.hypot(pts[:, 0], pts[:, 1]), np.arctan2(pts[:, 1], pts[:, 0])
    ring = (r > 9 * dp) & (r < 15 * dp)
    profile, _ = np.histogram(theta[ring], bins=36, range=(-math.pi, math.pi), weights=rose[ring])
    assert circular_runs(profile, 0.5 * profile.max()) == 5, np.round(profile / profile.max(), 2)
    assert profile.min() < 0.2 * profile.max(), np.round(profile / profile.max(), 2)


def test_flower_petals_are_longer_than_wide_and_meet_a_yellow_centre(flower):
    """Each petal reads as a petal: the rose pigment in its 72° sector beyond 4 d_p from the
    centre (fluid and paper) has second moments about its centroid whose major axis points
    outwards (within 15° of the petal's direction) and is at least 1.5 times the minor one in
    length (√ of the eigenvalue ratio; 3 at the start, a petal 12 d_p × 4 d_p in a halo). The
    centre is the yellow's: within 3 d_p of it at least 40 % of the pigment is hansa yellow (mixed
    with the rose that diffuses in from the petals' bases: orange), from 9 d_p out (the petals'
    middle and tips) at most 10 %."""
    scene, res = flower
    dp = scene.cfg.spacing
    f, b = res.state.fluid, res.state.boundary
    pts = np.concatenate([np.asarray(f.x)[:, :2], np.asarray(b.x)[:, :2]])
    mass = np.concatenate([np.asarray(f.mass)[:, None] * np.asarray(f.pigment),
                           np.asarray(b.pigment) + np.asarray(b.pore_pigment)])
    rose, yellow = mass[:, 0], mass[:, 1]
    r, theta = np.hypot(pts[:, 0], pts[:, 1]), np.arctan2(pts[:, 1], pts[:, 0])
    for k in range(5):
        direction = 2 * math.pi * k / 5
        sector = (np.abs(np.angle(np.exp(1j * (theta - direction)))) < math.pi / 5) & (r > 4 * dp)
        w, p = rose[sector], pts[sector]
        ev, vec = np.linalg.eigh(np.cov((p - (w[:, None] * p).sum(0) / w.sum()).T, aweights=w))
        assert math.sqrt(ev[1] / ev[0]) >= 1.5, (k, ev)
        axis = math.atan2(vec[1, 1], vec[0, 1])
        assert abs(math.sin(axis - direction)) < math.sin(math.radians(15)), (k, math.degrees(axis))
    centre, petals = r <= 3 * dp, r >= 9 * dp
    assert yellow[centre].sum() >= 0.4 * (yellow[centre].sum() + rose[centre].sum())
    assert yellow[petals].sum() <= 0.1 * (yellow[petals].sum() + rose[petals].sum())


# ---------------------------------------------------------------- CASA drops
CASA_STEPS = 350  # 0.35 s of the default 0.6 s: the last drop lands at ~0.22 s


@pytest.fixture(scope="module")
def casa():
    """logo_drop in 3D run for :data:`CASA_STEPS` (0.35 s) of its default 600 steps (0.6 s), with
    frames every 25 steps: by then all four drops have landed and spread (what the tests below
    decide); the rest of the default run only lets pigment diffuse further into the pool
    (`jaxpaint simulate logo_drop --dim 3` at the default length passes the same checks, see the
    report in the commit)."""
    scene = jp.make_scene("logo_drop", dim=3)
    res = jp.simulate(scene, CASA_STEPS, chunk=25, frames=CASA_STEPS // 25 + 1)  # frames at 0, 25, ..., 350 steps
    return scene, res


def test_casa_drops_are_round_balls_of_at_least_four_spacings(casa):
    """The drops start as spheres resolved by their particles, one pigment per drop: the radius
    of the sphere of their volume, r = (3 N / 4π)^(1/3) d_p, is ≥ 4 d_p, and no particle lies
    further than r + d_p/2 from the centroid (a cube of N particles reaches √3 times its half
    side, 1.4 r)."""
    scene, _ = casa
    dp = scene.cfg.spacing
    f = scene.state.fluid
    x, pig = np.asarray(f.x), np.asarray(f.pigment)
    assert pig.shape[1] == 4
    for k in range(4):
        d = x[pig[:, k] > 0]
        r = (3 * len(d) / (4 * math.pi)) ** (1 / 3) * dp
        assert r >= 4 * dp
        assert np.linalg.norm(d - d.mean(0), axis=1).max() <= r + dp / 2


def test_casa_drops_land_one_after_another(casa):
    """Each drop's lowest particle reaches the pool (its centre 1.5 d_p above the paper, the
    pool's one layer being d_p deep) at its own time: the four landing times, interpolated
    linearly between frames 25 steps (0.025 s) apart, are in the order of the drops' heights and
    at least 0.04 s apart (free fall from 2/7/14/23 cm: about 0.05 s apart)."""
    scene, res = casa
    dp = scene.cfg.spacing
    pig = np.asarray(scene.state.fluid.pigment)
    t = np.asarray(res.frames_t)
    np.testing.assert_allclose(np.diff(t), 25 * scene.cfg.dt, rtol=1e-4)
    level = 1.5 * dp
    landed = []
    for k in range(4):
        low = np.asarray(res.frames_x)[:, pig[:, k] > 0, 2].min(axis=1)
        hit = np.flatnonzero(low < level)
        assert len(hit) and hit[0] > 0, f"drop {k} never reaches the pool, or starts in it"
        i = hit[0]
        landed.append(float(t[i - 1] + (low[i - 1] - level) / (low[i - 1] - low[i]) * (t[i] - t[i - 1])))
    assert np.all(np.diff(landed) >= 0.04), landed


def test_casa_drops_are_four_round_spots_at_separate_places(casa):
    """From above, the pigment is four separate round spots: the image (cells of d_p, smoothed by
    a Gaussian of one spacing, less than the kernel support 2 d_p) has four connected regions
    above 0.4 of its peak; each drop's pigment above half its own peak is one region, round (the
    second moments about its centroid have an aspect ratio below 1.25), and each drop's paint
    particles stay round (aspect below 1.1) and apart (centroids ≥ 4 radii apart)."""
    scene, res = casa
    dp = scene.cfg.spacing
    half = 44 * dp
    img = ndimage.gaussian_filter(pigment_image(res.state, dp, half), (1.0, 1.0, 0.0))
    total = img.sum(-1)
    assert ndimage.label(total > 0.4 * total.max())[1] == 4
    c = (np.arange(total.shape[0]) + 0.5) * dp - half
    X, Y = np.meshgrid(c, c, indexing="ij")
    for k in range(4):
        core = img[..., k] > 0.5 * img[..., k].max()
        assert ndimage.label(core)[1] == 1
        w = np.where(core, img[..., k], 0.0)
        mx, my = (w * X).sum() / w.sum(), (w * Y).sum() / w.sum()
        ev = np.linalg.eigvalsh(np.cov(np.stack([X.ravel() - mx, Y.ravel() - my]), aweights=w.ravel()))
        assert math.sqrt(ev[1] / ev[0]) < 1.25, (k, ev)
    pig = np.asarray(scene.state.fluid.pigment)
    x = np.asarray(res.state.fluid.x)[:, :2]
    centres = []
    for k in range(4):
        p = x[pig[:, k] > 0]
        ev = np.linalg.eigvalsh(np.cov(p.T))
        assert math.sqrt(ev[1] / ev[0]) < 1.1, (k, ev)
        centres.append(p.mean(0))
    gaps = np.linalg.norm(np.diff(np.asarray(centres), axis=0), axis=1)
    assert np.all(gaps >= 4 * 4 * dp), gaps
