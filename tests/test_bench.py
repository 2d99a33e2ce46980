"""Benchmarks of issue 6: the stability grid (tiny version), the accuracy cases with analytic
answers at one small level, and a property test that a step never returns NaN silently."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st

import jaxpaint as jp
from jaxpaint.bench import accuracy, stability
from jaxpaint.config import SimConfig
from jaxpaint.physics.boundary import box_walls
from jaxpaint.physics.diffusion import laplacian_lattice_scale
from jaxpaint.scene import build_scene
from jaxpaint.sph.neighbors import allocate, make_grid


# ---------------------------------------------------------------- stability grid (quick version, tiny)
def test_stability_tiny_grid_writes_documented_json(tmp_path):
    grid = {"presets": {"viscoelastic_compare": 0.01}, "solvers": ("implicit",), "spacing_factors": (1.0,),
            "ladder": (0, 1), "walk": False, "params": ((1.0, 1.0, "lattice"), (1.0, 1.0, "jitter")),
            "force_elastic": False}
    cells, summary = stability.run_grid(grid, progress=False)
    path = tmp_path / "stab.json"
    md = stability.write_outputs(cells, summary, str(path), str(tmp_path / "out"), quick=True)
    data = json.loads(path.read_text())
    assert set(data) == {"meta", "cells", "summary"}
    assert len(data["cells"]) == 4  # 2 dt x 2 starts
    assert sorted({c["dt"] for c in data["cells"]}) == pytest.approx([5e-4, 1e-3])
    for c in data["cells"]:
        assert set(stability.CELL_KEYS) <= set(c), set(stability.CELL_KEYS) - set(c)
        assert c["status"] in stability.STATUS and c["stable"] == (c["status"] == "stable")
        assert c["steps"] >= 2 and c["wall_s"] >= 0
    (s,) = data["summary"]
    assert set(stability.SUMMARY_KEYS) <= set(s)
    assert set(s["bounds"]) == {"cfl", "viscous", "elastic", "diffusion"}
    assert s["bounds"]["viscous"] is None  # implicit viscosity has no viscous limit
    assert s["bounds"]["elastic"] == pytest.approx(0.4 * 0.01 / math.sqrt(1000.0 / 1000.0))
    assert 0 < s["speed_limit"] < math.inf  # the grid arms the speed check the presets leave at inf
    # the preset is stable at its own step from a lattice start
    own = [c for c in data["cells"] if c["dt"] == pytest.approx(5e-4) and c["perturbation"] == "lattice"]
    assert own[0]["stable"], own[0]
    assert "largest stable" in md and (tmp_path / "out" / "stability.png").stat().st_size > 0


def test_perturbations_are_seeded_and_bounded():
    x = np.stack(np.meshgrid(np.arange(6) * 0.01, np.arange(6) * 0.01, indexing="ij"), -1).reshape(-1, 2)
    j = stability.perturb(x, 0.01, "jitter")
    assert np.array_equal(j, stability.perturb(x, 0.01, "jitter"))
    assert np.max(np.abs(j - x)) <= stability.JITTER * 0.01 + 1e-15 and np.any(j != x)
    c = stability.perturb(x, 0.01, "cluster")
    d = np.linalg.norm(c[:, None] - c[None], axis=-1) + np.eye(len(c))
    moved = np.any(c != x, axis=1)
    assert 0 < moved.sum() <= round(stability.CLUSTER_FRACTION * len(x))
    nearest = d.min(axis=1)
    assert np.all(nearest[moved] <= stability.CLUSTER_DISTANCE * 0.01 * (1 + 1e-9)) and d.min() > 0.2 * 0.01
    with pytest.raises(ValueError, match="unknown perturbation"):
        stability.perturb(x, 0.01, "shaken")


def test_cli_offers_the_three_benchmarks():
    from jaxpaint.cli import build_parser

    for kind in ("accuracy", "stability", "speed"):
        args = build_parser().parse_args(["bench", kind, "--quick", "--json", "x.json", "--out", "d"])
        assert args.kind == kind and args.quick and args.json == "x.json" and args.out == "d"
    with pytest.raises(SystemExit):
        build_parser().parse_args(["bench", "accurate"])


def test_the_stage_costs_remove_or_add_exactly_the_stage_they_name(monkeypatch):
    """`bench speed --stages`: each case is the 3D watercolour drop with the named stages off (or
    elasticity, surface tension forced on through the preset's own switches), every other stage
    as in the preset, so its ms/step against the first case is that stage's cost (issue 13).
    (The preset is stood in for by its configuration: building the 3D drop takes ~40 s.)"""
    from dataclasses import asdict, dataclass

    from jaxpaint.bench import speed
    from jaxpaint.cli import build_parser
    from jaxpaint.config import Features

    @dataclass(frozen=True)
    class Drop:
        cfg: SimConfig
        kwargs: dict

    preset = Features(diffusion=True, absorption=True, wicking=True, n_pigments=1)
    monkeypatch.setattr(speed, "make_scene", lambda name, **kw: Drop(SimConfig(dim=3, spacing=1e-3, dt=1e-3,
                                                                                features=preset), {"name": name, **kw}))
    assert build_parser().parse_args(["bench", "speed", "--stages"]).stages
    built = {name: build() for name, build in speed.cases(False, stages_only=True)}
    assert {d.kwargs["name"] for d in built.values()} == {"watercolor_drop"}
    assert all(d.kwargs.get("dim") == 3 for d in built.values())
    changed = {name: {k for k, v in asdict(d.cfg.features).items() if v != asdict(preset)[k]}
               for name, d in built.items()}
    extra = {name: {k: v for k, v in d.kwargs.items() if k not in ("name", "dim")} for name, d in built.items()}
    assert changed == {"stages/watercolor_drop_3d_all": set(), "stages/no_diffusion": {"diffusion"},
                       "stages/no_wicking": {"wicking"}, "stages/no_absorption": {"absorption"},
                       "stages/no_paper": {"absorption", "wicking"},
                       "stages/no_diffusion_no_paper": {"diffusion", "absorption", "wicking"},
                       "stages/plus_elasticity": set(), "stages/plus_surface_tension": set()}
    assert {k: v for k, v in extra.items() if v} == {"stages/plus_elasticity": {"fitted": ["binder.elasticity"]},
                                                     "stages/plus_surface_tension": {"surface_forces": True}}


# ---------------------------------------------------------------- accuracy cases with analytic answers
def test_accuracy_diffusion_at_one_small_level():
    lv = {"spacing": (2e-3,), "courant": (1.0,), "mid_courant": ()}
    recs = accuracy.case_diffusion(True, levels=lv, axes=(("wendland", False),))
    by = {(r["case"], r["variant"]): r for r in recs}
    cal = by["diffusion", "calibrated"]
    assert cal["error"] < 0.02 and cal["extra"]["mass_drift"] < 1e-5
    assert by["diffusion_field", "calibrated"]["error"] < 0.05
    # the engine's uncalibrated operator spreads slower by exactly its lattice factor (docs/model.md's 0.01 h² guard)
    kern = SimConfig(dim=2, spacing=2e-3, dt=1.0).kern
    assert by["diffusion", "engine"]["error"] == pytest.approx(1 - 1 / laplacian_lattice_scale(kern, 2e-3), abs=2e-3)
    for r in recs:
        assert {"case", "spacing", "dt", "kernel", "dtype", "wall_s", "error"} <= set(r)


def test_accuracy_washburn_at_one_small_level():
    lv = {"spacing": (1e-3,), "dt": (1e-2,), "mid_dt": ()}
    recs = accuracy.case_washburn(True, levels=lv, dtypes=(False,))
    assert {r["variant"] for r in recs} == {"soft contact", "hard contact"}
    for r in recs:
        assert r["error"] < 0.02, r
        assert r["extra"]["n_contact"] > 0 and r["extra"]["n_no_contact_with_l"] == 0


def test_accuracy_analysis_helpers():
    recs = [accuracy._record("c", "v", s, 1e-3, 1.0, "wendland", "float32", w, 0.0, e, "m", 10, 10, 1.0)
            for s, w, e in ((4e-3, 0.1, 0.16), (2e-3, 0.4, 0.04), (1e-3, 1.6, 0.01))]
    (o,) = accuracy.convergence_orders(recs)
    assert o["order"] == pytest.approx(2.0, rel=1e-9)
    (b,) = accuracy.best_within(recs)
    assert b["within"] and b["record"]["spacing"] == 1e-3
    assert "| c |" in accuracy.markdown(recs, [o], [b])
    # the Martin & Moyce table is monotone and cited
    t, z = np.array(accuracy.MARTIN_MOYCE_N2_2).T
    assert np.all(np.diff(t) > 0) and np.all(np.diff(z) > 0) and "1952" in accuracy.MARTIN_MOYCE_CITATION


# ---------------------------------------------------------------- property: finite or loud, never silent NaN
N_RANDOM, DP = 6, 0.01
L_BOX = 8 * DP


def _fixed_specs(cfg: SimConfig, walls: np.ndarray):
    """Neighbour specs with room for every particle, on one fixed grid: shapes (and compiled
    code) are the same for every random scene."""
    lower, upper = np.full(2, -3 * DP), np.full(2, L_BOX + 3 * DP)
    grid = make_grid(lower, upper, cfg.search_radius, margin_cells=1)
    probe = np.asarray([[L_BOX / 2, L_BOX / 2]], np.float32)
    ff = allocate(probe, probe, cfg.search_radius, grid, exclude_self=True).grown(N_RANDOM, N_RANDOM + len(walls))
    fb = allocate(probe, walls, cfg.search_radius, grid, exclude_self=False).grown(len(walls), len(walls))
    return ff, fb


WALLS = box_walls((0.0, 0.0), (L_BOX, L_BOX), DP, layers=2, open_top=False)


@settings(max_examples=10, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.too_slow])
@given(xy=st.lists(st.tuples(st.floats(0.0, L_BOX), st.floats(0.0, L_BOX)), min_size=N_RANDOM, max_size=N_RANDOM),
       speed=st.floats(0.0, 20.0), viscosity=st.floats(0.0, 5.0), dt=st.sampled_from([2e-4, 2e-3]),
       seed=st.integers(0, 2**16))
def test_random_small_scene_is_finite_or_fails_loudly(xy, speed, viscosity, dt, seed):
    x = np.asarray(xy, np.float64)
    v = np.random.default_rng(seed).normal(0.0, 1.0, x.shape) * speed
    cfg = SimConfig(dim=2, spacing=DP, dt=dt)
    ff, fb = _fixed_specs(cfg, WALLS)
    cfg = SimConfig(dim=2, spacing=DP, dt=dt, fluid_neighbors=ff, boundary_neighbors=fb)
    params = jp.Materials.create({"w": {"viscosity": viscosity}})
    scene = build_scene("random", cfg, params, x, np.zeros(N_RANDOM, np.int32), boundary_x=WALLS, v=v)
    try:
        res = jp.simulate(scene, 20, chunk=20)
    except jp.SimulationError as e:
        event(f"loud failure: {e.quantity}")
        assert 0 <= e.step < 20 and e.count >= 1
        assert math.isfinite(e.suggested_dt) and 0 < e.suggested_dt <= dt
        return
    event("finite")
    f = res.state.fluid
    for name in ("x", "v", "rho", "pressure"):
        assert np.all(np.isfinite(np.asarray(getattr(f, name)))), name


# ---------------------------------------------------------------- README tables from the JSON (bench report)
def _acc(case, wall, err, spacing=1e-3):
    return accuracy._record(case, "v", spacing, 1e-3, 1.0, "wendland", "float32", wall, 0.0, err, "m", 10, 10, 1.0)


def _stab_row(preset, solver, own, best, lower, tested, viscous=2e-3, vf=1.0):
    return {"preset": preset, "dim": 2, "solver": solver, "preset_solver": own, "spacing": 5e-3,
            "viscosity_factor": vf, "elasticity_factor": 1.0, "default_dt": 1e-3, "largest_stable_dt": best,
            "lower_bound": lower, "smallest_unstable_dt": None, "tested_dts": tested,
            "bounds": {"cfl": 3e-3, "viscous": viscous if solver == "explicit" else None, "elastic": None,
                       "diffusion": None}}


def test_report_writes_the_right_tables_between_the_markers(tmp_path):
    from jaxpaint.bench import report
    from jaxpaint.cli import main

    acc = [_acc("c", 0.1, 0.02), _acc("c", 0.5, 0.005, 5e-4), _acc("c", 0.3, 0.009, 7e-4), _acc("d", 1.0, 0.2),
           _acc("d", 2.0, 0.05, 5e-4)]
    stab = {"meta": {"density_limit": 0.05}, "cells": [], "summary": [
        _stab_row("p", "explicit", "implicit", 1e-3, False, [1e-3, 2e-3]),
        _stab_row("p", "implicit", "implicit", 4e-3, True, [1e-3, 2e-3, 4e-3]),
        _stab_row("p", "explicit", "implicit", None, False, [1e-3], vf=10.0),  # not the preset's own parameters
        _stab_row("q", "explicit", "explicit", None, False, [5e-4, 1e-3]),
        _stab_row("q", "implicit", "explicit", 2e-3, False, [1e-3, 2e-3])]}
    (tmp_path / "a.json").write_text(json.dumps(acc))
    (tmp_path / "s.json").write_text(json.dumps(stab))
    readme = tmp_path / "README.md"
    before, middle, after = "# title\n\nkept text\n", "\n## between\n", "\n## Tests\nmore kept text\n"
    readme.write_text(before + "<!-- bench:accuracy -->\nold typed table\n<!-- /bench:accuracy -->" + middle +
                      "<!-- bench:stability -->\n<!-- /bench:stability -->" + after)
    argv = ["bench", "report", "--accuracy", str(tmp_path / "a.json"), "--stability", str(tmp_path / "s.json"),
            "--readme", str(readme)]
    assert main(argv) == 0
    text = readme.read_text()
    assert text.startswith(before) and text.endswith(after) and middle in text and "old typed table" not in text
    acc_rows = [ln for ln in text.splitlines() if ln.startswith(("| c |", "| d |"))]
    # c: the fastest of the two runs within 1 % (0.3 s, 0.9 %), not the fastest run (2 %) nor the most accurate
    assert acc_rows[0] == ("| c | v, d_p = 0.7 mm, Δt = 0.001 s, wendland, float32, N = 10 | 0.3 | 0.9 % |  |")
    # d: none within 1 %: the most accurate run, said so
    assert acc_rows[1].startswith("| d | none within 1%; most accurate: v, d_p = 0.5 mm") and "| 2 | 5 % |" in acc_rows[1]
    stab_rows = [ln for ln in text.splitlines() if ln.startswith(("| p |", "| q |"))]
    assert stab_rows == ["| p | 5 | 1 | 1 | ≥ 4 (preset) | 2 | 3 | - |",
                         "| q | 5 | 1 | < 0.5 (preset) | 2 | 2 | 3 | - |"]
    assert main(argv) == 0 and readme.read_text() == text  # idempotent
    # a wrong or missing marker is an error that names it, and the README is left as it was
    readme.write_text("no markers here\n")
    assert main(argv) == 2 and readme.read_text() == "no markers here\n"
    with pytest.raises(ValueError, match="bench:stability"):
        report.replace_between("<!-- /bench:stability --> <!-- bench:stability -->", "stability", "x")
    with pytest.raises(ValueError, match="not found"):
        report.tables_from(accuracy=str(tmp_path / "missing.json"))


def test_report_of_the_committed_benchmark_matches_the_readme():
    """README's generated section is exactly what `bench report` makes of docs/bench/*.json."""
    from pathlib import Path

    from jaxpaint.bench import report

    root = Path(__file__).resolve().parents[1]
    acc, stab = root / "docs/bench/accuracy.json", root / "docs/bench/stability.json"
    if not (acc.exists() and stab.exists()):
        pytest.skip("docs/bench JSON not committed")
    text = (root / "README.md").read_text()
    tables = report.tables_from(str(acc.relative_to(root)), str(stab.relative_to(root)))
    for name, body in tables.items():
        start, end = report.markers(name)
        assert text[text.index(start) + len(start):text.index(end)].strip("\n") == body.strip("\n"), name


# ---------------------------------------------------------------- bench speed --compare without a peer
def test_speed_compare_fixed_dt_skips_cleanly_without_a_peer(monkeypatch, capsys):
    from jaxpaint.bench import speed
    from jaxpaint.cli import main

    monkeypatch.setattr(speed, "find_peers", list)
    assert main(["bench", "speed", "--compare", "--fixed-dt", "--quick"]) == 0
    out = capsys.readouterr().out
    assert "skipped" in out and "pysplishsplash" in out and "jax_sph" in out
    assert set(speed.PEERS) == {"jax_sph", "pysplishsplash"}


def test_find_peers_looks_up_without_importing(monkeypatch):
    import importlib.util

    from jaxpaint.bench import speed

    seen = []

    def fake(name):
        seen.append(name)
        return object() if name == "pysplishsplash" else None

    monkeypatch.setattr(importlib.util, "find_spec", fake)
    assert speed.find_peers() == ["pysplishsplash"] and seen == list(speed.PEERS)
    monkeypatch.setattr(importlib.util, "find_spec", lambda name: None)
    assert speed.find_peers() == []


# ---------------------------------------------------------------- bench speed --compare at adaptive dt
TINY_N, TINY_T = 5, 0.02  # 250 particles, 20 ms simulated: one compilation shared by both tests


def test_speed_compare_without_the_peer_runs_jaxpaint_and_says_the_peer_is_missing(monkeypatch, capsys, tmp_path):
    from jaxpaint.bench import speed
    from jaxpaint.cli import main

    monkeypatch.setattr(speed, "find_peers", list)
    monkeypatch.setattr(speed, "COMPARE_SOLVERS", (("pcisph", "", {}),))  # one solver keeps it to one compilation
    path = tmp_path / "cmp.json"
    assert main(["bench", "speed", "--compare", "--n", str(TINY_N), "--t-end", str(TINY_T), "--json", str(path)]) == 0
    out = capsys.readouterr().out
    assert "peer missing" in out and "pysplishsplash" in out
    rec = json.loads(path.read_text())
    assert rec["n"] == TINY_N and rec["t_end"] == TINY_T and "peer missing" in rec["peer_note"]
    (row,) = rec["rows"]
    assert row["solver"] == "pcisph" and row["n_particles"] == 2 * TINY_N ** 3
    assert row["t_end"] == pytest.approx(TINY_T, rel=1e-5)  # the simulated clock reached the common end
    assert row["steps"] >= 1 and row["wall_s"] > 0 and row["compile_s"] > 0
    assert 0 <= row["max_density_error"] < 0.05 and row["ratio_to_splishsplash"] is None
    txt = (tmp_path / "cmp.txt").read_text()
    assert "jaxpaint PCISPH" in txt and "peer missing" in txt


def test_speed_compare_with_a_mocked_peer_reports_the_ratio_per_simulated_second(monkeypatch, capsys):
    from jaxpaint.bench import speed

    asked = []

    def fake_peer(n, t_end, method=4, timeout=0.0):
        asked.append((n, t_end, method))
        return {"peer": "SPlisHSPlasH (mock)", "method": "DFSPH", "n_particles": 2 * n ** 3, "steps": 4,
                "dt_mean": t_end / 4, "wall_s": 0.5, "sim_s_timed": 0.015, "wall_s_per_sim_s": 2.0,
                "startup_s": 1.0, "max_density_error": 0.004, "support_radius": 0.2}

    monkeypatch.setattr(speed, "find_peers", lambda: ["pysplishsplash"])
    monkeypatch.setattr(speed, "run_splishsplash_adaptive", fake_peer)
    status, rows = speed.compare_adaptive(TINY_N, TINY_T, solvers=(("pcisph", "", {}),))
    assert status == 0 and asked == [(TINY_N, TINY_T, 4)]  # DFSPH (method 4), same block, same simulated time
    jp_row, peer = rows
    assert peer["code"].startswith("SPlisHSPlasH") and peer["ratio_to_splishsplash"] == 1.0
    assert jp_row["ratio_to_splishsplash"] == pytest.approx(jp_row["wall_s"] / TINY_T / 2.0)
    out = capsys.readouterr().out
    assert "peer missing" not in out and f"{jp_row['ratio_to_splishsplash']:.2f}" in out


def test_peer_scene_runs_its_cfl_control_on_jaxpaints_block():
    from jaxpaint.bench import peer_splishsplash as peer

    n = 17
    dp = 0.5 / n
    fixed, cfl = peer.scene(n, 1e-3, 4, "box.obj"), peer.scene(n, 1e-3, 4, "box.obj", cfl=True)
    assert fixed["Configuration"]["cflMethod"] == 0 and cfl["Configuration"]["cflMethod"] == 1
    assert cfl["Configuration"]["simulationMethod"] == 4 and cfl["Configuration"]["particleRadius"] == dp / 2
    block = cfl["FluidBlocks"][0]
    counts = [round((e - s) / dp) for s, e in zip(block["start"], block["end"])]
    assert counts == [n + 1, 2 * n + 1, n + 1]  # one spacing larger: n x 2n x n sampled strictly inside
    assert all(t >= dp for t in block["translation"])  # clear of the wall particles (see peer_splishsplash)


def test_peer_water_has_jaxpaints_viscosity_in_the_units_splishsplash_reads():
    """SPlisHSPlasH's "Standard viscosity" is the kinematic ν (m²/s): the peer's water must be
    jaxpaint's μ = 1e-3 Pa s over ρ0 = 1000 kg/m³, i.e. 1e-6 m²/s (it once read 1e-3: 1000× water)."""
    from jaxpaint.bench import peer_splishsplash as peer

    material = peer.scene(9, 1e-3, 4, "box.obj")["Materials"][0]
    assert material["viscosityMethod"] == 1  # Standard
    assert material["Standard viscosity"]["viscosity"] == pytest.approx(1e-6, rel=1e-9)
