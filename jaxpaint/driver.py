"""The forward driver: one run loop of chunks, neighbour re-allocation, loud failure, progress.

:func:`run_chunk` runs one chunk of steps (one compiled function for any chunk length and Δt,
the step passed as data) and, when a neighbour list overflowed, grows the capacities, rebuilds
the lists at the chunk's start and re-runs it. :func:`run` drives a scene to a list of stops
with a step-size controller (:mod:`jaxpaint.timestep`: :class:`~jaxpaint.timestep.FixedStep`
or :class:`~jaxpaint.timestep.AdaptiveStep`), which plans each chunk and judges it (accept,
re-run at a smaller step, or raise :class:`SimulationError` naming the step, the quantity, the
number of particles and a time step that would be stable). :func:`simulate` is the public
front: fixed steps or ``adaptive_dt=True``, frames, a progress bar. Every forward caller
(benchmarks, batches, fits sizing their lists) runs through :func:`run_chunk` or :func:`run`.
"""

from __future__ import annotations

import functools
import math
import time
import warnings
from dataclasses import dataclass, replace

import equinox as eqx
import jax
import numpy as np

from .config import SimConfig
from .failure import Failure, describe
from .locality import reorder, restore
from .params import Materials
from .scene import Scene, reallocate
from .state import State
from .step import rollout, step
from .timestep import (DENSITY_TARGET, DT_GROWTH, DT_SAFETY, CFL_NUMBER, AdaptiveStep, Chunk, FixedStep,  # noqa: F401
                       diffusion_substeps_needed, dt_bounds, dt_summary, suggested_dt)


class SimulationError(RuntimeError):
    """A rollout broke a stability limit; carries the step, quantity, failure code and a suggested Δt."""

    def __init__(self, step: int, quantity: str, count: int, dt: float, suggested_dt: float, detail: str = "",
                 failure: Failure | None = None):
        self.step, self.quantity, self.count, self.dt, self.suggested_dt = step, quantity, count, dt, suggested_dt
        self.failure = failure
        super().__init__(
            f"simulation became unstable at step {step}: {quantity} in {count} particle(s) at dt = {dt:.3g} s. "
            f"Try dt <= {suggested_dt:.3g} s{detail}")


@dataclass
class RunResult:
    """What :func:`simulate` returns: the scene as run, frames (times in s, positions in m), wall and compile time (s), re-allocations."""
    scene: Scene  # the scene as run (capacities may have grown); .state is the final state
    frames_t: np.ndarray | None
    frames_x: np.ndarray | None
    wall_s: float
    compile_s: float
    reallocations: int
    steps: int = 0  # steps taken (with ``adaptive_dt`` not known in advance)
    dt_log: list | None = None  # adaptive runs: one dict per accepted chunk (see :func:`simulate`)

    @property
    def state(self) -> State:
        """The final state."""
        return self.scene.state


@functools.lru_cache(maxsize=32)
def _chunk_fn(cfg: SimConfig):
    def run_steps(params: Materials, state: State, n, dt):
        return jax.lax.fori_loop(0, n, lambda _, s: step(cfg, params, s, dt), state)

    return jax.jit(run_steps)


_COMPILED: dict = {}


def _signature(tree):
    leaves, treedef = jax.tree.flatten(tree)
    return treedef, tuple((np.shape(x), np.asarray(x).dtype.str if not hasattr(x, "dtype") else str(x.dtype))
                          for x in leaves)


def compiled_chunk(cfg: SimConfig, params: Materials, state: State):
    """The compiled chunk runner ``fn(params, state, n, dt)`` for these shapes (``n`` steps of
    ``dt`` seconds, both data: one compilation serves every chunk length and Δt), and the seconds
    spent compiling it now (0 if cached). ``cfg.reorder`` is the driver's, not the step's: it is
    set aside, so switching it does not recompile."""
    if cfg.reorder != "none":
        cfg = replace(cfg, reorder="none")
    key = (cfg, _signature(params), _signature(state))
    if key in _COMPILED:
        return _COMPILED[key], 0.0
    t = time.perf_counter()
    fn = _chunk_fn(cfg).lower(params, state, 1, np.asarray(cfg.dt, state.fluid.x.dtype)).compile()
    if len(_COMPILED) > 32:
        _COMPILED.clear()
    _COMPILED[key] = fn
    return fn, time.perf_counter() - t


