"""Speed benchmark: ms per step, particle-steps per second, neighbour rebuild and compile time.

Cases: the comparison block ``db3d`` (n = 17 → 9,826 particles; n = 29 → 48,778; n = 17 also
with the DFSPH pressure stage at the same Δt, ``db3d_n17_dfsph``) and a 2D dam break. Each case
is compiled once (timed separately), warmed up, then timed over ``--steps`` steps in one chunk;
the neighbour rebuild is timed on its own. ``--profile`` times the parts of a step instead
(:mod:`jaxpaint.bench.profile`); ``--reorder`` times db3d with its particles in the built,
a shuffled and the cell (Z-order) order (:func:`time_orders`, :mod:`jaxpaint.locality`).
"""

from __future__ import annotations

import json
import platform
import time
from dataclasses import replace

import jax
import numpy as np

from ..driver import compiled_chunk, run_chunk, simulate
from ..scenes import make_scene
from ..step import rebuild_neighbors


def time_case(name: str, scene, steps: int, repeats: int = 1, keep: dict | None = None) -> dict:
    """ms/step of ``scene`` over ``steps`` steps: warmed up through the driver (capacities grow
    there, compilation excluded), then the same chunk timed again from the same start, the
    fastest of ``repeats`` runs (a shared machine's load only ever adds time). ``keep`` (a dict)
    receives ``keep[name] = timed()``, a function that times the compiled chunk once more (s)."""
    warm = simulate(scene, 10, chunk=10)  # warm-up through the driver: capacities grow if needed
    compile_s = warm.compile_s
    done = run_chunk(warm.scene, warm.scene.state, steps)  # grows the lists if the timed chunk needs it
    scene, state = done.scene, done.scene.state
    cfg, params = scene.cfg, scene.params
    compile_s += done.compile_s
    fn, _ = compiled_chunk(cfg, params, state)
    dt = np.asarray(cfg.dt, state.fluid.x.dtype)

    def timed():
        t = time.perf_counter()
        out = jax.block_until_ready(fn(params, state, steps, dt))
        return time.perf_counter() - t, out

    wall, out = timed()
    for _ in range(repeats - 1):
        wall = min(wall, timed()[0])
    if keep is not None:
        keep[name] = lambda: timed()[0]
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
    n = scene.n_fluid
    rebuilds = int(out.health.rebuilds) - int(state.health.rebuilds)
    return {
        "case": name, "dim": cfg.dim, "n_particles": n, "n_boundary": scene.n_boundary,
        "mean_neighbors": mean_nb, "capacity": cfg.fluid_neighbors.capacity, "dt": cfg.dt, "steps": steps,
        **_rates(wall, steps, n, cfg.dt),
        "compile_s": compile_s, "rebuild_ms": rebuild_ms, "rebuilds_in_run": rebuilds,
        "max_density_error": float(out.health.max_density_error),
        "pci_iterations_max": int(out.health.pci_iterations), "kernel": cfg.kernel,
        "dtype": str(out.fluid.x.dtype), "device": jax.devices()[0].device_kind,
    }


PAINT = ["watercolor_drop", "watercolor_stroke", "watercolor_wash", "pollock_pour", "flower", "logo_drop",
         "viscoelastic_compare"]


def _rates(wall: float, steps: int, n: int, dt: float) -> dict:
    """A timed chunk's record fields: ms per step, particle-steps per second, wall s per simulated s."""
    return {"ms_per_step": wall / steps * 1e3, "particle_steps_per_s": n * steps / wall,
            "wall_s_per_sim_s": wall / steps / dt}


def _without(scene, **off):
    """The same scene with some stages switched off (state shapes stay compatible)."""
    feats = replace(scene.cfg.features, **off)
    return replace(scene, cfg=replace(scene.cfg, features=feats))


