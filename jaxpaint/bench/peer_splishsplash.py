"""Run the db3d block in SPlisHSPlasH (``pysplishsplash``) and print one JSON line of timings.

Run as a separate process by :func:`jaxpaint.bench.speed.compare` (an extension module that
crashes on import cannot take the CLI down with it)::

    python -m jaxpaint.bench.peer_splishsplash N STEPS DT METHOD        # fixed time step
    python -m jaxpaint.bench.peer_splishsplash adaptive N T_END METHOD  # its CFL-adaptive step

The scene matches :func:`jaxpaint.scenes.db3d`: water 0.5 × 1.0 × 0.5 m (vertical 1.0; SPlisHSPlasH
is y-up, so jaxpaint's (x, y, z) is its (x, z, y)) of n × 2n × n particles at spacing 0.5/n
(particle radius 0.25/n; SPlisHSPlasH's support radius is 4 radii = 2 spacings, jaxpaint's
h = 2 d_p, so the neighbour counts match) in a closed 1.6 × 1.2 × 0.6 m box of Akinci
boundary particles; water's viscosity μ = 1e-3 Pa s, given to SPlisHSPlasH's "Standard viscosity"
as the kinematic ν = μ/ρ0 = 1e-6 m²/s it takes (it read 1e-3 until the fifteenth session: a
fluid 1000× more viscous than jaxpaint's; over db3d n = 29's first 0.1 s that moved SPlisHSPlasH
from 51 to 53 steps, docs/bench/README.md). METHOD is SPlisHSPlasH's simulation method:
1 = PCISPH (jaxpaint's pressure solver), 4 = DFSPH. The first form runs a fixed time step (no CFL
control); ``adaptive`` runs SPlisHSPlasH's standard CFL control (``cflMethod`` 1: Δt =
``cflFactor`` · 0.4 · 2r / v_max with its defaults cflFactor 0.5 and Δt in [0.1 ms, 5 ms], the
same rule as jaxpaint's 0.5 × 0.4 d_p / v_max of docs/model.md Eq. 15) until the simulated time
T_END (s).
"""

from __future__ import annotations

import itertools
import json
import os
import sys
import tempfile
import time

CUBE_OBJ = """v -0.5 -0.5 -0.5
v 0.5 -0.5 -0.5
v 0.5 0.5 -0.5
v -0.5 0.5 -0.5
v -0.5 -0.5 0.5
v 0.5 -0.5 0.5
v 0.5 0.5 0.5
v -0.5 0.5 0.5
f 1 3 2
f 1 4 3
f 5 6 7
f 5 7 8
f 1 2 6
f 1 6 5
f 4 8 7
f 4 7 3
f 1 5 8
f 1 8 4
f 2 3 7
f 2 7 6
"""


def scene(n: int, dt: float, method: int, model: str, cfl: bool = False, boundary: int = 0) -> dict:
    """The SPlisHSPlasH scene file (a dict) of the db3d block: ``dt`` (s) fixed, or the first
    step of its CFL control where ``cfl``."""
    dp = 0.5 / n
    return {
        "Configuration": {
            "particleRadius": dp / 2, "simulationMethod": method, "gravitation": [0, -9.81, 0],
            "timeStepSize": dt, "cflMethod": 1 if cfl else 0, "boundaryHandlingMethod": boundary, "numberOfStepsPerRenderUpdate": 1,
            "enableZSort": True,
            "PCISPH": {"minIterations": 3, "maxIterations": 10, "maxError": 1.0},
            "DFSPH": {"minIterations": 2, "maxIterations": 100, "maxError": 1.0, "maxIterationsV": 100,
                      "maxErrorV": 0.1, "enableDivergenceSolver": True},
        },
        "Materials": [{"id": "Fluid", "density0": 1000, "viscosityMethod": 1,
                       "Standard viscosity": {"viscosity": WATER_KINEMATIC_VISCOSITY}}],
        "RigidBodies": [{"geometryFile": model, "translation": [0.8, 0.6, 0.3], "scale": [1.6, 1.2, 0.6],
                         "isDynamic": False, "isWall": True, "mapInvert": True, "mapThickness": 0.0,
                         "mapResolution": [32, 24, 12]}],
        # its regular sampling puts particles strictly inside the box at steps of d_p: a box one
        # spacing larger gives n x 2n x n particles at (k + 1/2) d_p, jaxpaint's lattice. Shifted
        # by d_p away from the walls (x, y, z): the Akinci particles lie on the wall surface, and
        # a fluid particle d_p/2 from them is compressed ~80 % (measured at n = 9: max density
        # 1,832 kg/m3 after the first step, corner particles thrown out at ~3,700 m/s, which then
        # hold its CFL step at the 0.1 ms minimum); 1.5 d_p from the wall starts at rest (max
        # density 1,000.0)
        "FluidBlocks": [{"denseMode": 0, "start": [-dp / 2] * 3, "end": [0.5 + dp / 2, 1.0 + dp / 2, 0.5 + dp / 2],
                         "translation": [dp, dp, dp], "scale": [1, 1, 1]}],
    }


