"""Speed benchmark: ms per step, particle-steps per second, neighbour rebuild and compile time.

Cases: the comparison block ``db3d`` (n = 17 → 9,826 particles; n = 29 → 48,778) and a 2D
dam break. Each case is compiled once (timed separately), warmed up, then timed over
``--steps`` steps in one chunk; the neighbour rebuild is timed on its own.
"""

from __future__ import annotations

import json
import platform
import time
from dataclasses import replace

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


PAINT = ["watercolor_drop", "watercolor_stroke", "pollock_pour", "flower", "logo_drop", "viscoelastic_compare"]


def _without(scene, **off):
    """The same scene with some stages switched off (state shapes stay compatible)."""
    feats = replace(scene.cfg.features, **off)
    return replace(scene, cfg=replace(scene.cfg, features=feats))


def cases(quick: bool):
    yield "dam_break_2d", lambda: make_scene("dam_break", dim=2, full=True)
    yield "db3d_n17", lambda: make_scene("db3d", dim=3, n=17)
    if not quick:
        yield "db3d_n29", lambda: make_scene("db3d", dim=3, n=29)
    dims = (2,) if quick else (2, 3)
    for dim in dims:
        for name in PAINT:
            yield f"{name}_{dim}d", (lambda n=name, d=dim: make_scene(n, dim=d))
    # stage skipping: the same scene with each stage removed, and elasticity forced on
    base = lambda: make_scene("watercolor_drop", dim=3)  # noqa: E731
    yield "stages/watercolor_drop_3d_all", base
    yield "stages/no_diffusion", lambda: _without(base(), diffusion=False)
    yield "stages/no_absorption", lambda: _without(base(), absorption=False)
    yield "stages/no_diffusion_no_absorption", lambda: _without(base(), diffusion=False, absorption=False)
    yield "stages/plus_elasticity", lambda: make_scene("watercolor_drop", dim=3, fitted=["binder.elasticity"])
    if not quick:
        yield "pollock_pour_3d_full", lambda: make_scene("pollock_pour", dim=3, full=True)


def main(args) -> int:
    records = []
    print(f"{'case':<34}{'dim':>4}{'N':>8}{'nbrs':>6}{'dt ms':>8}{'ms/step':>10}{'Mpart-st/s':>11}"
          f"{'wall/sim':>10}{'rebuild ms':>11}{'compile s':>10}{'max rho err':>12}")
    for name, build in cases(args.quick):
        rec = time_case(name, build(), args.steps)
        records.append(rec)
        print(f"{rec['case']:<34}{rec['dim']:>4}{rec['n_particles']:>8}{rec['mean_neighbors']:>6.1f}"
              f"{rec['dt'] * 1e3:>8.3f}{rec['ms_per_step']:>10.1f}{rec['particle_steps_per_s'] / 1e6:>11.2f}"
              f"{rec['wall_s_per_sim_s']:>10.1f}{rec['rebuild_ms']:>11.1f}{rec['compile_s']:>10.1f}"
              f"{rec['max_density_error']:>12.4f}", flush=True)
    for r in records:
        if r["case"] == "pollock_pour_3d_full":
            frame = (1 / 30) / r["dt"] * r["ms_per_step"] / 1e3
            r["seconds_per_frame"] = frame
            print(f"Pollock --full: {r['n_particles']} paint + {r['n_boundary']} canvas particles, "
                  f"{frame:.2f} s per 1/30 s frame (paper: 57 s on a 2.8 GHz Xeon; {57 / frame:.1f}x)")
    stage = {r["case"]: r["ms_per_step"] for r in records if r["case"].startswith("stages/")}
    if stage:
        full = stage["stages/watercolor_drop_3d_all"]
        for k, v in stage.items():
            print(f"  {k:<40} {v:8.2f} ms/step ({(v - full) / full * 100:+.0f} % vs all stages)")
    meta = {"machine": platform.platform(), "processor": platform.processor(), "jax": jax.__version__}
    for r in records:
        r["machine"] = meta
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(records, fh, indent=2)
    if args.out:
        plot(records, args.out)
    return 0


def plot(records: list[dict], out_dir: str) -> str:
    """Bar chart of ms per step per case (log scale) to OUT/speed.png."""
    import os

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    os.makedirs(out_dir, exist_ok=True)
    names = [r["case"] for r in records]
    ms = [r["ms_per_step"] for r in records]
    fig, ax = plt.subplots(figsize=(8, 0.35 * len(names) + 1.2))
    ax.barh(names, ms, color="tab:blue")
    ax.set_xscale("log")
    ax.set_xlabel("ms per step (2-core CPU, float32)")
    ax.invert_yaxis()
    for y, v in enumerate(ms):
        ax.text(v, y, f" {v:.1f}", va="center", fontsize=8)
    fig.tight_layout()
    path = os.path.join(out_dir, "speed.png")
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path
