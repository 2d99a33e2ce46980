"""The forward driver: chunks of steps, neighbour re-allocation, loud failure, progress.

:func:`simulate` runs a scene for a number of steps in chunks (one compiled function for any
chunk length). Between chunks it checks the neighbour lists' overflow flag (then grows the
capacity, rebuilds the lists at the chunk's start and re-runs the chunk) and the health
record (then raises :class:`SimulationError` naming the step, the quantity, the number of
particles and a time step that would be stable).

With ``adaptive_dt=True`` the step is chosen at the start of every chunk from the Δt limits
of MODEL.md §6 (CFL, viscous, elastic, diffusion; :func:`dt_bounds`) times a safety factor,
and passed to the compiled chunk as data, so changing it does not recompile. A chunk whose
particles outran the CFL limit of its own step, or that broke a health limit, is re-run
from its start at a smaller step. :attr:`RunResult.dt_log` records every chunk.
"""

from __future__ import annotations

import functools
import math
import time
import warnings
from dataclasses import dataclass, replace

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .config import SimConfig
from .params import Materials
from .scene import Scene, reallocate
from .state import State
from .step import FAILURES, step


DT_SAFETY = 0.5  # Δt = this × the smallest §6 bound
DT_GROWTH = 1.5  # Δt grows by at most this factor from one chunk to the next
DENSITY_TARGET = 0.05  # adaptive runs re-run a chunk whose density error passed this (as bench stability judges)


class SimulationError(RuntimeError):
    """A rollout broke a stability limit; carries the step, quantity and a suggested Δt."""

    def __init__(self, step: int, quantity: str, count: int, dt: float, suggested_dt: float, detail: str = ""):
        self.step, self.quantity, self.count, self.dt, self.suggested_dt = step, quantity, count, dt, suggested_dt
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


@functools.lru_cache(maxsize=32)
def _chunk_fn_dt(cfg: SimConfig):
    def run(params: Materials, state: State, n, dt):
        return jax.lax.fori_loop(0, n, lambda _, s: step(cfg, params, s, dt), state)

    return jax.jit(run)


def compiled_chunk_dt(cfg: SimConfig, params: Materials, state: State):
    """Like :func:`compiled_chunk`, but the runner takes the time step as a traced argument:
    ``fn(params, state, n, dt)``. One compilation serves every Δt."""
    key = ("dt", cfg, _signature(params), _signature(state))
    if key in _COMPILED:
        return _COMPILED[key], 0.0
    t = time.perf_counter()
    fn = _chunk_fn_dt(cfg).lower(params, state, 1, np.asarray(cfg.dt, state.fluid.x.dtype)).compile()
    if len(_COMPILED) > 32:
        _COMPILED.clear()
    _COMPILED[key] = fn
    return fn, time.perf_counter() - t


KAPPA_MAX = 3.0  # largest normalised curvature κ̂ of Eq. (8), as paint_scenes sizes the diffusion sub-steps


def dt_bounds(scene: Scene, max_speed: float, chunk_time: float = 0.0) -> dict[str, float]:
    """The Δt limits of MODEL.md §6 for ``scene`` (s; ``inf`` where one does not apply).

    ``cfl`` is 0.4 d_p / v with v = ``max_speed`` + |g| · ``chunk_time`` (the speed gravity
    alone adds over a chunk); ``viscous`` only for explicit viscosity; ``elastic`` only when
    the elastic stage is compiled; ``diffusion`` is 0.1 h² / (ω_D (1 + c_κ κ̂_max)) per
    diffusion sub-step, so it limits Δt / ``cfg.diffusion_substeps``.
    """
    cfg, p = scene.cfg, scene.params
    feats = cfg.features
    mu = float(np.max(np.asarray(p.viscosity))) if feats.viscosity == "explicit" else 0.0
    me = float(np.max(np.asarray(p.elasticity))) if feats.elastic else 0.0
    rho0 = float(np.min(np.asarray(p.rest_density)))
    wd = 0.0
    if feats.diffusion and feats.n_pigments > 0:
        wd = float(np.max(np.asarray(p.diffusivity_weight))) * (1.0 + cfg.curvature_coeff * KAPPA_MAX)
    g = float(np.linalg.norm(cfg.gravity))
    b = cfg.stable_dt_bounds(mu, me, rho0, max(float(max_speed), 0.0) + g * chunk_time, wd)
    b["diffusion"] *= cfg.diffusion_substeps
    return b


