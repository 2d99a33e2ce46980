"""Time-step limits (docs/model.md §6) and the step-size controllers of the driver, in one place.

The limits are the CFL bound of the integration plus each compiled stage's own bound
(:meth:`jaxpaint.physics.Stage.dt_bounds`: viscous, elastic, diffusion). The adaptive controller,
the blow-up message's suggested Δt (:func:`suggested_dt`), the diffusion sub-step count and
``bench stability`` all read :func:`dt_bounds`, so they cannot disagree.

Controllers (as diffrax keeps step-size controllers apart from solvers) decide each chunk's
Δt and length and judge the chunk that ran: :class:`FixedStep` runs ``cfg.dt`` and raises on a
broken limit; :class:`AdaptiveStep` picks Δt from the bounds at the current largest speed (and
the previous chunk's density error) and re-runs a chunk that broke the CFL limit of its own step,
the density target or a health limit at a smaller step. Δt is always passed to the compiled
chunk as data.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np

from .config import SimConfig
from .params import Materials
from .physics import stages_for
from .physics.diffusion import Diffusion, substep_bound, substeps_for

CFL_NUMBER = 0.4  # Δt v ≤ this × d_p (§6)
BOUND_NAMES = ("cfl", "viscous", "elastic", "diffusion")
DT_SAFETY = 0.5  # Δt ≤ this × each §6 bound (at the chunk's starting speed)
DT_GROWTH = 1.5  # Δt grows by at most this factor from one chunk to the next
DENSITY_TARGET = 0.05  # adaptive runs re-run a chunk whose density error passed this (as bench stability judges)


def gravity_norm(cfg: SimConfig) -> float:
    """|g| (m/s²)."""
    return float(np.linalg.norm(cfg.gravity))


def cfl_bound(cfg: SimConfig, max_speed: float) -> float:
    """0.4 d_p / v (s; ``inf`` at rest)."""
    return CFL_NUMBER * cfg.spacing / max_speed if max_speed > 0 else math.inf


def dt_bounds(cfg: SimConfig, params: Materials, max_speed: float = 0.0) -> dict[str, float]:
    """The Δt limits of docs/model.md §6 (s; ``inf`` where one does not apply): ``cfl`` =
    0.4 d_p / v at the particle speed v = ``max_speed`` (m/s), and the bounds of the compiled
    stages (:meth:`~jaxpaint.physics.Stage.dt_bounds`: ``viscous`` for explicit viscosity,
    ``elastic``, ``diffusion`` = the sub-step bound 0.1 h²/(ω_D (1 + c_κ κ̂_max)) times
    ``cfg.diffusion_substeps``, and any a stage adds)."""
    out = dict.fromkeys(BOUND_NAMES, math.inf)
    out["cfl"] = cfl_bound(cfg, max(float(max_speed), 0.0))
    for stage in stages_for(cfg):
        for name, value in stage.dt_bounds(cfg, params).items():
            out[name] = min(out.get(name, math.inf), value)
    return out


def diffusion_substeps_needed(cfg: SimConfig, params: Materials, dt: float | None = None) -> int:
    """Diffusion sub-steps that keep each explicit sub-step of Eq. (7) within its §4 bound at the
    parameters ``params`` and step ``dt`` (default ``cfg.dt``); 1 when the stage is not compiled.
    Presets size the count when they are built; a larger ω_D set later needs more."""
    if not Diffusion.needed(cfg):
        return 1
    bound = substep_bound(cfg.support, float(np.max(np.asarray(params.diffusivity_weight))), cfg.curvature_coeff,
                          cfg.curvature_max)
    return substeps_for(cfg.dt if dt is None else dt, bound)


def state_speed(state) -> float:
    """Largest finite particle speed of ``state`` (m/s)."""
    v = np.asarray(state.fluid.v, np.float64)
    if v.size == 0:
        return 0.0
    return float(np.linalg.norm(np.where(np.isfinite(v), v, 0.0), axis=-1).max())


def suggested_dt(cfg: SimConfig, params: Materials, state, dt: float | None = None) -> float:
    """Half the smallest §6 bound (:func:`dt_bounds`) at the largest speed the state reached
    (at least the free-fall speed over one spacing), and at most half the step that ran (s)."""
    vmax = max(state_speed(state), float(state.health.max_speed), math.sqrt(2 * gravity_norm(cfg) * cfg.spacing))
    bounds = dt_bounds(cfg, params, vmax)
    return 0.5 * min(min(bounds.values()), cfg.dt if dt is None else dt)


class Chunk(NamedTuple):
    """A controller's plan for the next chunk: ``steps`` steps of ``dt`` (s), the bound that set
    Δt (``limit``) and the §6 bounds at the chunk's start."""

    steps: int
    dt: float
    limit: str
    bounds: dict | None = None