def stage_cases():
    """The cost of each stage: the 3D watercolour drop (its preset stages: explicit viscosity,
    PCISPH, diffusion, the porous paper's uptake and wicking) with each removed, and with
    elasticity or surface tension and adhesion forced on (cases ``stages/...``)."""
    base = lambda: make_scene("watercolor_drop", dim=3)
    yield "stages/watercolor_drop_3d_all", base
    yield "stages/no_diffusion", lambda: _without(base(), diffusion=False)
    yield "stages/no_wicking", lambda: _without(base(), wicking=False)
    yield "stages/no_absorption", lambda: _without(base(), absorption=False)
    yield "stages/no_paper", lambda: _without(base(), absorption=False, wicking=False)
    yield "stages/no_diffusion_no_paper", lambda: _without(base(), diffusion=False, absorption=False, wicking=False)
    yield "stages/plus_elasticity", lambda: make_scene("watercolor_drop", dim=3, fitted=["binder.elasticity"])
    yield "stages/plus_surface_tension", lambda: make_scene("watercolor_drop", dim=3, surface_forces=True)


def cases(quick: bool, stages_only: bool = False):
    if stages_only:
        yield from stage_cases()
        return
    yield "dam_break_2d", lambda: make_scene("dam_break", dim=2, full=True)
    yield "db3d_n17", lambda: make_scene("db3d", dim=3, n=17)
    yield "db3d_n17_dfsph", lambda: make_scene("db3d", dim=3, n=17, pressure_solver="dfsph")
    if not quick:
        yield "db3d_n29", lambda: make_scene("db3d", dim=3, n=29)
    dims = (2,) if quick else (2, 3)
    for dim in dims:
        for name in PAINT:
            yield f"{name}_{dim}d", (lambda n=name, d=dim: make_scene(n, dim=d))
    yield from stage_cases()
    if not quick:
        yield "pollock_pour_3d_full", lambda: make_scene("pollock_pour", dim=3, full=True)


STAGE_ROUNDS = 5  # interleaved re-timings of the stage cases (bench speed)

PEERS = ("jax_sph", "pysplishsplash")  # import names, in the order tried
PEER_METHODS = {1: "PCISPH", 4: "DFSPH"}  # SPlisHSPlasH methods run by --compare


def find_peers() -> list[str]:
    """Peer SPH packages importable here (found without importing them: an extension module
    that crashes on import must not take the CLI down)."""
    import importlib.util

    out = []
    for name in PEERS:
        try:
            if importlib.util.find_spec(name) is not None:
                out.append(name)
        except (ImportError, ValueError):
            pass
    return out


def _peer_env() -> dict:
    """pysplishsplash bundles its own libGLdispatch; loading the system one first avoids the
    segmentation fault its import otherwise hits on this machine (measured with 2.19.0)."""
    import ctypes.util
    import os

    env = dict(os.environ)
    for cand in ("/lib/x86_64-linux-gnu/libGLdispatch.so.0", "/usr/lib/x86_64-linux-gnu/libGLdispatch.so.0",
                 ctypes.util.find_library("GLdispatch") or ""):
        if cand and os.path.exists(cand):
            env["LD_PRELOAD"] = (cand + " " + env.get("LD_PRELOAD", "")).strip()
            break
    return env


def run_splishsplash(n: int, steps: int, dt: float, method: int, timeout: float = 900.0) -> dict:
    """The db3d block in SPlisHSPlasH, in a subprocess (:mod:`jaxpaint.bench.peer_splishsplash`)."""
    import os
    import subprocess
    import sys

    script = os.path.join(os.path.dirname(__file__), "peer_splishsplash.py")
    proc = subprocess.run([sys.executable, script, str(n), str(steps), repr(dt), str(method)], check=False,
                          capture_output=True,
                          text=True, timeout=timeout, env=_peer_env())
    for line in proc.stdout.splitlines():
        if line.startswith("JAXPAINT_PEER "):
            return json.loads(line[len("JAXPAINT_PEER "):])
    tail = (proc.stdout + proc.stderr)[-800:]
    raise RuntimeError(f"SPlisHSPlasH run failed (exit {proc.returncode}): {tail}")


