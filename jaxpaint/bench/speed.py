"""Speed benchmark: ms per step, particle-steps per second, neighbour rebuild and compile time.

Cases: the comparison block ``db3d`` (n = 17 → 9,826 particles; n = 29 → 48,778) and a 2D
dam break. Each case is compiled once (timed separately), warmed up, then timed over
``--steps`` steps in one chunk; the neighbour rebuild is timed on its own.
"""

from __future__ import annotations

import json
import platform
import time

import jax
import numpy as np

from ..driver import compiled_chunk, simulate
from ..scene import reallocate
from ..scenes import make_scene
from ..step import rebuild_neighbors


def time_case(name: str, scene, steps: int) -> dict:
    t = time.perf_counter()
    warm = simulate(scene, 10, chunk=10)  # warm-up through the driver: capacities grow if needed
    compile_s = warm.compile_s
    scene = warm.scene
    for _ in range(4):
        cfg, params, state = scene.cfg, scene.params, scene.state
        fn, _ = compiled_chunk(cfg, params, state)
        t = time.perf_counter()
        out = jax.block_until_ready(fn(params, state, steps))
        wall = time.perf_counter() - t
        if not (bool(out.fluid_nbrs.overflow) or bool(out.boundary_nbrs.overflow)):
            break
        scene = reallocate(scene, state, out)  # grow and time again
    else:
        raise RuntimeError(f"{name}: neighbour lists keep overflowing")
    rebuild = jax.jit(lambda x, b: rebuild_neighbors(cfg, x, b))
    jax.block_until_ready(rebuild(out.fluid.x, out.boundary))
    t = time.perf_counter()
    for _ in range(3):
        jax.block_until_ready(rebuild(out.fluid.x, out.boundary))
    rebuild_ms = (time.perf_counter() - t) / 3 * 1e3
    idx = np.asarray(out.fluid_nbrs.idx)
    x = np.asarray(out.fluid.x)
    valid = idx < x.shape[0]
    d = np.linalg.norm(x[:, None, :] - x[np.where(valid, idx, 0)], axis=-1)
    mean_nb = float(np.sum(valid & (d < cfg.support)) / x.shape[0])
    ms = wall / steps * 1e3
    n = scene.n_fluid
    rebuilds = int(out.health.rebuilds) - int(state.health.rebuilds)
    return {
        "case": name, "dim": cfg.dim, "n_particles": n, "n_boundary": scene.n_boundary,
        "mean_neighbors": mean_nb, "capacity": cfg.fluid_neighbors.capacity, "dt": cfg.dt, "steps": steps,
        "ms_per_step": ms, "particle_steps_per_s": n * steps / wall, "wall_s_per_sim_s": ms / 1e3 / cfg.dt,
        "compile_s": compile_s, "rebuild_ms": rebuild_ms, "rebuilds_in_run": rebuilds,
        "max_density_error": float(out.health.max_density_error),
        "pci_iterations_max": int(out.health.pci_iterations), "kernel": cfg.kernel,
        "dtype": str(out.fluid.x.dtype), "device": jax.devices()[0].device_kind,
    }


def cases(quick: bool):
    yield "dam_break_2d", lambda: make_scene("dam_break", dim=2, full=True)
    yield "db3d_n17", lambda: make_scene("db3d", dim=3, n=17)
    if not quick:
        yield "db3d_n29", lambda: make_scene("db3d", dim=3, n=29)


def main(args) -> int:
    records = []
    print(f"{'case':<16}{'dim':>4}{'N':>8}{'nbrs':>6}{'dt ms':>8}{'ms/step':>10}{'Mpart-st/s':>11}"
          f"{'wall/sim':>10}{'rebuild ms':>11}{'compile s':>10}{'max rho err':>12}")
    for name, build in cases(args.quick):
        rec = time_case(name, build(), args.steps)
        records.append(rec)
        print(f"{rec['case']:<16}{rec['dim']:>4}{rec['n_particles']:>8}{rec['mean_neighbors']:>6.1f}"
              f"{rec['dt'] * 1e3:>8.3f}{rec['ms_per_step']:>10.1f}{rec['particle_steps_per_s'] / 1e6:>11.2f}"
              f"{rec['wall_s_per_sim_s']:>10.1f}{rec['rebuild_ms']:>11.1f}{rec['compile_s']:>10.1f}"
              f"{rec['max_density_error']:>12.4f}", flush=True)
    meta = {"machine": platform.platform(), "processor": platform.processor(), "jax": jax.__version__}
    for r in records:
        r["machine"] = meta
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(records, fh, indent=2)
    return 0