def diffusion_substeps_needed(scene: Scene) -> int:
    """Diffusion sub-steps that keep each explicit sub-step of Eq. (7) within its MODEL.md §4
    bound, 0.1 h² / (ω_D (1 + c_κ κ̂_max)), at the scene's *current* parameters and Δt (1 when the
    diffusion stage is off). Presets size the count when they are built; a larger ω_D set later
    (``params.set``, ``--set``) needs more."""
    cfg = scene.cfg
    if not (cfg.features.diffusion and cfg.features.n_pigments > 0):
        return 1
    single = dt_bounds(scene, 0.0)["diffusion"] / cfg.diffusion_substeps
    ratio = cfg.dt / single  # (the parameters are float32: forgive their last-digit rounding)
    return max(1, int(math.ceil(ratio * (1 - 1e-6)))) if math.isfinite(single) else 1


def _cfl_over_chunk(cfg: SimConfig, v: float, n: int) -> float:
    """Largest Δt with Δt (v + |g| n Δt) ≤ 0.4 d_p: the CFL limit holding to the end of an
    ``n``-step chunk that gravity alone accelerates (s; ``inf`` with no speed and no gravity)."""
    g = float(np.linalg.norm(cfg.gravity)) * n
    c = 0.4 * cfg.spacing
    if g <= 0:
        return c / v if v > 0 else math.inf
    return 2.0 * c / (v + math.sqrt(v * v + 4.0 * g * c))


def suggested_dt(scene: Scene, state: State, dt: float | None = None) -> float:
    """Half the smallest MODEL.md §6 bound at the state's speeds (s)."""
    p = scene.params
    cfg = scene.cfg
    v = np.asarray(state.fluid.v)
    vmax = float(np.nanmax(np.linalg.norm(np.where(np.isfinite(v), v, 0), axis=-1), initial=0.0))
    vmax = max(vmax, float(state.health.max_speed), math.sqrt(2 * 9.81 * cfg.spacing))
    rho0 = float(np.min(np.asarray(p.rest_density)))
    bounds = cfg.stable_dt_bounds(float(np.max(np.asarray(p.viscosity))), float(np.max(np.asarray(p.elasticity))),
                                  rho0, vmax, float(np.max(np.asarray(p.diffusivity_weight))) * 4.0)
    return 0.5 * min(min(bounds.values()), cfg.dt if dt is None else dt)


def check_health(scene: Scene, state: State, dt: float | None = None) -> None:
    """Raise :class:`SimulationError` if ``state.health`` recorded a broken limit (``dt``: the
    step that was run, default ``cfg.dt``)."""
    h = state.health
    bad = int(h.bad_step)
    if bad >= 0:
        code = int(h.bad_code)
        dt = scene.cfg.dt if dt is None else dt
        raise SimulationError(bad, FAILURES.get(code, f"failure code {code}"), int(h.bad_count), dt,
                              suggested_dt(scene, state, dt))


def _grow(scene: Scene, state: State, overflowed: State, realloc: int, max_reallocations: int):
    """The scene re-allocated to ``overflowed``'s neighbour counts, and the re-allocation count;
    an error once it passes ``max_reallocations``."""
    realloc += 1
    if realloc > max_reallocations:
        raise RuntimeError("neighbour lists keep overflowing after re-allocation; the scene is "
                           "probably collapsing (particles clustering)")
    return reallocate(scene, state, overflowed), realloc


def simulate(scene: Scene, steps: int | None = None, *, chunk: int = 50, frames: int = 0, progress: bool = False,
             max_reallocations: int = 8, adaptive_dt: bool = False, t_end: float | None = None,
             dt_safety: float = DT_SAFETY, dt_max: float | None = None, max_retries: int = 8,
             density_target: float = DENSITY_TARGET) -> RunResult:
    """Run ``steps`` steps of ``scene`` (forward only, adaptive PCISPH allowed).

    ``frames = F`` records fluid positions at F instants evenly spaced over the run, the first
    at t = 0 and the last at the end. The returned scene holds the final state and the
    (possibly grown) configuration.

    ``adaptive_dt=True`` runs for the simulated time ``t_end`` (default ``steps * cfg.dt``)
    with Δt chosen per chunk of at most ``chunk`` steps: ``dt_safety`` × the smallest bound of
    :func:`dt_bounds` (the CFL bound at the chunk's starting speed plus what gravity adds
    over the chunk), at most ``DT_GROWTH`` × the previous chunk's step and ``dt_max``. A
    chunk whose largest speed broke the CFL bound of its step (Δt v > 0.4 d_p), whose density
    error passed ``density_target`` (PCISPH did not hold incompressibility at that step) or
    that broke a health limit, is re-run from its start at half the step (at most ``max_retries`` times
    in a row, then the :class:`SimulationError` is raised). ``RunResult.dt_log`` holds, per
    accepted chunk: ``t`` (start, s), ``steps``, ``dt``, ``limit`` (the bound that set Δt:
    ``cfl``, ``viscous``, ``elastic``, ``diffusion``, ``growth``, ``dt_max``, ``retry`` or
    ``landing``, the last when a chunk is shortened to end on a frame or ``t_end``),
    ``bounds`` (the four §6 limits at the chunk's start, s), ``v_start`` and ``v_max`` (the
    largest speed during the chunk, m/s), ``density_error`` (largest during the chunk),
    ``retries``.
    """
    if adaptive_dt:
        return _simulate_adaptive(scene, steps, t_end, chunk, frames, progress, max_reallocations, dt_safety,
                                  dt_max, max_retries, density_target)
    if t_end is not None:
        raise ValueError("t_end is for adaptive_dt=True; a fixed step runs a number of steps")
    if steps is None:
        raise ValueError("give the number of steps")
    if steps < 0:
        raise ValueError(f"steps must be >= 0, got {steps}")
    if frames < 0 or frames == 1:
        raise ValueError(f"frames must be 0 or >= 2, got {frames}")
    if chunk < 1:
        raise ValueError(f"chunk must be >= 1, got {chunk}")
    need = diffusion_substeps_needed(scene)
    if need > scene.cfg.diffusion_substeps:  # parameters changed since the scene was built
        warnings.warn(f"{scene.name}: the diffusivity needs {need} diffusion sub-steps per step at dt = "
                      f"{scene.cfg.dt:.3g} s (the scene had {scene.cfg.diffusion_substeps}); running with {need}",
                      stacklevel=2)
        scene = replace(scene, cfg=replace(scene.cfg, diffusion_substeps=need))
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
                scene, realloc = _grow(scene, state, new, realloc, max_reallocations)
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
                     reallocations=realloc, steps=steps)


