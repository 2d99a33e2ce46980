"""Stability benchmark: largest stable time step per paint preset and viscosity solver (issue 6, item 2).

``jaxpaint bench stability [--quick] [--json FILE] [--out DIR]`` runs a grid over
time step × viscosity × elasticity × resolution × initial perturbation for the paint presets
(2D), each cell for a fixed simulated time, and classifies every cell:

- ``stable``: no failure;
- ``simulation_error``: the rollout raised :class:`jaxpaint.SimulationError` (NaN/Inf,
  compression past ``cfg.density_limit`` or speed past ``cfg.speed_limit``, which the grid sets
  to 10 × (the largest initial speed + the free-fall speed from the top of the scene to the
  paper): the presets leave it at ``inf``, and an explicit-viscosity blow-up can then scatter
  particles at thousands of m/s with no NaN and no compression, i.e. unflagged);
- ``density_error``: the maximum density error over the second half of the run exceeded
  5 % (the first half is allowed to absorb the perturbation of the initial state);
- ``non_finite``: the run finished without an error but left NaN/Inf in the state (a silent
  failure: this should never happen and is reported loudly);
- ``neighbour_overflow``: the neighbour lists kept overflowing after re-allocation (collapse).

Axes
----
time step
    a ladder ``dt0 · 2^k`` around the preset's own step ``dt0``, walked adaptively per
    (preset, resolution, solver): upwards while every perturbation variant at the nominal
    parameters is stable, downwards while any of them is not. Every parameter cell runs at
    every level that was walked, so a cell's largest stable step is bracketed by the next
    level up unless it was stable at the top of the walk (reported as a lower bound).
viscosity solver
    ``explicit`` and ``implicit`` for every preset (the preset's own choice is marked).
viscosity, elasticity
    multipliers applied to every material's μ_v and μ_e (elasticity only where the preset
    compiles the elastic stage; ``--full`` also forces the stage on with μ_e = 1000 Pa for
    presets that have none).
resolution
    multipliers of the preset's particle spacing.
perturbation
    ``lattice`` (the preset as built), ``jitter`` (uniform random displacement of ±0.2 d_p
    per axis) and ``cluster`` (a random quarter of the particles each moved to 0.6 d_p from its
    nearest neighbour: tight pairs, up to ≈ 40 % local over-density; at 0.5 d_p the start is
    already past the 50 % compression limit and fails at step 0 whatever Δt). Seeded; the same
    positions at every time step.

For each (preset, solver, resolution, viscosity, elasticity) the summary gives the largest
stable time step (over all perturbation variants) next to the bounds of docs/model.md §6 from
``jaxpaint.timestep.dt_bounds`` (CFL with the largest speed observed in the stable runs, viscous,
elastic, and diffusion with ω_D (1 + c_κ κ̂_max)); the presets sub-step diffusion, so its bound
limits the sub-step, not Δt.

Outputs: the printed table; ``--json FILE`` with ``{"meta", "cells", "summary"}``;
``DIR/stability.md`` (markdown table) and ``DIR/stability.png`` (heat map of the cells).

Cell keys: ``preset``, ``dim``, ``solver``, ``preset_solver`` (the preset's own), ``spacing``,
``spacing_factor``, ``dt``, ``dt_factor`` (dt / dt0), ``viscosity_factor``,
``elasticity_factor``, ``perturbation``, ``sim_time``, ``steps``, ``stable``, ``status``,
``failure_step``, ``failure_quantity``, ``suggested_dt``, ``max_density_error`` (second half),
``max_density_error_all``, ``max_speed``, ``wall_s``, ``compile_s``, ``n_fluid``,
``n_boundary``, ``diffusion_substeps``.

Summary keys: ``preset``, ``dim``, ``solver``, ``preset_solver``, ``spacing``,
``viscosity_factor``, ``elasticity_factor``, ``default_dt``, ``largest_stable_dt`` (None if no
walked level was stable), ``lower_bound`` (True when the largest walked level was stable),
``smallest_unstable_dt``, ``tested_dts``, ``bounds`` (``cfl``, ``viscous``, ``elastic``,
``diffusion``; s, null for infinity), ``min_bound``, ``vmax``, ``max_viscosity``,
``max_elasticity``, ``max_diffusivity``, ``diffusion_substeps``, ``speed_limit`` (m/s).
"""

