"""``jaxpaint bench speed --profile``: where the time of a step goes (issue 16, item 4).

For each case the scene is warmed up through the driver (lists sized, a representative
state), then, on that one state:

- **step**: ms per step of the compiled chunk the driver runs (``--steps`` steps, Δt =
  ``cfg.dt``), neighbour rebuilds included as they happen in that chunk;
- **parts**, each compiled alone (``jax.jit(...).lower(...).compile()``) and timed on the same
  inputs, median of ``reps`` calls: the neighbour rebuild (fluid–fluid and fluid–boundary lists,
  :func:`jaxpaint.step.rebuild_neighbors`), the step context (pairs, kernel values and the
  densities of docs/model.md §2, :func:`jaxpaint.step.step_context`), every stage of
  :func:`jaxpaint.physics.stages_for` in its order on the update the previous stages left (§6
  steps 3–7), and the integration with the health record (§6 steps 8–9);
- **rebuild amortisation**: the rebuild's ms × the rebuilds per step observed in the timed chunk
  (the lists are re-used while no particle moved more than half the skin);
- **per pressure-solver iteration**: the pressure stage compiled with a fixed number k of
  iterations (``pci_fixed``, ``pci_iterations = k``) for two values of k; the slope is the cost
  of one iteration (for DFSPH, of one Jacobi update in each of its two solves), the intercept the
  per-step set-up; with the iterations the adaptive solve used, the slope × iterations is the
  solver's share.

The parts are compiled separately, so XLA cannot fuse across them; their sum next to the full
step shows how much that matters (``sum of parts``). Times are wall-clock ms on this machine's
CPU (float32); run on an otherwise idle machine and report ``uptime`` with them.

For a trace of the whole step instead, ``jax.profiler.trace(DIR)`` around a chunk
(``jaxpaint.driver.run_chunk``) writes a TensorBoard/Perfetto trace (docs/bench/README.md).
"""

from __future__ import annotations

import dataclasses
import json
import platform
import time

import equinox as eqx
import jax
import numpy as np

from ..driver import compiled_chunk, run_chunk, simulate
from ..physics import stages_for
from ..scenes import make_scene
from ..step import first_update, integrate, rebuild_neighbors, step_context


def _median_ms(fn, *args, reps: int) -> float:
    """Median wall ms of ``reps`` calls of the compiled ``fn(*args)`` (after one warm call)."""
    jax.block_until_ready(fn(*args))
    out = []
    for _ in range(reps):
        t = time.perf_counter()
        jax.block_until_ready(fn(*args))
        out.append((time.perf_counter() - t) * 1e3)
    return float(np.median(out))


def _compiled(f, *args):
    return jax.jit(f).lower(*args).compile()


def warmed_chunk(scene, steps: int):
    """``scene`` warmed up through the driver (10 steps, then a chunk of ``steps`` so that its lists
    fit one), its state, the driver's compiled chunk ``fn``, Δt, the wall ms per step of one timed
    chunk of ``steps`` steps at the preset Δt (after a warm call) and that chunk's end state."""
    warm = simulate(scene, 10, chunk=10)
    done = run_chunk(warm.scene, warm.scene.state, steps)  # lists that fit the timed chunk
    scene, state = done.scene, done.scene.state
    dt = np.asarray(scene.cfg.dt, state.fluid.x.dtype)
    fn, _ = compiled_chunk(scene.cfg, scene.params, state)
    jax.block_until_ready(fn(scene.params, state, 1, dt))
    t = time.perf_counter()
    out = jax.block_until_ready(fn(scene.params, state, steps, dt))
    return scene, state, fn, dt, (time.perf_counter() - t) / steps * 1e3, out


def run_records(cases, measure, show, json_path: str | None = None) -> int:
    """``measure(name, scene)`` of every ``(name, build)`` of ``cases``, each shown as it comes
    (``show(record)``) and all written to ``json_path``; exit code 0."""
    records = []
    for name, build in cases:
        rec = measure(name, build())
        show(rec)
        records.append(rec)
    if json_path:
        with open(json_path, "w") as fh:
            json.dump(records, fh, indent=2)
    return 0