WATER_KINEMATIC_VISCOSITY = 1e-3 / 1000.0  # ν = μ/ρ0 (m²/s) of jaxpaint's engine water (scenes.engine.WATER)


def _simulator(n: int, dt: float, method: int, cfl: bool = False, boundary: int = 0):
    import pysplishsplash as sph

    tmp = tempfile.mkdtemp(prefix="jaxpaint-splash-")
    model = os.path.join(tmp, "box.obj")
    with open(model, "w") as fh:
        fh.write(CUBE_OBJ)
    path = os.path.join(tmp, "db3d.json")
    with open(path, "w") as fh:
        json.dump(scene(n, dt, method, model, cfl, boundary), fh)
    base = sph.Exec.SimulatorBase()
    base.init(["jaxpaint", "--no-gui", "--no-cache", "--output-dir", tmp, path], "jaxpaint-compare")
    return sph, base


def run(n: int, steps: int, dt: float, method: int, warmup: int = 3) -> dict:
    sph, base = _simulator(n, dt, method)
    stamps: list[float] = []
    info: dict = {}

    def on_step():  # called after every step: time stamps (the steps between them are what we time)
        stamps.append(time.perf_counter())
        if len(stamps) == 1:
            sim = sph.Simulation.getCurrent()
            info["n_fluid"] = int(sim.getFluidModel(0).numActiveParticles())
            info["support_radius"] = float(sim.getSupportRadius())
            try:
                nf = info["n_fluid"]
                idx = range(0, nf, max(1, nf // 2000))  # fluid-fluid neighbours (point set 0 with itself)
                info["mean_neighbors_fluid"] = float(sum(sim.numberOfNeighbors(0, 0, i) for i in idx) / len(idx))
            except (AttributeError, TypeError, RuntimeError, IndexError) as e:  # the binding's neighbour API differs between versions
                info["mean_neighbors_fluid"] = None
                info["neighbors_note"] = f"not available: {type(e).__name__}"

    base.setTimeStepCB(on_step)
    base.setValueFloat(base.STOP_AT, (warmup + steps + 0.5) * dt)
    base.run()
    if len(stamps) < warmup + 2:
        raise RuntimeError(f"SPlisHSPlasH ran {len(stamps)} steps, expected {warmup + steps}")
    timed = stamps[warmup - 1:]
    wall = timed[-1] - timed[0]
    steps = len(timed) - 1
    out = {"peer": "SPlisHSPlasH 2.19 (pysplishsplash)", "method": {1: "PCISPH", 4: "DFSPH"}.get(method, str(method)),
           "n_particles": info.get("n_fluid"), "steps": steps, "dt": dt, "ms_per_step": wall / steps * 1e3,
           "support_radius": info.get("support_radius"), "mean_neighbors_fluid": info.get("mean_neighbors_fluid"),
           "threads": os.environ.get("OMP_NUM_THREADS", "default")}
    if "neighbors_note" in info:
        out["neighbors_note"] = info["neighbors_note"]
    return out


def _compression(fm, nf: int) -> tuple[float, float]:
    """Largest and mean compression max(ρ − ρ0, 0) / ρ0 over the fluid particles (the measure of
    jaxpaint's ``Health.max_density_error``), from SPlisHSPlasH's densities of the step."""
    rho0 = float(fm.getDensity0())
    comp = [max(float(fm.getDensity(i)) - rho0, 0.0) / rho0 for i in range(nf)]
    return max(comp), sum(comp) / nf


def run_adaptive(n: int, t_end: float, method: int = 4, dt0: float = 1e-3, density_every: int = 10) -> dict:
    """Run the block with SPlisHSPlasH's CFL control to ``t_end`` (s). The wall time counts from
    the end of the first step to the end of the last (start-up, scene sampling and the first
    step are ``startup_s``); the densities read every ``density_every`` steps (to measure the
    compression) are timed and taken off the wall time."""
    t0 = time.perf_counter()
    sph, base = _simulator(n, dt0, method, cfl=True)
    stamps: list[float] = []
    times: list[float] = []
    dts: list[float] = []
    info: dict = {"measure_s": 0.0, "max_compression": 0.0, "mean_compression": []}

    def on_step():
        now = time.perf_counter()
        tm = sph.TimeManager.getCurrent()
        stamps.append(now)
        times.append(float(tm.getTime()))
        dts.append(float(tm.getTimeStepSize()))
        if len(stamps) == 1:
            sim = sph.Simulation.getCurrent()
            info["n_fluid"] = int(sim.getFluidModel(0).numActiveParticles())
            info["support_radius"] = float(sim.getSupportRadius())
            for key, name in (("cfl_factor", "CFL_FACTOR"), ("cfl_min", "CFL_MIN_TIMESTEPSIZE"),
                              ("cfl_max", "CFL_MAX_TIMESTEPSIZE")):
                try:
                    info[key] = float(sim.getValueFloat(getattr(sim, name)))
                except (AttributeError, TypeError, RuntimeError):  # the binding's parameter API differs between versions
                    info[key] = None
        if len(stamps) % density_every == 0:
            sim = sph.Simulation.getCurrent()
            mx, mean = _compression(sim.getFluidModel(0), info["n_fluid"])
            info["max_compression"] = max(info["max_compression"], mx)
            info["mean_compression"].append(mean)
            info["measure_s"] += time.perf_counter() - now

    base.setTimeStepCB(on_step)
    base.setValueFloat(base.STOP_AT, t_end)
    base.run()
    if len(stamps) < 3:
        raise RuntimeError(f"SPlisHSPlasH ran {len(stamps)} steps to t = {t_end} s")
    wall = stamps[-1] - stamps[0] - info["measure_s"]
    sim_timed = times[-1] - times[0]
    # the step sizes: the time manager's Δt after a step is the one chosen for the next, so the
    # steps' own sizes are the differences of the times
    steps_dt = [times[0]] + [b - a for a, b in itertools.pairwise(times)]
    mc = info["mean_compression"]
    return {"peer": "SPlisHSPlasH 2.19 (pysplishsplash)", "method": {1: "PCISPH", 4: "DFSPH"}.get(method, str(method)),
            "time_step": "CFL (cflMethod 1)", "n_particles": info.get("n_fluid"), "t_end": times[-1],
            "steps": len(stamps), "dt_mean": times[-1] / len(stamps), "dt_min": min(steps_dt), "dt_max": max(steps_dt),
            "wall_s": wall, "sim_s_timed": sim_timed, "wall_s_per_sim_s": wall / sim_timed,
            "startup_s": stamps[0] - t0, "ms_per_step": wall / (len(stamps) - 1) * 1e3,
            "max_density_error": info["max_compression"], "mean_density_error": sum(mc) / len(mc) if mc else None,
            "density_error_note": f"compression max(rho - rho0, 0) / rho0 read every {density_every} steps",
            "support_radius": info.get("support_radius"), "cfl_factor": info.get("cfl_factor"),
            "cfl_min": info.get("cfl_min"), "cfl_max": info.get("cfl_max"),
            "threads": os.environ.get("OMP_NUM_THREADS", "default")}


if __name__ == "__main__":
    if sys.argv[1] == "adaptive":
        res = run_adaptive(int(sys.argv[2]), float(sys.argv[3]), int(sys.argv[4]))
    else:
        n, steps, dt, method = int(sys.argv[1]), int(sys.argv[2]), float(sys.argv[3]), int(sys.argv[4])
        res = run(n, steps, dt, method)
    print("JAXPAINT_PEER " + json.dumps(res), flush=True)