from __future__ import annotations

import json
import math
import os
import platform
import time
from dataclasses import replace

import equinox as eqx
import jax
import numpy as np

from ..driver import SimulationError, simulate
from ..timestep import diffusion_substeps_needed, dt_bounds
from ..scene import Scene, fresh_state, reallocate
from ..scenes import make_scene

DENSITY_LIMIT = 0.05  # max density error (second half of a run) above which a cell is unstable
SPEED_FACTOR = 10.0  # cfg.speed_limit = this × (initial speed + free-fall speed from the top of the scene)
JITTER = 0.2  # ± fraction of d_p
CLUSTER_FRACTION, CLUSTER_DISTANCE = 0.25, 0.6  # fraction of particles, pair distance / d_p (≈ 40 % over-density)
STATUS = ("stable", "simulation_error", "density_error", "non_finite", "neighbour_overflow")
CELL_KEYS = ("preset", "dim", "solver", "preset_solver", "spacing", "spacing_factor", "dt", "dt_factor",
             "viscosity_factor", "elasticity_factor", "perturbation", "sim_time", "steps", "stable", "status",
             "failure_step", "failure_quantity", "suggested_dt", "max_density_error", "max_density_error_all",
             "max_speed", "wall_s", "compile_s", "n_fluid", "n_boundary", "diffusion_substeps")
SUMMARY_KEYS = ("preset", "dim", "solver", "preset_solver", "spacing", "viscosity_factor", "elasticity_factor",
                "default_dt", "largest_stable_dt", "lower_bound", "smallest_unstable_dt", "tested_dts", "bounds",
                "min_bound", "vmax", "max_viscosity", "max_elasticity", "max_diffusivity", "diffusion_substeps",
                "speed_limit")

GRIDS = {
    True: {  # quick: a few minutes on 2 cores
        "presets": {"viscoelastic_compare": 0.15, "watercolor_drop": 0.05, "pollock_pour": 0.12},
        "solvers": ("explicit", "implicit"),
        "spacing_factors": (1.0,),
        "ladder": (-3, 2),
        "params": ((1.0, 1.0, "lattice"), (1.0, 1.0, "jitter"), (1.0, 1.0, "cluster"), (10.0, 1.0, "lattice"),
                   (1.0, 10.0, "lattice")),
        "force_elastic": False,
    },
    False: {
        "presets": {"viscoelastic_compare": 0.3, "watercolor_drop": 0.1, "pollock_pour": 0.25, "flower": 0.2,
                    "logo_drop": 0.2, "watercolor_stroke": 0.1},
        "solvers": ("explicit", "implicit"),
        "spacing_factors": (1.0, 0.5),
        "ladder": (-4, 3),
        "params": tuple((v, e, p) for v in (0.1, 1.0, 10.0) for e in (0.0, 1.0, 10.0)
                        for p in ("lattice", "jitter", "cluster")),
        "force_elastic": True,
    },
}


# ------------------------------------------------------------------------------ perturbations
def perturb(x: np.ndarray, dp: float, kind: str, seed: int = 0) -> np.ndarray:
    """Fluid positions of a perturbation variant (host side, metres)."""
    x = np.array(x, np.float64)
    rng = np.random.default_rng(seed)
    if kind == "lattice":
        return x
    if kind == "jitter":
        return x + rng.uniform(-JITTER, JITTER, x.shape) * dp
    if kind == "cluster":
        n = len(x)
        k = max(1, int(round(CLUSTER_FRACTION * n)))
        movers = rng.choice(n, size=k, replace=False)
        out = x.copy()
        used = np.zeros(n, bool)  # movers and their partners: each pair is formed once
        for i in movers:
            if used[i]:
                continue
            d = np.linalg.norm(out - out[i], axis=1)
            d[i] = np.inf
            d[used] = np.inf
            j = int(np.argmin(d))
            if not np.isfinite(d[j]) or d[j] == 0:
                continue
            out[i] = out[j] + (out[i] - out[j]) * (CLUSTER_DISTANCE * dp / d[j])
            used[i] = used[j] = True
        return out
    raise ValueError(f"unknown perturbation {kind!r}; choose lattice, jitter or cluster")