def profile_case(name: str, scene, steps: int = 20, reps: int = 5, iterations=(2, 8)) -> dict:
    """The profile record of ``scene`` (see the module docstring); ms are wall-clock per call."""
    scene, state, fn, dt, step_ms, out = warmed_chunk(scene, steps)
    cfg, params = scene.cfg, scene.params
    rebuilds = int(out.health.rebuilds) - int(state.health.rebuilds)
    chunk_iterations = int(out.health.pci_iterations)  # the largest count of any step of the chunk

    rows = []
    rebuild = _compiled(lambda x, b: rebuild_neighbors(cfg, x, b), state.fluid.x, state.boundary)
    rebuild_ms = _median_ms(rebuild, state.fluid.x, state.boundary, reps=reps)

    ctx = eqx.filter_jit(lambda p, s, d: step_context(cfg, p, s, d))(params, state, dt)
    ctx_fn = _compiled(lambda p, s, d: eqx.partition(step_context(cfg, p, s, d), eqx.is_array)[0], params, state, dt)
    rows.append({"part": "step context (pairs, kernels, density)", "ms": _median_ms(ctx_fn, params, state, dt,
                                                                                       reps=reps)})
    update = first_update(ctx, state)
    dyn, static = eqx.partition(ctx, eqx.is_array)
    pressure = None
    for stage in stages_for(cfg):
        f = _compiled(lambda d, u, stage=stage: stage(eqx.combine(d, static), u), dyn, update)
        ms = _median_ms(f, dyn, update, reps=reps)
        rows.append({"part": f"stage {stage.name} ({stage.phase})", "ms": ms})
        if stage.phase == "pressure":
            pressure = (stage, update, rows[-1])
        update = f(dyn, update)
    integ = _compiled(lambda d, u, s: integrate(eqx.combine(d, static), u, s), dyn, update, state)
    rows.append({"part": "integrate + health", "ms": _median_ms(integ, dyn, update, state, reps=reps)})
    used = int(update.pressure_iterations)

    solver = None
    if pressure is not None:
        stage, before, row = pressure
        ms_k = []
        for k in iterations:
            ctx_k = dataclasses.replace(ctx, cfg=dataclasses.replace(cfg, pci_fixed=True, pci_iterations=int(k)))
            dyn_k, static_k = eqx.partition(ctx_k, eqx.is_array)
            f = _compiled(lambda d, u, stage=stage, st=static_k: stage(eqx.combine(d, st), u), dyn_k, before)
            ms_k.append(_median_ms(f, dyn_k, before, reps=reps))
        slope = (ms_k[1] - ms_k[0]) / (iterations[1] - iterations[0])
        solver = {"stage": stage.name, "fixed_iterations": list(iterations), "ms_at_fixed": ms_k,
                  "ms_per_iteration": slope, "setup_ms": ms_k[0] - slope * iterations[0],
                  "iterations_used": used, "iterations_max_in_chunk": chunk_iterations, "adaptive_stage_ms": row["ms"]}
        row["note"] = f"{used} iterations here ({chunk_iterations} at most in the chunk), {slope:.3g} ms each"

    rows.insert(0, {"part": "neighbour rebuild (when due)", "ms": rebuild_ms,
                    "note": f"{rebuilds} rebuilds in {steps} steps: {rebuild_ms * rebuilds / steps:.3g} ms/step amortised"})
    parts = sum(r["ms"] for r in rows[1:]) + rebuild_ms * rebuilds / steps
    for r in rows:
        r["percent_of_step"] = 100.0 * r["ms"] / step_ms
    return {"case": name, "n_particles": scene.n_fluid, "n_boundary": scene.n_boundary, "dim": cfg.dim,
            "dt": cfg.dt, "steps": steps, "step_ms": step_ms, "rebuilds": rebuilds,
            "rebuild_ms_amortised": rebuild_ms * rebuilds / steps, "sum_of_parts_ms": parts, "parts": rows,
            "solver": solver, "pressure_solver": cfg.pressure_solver, "device": jax.devices()[0].device_kind,
            "machine": {"machine": platform.platform(), "processor": platform.processor(), "jax": jax.__version__}}


def cases(quick: bool, n: int | None = None):
    n = n or (13 if quick else 17)
    yield f"db3d_n{n}", lambda: make_scene("db3d", dim=3, n=n)
    yield f"db3d_n{n}_dfsph", lambda: make_scene("db3d", dim=3, n=n, pressure_solver="dfsph")
    if not quick:
        yield "watercolor_drop_3d", lambda: make_scene("watercolor_drop", dim=3)


def print_record(rec: dict) -> None:
    print(f"{rec['case']}: {rec['n_particles']} fluid + {rec['n_boundary']} boundary particles, "
          f"dt = {rec['dt'] * 1e3:.3g} ms, {rec['step_ms']:.2f} ms/step over {rec['steps']} steps")
    print(f"  {'part':<44}{'ms':>9}{'% step':>8}  note")
    for r in rec["parts"]:
        print(f"  {r['part']:<44}{r['ms']:>9.3f}{r['percent_of_step']:>8.1f}  {r.get('note', '')}")
    print(f"  {'sum of parts (rebuild amortised)':<44}{rec['sum_of_parts_ms']:>9.3f}"
          f"{100 * rec['sum_of_parts_ms'] / rec['step_ms']:>8.1f}")
    s = rec["solver"]
    if s:
        print(f"  {s['stage']}: {s['ms_per_iteration']:.3f} ms per iteration, {s['setup_ms']:.3f} ms set-up "
              f"(fixed {s['fixed_iterations']} iterations: {', '.join(f'{v:.3f}' for v in s['ms_at_fixed'])} ms); "
              f"{s['iterations_used']} used by the adaptive solve here, {s['iterations_max_in_chunk']} at most in the "
              f"timed chunk" + (" (DFSPH: one iteration = one Jacobi update in each of its two solves)"
                                if s["stage"] == "dfsph" else ""), flush=True)


def main(args) -> int:
    return run_records(cases(args.quick, getattr(args, "n", None)),
                       lambda name, scene: profile_case(name, scene, steps=args.steps), print_record, args.json)