def run_splishsplash_adaptive(n: int, t_end: float, method: int = 4, timeout: float = 3600.0) -> dict:
    """The db3d block in SPlisHSPlasH at its own CFL-adaptive Δt to ``t_end`` (s), in a subprocess
    (:func:`jaxpaint.bench.peer_splishsplash.run_adaptive`)."""
    import os
    import subprocess
    import sys

    script = os.path.join(os.path.dirname(__file__), "peer_splishsplash.py")
    proc = subprocess.run([sys.executable, script, "adaptive", str(n), repr(t_end), str(method)], check=False,
                          capture_output=True, text=True, timeout=timeout, env=_peer_env())
    for line in proc.stdout.splitlines():
        if line.startswith("JAXPAINT_PEER "):
            return json.loads(line[len("JAXPAINT_PEER "):])
    tail = (proc.stdout + proc.stderr)[-800:]
    raise RuntimeError(f"SPlisHSPlasH run failed (exit {proc.returncode}): {tail}")


def run_adaptive_case(n: int, t_end: float, solver: str, chunk: int = 25, label: str = "", **overrides) -> dict:
    """db3d at ``n`` with ``solver`` ("pcisph" or "dfsph") for ``t_end`` simulated seconds at
    jaxpaint's adaptive Δt (:class:`~jaxpaint.timestep.AdaptiveStep`, docs/model.md Eq. 15), with
    ``overrides`` of its :class:`~jaxpaint.config.SimConfig` (named in the row after ``label``).
    A 10-step run first compiles the chunk and grows the lists (its time is ``compile_s`` with the
    compilations of the timed run); ``wall_s`` is the timed run less its compile time (rejected and
    re-run chunks included: they are the controller's cost)."""
    scene = make_scene("db3d", dim=3, n=n, pressure_solver=solver, **overrides)
    rebuilds_before = int(scene.state.health.rebuilds)
    t0 = time.perf_counter()
    warm = simulate(scene, 10, chunk=10)
    startup = time.perf_counter() - t0
    res = simulate(scene, t_end=t_end, adaptive_dt=True, chunk=chunk)
    log = res.dt_log or []
    dts = [r["dt"] for r in log]
    limited: dict[str, int] = {}
    for r in log:
        limited[r["limit"]] = limited.get(r["limit"], 0) + 1
    rejected = [q for r in log for q in r["rejected"]]
    h = res.scene.state.health
    return {
        "code": f"jaxpaint {solver.upper()}{label} (XLA CPU, float32)", "solver": solver, "overrides": overrides,
        "time_step": "AdaptiveStep", "neighbour_rebuilds": int(h.rebuilds) - rebuilds_before,
        "skin": scene.cfg.skin, "min_iterations": scene.cfg.pci_min_iterations,
        "n_particles": scene.n_fluid, "t_end": float(res.scene.state.time), "steps": res.steps,
        "dt_mean": t_end / res.steps if res.steps else None, "dt_min": min(dts) if dts else None,
        "dt_max": max(dts) if dts else None, "chunks": len(log), "limited_by": limited,
        "rejected_chunks": len(rejected), "rejected_steps": int(sum(q["steps"] for q in rejected)),
        "wall_s": res.wall_s, "sim_s_timed": t_end, "wall_s_per_sim_s": res.wall_s / t_end,
        "ms_per_step": res.wall_s / res.steps * 1e3 if res.steps else None,
        "compile_s": warm.compile_s + res.compile_s, "startup_s": startup,
        "max_density_error": max((r["density_error"] for r in log), default=None),
        "density_error_note": "compression max(rho - rho0, 0) / rho0, largest over every step (Health)",
        "max_speed": max((r["v_max"] for r in log), default=None),
        "solver_iterations_max": int(h.pci_iterations), "reallocations": res.reallocations,
        "neighbours": _list_sizes(res.scene),
        "support_radius": scene.cfg.support, "dtype": str(res.scene.state.fluid.x.dtype),
        "device": jax.devices()[0].device_kind,
    }


