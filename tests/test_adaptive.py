"""Adaptive time step (issue 6 item 3, issue 16 item 2): Δt from the docs/model.md §6 bounds per chunk, as data.

The rule (Eq. 15): Δt = the smallest of safety × (CFL 0.4 d_p / v at the chunk's starting
speed, the stages' bounds), 1.5 × the previous step, the density controller of the previous
chunk's density error, ``dt_max`` (and ``cfg.dt`` for the first chunk); no free-fall-over-chunk
term. A chunk that outran the CFL limit of its own step (measured speed), passed the density
target or broke a health limit is re-run smaller.

The scenes: the 2D dam break at 8 × its own step, which a fixed step takes to a loud
SimulationError within 0.04 s; the adaptive run over the same 0.08 s rejects its first tries and
completes. The settled 2D watercolour stroke, where the old rule's free fall over a chunk held
Δt near 0.4 ms."""

from __future__ import annotations

import itertools
import json
import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxpaint as jp
from jaxpaint import driver
from jaxpaint.config import free_fall_speed_limit
from jaxpaint.driver import simulate
from jaxpaint.scenes.engine import DAM_A
from jaxpaint.timestep import (
    CFL_NUMBER,
    DENSITY_TARGET,
    DT_GROWTH,
    DT_SAFETY,
    AdaptiveStep,
    Chunk,
    dt_bounds,
    dt_summary,
)

T_END = 0.08
LIMITS = ("cfl", "viscous", "elastic", "diffusion", "start", "growth", "density", "dt_max", "retry", "landing")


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
        simulate(big_dt_scene, math.ceil(T_END / big_dt_scene.cfg.dt), chunk=10)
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
    c = CFL_NUMBER * cfg.spacing
    log = res.dt_log
    assert len(log) >= 3
    t = 0.0
    for r in log:
        assert r["t"] == pytest.approx(t, rel=1e-9, abs=1e-12)
        t += r["steps"] * r["dt"]
        finite = [v for v in r["bounds"].values() if v is not None]
        assert r["dt"] <= DT_SAFETY * min(finite) * (1 + 1e-9), r
        # CFL over the chunk's own measured speeds, not just its starting speed
        assert r["dt"] * r["v_max"] <= c * (1 + 1e-6), r
        assert r["density_error"] <= DENSITY_TARGET
        assert r["limit"] in LIMITS
        if r["limit"] == "cfl":  # the plain CFL bound at the chunk's starting speed, times the safety
            assert r["dt"] == pytest.approx(DT_SAFETY * c / r["v_start"], rel=1e-6), r
    assert t == pytest.approx(T_END, rel=1e-9)
    # the step adapts: it shrinks as the surge accelerates and the CFL bound takes over
    dts = [r["dt"] for r in log if r["limit"] != "landing"]
    assert dts[-1] < max(dts)
    assert "cfl" in {r["limit"] for r in log}
    s = dt_summary(log)
    assert s["dt_min"] == min(r["dt"] for r in log) and s["dt_max"] == max(dts) and s["steps"] == res.steps
    assert s["dt_mean"] == pytest.approx(T_END / res.steps, rel=1e-6)
    assert sum(s["limited_by"].values()) == len(log)
    json.dumps(s)  # summary.json-ready


def test_a_chunk_too_large_is_rejected_and_retried(adaptive_run, big_dt_scene):
    """The first chunk starts at the scene's own (8 × too large) step: it breaks the density target
    or the CFL limit of its step, is re-run from its start at a smaller step, and the run goes on."""
    res, _ = adaptive_run
    c = CFL_NUMBER * big_dt_scene.cfg.spacing
    first = res.dt_log[0]
    assert first["retries"] >= 1 and first["limit"] == "retry" and len(first["rejected"]) == first["retries"]
    assert first["rejected"][0]["dt"] == pytest.approx(big_dt_scene.cfg.dt, rel=1e-9)
    tries = [q["dt"] for q in first["rejected"]] + [first["dt"]]
    assert all(b <= 0.5 * a * (1 + 1e-9) for a, b in itertools.pairwise(tries))  # each retry at most half the step
    for q in (q for r in res.dt_log for q in r["rejected"]):  # every rejected try broke something
        assert q["health"] or q["density_error"] > DENSITY_TARGET or q["v_max"] * q["dt"] > c, q
    assert sum(r["retries"] for r in res.dt_log) == dt_summary(res.dt_log)["retries"] >= 1