def check_health(scene: Scene, state: State, dt: float | None = None) -> None:
    """Raise :class:`SimulationError` if ``state.health`` recorded a broken limit (``dt``: the
    step that was run, default ``cfg.dt``); the suggested Δt is :func:`~jaxpaint.timestep.suggested_dt`."""
    h = state.health
    bad = int(h.bad_step)
    if bad >= 0:
        code = int(h.bad_code)
        dt = scene.cfg.dt if dt is None else dt
        failure = Failure(code) if code in set(Failure) else None
        raise SimulationError(bad, describe(code), int(h.bad_count), dt,
                              suggested_dt(scene.cfg, scene.params, state, dt), failure=failure)


def overflowed(state: State) -> bool:
    """Whether a neighbour list of ``state`` (or of any element of a batch of states) overflowed."""
    return bool(np.any(np.asarray(state.fluid_nbrs.overflow))) or \
        bool(np.any(np.asarray(state.boundary_nbrs.overflow)))


def largest_counts(states: State) -> State:
    """A batch of states ``[B, ...]`` reduced to the largest neighbour counts over the batch
    (what :func:`jaxpaint.scene.reallocate` reads); a single state is returned as it is."""
    if np.ndim(states.fluid_nbrs.max_count) == 0:
        return states
    return jax.tree.map(lambda a: jax.numpy.max(a, axis=0), states)


def until_fits(scene: Scene, attempt, *, fits=None, grow=None, max_reallocations: int = 8):
    """Run ``attempt(scene) -> (out, states)`` until its neighbour lists fit, growing them between tries.

    The one grow-and-re-run rule of every forward caller (chunks, batches, fits sizing their
    lists). ``fits(scene, states)`` (default: no list overflowed) says whether the run can
    stand; otherwise ``grow(scene, states)`` (default: :func:`jaxpaint.scene.reallocate` to the
    largest counts of ``states``, a batch included) gives the scene to try again. Returns
    ``(scene, out, states, reallocations)``; a ``RuntimeError`` after ``max_reallocations``
    growths that did not fit.
    """
    fits = fits or (lambda sc, st: not overflowed(st))
    grow = grow or (lambda sc, st: reallocate(sc, sc.state, largest_counts(st)))
    for reallocations in range(max_reallocations + 1):
        out, states = attempt(scene)
        if fits(scene, states):
            return scene, out, states, reallocations
        if reallocations < max_reallocations:
            scene = grow(scene, states)
    raise RuntimeError("neighbour lists keep overflowing after re-allocation; the scene is "
                       "probably collapsing (particles clustering)")


@functools.lru_cache(maxsize=16)
def _probe_fn(cfg: SimConfig, steps: int):
    return jax.jit(lambda p, s0: rollout(cfg, p, s0, steps, throw=False)[0])


def sized_for(scene: Scene, steps: int, slack: float = 1.5, params: Materials | None = None) -> Scene:
    """``scene`` with neighbour capacities that a ``steps``-step :func:`~jaxpaint.step.rollout`
    (at ``params``, default the scene's) needs, times ``slack`` for the other parameter values a
    fit or a sweep visits (allocation outside ``jit``, as jax-md's ``partition.allocate``).

    A rollout cannot re-run inside ``jit``: a list that overflows silently drops pairs (so
    ``rollout`` raises unless ``throw=False``), and for a fit the image jumps with the parameters
    (measured on the recovery scene: the paper list overflowed from step 5 and the 100-step loss
    jumped 10× within Δr_c/r_c = 6e-7). Runs through :func:`until_fits`; the returned scene
    records ``lists_sized_for = steps``.
    """
    params = scene.params if params is None else params

    def attempt(sc: Scene):
        return None, _probe_fn(sc.cfg, int(steps))(params, sc.state)

    def fits(sc: Scene, final: State) -> bool:
        ff, fb = final.fluid_nbrs, final.boundary_nbrs
        room = fb.max_targets is None or \
            min(sc.n_fluid, math.ceil(int(fb.max_targets) * slack)) <= sc.cfg.boundary_neighbors.target_capacity
        return not overflowed(final) and math.ceil(int(ff.max_count) * slack) <= sc.cfg.fluid_neighbors.capacity \
            and math.ceil(int(fb.max_count) * slack) <= sc.cfg.boundary_neighbors.capacity and room

    def grow(sc: Scene, final: State) -> Scene:
        ff, fb, cfg = final.fluid_nbrs, final.boundary_nbrs, sc.cfg
        targets = None if fb.max_targets is None else int(math.ceil(int(fb.max_targets) * slack))
        cfg = replace(cfg, fluid_neighbors=cfg.fluid_neighbors.grown(int(math.ceil(int(ff.max_count) * slack)),
                                                                     int(ff.max_row) + 1, factor=1.0),
                      boundary_neighbors=cfg.boundary_neighbors.grown(int(math.ceil(int(fb.max_count) * slack)),
                                                                      int(fb.max_row) + 1, factor=1.0,
                                                                      need_targets=targets, n_targets=sc.n_fluid))
        return reallocate(replace(sc, cfg=cfg), sc.state)

    scene, _, _, _ = until_fits(scene, attempt, fits=fits, grow=grow)
    return replace(scene, lists_sized_for=int(steps))