def _list_sizes(scene) -> dict:
    """The final lists' capacities against the largest counts the run reached (the width of
    every pair array of a step, and how much of it was used)."""
    st, cfg = scene.state, scene.cfg
    out = {"fluid_capacity": cfg.fluid_neighbors.capacity, "fluid_max_count": int(st.fluid_nbrs.max_count),
           "wall_capacity": cfg.boundary_neighbors.capacity, "wall_max_count": int(st.boundary_nbrs.max_count)}
    if st.boundary_nbrs.max_targets is not None:
        out.update(wall_rows=cfg.boundary_neighbors.target_capacity, wall_max_rows=int(st.boundary_nbrs.max_targets),
                   n_fluid=int(st.fluid.x.shape[0]))
    return out


def _load() -> list[float]:
    import os

    return [round(v, 2) for v in os.getloadavg()]


# jaxpaint's rows of ``bench speed --compare``: (solver, label, SimConfig overrides). The last runs
# DFSPH with SPlisHSPlasH's least numbers of Jacobi updates (its DFSPH has minIterations 2 in the
# density solve and 1 in the divergence solve; jaxpaint's pci_min_iterations is 3 in both);
# both stop the density solve at a mean density error of 1 %.
COMPARE_SOLVERS = (("pcisph", "", {}), ("dfsph", "", {}),
                   ("dfsph", ", SPlisHSPlasH's least iterations (2 density, 1 divergence)",
                    {"pci_min_iterations": 2, "dfsph_divergence_min_iterations": 1}))


def compare_adaptive(n: int, t_end: float, solvers=COMPARE_SOLVERS, json_path: str | None = None,
                     txt_path: str | None = None, chunk: int = 25) -> tuple[int, list[dict]]:
    """``bench speed --compare``: the db3d block at ``n`` in jaxpaint (each of ``solvers``) and in
    SPlisHSPlasH DFSPH (if ``pysplishsplash`` is importable), each at its own adaptive Δt over
    the same ``t_end`` simulated seconds, in one run. Reports per code: steps, mean Δt, wall
    seconds (compile and start-up excluded, given apart), wall seconds per simulated second,
    the largest density error, and jaxpaint / SPlisHSPlasH of the wall per simulated second."""
    rows: list[dict] = []
    status = 0
    meta = {"machine": platform.platform(), "processor": platform.processor(), "jax": jax.__version__,
            "cpus": __import__("os").cpu_count()}
    for row in solvers:
        solver, label, overrides = row
        before = _load()
        r = run_adaptive_case(n, t_end, solver, chunk, label=label, **overrides)
        r["load_before_after"] = [before, _load()]
        rows.append(r)
        print(f"  {r['code']}: {r['steps']} steps, {r['wall_s']:.1f} s wall (load {before[0]} -> {_load()[0]})",
              flush=True)
    peer_note = None
    if "pysplishsplash" in find_peers():
        before = _load()
        try:
            p = run_splishsplash_adaptive(n, t_end, 4)
        except (RuntimeError, OSError) as e:
            print(f"error: {e}")
            status, p = 1, None
        if p is not None:
            p["code"] = f"{p['peer']} {p['method']} (C++ OpenMP, float32)"
            p["load_before_after"] = [before, _load()]
            if p["n_particles"] != rows[0]["n_particles"]:
                print(f"error: SPlisHSPlasH sampled {p['n_particles']} particles, jaxpaint {rows[0]['n_particles']}")
                status = 1
            rows.append(p)
    else:
        peer_note = ("peer missing: pysplishsplash is not installed, so SPlisHSPlasH was not run and there is no "
                     "ratio; install it in a separate environment (`pip install pysplishsplash`) to compare. "
                     "jaxpaint never depends on it.")
    peer = next((r for r in rows if r["code"].startswith("SPlisHSPlasH")), None)
    for r in rows:
        r["ratio_to_splishsplash"] = r["wall_s_per_sim_s"] / peer["wall_s_per_sim_s"] if peer else None
        r["machine"] = meta
    head = (f"db3d block, n = {n}: {rows[0]['n_particles']} fluid particles, d_p = {0.5 / n * 1e3:.3g} mm, "
            f"h = {rows[0]['support_radius'] * 1e3:.3g} mm, {t_end:g} s simulated, each code at its own adaptive dt; "
            "wall excludes compile/start-up")
    cols = (f"{'code':<75}{'steps':>6}{'dt mean ms':>11}{'wall s':>9}{'wall/sim':>10}{'max rho err':>12}"
            f"{'startup s':>10}{'ratio':>7}")
    lines = [head, cols]
    for r in rows:
        ratio = "-" if r["ratio_to_splishsplash"] is None else f"{r['ratio_to_splishsplash']:.2f}"
        err = "-" if r.get("max_density_error") is None else f"{r['max_density_error'] * 100:.2f} %"
        start = r.get("compile_s", r.get("startup_s"))
        lines.append(f"{r['code']:<75}{r['steps']:>6}{r['dt_mean'] * 1e3:>11.3f}{r['wall_s']:>9.1f}"
                     f"{r['wall_s_per_sim_s']:>10.1f}{err:>12}{start:>10.1f}{ratio:>7}")
    lines.append("ratio: wall seconds per simulated second of the row / SPlisHSPlasH DFSPH's; startup s: "
                 "jaxpaint's compile time, SPlisHSPlasH's scene set-up and first step")
    if peer_note:
        lines.append(peer_note)
    text = "\n".join(lines)
    print(text)
    if json_path:
        with open(json_path, "w") as fh:
            json.dump({"n": n, "t_end": t_end, "peer_note": peer_note, "rows": rows}, fh, indent=2)
    if txt_path:
        with open(txt_path, "w") as fh:
            fh.write(text + "\n")
    return status, rows