@dataclass
class FixedStep:
    """Δt = ``cfg.dt``, chunks of at most ``chunk`` steps; progress counts steps; a chunk that broke a
    limit raises :class:`~jaxpaint.driver.SimulationError`."""

    chunk: int = 50
    unit = "step"

    def progress(self, steps: int, t: float) -> float:
        return steps

    def plan(self, scene, state, remaining: float) -> Chunk:
        return Chunk(int(min(self.chunk, round(remaining))), scene.cfg.dt, "fixed")

    def judge(self, scene, new, chunk: Chunk, remaining: float) -> Chunk | None:
        from .driver import check_health

        check_health(scene, new, chunk.dt)
        return None

    def accepted(self, new, chunk: Chunk, t: float) -> None:
        pass


@dataclass
class AdaptiveStep:
    """Δt per chunk of at most ``chunk`` steps (docs/model.md §6, Eq. 15).

    **Plan.** Δt is the smallest of: ``safety`` × each bound of :func:`dt_bounds` at the largest
    particle speed v of the chunk's start state (CFL 0.4 d_p / v, no free-fall term, and every
    compiled stage's own bound); ``DT_GROWTH`` × the previous step (``growth``); the density
    controller Δt_prev · 0.8 √(``density_target`` / e_prev) of the previous chunk's density error
    e_prev (``density``: Δt stops changing where e_prev = 0.64 × the target, whatever the power
    p of e ∝ Δt^p; the square root is p = 2, measured p ≈ 1.15–1.3 on the 2D stroke);
    ``dt_max``; and, for the first chunk, the scene's own ``cfg.dt`` (``start``). The chunk is
    shortened (``max_steps``) where the previous chunk's growth rate of the largest speed
    a = (v_max − v_start) / T would take v to 0.4 d_p / Δt before its end; the last chunk
    before a stop is shortened to land on it (``landing``).

    **Judge.** A chunk whose largest speed (``Health.max_speed``, measured at every step) broke
    the CFL bound of its own step (v_max Δt > 0.4 d_p), whose density error passed
    ``density_target``, or that broke a health limit, is re-run from its start (``retry``) at
    min(Δt / 2, ``safety`` · 0.4 d_p / v_max) (Δt / 2 after a density or health failure), at most
    ``max_retries`` times in a row, then it raises. So the CFL limit holds over every accepted
    chunk, not only at its start. Δt is passed to the compiled chunk as data: no recompilation.
    Progress counts simulated seconds; :attr:`log` holds one record per accepted chunk (its
    ``rejected`` list: the tries re-run before it, each with ``dt``, ``steps``, ``v_max``,
    ``density_error`` and ``health``, whether a health limit broke).
    """

    chunk: int = 50
    safety: float = DT_SAFETY
    dt_max: float | None = None
    max_retries: int = 8
    density_target: float = DENSITY_TARGET
    log: list = field(default_factory=list)
    unit = "s"
    _prev: float | None = None
    _prev_error: float = 0.0
    _accel: float = 0.0
    _retries: int = 0
    _rejected: list = field(default_factory=list)
    _v0: float = 0.0

    def __post_init__(self):
        if self.chunk < 1:
            raise ValueError(f"chunk must be >= 1, got {self.chunk}")
        if not (0 < self.safety <= 1):
            raise ValueError(f"dt_safety must be in (0, 1], got {self.safety}")
        if self.dt_max is not None and not (self.dt_max > 0 and math.isfinite(self.dt_max)):
            raise ValueError(f"dt_max must be a positive number of seconds, got {self.dt_max}")

    def progress(self, steps: int, t: float) -> float:
        return t

    def _max_steps(self, cfg: SimConfig, dt: float) -> int:
        """Steps before the largest speed, growing at the last chunk's rate, reaches 0.4 d_p / Δt."""
        if self._accel <= 0:
            return self.chunk
        room = CFL_NUMBER * cfg.spacing / dt - self._v0
        return max(1, min(self.chunk, int(room / (self._accel * dt))))

    def _fit(self, dt: float, limit: str, remaining: float, bounds, max_steps: int | None = None) -> Chunk:
        cap = self.chunk if max_steps is None else max_steps
        n = max(1, min(cap, math.ceil(remaining / dt * (1 - 1e-9))))
        if n * dt >= remaining:  # land exactly on the frame / the end
            dt_run = remaining / n
            return Chunk(n, dt_run, limit if dt_run >= 0.999 * dt else "landing", bounds)
        return Chunk(n, dt, limit, bounds)

    def plan(self, scene, state, remaining: float) -> Chunk:
        cfg = scene.cfg
        self._v0 = v0 = state_speed(state)
        self._retries, self._rejected = 0, []
        bounds = dt_bounds(cfg, scene.params, v0)
        cand = {k: self.safety * v for k, v in bounds.items()}
        if self._prev is None:
            cand["start"] = cfg.dt
        else:
            cand["growth"] = DT_GROWTH * self._prev
            if self._prev_error > 0:
                cand["density"] = self._prev * 0.8 * math.sqrt(self.density_target / self._prev_error)
        if self.dt_max is not None:
            cand["dt_max"] = self.dt_max
        limit = min(cand, key=cand.get)
        dt = cand[limit]
        return self._fit(dt, limit, remaining, bounds, self._max_steps(cfg, dt))

    def judge(self, scene, new, chunk: Chunk, remaining: float) -> Chunk | None:
        from .driver import check_health, give_up

        vmax = float(new.health.max_speed)
        rho_err = float(new.health.max_density_error)
        bad = int(new.health.bad_step) >= 0
        c = CFL_NUMBER * scene.cfg.spacing
        if not bad and vmax * chunk.dt <= c and rho_err <= self.density_target:
            return None
        self._retries += 1
        self._rejected.append({"dt": chunk.dt, "steps": chunk.steps, "v_max": vmax, "density_error": rho_err,
                               "health": bad})
        if self._retries > self.max_retries or chunk.dt < 1e-12:
            check_health(scene, new, chunk.dt)  # raises where a limit broke
            give_up(scene, new, chunk.dt, vmax, rho_err, self.density_target, self._retries - 1)
        speed_only = not bad and math.isfinite(vmax) and rho_err <= self.density_target
        dt = min(0.5 * chunk.dt, self.safety * c / vmax) if speed_only else 0.5 * chunk.dt
        return self._fit(dt, "retry", remaining, chunk.bounds, chunk.steps)

    def accepted(self, new, chunk: Chunk, t: float) -> None:
        v_max = float(new.health.max_speed)
        err = float(new.health.max_density_error)
        self.log.append({"t": t, "steps": chunk.steps, "dt": chunk.dt, "limit": chunk.limit,
                         "bounds": {k: (float(v) if math.isfinite(v) else None) for k, v in chunk.bounds.items()},
                         "v_start": self._v0, "v_max": v_max, "density_error": err, "retries": self._retries,
                         "rejected": self._rejected})
        if chunk.limit != "landing" or self._prev is None:  # a step shortened to land does not set the growth
            self._prev, self._prev_error = chunk.dt, err
        self._accel = max(v_max - self._v0, 0.0) / (chunk.steps * chunk.dt)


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