def _scale_params(params, viscosity_factor: float, elasticity_factor: float, force_elasticity: float = 0.0):
    """μ_v × ``viscosity_factor`` and μ_e × ``elasticity_factor`` for every material; with
    ``force_elasticity`` > 0 the first material (the binder) gets that μ_e first if it has none."""
    p = eqx.tree_at(lambda q: q.viscosity, params, params.viscosity * viscosity_factor)
    el = np.asarray(p.elasticity, np.float64).copy()
    if force_elasticity > 0 and el[0] == 0:
        el[0] = force_elasticity
    return eqx.tree_at(lambda q: q.elasticity, p, jax.numpy.asarray(el * elasticity_factor, p.elasticity.dtype))


def _with_positions(scene: Scene, x: np.ndarray) -> Scene:
    f = eqx.tree_at(lambda q: q.x, scene.state.fluid, jax.numpy.asarray(x, scene.state.fluid.x.dtype))
    state = fresh_state(scene.cfg, f, scene.state.boundary, scene.state.pigment_internal.shape[0], f.x.dtype)
    return scene.with_state(state)


def _shared_specs(scene: Scene, positions: list[np.ndarray]) -> Scene:
    """The scene with neighbour capacities large enough for every perturbation variant."""
    for _ in range(8):
        grow = False
        for x in positions:
            s = _with_positions(scene, x).state
            if bool(s.fluid_nbrs.overflow) or bool(s.boundary_nbrs.overflow):
                scene = reallocate(scene, scene.state, s)
                grow = True
        if not grow:
            return scene
    raise RuntimeError("could not size the neighbour lists for the perturbed scenes")


def _headroom(scene: Scene, factor: float = 1.5) -> Scene:
    """Neighbour capacities ``factor`` above the current ones, so that the runs of the grid
    (which compact on impact) rarely re-allocate, and so rarely recompile."""
    cfg = scene.cfg
    ff, fb = cfg.fluid_neighbors, cfg.boundary_neighbors
    rows = None if fb.target_capacity is None else int(fb.target_capacity * factor)  # a compact wall list's rows
    cfg = replace(cfg, fluid_neighbors=ff.grown(int(ff.capacity * factor), int(ff.row_capacity * factor), 1.0),
                  boundary_neighbors=fb.grown(int(fb.capacity * factor), int(fb.row_capacity * factor), 1.0,
                                              need_targets=rows, n_targets=scene.n_fluid))
    scene = replace(scene, cfg=cfg)
    return scene.with_state(fresh_state(cfg, scene.state.fluid, scene.state.boundary,
                                        scene.state.pigment_internal.shape[0], scene.state.fluid.x.dtype))


# ------------------------------------------------------------------------------ one cell
def _reset_max(state):
    z = state.health.max_density_error * 0
    return eqx.tree_at(lambda s: (s.health.max_density_error, s.health.max_speed), state, (z, z))


def _run(scene: Scene, steps: int):
    """``steps`` steps through the driver's run loop in chunks (at most 16 of them): a blow-up
    stops the run at the next chunk end (SimulationError), lists grow at most 3 times."""
    res = simulate(scene, steps, chunk=max(16, int(math.ceil(steps / 16))), max_reallocations=3)
    return res.scene, res.compile_s


def _finite(state) -> bool:
    f = state.fluid
    return all(bool(np.all(np.isfinite(np.asarray(a)))) for a in (f.x, f.v, f.rho, f.pressure, f.pigment))