def compare(args) -> int:
    """``bench speed --compare``: the adaptive comparison (:func:`compare_adaptive`), or with
    ``--fixed-dt`` the per-step comparison at jaxpaint's fixed Δt (:func:`compare_fixed`)."""
    if not getattr(args, "fixed_dt", False):
        n = args.n or (17 if args.quick else 29)
        txt = args.json[:-5] + ".txt" if args.json and args.json.endswith(".json") else None
        return compare_adaptive(n, args.t_end, COMPARE_SOLVERS, json_path=args.json, txt_path=txt)[0]
    return compare_fixed(args)


def compare_fixed(args) -> int:
    """``bench speed --compare --fixed-dt``: the db3d block (n = 17, or 29 without --quick) in jaxpaint and
    in every importable peer, same particle count, spacing, support radius (2 d_p, hence the
    same neighbour count) and time step; prints the per-step ratio from one run each."""
    peers = find_peers()
    if not peers:
        print("bench speed --compare: skipped, no peer SPH package is installed (tried: "
              f"{', '.join(PEERS)}). Install one in a separate environment, e.g. `pip install pysplishsplash`, "
              "to run the side-by-side comparison; jaxpaint never depends on it.")
        return 0
    n = args.n or (17 if args.quick else 29)
    steps = args.steps
    scene = make_scene("db3d", dim=3, n=n)
    rec = time_case(f"db3d_n{n}", scene, steps)
    rec["machine"] = {"machine": platform.platform(), "processor": platform.processor(), "jax": jax.__version__}
    rows = [{"code": "jaxpaint (PCISPH, XLA CPU, float32)", **rec}]
    status = 0
    for peer in peers:
        if peer == "pysplishsplash":
            for method in PEER_METHODS:
                try:
                    r = run_splishsplash(n, steps, rec["dt"], method)
                except (RuntimeError, OSError) as e:
                    print(f"error: {e}")
                    status = 1
                    continue
                if r["n_particles"] != rec["n_particles"]:
                    print(f"error: SPlisHSPlasH sampled {r['n_particles']} particles, jaxpaint {rec['n_particles']}")
                    status = 1
                rows.append({"code": f"{r['peer']} {r['method']}", **r})
        else:
            print(f"bench speed --compare: {peer} is importable but jaxpaint has no runner for it yet; skipped")
    print(f"db3d block, n = {n}: {rec['n_particles']} fluid particles, d_p = {scene.cfg.spacing * 1e3:.3g} mm, "
          f"h = {scene.cfg.support * 1e3:.3g} mm, dt = {rec['dt'] * 1e3:.3g} ms, {steps} timed steps each")
    print(f"{'code':<44}{'N':>7}{'nbrs':>7}{'h (mm)':>8}{'ms/step':>10}{'ratio':>8}")
    base = rec["ms_per_step"]
    for r in rows:
        h = r.get("support_radius", scene.cfg.support) or scene.cfg.support
        nb = r.get("mean_neighbors", r.get("mean_neighbors_fluid"))
        r["ratio_to_jaxpaint"] = r["ms_per_step"] / base
        print(f"{r['code']:<44}{r['n_particles']:>7}{_fmt_nb(nb):>7}{h * 1e3:>8.3g}{r['ms_per_step']:>10.1f}"
              f"{r['ratio_to_jaxpaint']:>8.2f}")
    for r in rows[1:]:
        print(f"jaxpaint / {r['code']}: {base / r['ms_per_step']:.2f}x the peer's time per step")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(rows, fh, indent=2)
    return status


