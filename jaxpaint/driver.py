"""The forward driver: chunks of steps, neighbour re-allocation, loud failure, progress.

:func:`simulate` runs a scene for a number of steps in chunks (one compiled function for any
chunk length). Between chunks it checks the neighbour lists' overflow flag (then grows the
capacity, rebuilds the lists at the chunk's start and re-runs the chunk) and the health
record (then raises :class:`SimulationError` naming the step, the quantity, the number of
particles and a time step that would be stable).
"""

from __future__ import annotations

import functools
import math
import time
from dataclasses import dataclass

import jax
import numpy as np

from .config import SimConfig
from .params import Materials
from .scene import Scene, reallocate
from .state import State
from .step import FAILURES, step


class SimulationError(RuntimeError):
    """A rollout broke a stability limit; carries the step, quantity and a suggested Δt."""

    def __init__(self, step: int, quantity: str, count: int, dt: float, suggested_dt: float, detail: str = ""):
        self.step, self.quantity, self.count, self.dt, self.suggested_dt = step, quantity, count, dt, suggested_dt
        super().__init__(
            f"simulation became unstable at step {step}: {quantity} in {count} particle(s) at dt = {dt:.3g} s. "
            f"Try dt <= {suggested_dt:.3g} s{detail}")


@dataclass
class RunResult:
    scene: Scene  # the scene as run (capacities may have grown); .state is the final state
    frames_t: np.ndarray | None
    frames_x: np.ndarray | None
    wall_s: float
    compile_s: float
    reallocations: int

    @property
    def state(self) -> State:
        return self.scene.state


@functools.lru_cache(maxsize=32)
def _chunk_fn(cfg: SimConfig):
    def run(params: Materials, state: State, n):
        return jax.lax.fori_loop(0, n, lambda _, s: step(cfg, params, s), state)

    return jax.jit(run)


_COMPILED: dict = {}


def _signature(tree):
    leaves, treedef = jax.tree.flatten(tree)
    return treedef, tuple((np.shape(x), np.asarray(x).dtype.str if not hasattr(x, "dtype") else str(x.dtype))
                          for x in leaves)


def compiled_chunk(cfg: SimConfig, params: Materials, state: State):
    """The compiled chunk runner for these shapes, and the seconds spent compiling it now (0 if cached)."""
    key = (cfg, _signature(params), _signature(state))
    if key in _COMPILED:
        return _COMPILED[key], 0.0
    t = time.perf_counter()
    fn = _chunk_fn(cfg).lower(params, state, 1).compile()
    if len(_COMPILED) > 32:
        _COMPILED.clear()
    _COMPILED[key] = fn
    return fn, time.perf_counter() - t


def suggested_dt(scene: Scene, state: State) -> float:
    """Half the smallest MODEL.md §6 bound at the state's speeds (s)."""
    p = scene.params
    cfg = scene.cfg
    v = np.asarray(state.fluid.v)
    vmax = float(np.nanmax(np.linalg.norm(np.where(np.isfinite(v), v, 0), axis=-1), initial=0.0))
    vmax = max(vmax, float(state.health.max_speed), math.sqrt(2 * 9.81 * cfg.spacing))
    rho0 = float(np.min(np.asarray(p.rest_density)))
    bounds = cfg.stable_dt_bounds(float(np.max(np.asarray(p.viscosity))), float(np.max(np.asarray(p.elasticity))),
                                  rho0, vmax, float(np.max(np.asarray(p.diffusivity_weight))) * 4.0)
    return 0.5 * min(min(bounds.values()), cfg.dt)


def check_health(scene: Scene, state: State) -> None:
    """Raise :class:`SimulationError` if ``state.health`` recorded a broken limit."""
    h = state.health
    bad = int(h.bad_step)
    if bad >= 0:
        code = int(h.bad_code)
        raise SimulationError(bad, FAILURES.get(code, f"failure code {code}"), int(h.bad_count), scene.cfg.dt,
                              suggested_dt(scene, state))


def simulate(scene: Scene, steps: int, *, chunk: int = 50, frames: int = 0, progress: bool = False,
             max_reallocations: int = 8) -> RunResult:
    """Run ``steps`` steps of ``scene`` (forward only, adaptive PCISPH allowed).

    ``frames = F`` records fluid positions at F instants evenly spaced over the run, the first
    at t = 0 and the last at the end. The returned scene holds the final state and the
    (possibly grown) configuration.
    """
    if steps < 0:
        raise ValueError(f"steps must be >= 0, got {steps}")
    if frames < 0 or frames == 1:
        raise ValueError(f"frames must be 0 or >= 2, got {frames}")
    if chunk < 1:
        raise ValueError(f"chunk must be >= 1, got {chunk}")
    stops = set(range(0, steps, chunk)) | {steps}
    frame_steps = []
    if frames:
        frame_steps = [int(round(i * steps / (frames - 1))) for i in range(frames)]
        stops |= set(frame_steps)
    stops = sorted(stops)
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=steps, unit="step", desc=scene.name, dynamic_ncols=True)
    fx, ft = [], []
    compile_s = 0.0
    realloc = 0
    t0 = time.perf_counter()
    state = scene.state

    def record(s: State):
        fx.append(np.asarray(s.fluid.x))
        ft.append(float(s.time))

    if frames and frame_steps[0] == 0:
        record(state)
    done = 0
    for target in stops[1:]:
        n = target - done
        while True:
            fn, dc = compiled_chunk(scene.cfg, scene.params, state)
            compile_s += dc
            new = fn(scene.params, state, n)
            if bool(new.fluid_nbrs.overflow) or bool(new.boundary_nbrs.overflow):
                realloc += 1
                if realloc > max_reallocations:
                    raise RuntimeError("neighbour lists keep overflowing after re-allocation; the scene is "
                                       "probably collapsing (particles clustering)")
                scene = reallocate(scene, state, new)
                state = scene.state
                continue
            break
        check_health(scene, new)
        state = new
        done = target
        if frames and done in frame_steps:
            record(state)
        if bar is not None:
            bar.update(n)
            bar.set_postfix(t=f"{float(state.time):.3g}s", refresh=False)
    if bar is not None:
        bar.close()
    jax.block_until_ready(state)
    wall = time.perf_counter() - t0 - compile_s
    scene = scene.with_state(state)
    return RunResult(scene=scene, frames_t=np.asarray(ft) if frames else None,
                     frames_x=np.stack(fx) if frames else None, wall_s=wall, compile_s=compile_s,
                     reallocations=realloc)