def run_cell(scene: Scene, sim_time: float) -> dict:
    """Run ``scene`` for ``sim_time`` seconds and classify it (the density criterion applies to
    the second half of the run)."""
    dt = scene.cfg.dt
    steps = max(2, int(math.ceil(sim_time / dt)))
    half = steps // 2
    out = {"steps": steps, "sim_time": steps * dt, "failure_step": None, "failure_quantity": None,
           "suggested_dt": None, "max_density_error": None, "max_density_error_all": None, "max_speed": None}
    t0 = time.perf_counter()
    compile_s = 0.0
    status = "stable"
    try:
        first, c1 = _run(scene, half)
        all_err = float(first.state.health.max_density_error)
        first = first.with_state(_reset_max(first.state))
        second, c2 = _run(first, steps - half)
        compile_s = c1 + c2
        st = second.state
        out["grown"] = second.cfg if second.cfg.fluid_neighbors != scene.cfg.fluid_neighbors or \
            second.cfg.boundary_neighbors != scene.cfg.boundary_neighbors else None
        out["max_density_error"] = float(st.health.max_density_error)
        out["max_density_error_all"] = max(all_err, out["max_density_error"])
        out["max_speed"] = float(st.health.max_speed)
        if not _finite(st):
            status = "non_finite"
        elif out["max_density_error"] > DENSITY_LIMIT:
            status = "density_error"
    except SimulationError as e:
        status = "simulation_error"
        out.update(failure_step=int(e.step), failure_quantity=e.quantity, suggested_dt=float(e.suggested_dt))
    except RuntimeError as e:
        if "overflow" not in str(e):
            raise
        status = "neighbour_overflow"
    out.update(status=status, stable=status == "stable", compile_s=compile_s,
               wall_s=time.perf_counter() - t0 - compile_s)
    return out


# ------------------------------------------------------------------------------ the grid
def bounds(scene: Scene, vmax: float) -> tuple[dict, dict]:
    """The §6 bounds of :func:`jaxpaint.timestep.dt_bounds` at speed ``vmax`` (m/s), the diffusion
    bound per sub-step (the presets sub-step diffusion: it limits the sub-step, not Δt), and
    the largest viscosity, elasticity and diffusivity that set them."""
    cfg, p = scene.cfg, scene.params
    b = dt_bounds(replace(cfg, diffusion_substeps=1), p, vmax)
    me = float(np.max(np.asarray(p.elasticity))) if cfg.features.elastic else 0.0
    wd = float(np.max(np.asarray(p.diffusivity_weight))) if cfg.features.diffusion else 0.0
    return b, {"max_viscosity": float(np.max(np.asarray(p.viscosity))), "max_elasticity": me,
               "max_diffusivity": wd * (1.0 + cfg.curvature_coeff * cfg.curvature_max)}


def _free_fall_speed(scene: Scene) -> float:
    """Largest initial speed plus the free-fall speed from the top of the fluid to the floor (m/s)."""
    x = np.asarray(scene.state.fluid.x)
    v = np.asarray(scene.state.fluid.v)
    xb = np.asarray(scene.state.boundary.x)
    floor = float(xb[:, -1].min()) if len(xb) else float(x[:, -1].min())
    height = max(float(x[:, -1].max()) - floor, scene.cfg.spacing)
    return float(np.max(np.linalg.norm(v, axis=1), initial=0.0)) + math.sqrt(2 * 9.81 * height)


def run_grid(grid: dict, progress: bool = True) -> tuple[list[dict], list[dict]]:
    """Run a grid (see :data:`GRIDS` for its keys) and return (cells, summary)."""
    cells: list[dict] = []
    summary: list[dict] = []
    lo, hi = grid["ladder"]
    for preset, sim_time in grid["presets"].items():
        variants = [(preset, 0.0)]
        if grid.get("force_elastic"):
            probe = make_scene(preset, dim=2)
            if not probe.cfg.features.elastic:
                variants.append((preset + "+elastic", 1000.0))
        for label, forced in variants:
            for sf in grid["spacing_factors"]:
                cells_p, summary_p = _run_preset(preset, label, forced, sf, sim_time, grid, lo, hi, progress)
                cells += cells_p
                summary += summary_p
    return cells, summary