def test_changing_dt_does_not_recompile(adaptive_run):
    """Δt is data to the compiled chunk: one compilation per list size serves every Δt, and a
    second run from the warmed scene at other steps triggers no XLA compilation at all."""
    res, compiled = adaptive_run
    assert len({r["dt"] for r in res.dt_log}) > 3
    assert len(compiled) <= 1 + res.reallocations  # one compilation for every Δt
    seen = []
    listening = [True]

    def on_event(event, duration, **kw):
        if listening[0] and event == "/jax/core/compile/backend_compile_duration":
            seen.append(duration)

    jax.monitoring.register_event_duration_secs_listener(on_event)
    try:
        again = simulate(res.scene, t_end=0.01, adaptive_dt=True, chunk=7, dt_max=0.3 * min(r["dt"] for r in res.dt_log))
    finally:
        listening[0] = False
    assert again.reallocations == 0
    assert len({r["dt"] for r in again.dt_log} - {r["dt"] for r in res.dt_log}) >= 1  # steps this run had not used
    assert seen == []


# -- the rule on single chunks (plan and judge, no simulation) --------------------------------

@pytest.fixture(scope="module")
def dam2d():
    return jp.make_scene("dam_break", dim=2)


def _moving(state, v):
    """``state`` with particle 0 moving at ``v`` m/s along x, the others at rest."""
    vel = np.zeros(np.shape(state.fluid.v), np.float32)
    vel[0, 0] = v
    return eqx.tree_at(lambda s: s.fluid.v, state, jnp.asarray(vel))


def _after(state, v_max=0.0, density_error=0.0, bad_step=-1):
    """``state`` as a chunk leaves it: the health maxima it recorded."""
    h = state.health
    return eqx.tree_at(lambda s: (s.health.max_speed, s.health.max_density_error, s.health.bad_step), state,
                       (jnp.asarray(v_max, h.max_speed.dtype), jnp.asarray(density_error, h.max_density_error.dtype),
                        jnp.asarray(bad_step, h.bad_step.dtype)))


def test_first_chunk_runs_the_scene_step_then_grows_by_the_growth_limit(dam2d):
    ctl = AdaptiveStep(chunk=20)
    first = ctl.plan(dam2d, dam2d.state, remaining=10.0)
    assert (first.limit, first.steps) == ("start", 20) and first.dt == pytest.approx(dam2d.cfg.dt, rel=1e-12)
    ctl.accepted(_after(dam2d.state, 0.0, 1e-4), first, 0.0)
    nxt = ctl.plan(dam2d, dam2d.state, remaining=10.0)
    assert nxt.limit == "growth" and nxt.dt == pytest.approx(DT_GROWTH * dam2d.cfg.dt, rel=1e-12)


def test_dt_is_the_cfl_bound_at_the_current_speed_without_free_fall(dam2d):
    """At a settled speed the step is 0.4 d_p / v × safety, far above the old free-fall-over-chunk
    rule Δt (v + |g| n Δt) = 0.4 d_p (which held a 50-step chunk under 1 ms here)."""
    c, g, n = CFL_NUMBER * dam2d.cfg.spacing, 9.81, 50
    for v in (0.02, 0.3, 2.0):
        ctl = AdaptiveStep(chunk=n)
        ctl.accepted(_after(dam2d.state, 0.0, 1e-4), Chunk(n, 10.0, "cfl", {}), 0.0)  # growth far away
        ch = ctl.plan(dam2d, _moving(dam2d.state, v), remaining=100.0)
        assert ch.limit == "cfl" and ch.steps == n
        assert ch.dt == pytest.approx(DT_SAFETY * c / v, rel=1e-6)
        assert ch.bounds["cfl"] == pytest.approx(c / v, rel=1e-6)
        free_fall = DT_SAFETY * 2 * c / (v + math.sqrt(v * v + 4 * g * n * c))
        if v == 0.02:
            assert ch.dt > 20 * free_fall


def test_density_error_of_the_last_chunk_limits_the_next_step(dam2d):
    ctl = AdaptiveStep(chunk=10)
    dt0 = 1e-3
    ctl.accepted(_after(dam2d.state, 0.0, DENSITY_TARGET), Chunk(10, dt0, "cfl", {}), 0.0)
    ch = ctl.plan(dam2d, dam2d.state, remaining=10.0)
    assert ch.limit == "density" and ch.dt == pytest.approx(0.8 * dt0, rel=1e-6)  # (the error is stored in float32)
    ctl.accepted(_after(dam2d.state, 0.0, DENSITY_TARGET / 16), Chunk(10, dt0, "cfl", {}), 0.0)
    assert ctl.plan(dam2d, dam2d.state, remaining=10.0).limit == "growth"  # 0.8 · 4 > 1.5