def _finite_or_inf(v: float):
    return float(v) if math.isfinite(v) else None


def _speed(state: State) -> float:
    v = np.asarray(state.fluid.v, np.float64)
    if v.size == 0:
        return 0.0
    s = np.linalg.norm(np.where(np.isfinite(v), v, 0.0), axis=-1)
    return float(s.max())


def _reset_maxima(state: State) -> State:
    h = state.health
    return eqx.tree_at(lambda s: (s.health.max_speed, s.health.max_density_error), state,
                       (h.max_speed * 0, h.max_density_error * 0))


def _simulate_adaptive(scene: Scene, steps, t_end, chunk, frames, progress, max_reallocations, safety, dt_max,
                       max_retries, density_target) -> RunResult:
    if t_end is None:
        if steps is None:
            raise ValueError("adaptive_dt needs t_end (s) or steps (run for steps * cfg.dt)")
        if steps < 0:
            raise ValueError(f"steps must be >= 0, got {steps}")
        t_end = steps * scene.cfg.dt
    if not (math.isfinite(t_end) and t_end >= 0):
        raise ValueError(f"t_end must be a non-negative number of seconds, got {t_end}")
    if frames < 0 or frames == 1:
        raise ValueError(f"frames must be 0 or >= 2, got {frames}")
    if chunk < 1:
        raise ValueError(f"chunk must be >= 1, got {chunk}")
    if not (0 < safety <= 1):
        raise ValueError(f"dt_safety must be in (0, 1], got {safety}")
    if dt_max is not None and not (dt_max > 0 and math.isfinite(dt_max)):
        raise ValueError(f"dt_max must be a positive number of seconds, got {dt_max}")
    stops = [t_end * i / (frames - 1) for i in range(frames)] if frames else [0.0, t_end]
    stops[-1] = t_end
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=t_end, unit="s", desc=scene.name, dynamic_ncols=True,
                   bar_format="{l_bar}{bar}| {n:.3g}/{total:.3g} s [{elapsed}<{remaining}{postfix}]")
    fx, ft, log = [], [], []
    compile_s, realloc, n_steps = 0.0, 0, 0
    t0 = time.perf_counter()
    state = scene.state
    if frames:
        fx.append(np.asarray(state.fluid.x))
        ft.append(float(state.time))
    dtype = state.fluid.x.dtype
    c = 0.4 * scene.cfg.spacing
    t, dt_prev = 0.0, None
    run_v, run_rho = state.health.max_speed, state.health.max_density_error
    for stop in stops[1:]:
        while t < stop * (1 - 1e-12) and stop - t > 1e-15:
            v0 = _speed(state)
            bounds = dt_bounds(scene, v0)
            bounds["cfl"] = _cfl_over_chunk(scene.cfg, v0, chunk)
            cand = {k: safety * v for k, v in bounds.items()}
            if dt_prev is not None:
                cand["growth"] = DT_GROWTH * dt_prev
            if dt_max is not None:
                cand["dt_max"] = dt_max
            limit = min(cand, key=cand.get)
            dt = cand[limit]
            if not math.isfinite(dt):
                dt, limit = scene.cfg.dt, "dt_max"
            retries = 0
            while True:
                n = max(1, min(chunk, int(math.ceil((stop - t) / dt * (1 - 1e-9)))))
                if n * dt >= stop - t:  # land exactly on the frame / the end
                    dt_run = (stop - t) / n
                    lim = limit if dt_run >= 0.999 * dt else "landing"
                else:
                    dt_run, lim = dt, limit
                start = _reset_maxima(state)
                fn, dc = compiled_chunk_dt(scene.cfg, scene.params, start)
                compile_s += dc
                new = fn(scene.params, start, n, np.asarray(dt_run, dtype))
                if bool(new.fluid_nbrs.overflow) or bool(new.boundary_nbrs.overflow):
                    if int(new.health.bad_step) < 0:  # a healthy chunk that outgrew its lists: grow, re-run
                        scene, realloc = _grow(scene, state, new, realloc, max_reallocations)
                        state = scene.state
                        continue
                vmax = float(new.health.max_speed)
                rho_err = float(new.health.max_density_error)
                bad = int(new.health.bad_step) >= 0
                if not bad and vmax * dt_run <= c and rho_err <= density_target:
                    break
                retries += 1
                if retries > max_retries or dt_run < 1e-12:
                    check_health(scene, new, dt_run)  # raises where a limit broke
                    _give_up(scene, new, dt_run, vmax, rho_err, density_target, retries - 1)
                dt = 0.5 * dt_run if bad or not math.isfinite(vmax) else min(0.5 * dt_run, safety * c / vmax)
                limit = "retry"
            run_v = jnp.maximum(run_v, new.health.max_speed)
            run_rho = jnp.maximum(run_rho, new.health.max_density_error)
            state = eqx.tree_at(lambda s: (s.health.max_speed, s.health.max_density_error), new, (run_v, run_rho))
            log.append({"t": t, "steps": n, "dt": dt_run, "limit": lim,
                        "bounds": {k: _finite_or_inf(v) for k, v in bounds.items()}, "v_start": v0,
                        "v_max": vmax, "density_error": rho_err, "retries": retries})
            t += n * dt_run
            n_steps += n
            dt_prev = dt_run if lim != "landing" else max(dt_run, dt_prev or 0.0)
            if bar is not None:
                bar.update(n * dt_run)
                bar.set_postfix(dt=f"{dt_run:.3g}s", refresh=False)
        t = stop
        if frames:
            fx.append(np.asarray(state.fluid.x))
            ft.append(float(state.time))
    if bar is not None:
        bar.close()
    jax.block_until_ready(state)
    wall = time.perf_counter() - t0 - compile_s
    scene = scene.with_state(state)
    return RunResult(scene=scene, frames_t=np.asarray(ft) if frames else None,
                     frames_x=np.stack(fx) if frames else None, wall_s=wall, compile_s=compile_s,
                     reallocations=realloc, steps=n_steps, dt_log=log)


