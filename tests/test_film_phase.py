"""The film phase (docs/model.md §12.2, Eqs. 36–41): the SPH state handed over to a film on the
paper grid conserving liquid and pigment, and one film model from wet to dry — uptake that
follows Lucas–Washburn to saturation, evaporation at J₀ (mean) with the contact-line
enhancement, Stokes settling, pigment dispersion whose variance grows as 2 ω_D t — with budgets
exact to round-off over a whole run and gradients that match finite differences."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxpaint as jp
from jaxpaint.film import phase
from jaxpaint.film.thin_film import Controller
from jaxpaint.io import conservation

W = 200
DX = 1e-4  # 2 cm of 1D film
H_PAPER = 1e-3
PHI = 0.5


@pytest.fixture(scope="module")
def x64():
    with jax.enable_x64(True):
        yield


@pytest.fixture(scope="module")
def line(x64):
    """A 1D grid, all terms compiled, one compiled run shared by the flat-film tests (the terms
    are switched off through the paint: r_c = 0 drinks nothing, J₀ = 0 keeps the liquid...)."""
    grid = phase.FilmGrid(extent=(0.0, W * DX, -0.5, 0.5), shape=(1, W), paper_thickness=H_PAPER,
                          paper_porosity=PHI)
    run = jax.jit(phase.run, static_argnames=("grid", "max_steps", "controller"))
    return grid, run


def flat(grid, h, sigma=None, depth=0.0):
    shape = grid.shape
    h = jnp.broadcast_to(jnp.asarray(h, jnp.float64), shape) + grid.precursor
    sigma = jnp.zeros(shape + (1,)) if sigma is None else jnp.asarray(sigma, jnp.float64).reshape(shape + (1,))
    return phase.FilmState(height=h, suspended=sigma, deposited=jnp.zeros_like(sigma), pore_pigment=jnp.zeros_like(sigma),
                           depth=jnp.full(shape, depth, jnp.float64), evaporated=jnp.zeros(shape), time=jnp.zeros(()))


QUIET = dict(capillary_radius=0.0, evaporation_rate=0.0, settling_velocity=0.0, diffusivity=0.0, viscosity=1e-3)


def paint(**kw):
    return phase.FilmPaint(**{**QUIET, **kw})


def test_uptake_from_a_film_follows_washburn_and_stops_at_saturation(line):
    grid, run = line
    r_c, gamma, mu = 1e-8, 0.07, 1e-3
    K = 2 * gamma * r_c / (8 * mu)  # the hydrostatic term r_c² ρ g h is 1e-5 of it here
    p = paint(capillary_radius=r_c, surface_tension=gamma)
    st, stats = run(flat(grid, 1e-3), 1.0, p, grid=grid, max_steps=100)
    assert bool(stats.finished)
    np.testing.assert_allclose(np.asarray(st.depth), np.sqrt(2 * K * 1.0), rtol=1e-4)
    st, _ = run(flat(grid, 1e-3), 10.0, p, grid=grid, max_steps=100)  # saturates at t = H²/2K = 2.9 s
    np.testing.assert_allclose(np.asarray(st.depth), H_PAPER, rtol=1e-12)
    np.testing.assert_allclose(np.asarray(st.height) - grid.precursor, 1e-3 - PHI * H_PAPER, rtol=1e-10)


def test_pigment_in_the_pores_travels_with_the_wicking_liquid_and_stops_at_its_front(line):
    """Eq. 39b: liquid in a 2 mm strip of paper, carrying pigment at one concentration, wicks
    sideways; the pigment goes with it — the concentration stays that one everywhere the paper
    is wet — and none passes the wetting front; both are conserved to round-off. On a paper that
    filters everything at its surface (f_dep = 1) the pore pigment does not move."""
    _, run = line
    grid = phase.FilmGrid(extent=(0.0, W * DX, -0.5, 0.5), shape=(1, W), paper_thickness=H_PAPER,
                          paper_porosity=PHI, deposit_fraction=0.3)
    strip = 0.5 * (1 - np.tanh((np.abs(np.arange(W) - W / 2 + 0.5) - 10) / 2))
    conc = 2.0  # kg/m³ of pore liquid
    depth0 = 0.8 * H_PAPER * strip
    st0 = flat(grid, 0.0, depth=0.0)
    st0 = phase.FilmState(height=st0.height, suspended=st0.suspended, deposited=st0.deposited,
                          pore_pigment=jnp.asarray(conc * PHI * depth0)[None, :, None], depth=jnp.asarray(depth0)[None],
                          evaporated=st0.evaporated, time=st0.time)
    p = paint(capillary_radius=1e-6, surface_tension=0.07, viscosity=0.01)
    st, stats = run(st0, 5.0, p, grid=grid, max_steps=200)
    assert bool(stats.finished)
    b0, b1 = phase.budgets(st0, grid), phase.budgets(st, grid)
    assert b1["pigment_pores"][0] == pytest.approx(b0["pigment_pores"][0], rel=1e-12)
    assert b1["pore_liquid"] == pytest.approx(b0["pore_liquid"], rel=1e-12)
    pores, depth = np.asarray(st.pore_pigment)[0, :, 0], np.asarray(st.depth)[0]
    assert (depth > 0.1 * H_PAPER).sum() >= (depth0 > 0.1 * H_PAPER).sum() + 6  # spread ≥ 0.3 mm each way
    wet = depth > 1e-3 * H_PAPER
    np.testing.assert_allclose(pores[wet] / (PHI * depth[wet]), conc, rtol=1e-6)
    assert np.all(pores[depth == 0.0] == 0.0) and (depth == 0.0).sum() > W // 4
    st1, _ = run(phase.FilmState(height=st0.height, suspended=st0.suspended, deposited=st0.deposited,
                                 pore_pigment=st0.pore_pigment, depth=st0.depth, evaporated=st0.evaporated,
                                 time=st0.time), 5.0, p, grid=line[0], max_steps=200)
    np.testing.assert_array_equal(np.asarray(st1.pore_pigment), np.asarray(st0.pore_pigment))


def test_evaporation_thins_a_flat_film_at_j0_and_a_dried_film_leaves_its_pigment_on_the_paper(line):
    grid, run = line
    J = 1e-6
    p = paint(evaporation_rate=J, edge_exponent=0.0, settling_velocity=1e-7)
    st, _ = run(flat(grid, 1e-4, sigma=np.full(W, 1e-3)), 20.0, p, grid=grid, max_steps=100)
    # the grid's walls are the film's edge: the whole film evaporates at J₀ when λ = 0
    np.testing.assert_allclose(np.asarray(st.height) - grid.precursor, 1e-4 - 20 * J, rtol=1e-9)
    st, _ = run(flat(grid, 1e-5, sigma=np.full(W, 1e-3)), 30.0, p, grid=grid, max_steps=100)  # dry at 10 s
    np.testing.assert_allclose(np.asarray(st.height), grid.precursor, rtol=1e-12)
    assert float(jnp.max(st.suspended)) < 1e-12
    np.testing.assert_allclose(np.asarray(st.deposited)[..., 0], 1e-3, rtol=1e-12)


def test_evaporation_is_faster_at_the_contact_line_and_its_mean_is_j0(line):
    grid, run = line
    x = (np.arange(W) + 0.5) * DX
    R, centre = 5e-3, W * DX / 2
    cap = np.maximum(1e-4 * (1 - ((x - centre) / R) ** 2), 0.0)  # a drop 10 mm wide, 0.1 mm high
    cap[cap < 4 * 2e-6] = 0.0  # its edge cells well inside the wet weight's w = 1 (> 3/2 h_p) all run long
    J, t = 1e-7, 0.5  # short enough that no cell at the edge runs dry (it would then lose less)
    viscous = paint(evaporation_rate=J, edge_exponent=0.5, viscosity=1e6)  # it cannot flow in 0.5 s
    st, _ = run(flat(grid, cap), t, viscous, grid=grid, max_steps=100)
    lost = np.asarray(st.evaporated)[0]
    ramp = np.clip(cap / grid.precursor - 0.5, 0, 1)
    wet = ramp * ramp * (3 - 2 * ramp)  # the wet weight of Eq. 40: 1 on the drop, 0 off it
    np.testing.assert_allclose(lost.sum(), J * t * wet.sum(), rtol=1e-9)  # mean flux J₀ over the wet film
    edge, middle = lost[np.flatnonzero(cap > 0)[0]], lost[W // 2]
    assert edge > 3 * middle  # Deegan: J ∝ d^(−1/2), the edge cell is ~1/50 of the half width away


def test_settling_empties_the_film_exponentially_at_the_stokes_velocity(line):
    grid, run = line
    v_s, h, t = 1e-6, 1e-4, 30.0
    st, _ = run(flat(grid, h, sigma=np.full(W, 1e-3)), t, paint(settling_velocity=v_s), grid=grid, max_steps=100)
    np.testing.assert_allclose(np.asarray(st.suspended)[..., 0], 1e-3 * np.exp(-v_s * t / h), rtol=1e-4)
    np.testing.assert_allclose(np.asarray(st.suspended + st.deposited), 1e-3, rtol=1e-12)


def test_dispersion_spreads_pigment_with_variance_growing_as_two_omega_t(line):
    grid, run = line
    x = (np.arange(W) + 0.5) * DX
    s0, D, t = 1e-3, 1e-8, 20.0
    centre = W * DX / 2
    sigma = np.exp(-0.5 * ((x - centre) / s0) ** 2)
    st, stats = run(flat(grid, 1e-4, sigma=sigma), t, paint(diffusivity=D), grid=grid, max_steps=100)
    out = np.asarray(st.suspended)[0, :, 0]
    var0 = np.sum(sigma * (x - centre) ** 2) / sigma.sum()
    var = np.sum(out * (x - centre) ** 2) / out.sum()
    assert int(stats.accepted) >= 3
    assert var - var0 == pytest.approx(2 * D * t, rel=1e-3)
    assert out.sum() == pytest.approx(sigma.sum(), rel=1e-12)


# -- from the SPH phase ------------------------------------------------------------------------

@pytest.fixture(scope="module")
def drop(x64):
    """The 2D watercolour drop on a thick, thirsty paper after 100 SPH steps, then 60 s of film
    (three frames, :func:`phase.after_sph`)."""
    scene = jp.make_scene("watercolor_drop", dim=2, paper_thickness=3e-4)
    scene = scene.with_params(scene.params.set("solvent.capillary_radius", 1e-6))
    res = jp.simulate(scene, 100, chunk=100)
    seen = []
    film = phase.after_sph(res.scene, res.state, 60.0, frames=3, progress=lambda t, end: seen.append(t))
    return res, film, seen


def test_hand_off_keeps_the_liquid_and_the_pigment_of_the_sph_state(drop):
    res, film, _ = drop
    c = conservation(res.state)
    f = res.state.fluid
    rho0 = np.asarray(res.scene.params.rest_density)[np.asarray(f.material)]
    liquid = np.sum(np.asarray(f.mass) * (1 - np.asarray(f.absorbed)) / rho0)
    pores = np.asarray(res.state.boundary.pore_liquid).sum()
    assert pores > 0.01 * liquid  # the paper has drunk: the pores' liquid is handed over too
    b = phase.budgets(film.handoff.state, film.grid)
    assert b["liquid_total"] == pytest.approx(liquid + pores, rel=1e-12)
    assert b["pigment_total"][0] == pytest.approx(c["pigment_total_kg"][0], rel=1e-12)
    assert b["pigment_paper"][0] == pytest.approx(c["pigment_paper_kg"][0], rel=1e-12)
    # the mixture is between its materials (solvent water, binder gum): its viscosity in between
    mus = np.asarray(res.scene.params.viscosity)
    assert mus.min() <= float(film.paint.viscosity) <= mus.max()


def test_a_film_run_from_the_hand_off_conserves_liquid_and_pigment_to_round_off(drop):
    _, film, seen = drop
    b0, b1 = phase.budgets(film.handoff.state, film.grid), phase.budgets(film.state, film.grid)
    assert float(film.state.time) == pytest.approx(60.0, rel=1e-12)
    assert seen and seen[-1] == pytest.approx(60.0) and seen == sorted(seen)  # progress as it went
    assert [float(s.time) for s in film.frames] == pytest.approx([0.0, 30.0, 60.0])
    assert b1["pore_liquid"] > b0["pore_liquid"] and b1["evaporated"] > 0  # it soaked and dried
    assert b1["pigment_paper"][0] > b0["pigment_paper"][0]
    assert b1["liquid_total"] == pytest.approx(b0["liquid_total"], rel=1e-12)
    assert b1["pigment_total"][0] == pytest.approx(b0["pigment_total"][0], rel=1e-12)
    assert np.all(np.asarray(film.state.depth) <= film.grid.paper_thickness * (1 + 1e-9))


def test_the_film_writes_its_fields_the_dried_paper_and_an_animation(drop, tmp_path):
    from PIL import Image

    from jaxpaint.film.output import write_film

    res, film, _ = drop
    rec = write_film(film, tmp_path, pigment_names=res.scene.view.pigments)
    assert sorted(rec["files"]) == ["film.gif", "film.npz", "film_final.png"]
    with np.load(tmp_path / "film.npz") as z:
        np.testing.assert_array_equal(z["dried"], np.asarray(phase.dried(film.state, film.grid)))
    png = np.asarray(Image.open(tmp_path / "film_final.png").convert("RGB"), float) / 255
    assert png.shape[1] == film.grid.shape[1] and png.shape[0] >= 64
    assert png.std() > 0.02  # the paint shows on the paper
    assert abs(rec["liquid_drift"]) < 1e-12 and rec["seconds"] == pytest.approx(60.0)


def test_after_sph_names_a_bad_duration_before_any_work(drop):
    res, _, _ = drop
    with pytest.raises(ValueError, match="seconds must be > 0"):
        phase.after_sph(res.scene, res.state, 0.0)


# -- gradients ---------------------------------------------------------------------------------

def test_dried_image_gradients_in_viscosity_capillary_radius_and_diffusivity_match_finite_differences(line):
    grid, run = line
    x = (np.arange(W) + 0.5) * DX
    centre = W * DX / 2
    cap = np.maximum(2e-4 * (1 - ((x - centre) / 4e-3) ** 2), 0.0)
    sigma = 1e-2 * cap / 2e-4
    fixed = Controller(change=1e9, growth=1.0, shrink=1.0, dt_min=0.05, dt_max=0.05)  # Δt fixed: no switching
    state = flat(grid, cap, sigma=sigma)
    weights = jnp.asarray(np.cos(7 * x / x[-1]) + 1.5)

    def loss(logs):
        mu, r_c, D = jnp.exp(logs)
        p = paint(viscosity=mu, capillary_radius=r_c, diffusivity=D, evaporation_rate=1e-6, settling_velocity=1e-6)
        st, _ = phase.run(state, 1.0, p, grid, dt0=0.05, controller=fixed, max_steps=20)
        return jnp.sum(weights * phase.dried(st, grid)[0, :, 0] * st.depth[0])

    logs = jnp.log(jnp.asarray([0.05, 3e-8, 1e-8]))
    f = jax.jit(loss)
    g = np.asarray(jax.jit(jax.grad(loss))(logs))
    e = 1e-5
    for i, name in enumerate(["viscosity", "capillary_radius", "diffusivity"]):
        du = jnp.zeros(3).at[i].set(e)
        fd = float((f(logs + du) - f(logs - du)) / (2 * e))
        assert abs(g[i]) > 1e-6 * abs(float(f(logs))), name
        assert g[i] == pytest.approx(fd, rel=1e-4), name


# -- the command -------------------------------------------------------------------------------

def test_simulate_film_runs_both_phases_and_reports_the_film(tmp_path, capsys):
    import json

    from jaxpaint.cli import main

    out = tmp_path / "run"
    code = main(["simulate", "watercolor_drop", "--dim", "2", "--steps", "10", "--chunk", "10", "--film", "5",
                 "--drying", "off", "--quiet", "--out", str(out)])
    assert code == 0
    summary = json.loads((out / "summary.json").read_text())
    film = summary["film"]
    assert film["seconds"] == pytest.approx(5.0) and film["accepted"] > 0
    assert abs(film["liquid_drift"]) < 1e-5  # float32 run
    assert (out / "film_final.png").exists() and (out / "film.npz").exists()
    assert "film phase: 5 s" in capsys.readouterr().err


@pytest.mark.parametrize("bad", ["0", "-3", "soon", "inf"])
def test_simulate_film_names_a_bad_duration_before_any_work(bad, capsys):
    from jaxpaint.cli import main

    with pytest.raises(SystemExit) as e:
        main(["simulate", "watercolor_drop", "--film", bad])
    assert e.value.code == 2
    assert "--film" in capsys.readouterr().err


def test_the_dried_film_is_differentiable_through_sph_hand_off_and_film(x64):
    """d(dried image)/d ln r_c through 10 SPH steps, the hand-off and 1 s of film (forward mode,
    float64) against central differences."""
    from jaxpaint.inverse.fit import differentiable

    scene = jp.make_scene("watercolor_drop", dim=2, paper_thickness=3e-4, fitted=["solvent.capillary_radius"])
    scene = jp.sized_for(differentiable(scene), 10)
    grid = phase.grid_for(scene, scene.state, flow_tolerance=1e-13)
    radius = 2.0 * scene.cfg.spacing
    # Δt fixed (no step switching), small, and the flow's pressure solve tight: the derivative of
    # a linear solve is taken as that of its exact solution, so a loose iterate (on this 9 mm
    # thick 2D film the true residual stalls near 3e-5 at Δt = 0.1 s) misses it by ~1 %
    fixed = Controller(change=1e9, growth=1.0, shrink=1.0, dt_min=0.01, dt_max=0.01)
    w = grid.shape[1]
    weights = jnp.asarray(np.cos(5 * np.arange(w) / w) + 1.5)

    def dried(log_rc):
        params = scene.params.set("solvent.capillary_radius", jnp.exp(log_rc))
        st = jp.rollout(scene.cfg, params, scene.state, 10)[0]
        ho = phase.hand_off(st, params, grid, radius=radius)
        film, _ = phase.run(ho.state, 1.0, ho.paint, grid, dt0=0.01, controller=fixed, max_steps=100)
        return jnp.sum(weights * phase.dried(film, grid)[0, :, 0] * (1.0 + film.depth[0] / grid.paper_thickness))

    x = jnp.log(jnp.asarray(1e-9))  # a paper that is not saturated within the second of film
    f = jax.jit(dried)
    _, tangent = jax.jit(lambda u: jax.jvp(dried, (u,), (jnp.ones(()),)))(x)
    e = 1e-4
    fd = float((f(x + e) - f(x - e)) / (2 * e))
    assert abs(float(tangent)) > 1e-4 * abs(float(f(x)))  # the paper's capillary radius shows in the image
    assert float(tangent) == pytest.approx(fd, rel=1e-3)


def test_a_film_layer_fit_whose_sph_end_state_is_not_finite_names_it_not_the_tries():
    """check_film_tries on FitProblem(layer="film") with 5 film tries (from Δt = 1 ms they reach
    at most 31 ms of the 1 s): from a finite SPH end state the film ran out of tries
    (FilmTriesError: raise film_tries); with 3 particles started at a NaN velocity the SPH end
    state handed over is not finite, and the error (a FilmStartError) says so with the counts of
    non-finite positions and velocities, counted here from the rollout itself, and does not
    suggest more tries."""
    from dataclasses import replace

    import equinox as eqx

    from jaxpaint.inverse.fit import FitProblem, ParamSpace, check_film_tries, differentiable

    scene = jp.sized_for(differentiable(jp.make_scene("watercolor_drop", dim=2, fitted=["solvent.capillary_radius"])),
                         2)
    grid = phase.grid_for(scene, scene.state)
    space = ParamSpace.create(["solvent.capillary_radius"], around={"solvent.capillary_radius": 1e-6})
    u = jnp.asarray(space.coords([1e-6]))

    def problem(sc):
        return FitProblem(scene=sc, space=space, steps=2, target=np.zeros(grid.shape), extent=grid.extent,
                          layer="film", film_seconds=1.0, film_tries=5)

    with pytest.raises(phase.FilmTriesError, match=r"in 5 tries .* raise film_tries") as err:
        check_film_tries(problem(scene), u)
    assert type(err.value) is phase.FilmTriesError
    broken = replace(scene, state=eqx.tree_at(lambda s: s.fluid.v, scene.state,
                                               scene.state.fluid.v.at[:3].set(jnp.nan)))
    end = jp.rollout(broken.cfg, broken.params, broken.state, 2, throw=False)[0]
    positions = int(np.any(~np.isfinite(np.asarray(end.fluid.x)), axis=1).sum())
    velocities = int(np.any(~np.isfinite(np.asarray(end.fluid.v)), axis=1).sum())
    assert positions >= 3 and velocities >= 3
    with pytest.raises(phase.FilmStartError) as err:
        check_film_tries(problem(broken), u)
    msg = str(err.value)
    assert (err.value.positions, err.value.velocities, err.value.particles) == (positions, velocities, scene.n_fluid)
    assert f"{positions} of {scene.n_fluid} particle positions and {velocities} velocities are NaN/Inf" in msg
    assert "non-finite SPH end state" in msg and "raise film_tries" not in msg
    assert isinstance(err.value, phase.FilmTriesError)  # (what `jaxpaint fit` reports with exit 3)


def test_a_fit_problem_on_the_film_layer_sees_the_dried_paper_with_all_the_pigment(x64):
    """FitProblem(layer="film"): 10 SPH steps, the hand-off on the target's grid and 1 s of film;
    the dried image holds every kilogram of pigment the scene started with."""
    from jaxpaint.inverse.fit import FitProblem, ParamSpace, differentiable

    scene = jp.sized_for(differentiable(jp.make_scene("watercolor_drop", dim=2, paper_thickness=3e-4,
                                                      fitted=["solvent.capillary_radius"])), 10)
    grid = phase.grid_for(scene, scene.state)
    space = ParamSpace.create(["solvent.capillary_radius"], around={"solvent.capillary_radius": 1e-6})
    p = FitProblem(scene=scene, space=space, steps=10, target=np.zeros(grid.shape), extent=grid.extent,
                   layer="film", film_seconds=1.0, film_tries=300)
    assert p.film_grid.paper_thickness == pytest.approx(3e-4)  # the scene's paper
    u = jnp.asarray(space.coords([1e-6]))
    image = np.asarray(p.jitted("observe")(u))
    assert image.shape == tuple(grid.shape) and np.all(np.isfinite(image))
    total = conservation(scene.state)["pigment_total_kg"][0]
    assert image.sum() * grid.cell_area == pytest.approx(total, rel=1e-9)
    with pytest.raises(ValueError, match="film_seconds"):
        FitProblem(scene=scene, space=space, steps=10, target=np.zeros(grid.shape), extent=grid.extent,
                   layer="film", film_seconds=0.0)