def _finite(state: State) -> bool:
    f = state.fluid
    return bool(np.all(np.isfinite(np.asarray(f.x)))) and bool(np.all(np.isfinite(np.asarray(f.v))))


@dataclass
class ChunkRun:
    """One chunk as run: the scene (capacities may have grown; ``.state`` is the chunk's start
    with lists that fit), the state after the chunk, compile seconds and re-allocations so far."""
    scene: Scene
    state: State
    compile_s: float
    reallocations: int


def run_chunk(scene: Scene, start: State, steps: int, dt: float | None = None, *, reallocations: int = 0,
              max_reallocations: int = 8) -> ChunkRun:
    """Run ``steps`` steps of ``dt`` (default ``cfg.dt``) from ``start``. Where a neighbour list
    overflowed (and the state is still finite: a blown-up state's counts mean nothing), grow the
    capacities to what the chunk needed, rebuild the lists at ``start`` and run it again
    (:func:`until_fits`; ``reallocations`` growths so far count against ``max_reallocations``)."""
    compile_s = 0.0
    dt = np.asarray(scene.cfg.dt if dt is None else dt, start.fluid.x.dtype)

    def attempt(sc: Scene):
        nonlocal compile_s
        fn, dc = compiled_chunk(sc.cfg, sc.params, sc.state)
        compile_s += dc
        return None, fn(sc.params, sc.state, steps, dt)

    scene, _, new, grew = until_fits(scene.with_state(start), attempt,
                                     fits=lambda sc, st: not overflowed(st) or not _finite(st),
                                     max_reallocations=max_reallocations - reallocations)
    return ChunkRun(scene, new, compile_s, reallocations + grew)


def _reset_maxima(state: State) -> State:
    h = state.health
    return eqx.tree_at(lambda s: (s.health.max_speed, s.health.max_density_error), state,
                       (h.max_speed * 0, h.max_density_error * 0))


