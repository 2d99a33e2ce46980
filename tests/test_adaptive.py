"""Adaptive time step (issue 6, item 3): Δt from the docs/model.md §6 bounds per chunk, as data.

The scene: the 2D dam break at 8 × its own step, which a fixed step takes to a loud
SimulationError within 0.04 s; the adaptive run over the same 0.08 s completes."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

import jaxpaint as jp
from jaxpaint import driver
from jaxpaint.config import free_fall_speed_limit
from jaxpaint.driver import simulate
from jaxpaint.scenes.engine import DAM_A
from jaxpaint.timestep import DENSITY_TARGET, DT_SAFETY, cfl_over_chunk, dt_bounds, dt_summary

T_END = 0.08


@pytest.fixture(scope="module")
def big_dt_scene():
    base = jp.make_scene("dam_break", dim=2)
    return jp.make_scene("dam_break", dim=2, dt=8 * base.cfg.dt)


@pytest.fixture(scope="module")
def adaptive_run(big_dt_scene):
    before = set(driver._COMPILED)
    res = simulate(big_dt_scene, t_end=T_END, adaptive_dt=True, chunk=10, frames=3)
    compiled = set(driver._COMPILED) - before
    return res, compiled


def test_fixed_large_step_fails_loudly(big_dt_scene):
    with pytest.raises(jp.SimulationError) as e:
        simulate(big_dt_scene, int(math.ceil(T_END / big_dt_scene.cfg.dt)), chunk=10)
    assert e.value.step < T_END / big_dt_scene.cfg.dt and e.value.suggested_dt < big_dt_scene.cfg.dt


def test_adaptive_run_completes_and_stays_stable(adaptive_run, big_dt_scene):
    res, _ = adaptive_run
    st = res.state
    assert float(st.time) == pytest.approx(T_END, rel=1e-5)
    assert int(st.health.bad_step) == -1
    for name in ("x", "v", "rho", "pressure"):
        assert np.all(np.isfinite(np.asarray(getattr(st.fluid, name)))), name
    assert float(st.health.max_density_error) <= DENSITY_TARGET
    assert res.steps == sum(r["steps"] for r in res.dt_log) == int(st.step)
    # the surge has started and no particle left the tank
    x = np.asarray(st.fluid.x)
    assert x[:, 0].max() > 1.2 * DAM_A and x.min() > -0.01
    # frames at 0, T/2, T
    assert res.frames_t == pytest.approx([0.0, T_END / 2, T_END], rel=1e-5, abs=1e-9)


def test_adaptive_dt_respects_the_bounds(adaptive_run, big_dt_scene):
    res, _ = adaptive_run
    cfg = big_dt_scene.cfg
    log = res.dt_log
    assert len(log) >= 3
    t = 0.0
    for r in log:
        assert r["t"] == pytest.approx(t, rel=1e-9, abs=1e-12)
        t += r["steps"] * r["dt"]
        finite = [v for v in r["bounds"].values() if v is not None]
        assert r["dt"] <= DT_SAFETY * min(finite) * (1 + 1e-9), r
        # CFL over the chunk's own speeds, not just its starting speed
        assert r["dt"] * r["v_max"] <= 0.4 * cfg.spacing * (1 + 1e-6), r
        assert r["density_error"] <= DENSITY_TARGET
        assert r["limit"] in ("cfl", "viscous", "elastic", "diffusion", "growth", "dt_max", "retry", "landing")
    assert t == pytest.approx(T_END, rel=1e-9)
    # the step adapts: it shrinks as the surge accelerates, and never reaches the failing fixed step
    dts = [r["dt"] for r in log]
    assert max(dts) < cfg.dt and dts[-1] < dts[0]
    assert "cfl" in {r["limit"] for r in log}
    s = dt_summary(log)
    assert s["dt_min"] == min(dts) and s["dt_max"] == max(dts) and s["steps"] == res.steps
    assert s["dt_mean"] == pytest.approx(T_END / res.steps, rel=1e-6)
    assert sum(s["limited_by"].values()) == len(log)
    json.dumps(s)  # summary.json-ready


def test_changing_dt_does_not_recompile(adaptive_run):
    res, compiled = adaptive_run
    assert len({r["dt"] for r in res.dt_log}) > 3
    assert len(compiled) <= 1 + res.reallocations  # one compilation for every Δt


def test_viscous_bound_limits_a_viscous_scene():
    mu = 5.0
    sc = jp.make_scene("dam_break", dim=2)
    sc = sc.with_params(sc.params.set("water.viscosity", mu))
    h = sc.cfg.support
    viscous = 0.125 * 1000.0 * h * h / mu
    res = simulate(sc, t_end=6 * viscous, adaptive_dt=True, chunk=5)
    assert {r["limit"] for r in res.dt_log} <= {"viscous", "landing"}
    for r in res.dt_log:
        assert r["bounds"]["viscous"] == pytest.approx(viscous, rel=1e-12)
        if r["limit"] == "viscous":
            assert r["dt"] == pytest.approx(DT_SAFETY * viscous, rel=1e-12)


def test_bounds_match_model_section_6():
    sc = jp.make_scene("pollock_pour", dim=2)  # explicit? no: implicit viscosity, elastic, diffusion
    cfg, p = sc.cfg, sc.params
    h, dp = cfg.support, cfg.spacing
    rho0 = float(np.min(np.asarray(p.rest_density)))
    b = dt_bounds(sc.cfg, sc.params, 2.0)
    assert b["cfl"] == pytest.approx(0.4 * dp / 2.0)
    assert b["viscous"] == math.inf  # implicit viscosity has no viscous bound
    assert cfg.features.elastic and b["elastic"] == pytest.approx(
        0.4 * h / math.sqrt(float(np.max(np.asarray(p.elasticity))) / rho0))
    w = float(np.max(np.asarray(p.diffusivity_weight)))
    assert cfg.features.diffusion and b["diffusion"] == pytest.approx(
        cfg.diffusion_substeps * 0.1 * h * h / (w * (1 + cfg.curvature_coeff * 3.0)))
    # gravity's share of the CFL speed over a chunk; the chunk rule solves Δt (v + g n Δt) = 0.4 d_p
    assert dt_bounds(sc.cfg, sc.params, 2.0, chunk_time=0.1)["cfl"] == pytest.approx(0.4 * dp / (2.0 + 9.81 * 0.1))
    d = cfl_over_chunk(cfg, 2.0, 10)
    assert d * (2.0 + 9.81 * 10 * d) == pytest.approx(0.4 * dp)
    ex = jp.make_scene("dam_break", dim=2)
    assert dt_bounds(ex.cfg, ex.params, 0.0)["viscous"] == pytest.approx(0.125 * 1000.0 * ex.cfg.support ** 2 / 1e-3)
    assert dt_bounds(ex.cfg, ex.params, 0.0)["elastic"] == math.inf and dt_bounds(ex.cfg, ex.params, 0.0)["diffusion"] == math.inf


def test_adaptive_argument_errors(big_dt_scene):
    with pytest.raises(ValueError, match="dt_safety"):
        simulate(big_dt_scene, 10, adaptive_dt=True, dt_safety=1.5)
    with pytest.raises(ValueError, match="t_end"):
        simulate(big_dt_scene, adaptive_dt=True, t_end=-1.0)
    with pytest.raises(ValueError, match="t_end is for adaptive"):
        simulate(big_dt_scene, 10, t_end=1.0)
    with pytest.raises(ValueError, match="dt_max"):
        simulate(big_dt_scene, 10, adaptive_dt=True, dt_max=0.0)


def test_presets_have_a_finite_energy_speed_limit():
    armed = 0
    for name in ("watercolor_drop", "watercolor_stroke", "watercolor_wash", "pollock_pour", "flower", "logo_drop",
                 "viscoelastic_compare"):
        sc = jp.make_scene(name, dim=2)
        lim = sc.cfg.speed_limit
        armed += 1
        x = np.asarray(sc.state.fluid.x)
        v0 = float(np.max(np.linalg.norm(np.asarray(sc.state.fluid.v), axis=1)))
        floor = float(np.asarray(sc.state.boundary.x)[np.asarray(sc.state.boundary.paper), -1].min())
        assert math.isfinite(lim), name
        assert lim == pytest.approx(free_fall_speed_limit(v0, x[:, -1].max() - floor)), name
        assert lim >= 10 * math.sqrt(2 * 9.81 * sc.cfg.spacing)
    assert armed == 7  # absorbing presets too, since soaking particles stay on the paper
    with pytest.raises(ValueError):
        free_fall_speed_limit(-1.0, 1.0)


def test_nearly_absorbed_particles_stay_on_the_paper():
    sc = jp.make_scene("watercolor_drop", dim=2)
    sc = sc.with_params(sc.params.set("solvent.capillary_radius", 1e-6))  # fast soaking, as test_presets
    res = simulate(sc, 250, chunk=250)
    x = np.asarray(res.state.fluid.x)
    paper_bottom = float(np.asarray(sc.state.boundary.x)[np.asarray(sc.state.boundary.paper), -1].min())
    # (before the own-mass density term, soaking particles lost their pressure and fell 0.22 m in 250 steps)
    assert x[:, -1].min() > paper_bottom - sc.cfg.spacing
    assert float(res.state.health.max_speed) < free_fall_speed_limit(0.0, 0.02)


def test_cli_adaptive_dt_writes_the_record(tmp_path):
    from jaxpaint.cli import main

    out = tmp_path / "run"
    rc = main(["simulate", "dam_break", "--dim", "2", "--time", "0.02", "--dt", "3e-3", "--adaptive-dt",
               "--chunk", "10", "--quiet", "--out", str(out)])
    assert rc == 0
    s = json.loads((out / "summary.json").read_text())
    a = s["adaptive_dt"]
    assert a["chunks"] == len(a["log"]) >= 1 and a["steps"] == s["steps"]
    assert s["simulated_time"] == pytest.approx(0.02, rel=1e-5)
    assert 0 < a["dt_min"] <= a["dt_mean"] <= a["dt_max"] < 3e-3
    assert set(a["log"][0]["bounds"]) == {"cfl", "viscous", "elastic", "diffusion"}
    assert sum(a["limited_by"].values()) == a["chunks"]
    fixed = tmp_path / "fixed"
    assert main(["simulate", "dam_break", "--dim", "2", "--steps", "2", "--quiet", "--out", str(fixed)]) == 0
    assert json.loads((fixed / "summary.json").read_text())["adaptive_dt"] is None


def test_adaptive_run_gives_up_loudly_when_no_step_helps(big_dt_scene):
    """A start already past the adaptive density target fails whatever the step: after the
    allowed retries the error names the quantity and the step count."""
    from jaxpaint.bench.stability import _with_positions, perturb

    x = perturb(np.asarray(big_dt_scene.state.fluid.x), big_dt_scene.cfg.spacing, "cluster")
    sc = _with_positions(big_dt_scene, x)
    with pytest.raises(jp.SimulationError, match="density error .* above the adaptive target") as e:
        simulate(sc, t_end=0.01, adaptive_dt=True, chunk=5, max_retries=2, density_target=0.01)
    assert e.value.count >= 1 and "2 smaller steps" in str(e.value)
