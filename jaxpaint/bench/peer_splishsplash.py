"""Run the db3d block in SPlisHSPlasH (``pysplishsplash``) and print one JSON line of timings.

Run as a separate process by :func:`jaxpaint.bench.speed.compare` (an extension module that
crashes on import cannot take the CLI down with it)::

    python -m jaxpaint.bench.peer_splishsplash N STEPS DT METHOD

The scene matches :func:`jaxpaint.scenes.db3d`: water 0.5 × 1.0 × 0.5 m (vertical 1.0; SPlisHSPlasH
is y-up, so jaxpaint's (x, y, z) is its (x, z, y)) of n × 2n × n particles at spacing 0.5/n
(particle radius 0.25/n; SPlisHSPlasH's support radius is 4 radii = 2 spacings, jaxpaint's
h = 2 d_p, so the neighbour counts match) in a closed 1.6 × 1.2 × 0.6 m box of Akinci
boundary particles; fixed time step (no CFL control), viscosity 1e-3 Pa s standard. METHOD
is SPlisHSPlasH's simulation method: 1 = PCISPH (jaxpaint's pressure solver), 4 = DFSPH.
"""

from __future__ import annotations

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


def scene(n: int, dt: float, method: int, model: str) -> dict:
    dp = 0.5 / n
    return {
        "Configuration": {
            "particleRadius": dp / 2, "simulationMethod": method, "gravitation": [0, -9.81, 0],
            "timeStepSize": dt, "cflMethod": 0, "boundaryHandlingMethod": 0, "numberOfStepsPerRenderUpdate": 1,
            "enableZSort": True,
            "PCISPH": {"minIterations": 3, "maxIterations": 10, "maxError": 1.0},
            "DFSPH": {"minIterations": 2, "maxIterations": 100, "maxError": 1.0, "maxIterationsV": 100,
                      "maxErrorV": 0.1, "enableDivergenceSolver": True},
        },
        "Materials": [{"id": "Fluid", "density0": 1000, "viscosityMethod": 1,
                       "Standard viscosity": {"viscosity": 1e-3}}],
        "RigidBodies": [{"geometryFile": model, "translation": [0.8, 0.6, 0.3], "scale": [1.6, 1.2, 0.6],
                         "isDynamic": False, "isWall": True, "mapInvert": True, "mapThickness": 0.0,
                         "mapResolution": [32, 24, 12]}],
        # its regular sampling puts particles strictly inside the box at steps of d_p: a box one
        # spacing larger gives n x 2n x n particles at (k + 1/2) d_p, jaxpaint's lattice
        "FluidBlocks": [{"denseMode": 0, "start": [-dp / 2] * 3, "end": [0.5 + dp / 2, 1.0 + dp / 2, 0.5 + dp / 2],
                         "translation": [0.0, 0.0, 0.0], "scale": [1, 1, 1]}],
    }


def run(n: int, steps: int, dt: float, method: int, warmup: int = 3) -> dict:
    import pysplishsplash as sph

    tmp = tempfile.mkdtemp(prefix="jaxpaint-splash-")
    model = os.path.join(tmp, "box.obj")
    with open(model, "w") as fh:
        fh.write(CUBE_OBJ)
    path = os.path.join(tmp, "db3d.json")
    with open(path, "w") as fh:
        json.dump(scene(n, dt, method, model), fh)
    base = sph.Exec.SimulatorBase()
    base.init(["jaxpaint", "--no-gui", "--no-cache", "--output-dir", tmp, path], "jaxpaint-compare")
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
            except Exception as e:  # the binding's neighbour API differs between versions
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


if __name__ == "__main__":
    n, steps, dt, method = int(sys.argv[1]), int(sys.argv[2]), float(sys.argv[3]), int(sys.argv[4])
    res = run(n, steps, dt, method)
    print("JAXPAINT_PEER " + json.dumps(res), flush=True)