def run(scene: Scene, controller, stops, *, record=None, bar=None, max_reallocations: int = 8):
    """Drive ``scene`` through ``stops`` (increasing, in the controller's progress unit: steps for
    :class:`~jaxpaint.timestep.FixedStep`, seconds for :class:`~jaxpaint.timestep.AdaptiveStep`).

    Each chunk is planned by ``controller.plan``, run by :func:`run_chunk` (from a state whose
    speed and density maxima are reset, so the controller judges the chunk alone; the run's maxima
    are kept), judged by ``controller.judge`` (accept, re-plan a smaller step, or raise) and
    reported to ``controller.accepted``. With ``cfg.reorder == "cells"`` the particles are moved to
    Z-order of their cells before every chunk (:func:`jaxpaint.locality.reorder`); ``record`` and
    the returned scene get the states back in the scene's order. ``record(state)`` is called at every stop, ``bar`` (tqdm)
    advances by the progress made. Returns ``(scene, steps, compile_s, reallocations)``; the
    scene holds the final state and the (possibly grown) configuration.
    """
    state = scene.state
    steps, t, compile_s, realloc = 0, 0.0, 0.0, 0
    run_v, run_rho = state.health.max_speed, state.health.max_density_error
    order = None  # with cfg.reorder == "cells": the original index of the particle in each slot

    def original(s: State) -> State:
        return s if order is None else restore(s, order)

    for stop in stops:
        while (remaining := stop - controller.progress(steps, t)) > 1e-12 * max(abs(stop), 1.0):
            if scene.cfg.reorder == "cells":  # Z-order of cells at every chunk boundary (jaxpaint.locality)
                state, order = reorder(scene.cfg.fluid_neighbors.grid, state,
                                       jax.numpy.arange(state.fluid.n, dtype=jax.numpy.int32) if order is None
                                       else order)
            chunk = controller.plan(scene, state, remaining)
            while True:
                done = run_chunk(scene, _reset_maxima(state), chunk.steps, chunk.dt, reallocations=realloc,
                                 max_reallocations=max_reallocations)
                scene, compile_s, realloc = done.scene, compile_s + done.compile_s, done.reallocations
                state = scene.state
                retry = controller.judge(scene, done.state, chunk, remaining)
                if retry is None:
                    break
                chunk = retry
            new = done.state
            run_v = np.maximum(run_v, new.health.max_speed)
            run_rho = np.maximum(run_rho, new.health.max_density_error)
            controller.accepted(new, chunk, t)
            state = eqx.tree_at(lambda s: (s.health.max_speed, s.health.max_density_error), new,
                                (jax.numpy.asarray(run_v), jax.numpy.asarray(run_rho)))
            before = controller.progress(steps, t)
            steps, t = steps + chunk.steps, t + chunk.steps * chunk.dt
            if bar is not None:
                bar.update(controller.progress(steps, t) - before)
                bar.set_postfix(t=f"{float(state.time):.3g}s", dt=f"{chunk.dt:.3g}s", refresh=False)
        if controller.unit == "s":
            t = stop  # (land exactly: the last chunk's steps were fitted to the stop)
        if record is not None:
            record(original(state))
    state = jax.block_until_ready(original(state))
    return scene.with_state(state), steps, compile_s, realloc


