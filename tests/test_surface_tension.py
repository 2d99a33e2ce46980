"""Surface tension and adhesion (jaxpaint.physics.surface_tension, docs/model.md §14): a block of
liquid without gravity rounds up with momentum conserved, resting discs show the Young–Laplace
pressure difference γ (1/R1 − 1/R2) and resting spheres 2γ (1/R1 − 1/R2), sessile drops settle at their material's contact angle
(30°, 45°, 60°, 90°, 120°), the stage is opt-in and compiled only when asked, and its Δt bounds."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.optimize import brentq
from scipy.spatial import ConvexHull

import jaxpaint as jp
from jaxpaint.config import Features, SimConfig
from jaxpaint.physics import SurfaceTension, stages_for
from jaxpaint.physics.surface_tension import tension_constants
from jaxpaint.scene import build_scene
from jaxpaint.scenes.geometry import ball, lattice_block, paper
from jaxpaint.scenes.paint import features_for
from jaxpaint.timestep import dt_bounds

DP = 1e-3
GAMMA = 0.07275  # water, N/m


def _liquid(x, dp: float = DP, dt: float = 2e-4, viscosity: float = 0.05, surface_tension: bool = True,
            pci_tol: float = 1e-3):
    """A body of liquid at positions x (2D or 3D by their shape; γ of water, μ = ``viscosity``
    Pa s), no gravity, PCISPH to a relative density error of ``pci_tol`` (at most 30 iterations)."""
    dim = x.shape[1]
    cfg = SimConfig(dim=dim, spacing=dp, dt=dt, gravity=(0.0,) * dim, pci_tol=pci_tol, pci_iterations=30,
                    features=Features(viscosity="explicit", surface_tension=surface_tension))
    params = jp.Materials.create({"liquid": {"viscosity": viscosity, "surface_tension": GAMMA}})
    return build_scene("liquid", cfg, params, x, np.zeros(len(x), np.int32))


def _block(surface_tension: bool = True):
    """A 2:1 block of 16 × 8 particles (d_p = 1 mm)."""
    return _liquid(lattice_block((0.0, 0.0), (16, 8), DP), surface_tension=surface_tension)


def _shape(x):
    """(λ_max/λ_min − 1 of the second moment, convex-hull circularity 4πA/P²) of positions x."""
    d = x - x.mean(0)
    ev = np.linalg.eigvalsh(d.T @ d / len(x))
    hull = ConvexHull(x)
    return ev[1] / ev[0] - 1.0, 4 * math.pi * hull.volume / hull.area ** 2


@pytest.fixture(scope="module")
def relaxed():
    scene = _block()
    # 0.3 s: at 0.2 s the block is mid-way and how far it has come depends on round-off (the
    # second-moment anisotropy 0.48 and 0.72 with neighbour capacities 15 and 30); by 0.3 s it
    # is round at either (0.053, 0.045)
    out = jp.simulate(scene, 1500, chunk=1500)
    return scene, out.state


def test_block_rounds_up(relaxed):
    scene, state = relaxed
    a0, c0 = _shape(np.asarray(scene.state.fluid.x))
    a1, c1 = _shape(np.asarray(state.fluid.x))
    assert a0 == pytest.approx(3.0, rel=0.05)  # a 2:1 block
    # The second-moment anisotropy at 0.3 s is round-off-chaotic: from this exact lattice 0.082
    # (code of 2edb6c9) and 0.098 / 0.196 (pairs by component, XLA's default / the suite's legacy
    # emitters); from the same lattice jittered by 1e-6 or 1e-4 d_p 0.22–0.27 in either code, and
    # it plateaus there (0.33–0.38 at 0.5 s: a jittered block stays slightly elongated). What is
    # robust is the tenfold fall from 3.05 and the round hull (0.982–0.987 in all of those runs).
    assert a1 < 0.1 * a0
    assert c1 > 0.97 and c1 > c0 + 0.1  # 0.68 → 0.98


def test_momentum_is_conserved(relaxed):
    scene, state = relaxed
    m = np.asarray(scene.state.fluid.mass)[:, None]
    p = np.abs((m * np.asarray(state.fluid.v, np.float64)).sum(0))
    scale = float(m.sum()) * float(state.health.max_speed)
    assert float(state.health.max_speed) > 0.01  # it really moved
    assert np.all(p < 1e-4 * scale)


def _interior_pressures(radii_dp, dim: int = 2, dp: float = DP, dt: float = 2e-4, steps: int = 3000,
                        viscosity: float = 1.0, jitter: float = 0.0, pci_tol: float = 1e-3) -> list[tuple[float, float]]:
    """[(R (m), the mean PCISPH pressure inside R/2 (Pa) over 40 instants of the last two thirds
    of ``steps``)] of resting drops (discs in 2D, spheres in 3D) of ``radii_dp`` spacings
    (μ = ``viscosity`` Pa s), R from the drop's volume. The drops share one scene (one compiled
    step), 4 h apart; lattice positions are displaced by up to ``jitter`` d_p (uniform, seed 0)
    so that the liquid starts disordered."""
    xs, x0 = [], 0.0
    for i, r in enumerate(radii_dp):
        x0 += (radii_dp[i - 1] + r + 8.0) * dp if i else 0.0
        xs.append(ball(dim, (x0,) + (0.0,) * (dim - 1), r * dp, dp))
    x = np.concatenate(xs)
    if jitter:
        x = x + np.random.default_rng(0).uniform(-jitter, jitter, x.shape) * dp
    drops = np.repeat(np.arange(len(xs)), [len(d) for d in xs])
    scene = _liquid(x, dp=dp, dt=dt, viscosity=viscosity, pci_tol=pci_tol)
    ball_volume = math.pi if dim == 2 else 4 * math.pi / 3
    radius = [(len(d) / ball_volume) ** (1 / dim) * dp for d in xs]
    chunk, samples = steps // 60, []
    for i in range(60):
        scene = jp.simulate(scene, chunk, chunk=chunk).scene
        if i >= 20:
            y, p = np.asarray(scene.state.fluid.x), np.asarray(scene.state.fluid.pressure)
            row = []
            for k, r in enumerate(radius):
                yk = y[drops == k]
                inside = np.linalg.norm(yk - yk.mean(0), axis=1) < 0.5 * r
                row.append(float(p[drops == k][inside].mean()))
            samples.append(row)
    return list(zip(radius, np.mean(samples, 0).tolist()))


def _interior_pressure(radius_dp: float, dp: float = DP, dt: float = 2e-4, steps: int = 3000) -> tuple[float, float]:
    """(R (m), the mean PCISPH pressure inside R/2 (Pa) over 40 instants of the last two thirds
    of ``steps``) of a disc of ``radius_dp`` spacings at rest (μ = 1 Pa s), R from its area."""
    return _interior_pressures([radius_dp], 2, dp, dt, steps)[0]


def test_young_laplace_pressure_difference():
    """The interior pressures of resting discs of 4 and 10 spacings differ by γ (1/R1 − 1/R2)
    within 10 % (the bulk tension p_0, the same in both, cancels; module docstring). This is the
    calibration's own protocol at its spacing; at d_p = 0.5 mm (4200 steps of 7e-5 s) it
    measured 0.91 γ (not run here: 3 minutes)."""
    r1, p1 = _interior_pressure(4)
    r2, p2 = _interior_pressure(10)
    assert p1 - p2 == pytest.approx(GAMMA * (1 / r1 - 1 / r2), rel=0.10)


def test_young_laplace_pressure_difference_3d():
    """Resting spheres of 4 and 7 spacings (280 and 1472 particles in one scene, started from the
    lattice with every particle displaced by up to d_p/4, μ = 0.5 Pa s, 600 steps of 0.5 ms: half
    the viscous bound; PCISPH to the default 1 % density error) have interior pressures that
    differ by 2γ (1/R1 − 1/R2) within 10 %: one of the protocols of the 3D calibration at its
    spacing (module docstring, RELAXED_TENSION[3]; measured 0.996 here, 1.835 with the lattice
    tension, factor 1)."""
    (r1, p1), (r2, p2) = _interior_pressures([4, 7], dim=3, dt=5e-4, steps=600, viscosity=0.5, jitter=0.25,
                                             pci_tol=1e-2)
    print(f"3D: {p1:.2f} Pa, {p2:.2f} Pa; difference / 2γ(1/R1 − 1/R2) = {(p1 - p2) / (2 * GAMMA * (1 / r1 - 1 / r2)):.3f}")
    assert p1 - p2 == pytest.approx(2 * GAMMA * (1 / r1 - 1 / r2), rel=0.10)


def test_the_stage_is_opt_in():
    assert not _block(False).cfg.features.surface_tension
    assert not any(isinstance(s, SurfaceTension) for s in stages_for(_block(False).cfg))
    assert any(isinstance(s, SurfaceTension) for s in stages_for(_block(True).cfg))
    water = {"solvent": {"surface_tension": GAMMA}}
    assert not features_for(water, 1, True, "implicit").surface_tension  # presets keep it off
    assert features_for(water, 1, True, "implicit", surface_forces=True).surface_tension
    assert not features_for({"s": {"surface_tension": 0.0}}, 1, True, "implicit", surface_forces=True).surface_tension


def test_presets_keep_it_off_unless_asked():
    """The presets do not compile the stage (their behaviour is unchanged); paint_scene's
    ``surface_forces`` switches it on."""
    from jaxpaint.scenes.registry import make_scene

    drop = make_scene("watercolor_drop")
    assert not drop.cfg.features.surface_tension
    assert not any(isinstance(s, SurfaceTension) for s in stages_for(drop.cfg))
    wet = make_scene("watercolor_drop", surface_forces=True)
    assert wet.cfg.features.surface_tension
    assert wet.cfg.features == Features(**{**drop.cfg.features.__dict__, "surface_tension": True})


def test_time_step_bounds():
    scene = _block()
    b = dt_bounds(scene.cfg, scene.params)
    assert b["capillary"] == pytest.approx(math.sqrt(1000.0 * DP ** 3 / (2 * math.pi * GAMMA)), rel=1e-6)
    G, beta = tension_constants(scene.cfg.kern, DP)
    assert b["cohesion"] == pytest.approx(0.4 * DP / math.sqrt(GAMMA * beta / (1000.0 * G)), rel=1e-6)
    assert b["cohesion"] > scene.cfg.dt  # the test's own step is inside it
    assert "capillary" not in dt_bounds(_block(False).cfg, scene.params)


# ---- sessile drops: the contact angle -------------------------------------------------------

DROP_AREA = 0.5 * math.pi * 10 ** 2  # d_p²: the area of a half-disc of 10 spacings (158 particles)


def _cap(theta0: float, area: float = DROP_AREA, dp: float = DP) -> np.ndarray:
    """Lattice particles of a circular cap of ``area`` (d_p²) meeting the plane z = 0 at ``theta0``
    (rad), its lowest layer at z = d_p/2 (2D)."""
    rc = math.sqrt(area / (theta0 - math.sin(theta0) * math.cos(theta0)))
    x = ball(2, (0.0, -rc * math.cos(theta0) * dp), rc * dp, dp)
    x = x[x[:, 1] > 0]
    x[:, 1] -= x[:, 1].min() - 0.5 * dp
    return x


def cap_angle(x, dp: float = DP) -> float:
    """The contact angle (deg) of the circular cap (2D) with the drop's area N d_p² and its height
    (top particle + d_p/2) above the wall's surface z = 0: A/H² = (θ − sin θ cos θ)/(1 − cos θ)²."""
    ratio = len(x) * dp * dp / (float(np.max(x[:, 1])) + 0.5 * dp) ** 2
    return math.degrees(brentq(lambda t: (t - math.sin(t) * math.cos(t)) / (1 - math.cos(t)) ** 2 - ratio,
                               1e-3, math.pi - 1e-6))