def _fmt_nb(v) -> str:
    return "-" if v is None else f"{v:.1f}"


def time_orders(scene, steps: int, repeats: int = 5, seed: int = 0) -> list[dict]:
    """``bench speed --reorder``: ms/step of ``scene`` with its particles in four orders, one
    compiled chunk for all (the shapes are the same): as built, as built then reordered by
    cells (:func:`jaxpaint.locality.reorder`), randomly shuffled (a stand-in for the order a
    splashing run drifts into, or a scene sampled in no order), shuffled then reordered.
    Each order is timed ``repeats`` times, interleaved, and the fastest kept (the machine is
    shared), in wall and in this process's CPU time (which a loaded machine inflates less); also the
    median |i − j| over the neighbour pairs and the cost of one reorder."""
    import jax.numpy as jnp

    from ..locality import pair_index_distance, permute_state, reorder

    warm = simulate(scene, 10, chunk=10)  # lists sized, chunk compiled
    done = run_chunk(warm.scene, warm.scene.state, steps)
    scene, state = done.scene, done.scene.state
    cfg, params = scene.cfg, scene.params
    fn, _ = compiled_chunk(cfg, params, state)
    dt = np.asarray(cfg.dt, state.fluid.x.dtype)
    grid, n = cfg.fluid_neighbors.grid, state.fluid.n
    ident = jnp.arange(n, dtype=jnp.int32)
    shuffled = permute_state(state, jnp.asarray(np.random.default_rng(seed).permutation(n), jnp.int32))
    orders = {"as built": state, "as built, cells": reorder(grid, state, ident)[0],
              "shuffled": shuffled, "shuffled, cells": reorder(grid, shuffled, ident)[0]}
    jax.block_until_ready(orders)
    t = time.perf_counter()
    for _ in range(3):
        jax.block_until_ready(reorder(grid, shuffled, ident))
    reorder_ms = (time.perf_counter() - t) / 3 * 1e3
    best = {k: np.inf for k in orders}
    cpu = {k: np.inf for k in orders}  # CPU seconds of this process (all its threads): less load-sensitive
    for _ in range(repeats):
        for k, s in orders.items():
            t, c = time.perf_counter(), time.process_time()
            jax.block_until_ready(fn(params, s, steps, dt))
            best[k] = min(best[k], (time.perf_counter() - t) / steps * 1e3)
            cpu[k] = min(cpu[k], (time.process_time() - c) / steps * 1e3)
    base = best["as built"]
    return [{"case": f"{scene.name}_n{scene.n_fluid}", "order": k, "n_particles": n, "steps": steps,
             "repeats": repeats, "ms_per_step": best[k], "ratio_to_as_built": best[k] / base,
             "cpu_ms_per_step": cpu[k], "cpu_ratio_to_as_built": cpu[k] / cpu["as built"],
             "median_pair_index_distance": pair_index_distance(s.fluid_nbrs), "reorder_ms": reorder_ms,
             "load": _load(), "dtype": str(state.fluid.x.dtype), "device": jax.devices()[0].device_kind}
            for k, s in orders.items()]