def simulate(scene: Scene, steps: int | None = None, *, chunk: int = 50, frames: int = 0, progress: bool = False,
             max_reallocations: int = 8, adaptive_dt: bool = False, t_end: float | None = None,
             dt_safety: float = DT_SAFETY, dt_max: float | None = None, max_retries: int = 8,
             density_target: float = DENSITY_TARGET, on_frame=None) -> RunResult:
    """Run ``steps`` steps of ``scene`` (forward only, adaptive PCISPH allowed).

    ``frames = F`` records fluid positions at F instants evenly spaced over the run, the first
    at t = 0 and the last at the end; ``on_frame(state)``, when given, is called with the whole
    state at each of them (e.g. :class:`jaxpaint.export.FrameExporter`). The returned scene
    holds the final state and the (possibly grown) configuration. A scene whose parameters need more diffusion sub-steps
    than it was built with (:func:`~jaxpaint.timestep.diffusion_substeps_needed`) runs with them, and warns.

    ``adaptive_dt=True`` runs for the simulated time ``t_end`` (default ``steps * cfg.dt``)
    with Δt chosen per chunk of at most ``chunk`` steps by
    :class:`~jaxpaint.timestep.AdaptiveStep` (``dt_safety`` × the smallest bound of
    :func:`~jaxpaint.timestep.dt_bounds` at the current largest speed, growth at most
    ``DT_GROWTH`` per chunk, the density controller, ``dt_max``; chunks re-run smaller when they
    break the CFL bound of their own step, the ``density_target`` or a health limit, at most
    ``max_retries`` times in a row; docs/model.md Eq. 15).
    ``RunResult.dt_log`` holds, per accepted chunk: ``t`` (start, s), ``steps``, ``dt``,
    ``limit`` (what set Δt: ``cfl``, ``viscous``, ``elastic``, ``diffusion`` (or another
    stage's bound), ``start`` (the scene's own Δt, first chunk), ``growth``, ``density``,
    ``dt_max``, ``retry`` or ``landing``, the last when a chunk is shortened to end on a frame or
    ``t_end``), ``bounds`` (the §6 limits at the chunk's start, s), ``v_start`` and ``v_max``
    (the largest speed during the chunk, m/s), ``density_error`` (largest during the chunk),
    ``retries`` and ``rejected`` (the tries re-run before it).
    """
    if frames < 0 or frames == 1:
        raise ValueError(f"frames must be 0 or >= 2, got {frames}")
    if chunk < 1:
        raise ValueError(f"chunk must be >= 1, got {chunk}")
    if adaptive_dt:
        if t_end is None:
            if steps is None:
                raise ValueError("adaptive_dt needs t_end (s) or steps (run for steps * cfg.dt)")
            if steps < 0:
                raise ValueError(f"steps must be >= 0, got {steps}")
            t_end = steps * scene.cfg.dt
        if not (math.isfinite(t_end) and t_end >= 0):
            raise ValueError(f"t_end must be a non-negative number of seconds, got {t_end}")
        controller = AdaptiveStep(chunk=chunk, safety=dt_safety, dt_max=dt_max, max_retries=max_retries,
                                  density_target=density_target)
        total = t_end
        stops = [t_end * i / (frames - 1) for i in range(1, frames)] if frames else [t_end]
        stops[-1] = t_end
    else:
        if t_end is not None:
            raise ValueError("t_end is for adaptive_dt=True; a fixed step runs a number of steps")
        if steps is None:
            raise ValueError("give the number of steps")
        if steps < 0:
            raise ValueError(f"steps must be >= 0, got {steps}")
        need = diffusion_substeps_needed(scene.cfg, scene.params)
        if need > scene.cfg.diffusion_substeps:  # parameters changed since the scene was built
            warnings.warn(f"{scene.name}: the diffusivity needs {need} diffusion sub-steps per step at dt = "
                          f"{scene.cfg.dt:.3g} s (the scene had {scene.cfg.diffusion_substeps}); running with {need}",
                          stacklevel=2)
            scene = replace(scene, cfg=replace(scene.cfg, diffusion_substeps=need))
        controller = FixedStep(chunk=chunk)
        total = steps
        stops = [int(round(i * steps / (frames - 1))) for i in range(1, frames)] if frames else [steps]
    bar = None
    if progress:
        from tqdm.auto import tqdm

        fmt = None if controller.unit == "step" else \
            "{l_bar}{bar}| {n:.3g}/{total:.3g} s [{elapsed}<{remaining}{postfix}]"
        bar = tqdm(total=total, unit=controller.unit, desc=scene.name, dynamic_ncols=True, bar_format=fmt)
    fx, ft = [], []

    def record(s: State):
        fx.append(np.asarray(s.fluid.x))
        ft.append(float(s.time))
        if on_frame is not None:
            on_frame(s)

    t0 = time.perf_counter()
    if frames:
        record(scene.state)
    try:
        scene, n_steps, compile_s, realloc = run(scene, controller, stops, record=record if frames else None,
                                                 bar=bar, max_reallocations=max_reallocations)
    finally:
        if bar is not None:
            bar.close()
    wall = time.perf_counter() - t0 - compile_s
    return RunResult(scene=scene, frames_t=np.asarray(ft) if frames else None,
                     frames_x=np.stack(fx) if frames else None, wall_s=wall, compile_s=compile_s,
                     reallocations=realloc, steps=n_steps, dt_log=controller.log if adaptive_dt else None)


def give_up(scene: Scene, new: State, dt: float, vmax: float, rho_err: float, target: float, tries: int):
    """Raise the adaptive driver's :class:`SimulationError`: no step tried kept the chunk within
    the density target or the CFL limit (counts from the chunk's last state)."""
    f = new.fluid
    c = CFL_NUMBER * scene.cfg.spacing
    if rho_err > target:
        rho0 = np.asarray(scene.params.rest_density)[np.asarray(f.material)]
        comp = np.maximum(np.asarray(f.rho) - rho0, 0.0) / rho0 * (1.0 - np.asarray(f.absorbed))
        count = int(np.sum(comp > target))
        what = f"density error {rho_err:.3g} above the adaptive target {target:g}"
        suggest, failure = 0.5 * dt, Failure.COMPRESSION
    else:
        count = int(np.sum(np.linalg.norm(np.asarray(f.v), axis=-1) * dt > c))
        what = f"speed {vmax:.3g} m/s past the CFL limit 0.4 d_p / dt"
        suggest, failure = 0.5 * c / max(vmax, 1e-30), Failure.SPEED
    raise SimulationError(int(new.step), f"{what} at every step tried ({tries} smaller steps)", max(count, 1), dt,
                          suggest, failure=failure)