def test_cap_angle_measures_a_lattice_cap():
    """The measure reads the angle a lattice cap was cut at (within the lattice's rounding)."""
    for theta in (30, 60, 90, 120):
        assert cap_angle(_cap(math.radians(theta))) == pytest.approx(theta, abs=6)


SESSILE_DROPS = 8  # drops per scene, side by side: the angle is their mean
SESSILE_GAP = 100 * DP  # between drop centres: a 10° cap of DROP_AREA is 77 d_p wide with its support


@pytest.fixture(scope="module")
def sessile():
    """settle(θ_deg) -> the mean contact angle (deg) of 8 drops of 158 particles each (d_p = 1 mm,
    γ of water, μ = 0.05 Pa s, no gravity), set down as near-discs (a cap at 150°, every particle
    moved by up to 1 % of a spacing, seeds 1000–1007: not the calibration's) 100 spacings apart on
    one two-layer lattice plate (free-slip: the angle is static, the wall's viscous friction only
    slows the contact line), steps of 1 ms (the capillary bound is 1.5 ms), each drop's
    :func:`cap_angle` averaged over the instants 0.6, 0.7, 0.8 and 0.9 s. One drop's angle moves by
    ±2–7° with round-off (the start's jitter), so the stage's angle is the mean of several; one
    scene holds them all and one compiled chunk serves every angle: θ is a material parameter
    (data)."""
    cfg = SimConfig(dim=2, spacing=DP, dt=1e-3, gravity=(0.0, 0.0), pci_tol=1e-3, pci_iterations=30,
                    boundary_friction=False, features=Features(viscosity="explicit", surface_tension=True))
    params = jp.Materials.create({"liquid": {"viscosity": 0.05, "surface_tension": GAMMA}})
    drops = []
    for k in range(SESSILE_DROPS):
        x = _cap(math.radians(150.0))
        x += np.random.default_rng(1000 + k).uniform(-0.01, 0.01, x.shape) * DP
        x[:, 0] += (k - (SESSILE_DROPS - 1) / 2) * SESSILE_GAP
        drops.append(x)
    half = SESSILE_DROPS / 2 * SESSILE_GAP
    scene = build_scene("sessile", cfg, params, np.concatenate(drops), np.zeros(sum(map(len, drops)), np.int32),
                        boundary_x=paper(2, -half, half, DP))
    n = len(drops[0])

    def settle(theta_deg: float) -> float:
        sc = scene.with_params(params.set("liquid.contact_angle", math.radians(theta_deg)))
        angles = []
        for k in range(9):
            sc = jp.simulate(sc, 100, chunk=100).scene
            if k >= 5:
                x = np.asarray(sc.state.fluid.x)
                angles.append([cap_angle(x[d * n:(d + 1) * n]) for d in range(SESSILE_DROPS)])
        per_drop = np.mean(angles, 0)
        print(f"set {theta_deg}: {np.round(per_drop, 1)} mean {per_drop.mean():.1f}")
        return float(per_drop.mean())

    return settle


@pytest.mark.parametrize("theta", [30.0, 45.0, 60.0, 90.0, 120.0])
def test_sessile_drop_contact_angle(sessile, theta):
    """Sessile drops settle within 10° of their material's contact angle (issue 13), the mean of
    8 drops (the advancing angle: set down steeper than they rest) on the measured table of
    docs/model.md Eq. 30a (16 drops of other seeds). Measured (2026-12-18, AVX-512 host):
    30° → 32.2°, 45° → 44.1°, 60° → 59.5°, 90° → 88.7°, 120° → 119.4°, the drops' own angles
    22–42°, 41–51°, 55–65°, 82–100°, 116–123°; a single drop of the earlier protocol missed 30° and
    90° on this host (40.7°, 107.4°)."""
    assert sessile(theta) == pytest.approx(theta, abs=10.0)