def _run_preset(preset, label, forced, sf, sim_time, grid, lo, hi, progress):
    kw = {}
    if forced:
        probe = make_scene(preset, dim=2)
        kw["fitted"] = [f"{probe.params.names[0]}.elasticity"]
    base0 = make_scene(preset, dim=2, **kw)
    dp = base0.cfg.spacing * sf
    base = make_scene(preset, dim=2, spacing=dp, **kw) if sf != 1.0 else base0
    dt0 = base.cfg.dt
    own_solver = base.cfg.features.viscosity
    x0 = np.asarray(base.state.fluid.x, np.float64)
    kinds = sorted({c[2] for c in grid["params"]}, key=["lattice", "jitter", "cluster"].index)
    positions = {k: perturb(x0, dp, k) for k in kinds}
    base = _headroom(_shared_specs(base, list(positions.values())))
    states = {k: _with_positions(base, x).state for k, x in positions.items()}
    holder = {"base": base, "states": states}
    speed_limit = SPEED_FACTOR * _free_fall_speed(base)
    elastic_stage = base.cfg.features.elastic
    params_cells = [c for c in grid["params"] if elastic_stage or c[1] == 1.0]
    cells, summary = [], []
    for solver in grid["solvers"]:
        results: dict[int, list[dict]] = {}

        def level(k):
            dt = dt0 * 2.0 ** k
            cfg = replace(base.cfg, dt=dt, diffusion_substeps=diffusion_substeps_needed(base.cfg, base.params, dt), speed_limit=speed_limit,
                          features=replace(base.cfg.features, viscosity=solver))
            out = []
            for vf, ef, kind in params_cells:
                b = holder["base"]
                cfg = replace(cfg, fluid_neighbors=b.cfg.fluid_neighbors, boundary_neighbors=b.cfg.boundary_neighbors)
                params = _scale_params(b.params, vf, ef, forced)
                sc = replace(b, name=preset, cfg=cfg, params=params, state=holder["states"][kind])
                r = run_cell(sc, sim_time)
                grown = r.pop("grown", None)
                if grown is not None:  # carry larger capacities forward: later cells start with them
                    nb = replace(b, cfg=replace(b.cfg, fluid_neighbors=grown.fluid_neighbors,
                                                boundary_neighbors=grown.boundary_neighbors))
                    holder["base"] = nb
                    holder["states"] = {kk: _with_positions(nb, xx).state for kk, xx in positions.items()}
                rec = {"preset": label, "dim": 2, "solver": solver, "preset_solver": own_solver, "spacing": dp,
                       "spacing_factor": sf, "dt": dt, "dt_factor": 2.0 ** k, "viscosity_factor": vf,
                       "elasticity_factor": ef, "perturbation": kind, "n_fluid": sc.n_fluid,
                       "n_boundary": sc.n_boundary, "diffusion_substeps": cfg.diffusion_substeps, **r}
                out.append(rec)
                if progress:
                    print(f"{label:<28}{solver:<9}{dp * 1e3:>7.3g}{dt * 1e3:>9.4g}{vf:>6g}{ef:>6g} {kind:<8}"
                          f"{rec['status']:<19}{_fmt(rec['max_density_error'], '.3f'):>8}"
                          f"{_fmt(rec['max_speed'], '.3g'):>8}{rec['wall_s']:>8.2f}{rec['compile_s']:>8.2f}",
                          flush=True)
            results[k] = out
            return out

        def nominal_ok(rs):
            return all(r["stable"] for r in rs if r["viscosity_factor"] == 1.0 and r["elasticity_factor"] == 1.0)

        k = 0
        if not grid.get("walk", True):  # a fixed ladder: every level
            for kk in range(lo, hi + 1):
                level(kk)
        elif nominal_ok(level(0)):
            while k < hi:
                k += 1
                if not nominal_ok(level(k)):
                    break
        else:
            while k > lo:
                k -= 1
                if nominal_ok(level(k)):
                    break
        recs = [r for rs in results.values() for r in rs]
        cells += recs
        for vf, ef in dict.fromkeys((c[0], c[1]) for c in params_cells):
            mine = [r for r in recs if r["viscosity_factor"] == vf and r["elasticity_factor"] == ef]
            tested = sorted({r["dt"] for r in mine})
            stable_dts = [d for d in tested if all(r["stable"] for r in mine if r["dt"] == d)]
            best = max(stable_dts) if stable_dts else None
            unstable = [d for d in tested if d not in stable_dts and (best is None or d > best)]
            speeds = [r["max_speed"] for r in mine if r["stable"] and r["max_speed"] is not None]
            vmax = max(speeds) if speeds else _free_fall_speed(base)
            cfg = replace(base.cfg, features=replace(base.cfg.features, viscosity=solver))
            params = _scale_params(base.params, vf, ef, forced)
            bounds_, maxima = bounds(Scene(name=preset, cfg=cfg, params=params, state=base.state), vmax)
            finite = [v for v in bounds_.values() if math.isfinite(v)]
            summary.append({
                "preset": label, "dim": 2, "solver": solver, "preset_solver": own_solver, "spacing": dp,
                "viscosity_factor": vf, "elasticity_factor": ef, "default_dt": dt0, "largest_stable_dt": best,
                "lower_bound": best is not None and best == max(tested),
                "smallest_unstable_dt": min(unstable) if unstable else None,
                "tested_dts": tested, "bounds": {k2: (v if math.isfinite(v) else None) for k2, v in bounds_.items()},
                "min_bound": min(finite) if finite else None, "vmax": vmax, "vmax_observed": bool(speeds),
                "diffusion_substeps": diffusion_substeps_needed(base.cfg, base.params, best or dt0), "speed_limit": speed_limit,
                **maxima})
    return cells, summary