def reorder_main(args) -> int:
    """``bench speed --reorder``: :func:`time_orders` on db3d (n = 17 with --quick, else 29, or --n)."""
    n = args.n or (17 if args.quick else 29)
    before = _load()
    rows = time_orders(make_scene("db3d", dim=3, n=n), args.steps)
    print(f"db3d n = {n}: {rows[0]['n_particles']} fluid particles, {args.steps} steps per timing, best of "
          f"{rows[0]['repeats']}; one reorder {rows[0]['reorder_ms']:.1f} ms; load {before} -> {_load()}")
    print(f"{'order':<18}{'ms/step':>9}{'ratio':>7}{'CPU ms/step':>13}{'ratio':>7}{'median |i-j|':>14}")
    for r in rows:
        print(f"{r['order']:<18}{r['ms_per_step']:>9.1f}{r['ratio_to_as_built']:>7.2f}{r['cpu_ms_per_step']:>13.1f}"
              f"{r['cpu_ratio_to_as_built']:>7.2f}{r['median_pair_index_distance']:>14.0f}")
    s, c = rows[2]["ms_per_step"], rows[3]["ms_per_step"]
    print(f"reordering a shuffled block: {s / c:.2f}x faster per step; the built (lattice) order: "
          f"{rows[0]['ms_per_step'] / rows[1]['ms_per_step']:.2f}x")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump({"load_before": before, "rows": rows}, fh, indent=2)
    return 0


def main(args) -> int:
    if getattr(args, "compare", False):
        return compare(args)
    if getattr(args, "reorder", False):
        return reorder_main(args)
    if getattr(args, "profile", False):
        from .profile import main as profile

        return profile(args)
    if getattr(args, "trace", False):
        from .trace import main as trace

        return trace(args)
    records, timers, before = [], {}, _load()
    print(f"{'case':<34}{'dim':>4}{'N':>8}{'nbrs':>6}{'dt ms':>8}{'ms/step':>10}{'Mpart-st/s':>11}"
          f"{'wall/sim':>10}{'rebuild ms':>11}{'compile s':>10}{'max rho err':>12}")
    for name, build in cases(args.quick, getattr(args, "stages", False)):
        rec = time_case(name, build(), args.steps, repeats=3 if name.startswith("stages/") else 1,
                        keep=timers if name.startswith("stages/") else None)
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
    # the stage cases once more, in turn, ``STAGE_ROUNDS`` times: each keeps its fastest chunk, so
    # that a load that changed while they compiled one after another does not pass for a stage's cost
    staged = [r for r in records if r["case"].startswith("stages/")]
    for _ in range(STAGE_ROUNDS if staged else 0):
        for r in staged:
            wall = timers[r["case"]]()
            if wall / r["steps"] * 1e3 < r["ms_per_step"]:
                r.update(_rates(wall, r["steps"], r["n_particles"], r["dt"]))
    if staged:
        print(f"stage costs: the fastest of {3 + STAGE_ROUNDS} timed chunks each (the last {STAGE_ROUNDS} in turn), "
              f"load average before/after {before} / {_load()}")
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

    from ..figures import subplots

    os.makedirs(out_dir, exist_ok=True)
    names = [r["case"] for r in records]
    ms = [r["ms_per_step"] for r in records]
    fig, ax = subplots(figsize=(8, 0.35 * len(names) + 1.2))
    ax.barh(names, ms, color="tab:blue")
    ax.set_xscale("log")
    ax.set_xlabel("ms per step (2-core CPU, float32)")
    ax.invert_yaxis()
    for y, v in enumerate(ms):
        ax.text(v, y, f" {v:.1f}", va="center", fontsize=8)
    fig.tight_layout()
    path = os.path.join(out_dir, "speed.png")
    fig.savefig(path, dpi=120)
    return path