def test_growing_speed_shortens_the_next_chunk(dam2d):
    """The largest speed grew by a over the last chunk: the next chunk stops before that growth
    would carry it past 0.4 d_p / Δt."""
    c = CFL_NUMBER * dam2d.cfg.spacing
    ctl = AdaptiveStep(chunk=50)
    first = ctl.plan(dam2d, dam2d.state, remaining=10.0)  # v_start = 0
    ctl.accepted(_after(dam2d.state, v_max=2.0, density_error=1e-4), first, 0.0)  # from rest to 2 m/s
    a = 2.0 / (first.steps * first.dt)
    v0 = 0.05
    ch = ctl.plan(dam2d, _moving(dam2d.state, v0), remaining=10.0)
    assert 1 <= ch.steps < 50
    assert (v0 + a * ch.steps * ch.dt) * ch.dt <= c * (1 + 1e-9)
    assert (v0 + a * (ch.steps + 1) * ch.dt) * ch.dt > c


def test_judge_accepts_or_retries_smaller(dam2d):
    c = CFL_NUMBER * dam2d.cfg.spacing
    dt = 1e-3
    chunk = Chunk(10, dt, "cfl", {"cfl": 1.0})
    ok = AdaptiveStep()
    assert ok.judge(dam2d, _after(dam2d.state, v_max=0.99 * c / dt, density_error=0.5 * DENSITY_TARGET), chunk,
                    1.0) is None
    fast = 4 * c / dt  # outran the CFL limit of its step: re-run at the safe step for the speed it reached
    r = AdaptiveStep().judge(dam2d, _after(dam2d.state, v_max=fast), chunk, 1.0)
    assert r.limit == "retry" and r.steps == 10 and r.dt == pytest.approx(DT_SAFETY * c / fast, rel=1e-9)
    slow = 1.2 * c / dt  # barely past it, at a safety factor that would allow 0.75 Δt: at least halved
    assert AdaptiveStep(safety=0.9).judge(dam2d, _after(dam2d.state, v_max=slow), chunk, 1.0).dt == \
        pytest.approx(0.5 * dt)
    dense = AdaptiveStep().judge(dam2d, _after(dam2d.state, density_error=1.01 * DENSITY_TARGET), chunk, 1.0)
    assert dense.limit == "retry" and dense.dt == pytest.approx(0.5 * dt)
    sick = AdaptiveStep().judge(dam2d, _after(dam2d.state, bad_step=3), chunk, 1.0)
    assert sick.limit == "retry" and sick.dt == pytest.approx(0.5 * dt)


def test_settled_stroke_steps_far_above_the_free_fall_rule():
    """The settled 2D watercolour stroke: the old rule (free fall over a 50-step chunk) never
    allowed more than safety × √(0.4 d_p / (|g| · 50)) ≈ 0.45 ms; the step now grows from the
    scene's own 0.89 ms until the density error (PCISPH at its iteration cap) binds, far below
    the CFL bound at the stroke's speeds, and the run needs fewer steps than the fixed step."""
    sc = jp.make_scene("watercolor_stroke", dim=2)
    cfg = sc.cfg
    c, n, t_end = CFL_NUMBER * cfg.spacing, 50, 0.2
    res = simulate(sc, t_end=t_end, adaptive_dt=True, chunk=n)
    assert int(res.state.health.bad_step) == -1 and float(res.state.time) == pytest.approx(t_end, rel=1e-5)
    assert float(res.state.health.max_density_error) <= DENSITY_TARGET
    old_ceiling = DT_SAFETY * math.sqrt(c / (9.81 * n))
    dts = [r["dt"] for r in res.dt_log]
    assert max(dts) > 3 * old_ceiling and max(dts) > 1.5 * cfg.dt
    assert res.steps < 0.8 * t_end / cfg.dt
    settled = [r for r in res.dt_log if r["v_max"] < 0.1]
    assert settled and all(r["bounds"]["cfl"] > 5 * r["dt"] for r in settled)  # CFL is far from binding there


def test_viscous_bound_limits_a_viscous_scene():
    mu = 5.0
    sc = jp.make_scene("dam_break", dim=2)
    sc = sc.with_params(sc.params.set("water.viscosity", mu))
    h = sc.cfg.support
    viscous = 0.125 * 1000.0 * h * h / mu
    res = simulate(sc, t_end=6 * viscous, adaptive_dt=True, chunk=5)
    # the first chunk runs the scene's own step (below the viscous one here), then the viscous bound holds Δt
    assert res.dt_log[0]["limit"] == "start" and res.dt_log[0]["dt"] < DT_SAFETY * viscous
    assert {r["limit"] for r in res.dt_log[1:]} <= {"viscous", "landing"}
    assert "viscous" in {r["limit"] for r in res.dt_log}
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
    # the CFL bound is at the given speed alone: no free-fall term, so a scene at rest has none
    assert dt_bounds(sc.cfg, sc.params, 0.0)["cfl"] == math.inf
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