def _give_up(scene: Scene, new: State, dt: float, vmax: float, rho_err: float, target: float, tries: int):
    """Raise the adaptive driver's :class:`SimulationError`: no step tried kept the chunk within
    the density target or the CFL limit (counts from the chunk's last state)."""
    f = new.fluid
    c = 0.4 * scene.cfg.spacing
    if rho_err > target:
        rho0 = np.asarray(scene.params.rest_density)[np.asarray(f.material)]
        comp = np.maximum(np.asarray(f.rho) - rho0, 0.0) / rho0 * (1.0 - np.asarray(f.absorbed))
        count = int(np.sum(comp > target))
        what = f"density error {rho_err:.3g} above the adaptive target {target:g}"
        suggest = 0.5 * dt
    else:
        count = int(np.sum(np.linalg.norm(np.asarray(f.v), axis=-1) * dt > c))
        what = f"speed {vmax:.3g} m/s past the CFL limit 0.4 d_p / dt"
        suggest = 0.5 * c / max(vmax, 1e-30)
    raise SimulationError(int(new.step), f"{what} at every step tried ({tries} smaller steps)", max(count, 1), dt,
                          suggest)


def dt_summary(log: list[dict], safety: float = DT_SAFETY) -> dict:
    """The ``"adaptive_dt"`` entry of summary.json: min / max / time-weighted mean Δt, how
    many chunks each bound limited, and the per-chunk log."""
    if not log:
        return {"chunks": 0, "steps": 0, "safety": safety, "log": []}
    dts = np.array([r["dt"] for r in log])
    n = np.array([r["steps"] for r in log])
    limited: dict[str, int] = {}
    for r in log:
        limited[r["limit"]] = limited.get(r["limit"], 0) + 1
    return {"chunks": len(log), "steps": int(n.sum()), "safety": safety, "dt_min": float(dts.min()),
            "dt_max": float(dts.max()), "dt_mean": float((dts * n).sum() / n.sum()),
            "limited_by": limited, "retries": int(sum(r["retries"] for r in log)), "log": log}