def _fmt(v, spec):
    return "-" if v is None else format(v, spec)


def _ms(v):
    return "-" if v is None else f"{v * 1e3:.3g}"


def markdown(summary: list[dict]) -> str:
    lines = ["| preset | solver | d_p (mm) | μ_v ×, μ_e × | largest stable Δt (ms) | first unstable (ms) | "
             "CFL (ms) | viscous (ms) | elastic (ms) | diffusion (ms) | largest stable / min bound |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    for s in summary:
        b = s["bounds"]
        best = s["largest_stable_dt"]
        if best is None:
            best_s = f"< {_ms(min(s['tested_dts']))}" if s["tested_dts"] else "-"
        else:
            best_s = ("≥ " if s["lower_bound"] else "") + _ms(best)
        ratio = "-" if best is None or s["min_bound"] is None else f"{best / s['min_bound']:.2g}"
        own = " (preset)" if s["solver"] == s["preset_solver"] else ""
        diff = _ms(b["diffusion"])
        if b["diffusion"] is not None and s["diffusion_substeps"] > 1:
            diff += f" (sub-stepped ×{s['diffusion_substeps']})"
        lines.append(f"| {s['preset']} | {s['solver']}{own} | {s['spacing'] * 1e3:.3g} | {s['viscosity_factor']:g}, "
                     f"{s['elasticity_factor']:g} | {best_s} | {_ms(s['smallest_unstable_dt'])} | {_ms(b['cfl'])} | "
                     f"{_ms(b['viscous'])} | {_ms(b['elastic'])} | {diff} | {ratio} |")
    lines += ["", "Largest stable Δt: the largest step of the walked ladder dt0·2^k at which every start run for "
              "that row (lattice; jittered by ±0.2 d_p; clustered, pairs at 0.6 d_p; the quick grid runs only the "
              "lattice start for the μ_v × 10 and μ_e × 10 rows) ran without error, kept the density error of the "
              f"second half of the run below {DENSITY_LIMIT:.0%} and stayed below {SPEED_FACTOR:g} × the free-fall "
              "speed. '≥': stable at the top of the walk; '<': unstable at every step tried. CFL uses the largest "
              "speed of the stable runs; the implicit solver has no viscous bound; the presets sub-step diffusion, "
              "so its bound limits the sub-step, not Δt."]
    return "\n".join(lines) + "\n"


def heatmap(cells: list[dict], out_dir: str) -> str:
    """Status of every cell: one panel per preset, rows = solver × parameters × perturbation,
    columns = time step. ``OUT/stability.png``."""
    from ..figures import subplots
    from matplotlib.colors import ListedColormap

    os.makedirs(out_dir, exist_ok=True)
    presets = list(dict.fromkeys((c["preset"], c["spacing"]) for c in cells))
    colours = ["#2ca02c", "#d62728", "#ff7f0e", "#9467bd", "#8c564b", "#dddddd"]
    cmap = ListedColormap(colours)
    n_rows = [len({(c["solver"], c["viscosity_factor"], c["elasticity_factor"], c["perturbation"]) for c in cells
                   if (c["preset"], c["spacing"]) == key}) for key in presets]
    fig, axes = subplots(len(presets), 1, figsize=(8, 0.8 + sum(0.18 * r + 0.8 for r in n_rows)), squeeze=False,
                             gridspec_kw={"height_ratios": [r + 3 for r in n_rows]})
    for ax, (preset, dp) in zip(axes[:, 0], presets):
        cs = [c for c in cells if c["preset"] == preset and c["spacing"] == dp]
        dts = sorted({c["dt"] for c in cs})
        rows = list(dict.fromkeys((c["solver"], c["viscosity_factor"], c["elasticity_factor"], c["perturbation"])
                                  for c in cs))
        grid = np.full((len(rows), len(dts)), len(colours) - 1)
        for c in cs:
            grid[rows.index((c["solver"], c["viscosity_factor"], c["elasticity_factor"], c["perturbation"])),
                 dts.index(c["dt"])] = STATUS.index(c["status"])
        ax.imshow(grid, cmap=cmap, vmin=0, vmax=len(colours) - 1, aspect="auto", interpolation="nearest")
        ax.set_xticks(range(len(dts)))
        ax.set_xticklabels([f"{d * 1e3:.3g}" for d in dts], fontsize=7)
        ax.set_yticks(range(len(rows)))
        ax.set_yticklabels([f"{s} μv×{v:g} μe×{e:g} {p}" for s, v, e, p in rows], fontsize=6)
        ax.set_title(f"{preset} (2D, d_p = {dp * 1e3:.3g} mm)", fontsize=8)
        ax.set_xlabel("Δt (ms)", fontsize=7)
    from matplotlib.patches import Patch

    fig.legend(handles=[Patch(color=c, label=l) for c, l in zip(colours, list(STATUS) + ["not run"])],
               loc="lower center", ncol=6, fontsize=7)
    fig.tight_layout(rect=(0, 0.04, 1, 1))
    path = os.path.join(out_dir, "stability.png")
    fig.savefig(path, dpi=120)
    return path


def _header():
    print(f"{'preset':<28}{'solver':<9}{'dp mm':>7}{'dt ms':>9}{'μv×':>6}{'μe×':>6} {'start':<8}{'status':<19}"
          f"{'ρ err':>8}{'vmax':>8}{'wall s':>8}{'comp s':>8}", flush=True)


def write_outputs(cells: list[dict], summary: list[dict], json_path: str | None, out_dir: str | None,
                  **meta) -> str:
    """Write ``{"meta", "cells", "summary"}`` to ``json_path`` and ``stability.md`` and
    ``stability.png`` to ``out_dir`` (either may be None); returns the markdown."""
    md = markdown(summary)
    meta = {"machine": platform.platform(), "processor": platform.processor(), "jax": jax.__version__,
            "device": jax.devices()[0].device_kind, "density_limit": DENSITY_LIMIT, "jitter": JITTER,
            "cluster_fraction": CLUSTER_FRACTION, "cluster_distance": CLUSTER_DISTANCE, **meta}
    if json_path:
        with open(json_path, "w") as fh:
            json.dump({"meta": meta, "cells": cells, "summary": summary}, fh, indent=2)
    if out_dir:
        os.makedirs(out_dir, exist_ok=True)
        with open(os.path.join(out_dir, "stability.md"), "w") as fh:
            fh.write(md)
        heatmap(cells, out_dir)
    return md


def main(args) -> int:
    from .accuracy import enable_compile_cache

    enable_compile_cache()
    quick = bool(getattr(args, "quick", False))
    t0 = time.perf_counter()
    print(f"jaxpaint bench stability ({'quick' if quick else 'full'}) on {jax.devices()[0].device_kind}, "
          f"{os.cpu_count()} cores", flush=True)
    _header()
    cells, summary = run_grid(GRIDS[quick])
    total = time.perf_counter() - t0
    md = write_outputs(cells, summary, getattr(args, "json", None), getattr(args, "out", None), quick=quick,
                       total_wall_s=total)
    print()
    print(md)
    print(f"total wall time {total:.1f} s")
    return 0
