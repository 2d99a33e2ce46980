"""Fitting paint parameters to a target image by gradients through the simulation (issue 5).

The chain (docs/design.md "data flows one way"): bounded log-space vector ``u`` → parameter values
→ ``rollout`` (fixed-count PCISPH, checkpointed per step) → :func:`jaxpaint.render.density_image`
→ :func:`jaxpaint.inverse.losses.image_loss` against the target → gradient → optax update.

- **Parameters in log space within bounds**: value = exp(log lo + (log hi − log lo) σ(u)), so
  every u is valid and the gradient never vanishes at a bound.
- **Optimiser**: Adam with global-norm gradient clipping (optax). A non-finite loss or gradient
  is never applied: the step is rejected, ``u`` kept, the learning rate halved.
- **Multi-start**: several starting points run a few probe iterations; the best continues.
- **Convergence**: ``iterations`` is a budget. Before each step the fit tests its
  :class:`Tolerance` (relative loss change of the last step, length of the last step in u,
  gradient norm) and stops at the first criterion met; a fit that spends the budget first ends
  with ``FitResult.converged = False`` and a :class:`NotConvergedWarning`.
- **Resumable**: ``history.jsonl`` gets one flushed line per iteration and ``checkpoint.npz`` the
  optimiser state (written atomically), so a stopped fit continues exactly where it stopped
  and ends where an uninterrupted one ends.
- **Uncertainty**: Gauss–Newton / Laplace at the optimum: J = ∂r/∂u by forward mode, residual
  variance s² = |r|²/(n − p), Cov_u = s² (JᵀJ)⁻¹, mapped to the parameter values.
- **No unstable value in the search range**: where an explicit stage bounds Δt by a fitted
  parameter (explicit viscosity: Δt ≤ 0.125 ρ0 h²/μ; the diffusion sub-step 0.1 h²/(ω_D (1 + c_κ
  κ̂_max)); the elastic wave 0.4 h/√(μ_e/ρ0); docs/model.md §6), :class:`FitProblem` cuts the
  search range at the value where that bound reaches the scene's Δt (:func:`stability_limits`)
  and says so (:class:`StabilityLimitWarning`). ``jaxpaint fit`` runs implicit viscosity, which
  has no such bound (:mod:`jaxpaint.inverse.fitdir`).
- **Bounds reported**: a fitted value within :data:`AT_BOUND` (relative) of a search bound or
  a stability limit is named in :attr:`FitResult.bound` (e.g. "at the upper search bound 5 Pa s",
  "at the explicit-viscosity stability limit 1.58 Pa s") and warned (:class:`AtBoundWarning`).
"""

from __future__ import annotations

import json
import math
import time
import warnings
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np
import optax

from ..driver import sized_for
from ..params import PARAMS, split_key
from ..render import density_image, density_layers, dried_layers
from ..scene import Scene
from ..step import rollout
from .losses import image_loss, residuals


JACOBIANS = ("ad", "fd")  # how Levenberg–Marquardt takes J: forward mode, or central differences
# units of a film fit's latent deposit geometry (``deposit.NAME``, film_fit.LATENT; shares have none)
LATENT_UNITS = {"thickness": "m", "length": "m", "width": "m", "level": "", "load": "", "streaks": ""}


# prefixes of a film fit's keys that are not a material's parameter: the deposit's latent
# geometry (film_fit.LATENT) and the scan's observation (observation.py: blur, noise)
NON_MATERIAL = ("deposit.", "observation.")


def unit_of(key: str) -> str:
    """The SI unit of a fitted ``MATERIAL.PARAM`` (or ``deposit.NAME``, ``observation.NAME``) key."""
    if key.startswith("deposit."):  # (a joint fit's per-scan key: deposit.NAME@LABEL, joint_fit.SCAN)
        return LATENT_UNITS.get(key.split(".", 1)[1].split("@", 1)[0], "")
    if key.startswith("observation."):
        from .observation import OBSERVATION_UNITS

        return OBSERVATION_UNITS.get(key.split(".", 1)[1], "")
    return PARAMS[split_key(key)[1]].unit


@dataclass(frozen=True)
class ParamSpace:
    """Bounded log-space coordinates for the fitted ``keys`` (``MATERIAL.PARAM``)."""

    keys: tuple[str, ...]
    lower: tuple[float, ...]
    upper: tuple[float, ...]

    @classmethod
    def create(cls, keys: Sequence[str], bounds: dict[str, tuple[float, float]] | None = None,
               around: dict[str, float] | None = None) -> "ParamSpace":
        """Bounds default to [value/100, value·100] around the start values ``around``."""
        bounds = dict(bounds or {})
        around = dict(around or {})
        if not keys:
            raise ValueError("a fit needs at least one parameter")
        lo, hi = [], []
        for k in keys:
            if not k.startswith(NON_MATERIAL):  # (a film fit's deposit geometry or scan observation)
                split_key(k)
            if k in bounds:
                a, b = bounds[k]
            else:
                v = around.get(k)
                if v is None or not v > 0:
                    raise ValueError(f"{k}: give bounds or a positive start value (fitted in log space)")
                a, b = v / 100.0, v * 100.0
            if not (a > 0 and b > a and math.isfinite(b)):
                raise ValueError(f"bounds of {k} must satisfy 0 < lower < upper < inf, got [{a}, {b}]")
            lo.append(float(a))
            hi.append(float(b))
        return cls(tuple(keys), tuple(lo), tuple(hi))

    def values(self, u):
        """Parameter values (SI) from coordinates ``u`` [p]."""
        llo = jnp.log(jnp.asarray(self.lower))
        lhi = jnp.log(jnp.asarray(self.upper))
        return jnp.exp(llo + (lhi - llo) * jax.nn.sigmoid(u))

    def coords(self, values) -> np.ndarray:
        """Inverse of :meth:`values` (values are clipped just inside the bounds)."""
        v = np.asarray(values, np.float64)
        llo, lhi = np.log(self.lower), np.log(self.upper)
        s = (np.log(np.clip(v, np.asarray(self.lower) * (1 + 1e-9), np.asarray(self.upper) * (1 - 1e-9))) - llo) / (lhi - llo)
        return np.log(s / (1 - s))

    def dlogv_du(self, u):
        s = jax.nn.sigmoid(u)
        return (jnp.log(jnp.asarray(self.upper)) - jnp.log(jnp.asarray(self.lower))) * s * (1 - s)


class StabilityLimitWarning(UserWarning):
    """A fit's search range was cut to a stability limit of its scene (:func:`stability_limits`)."""


class AtBoundWarning(UserWarning):
    """A fitted value ended at (within :data:`AT_BOUND` of) a search bound or a stability limit."""


class NotConvergedWarning(UserWarning):
    """A fit spent its iteration budget before any criterion of its :class:`Tolerance` was met:
    its values are where the budget ran out, not an optimum."""


TOLERANCE_KEYS = ("loss", "step", "gradient")


@dataclass(frozen=True)
class Tolerance:
    """When a fit has converged: the first criterion met stops it (a criterion set to 0 is off).

    With L_k the loss at the fit coordinates u_k (dimensionless, the bounded log-space
    coordinates of :class:`ParamSpace`) and Δu_{k−1} = u_k − u_{k−1} the last step taken:

    - ``loss``: relative loss change of the last step, |L_k − L_{k−1}| ≤ loss · |L_{k−1}|
      (default 1e-4);
    - ``step``: the last step's length max_i |Δu_{k−1,i}| ≤ step (default 1e-4: at the default
      bounds [v/100, 100 v] a change of ≤ 2.3e-4 in ln v). For Levenberg–Marquardt an iteration
      that found no improving step counts the last (most damped) trial step it refused, so a fit
      stalled at a minimum stops once no step longer than ``step`` lowers the loss;
    - ``gradient``: |∂L/∂u|₂ at u_k ≤ gradient (loss units per unit u; default 0, off: its
      scale is the loss's, which depends on the target).

    A rejected step (a non-finite loss or gradient) moves nothing and meets no criterion."""

    loss: float = 1e-4
    step: float = 1e-4
    gradient: float = 0.0

    def __post_init__(self):
        for k in TOLERANCE_KEYS:
            v = getattr(self, k)
            if isinstance(v, bool) or not isinstance(v, (int, float, np.floating, np.integer)) \
                    or not (math.isfinite(v) and v >= 0):
                raise ValueError(f"tolerance {k} must be a finite number >= 0 (0 switches it off), got {v!r}")

    @classmethod
    def create(cls, value=None) -> Tolerance:
        """A :class:`Tolerance` from None (the defaults), itself, or a mapping of some of
        ``loss``, ``step``, ``gradient`` (the others at their defaults); an unknown key is a
        ValueError naming it."""
        if value is None:
            return cls()
        if isinstance(value, cls):
            return value
        if not isinstance(value, dict):
            # a ValueError, as every bad fit.toml value (jaxpaint fit reports ValueErrors)
            raise ValueError(f"tolerance must be a table of {', '.join(TOLERANCE_KEYS)}, got {value!r}")  # noqa: TRY004
        unknown = sorted(set(value) - set(TOLERANCE_KEYS))
        if unknown:
            raise ValueError(f"tolerance: unknown key(s) {', '.join(map(repr, unknown))}; "
                             f"known: {', '.join(TOLERANCE_KEYS)}")
        return cls(**value)

    def met(self, history: Sequence[dict], loss: float | None, grad_norm: float | None = None) -> str | None:
        """The criterion met at the current point — its ``loss`` and gradient norm (None where
        not finite or not known) after the iterations of ``history`` (records of
        :func:`iteration_record`) — as "criterion: why", or None."""
        if self.gradient > 0 and grad_norm is not None and grad_norm <= self.gradient:
            return f"gradient: |dL/du| = {grad_norm:.3g} <= {self.gradient:g}"
        if not history:
            return None
        prev = history[-1]
        step, trial = prev.get("step"), prev.get("trial_step")
        if self.step > 0 and step is not None and step <= self.step:
            return f"step: last step max|du| = {step:.3g} <= {self.step:g}"
        if self.step > 0 and step is None and trial is not None and trial <= self.step:
            return f"step: no step longer than max|du| = {trial:.3g} <= {self.step:g} lowers the loss"
        if self.loss > 0 and step is not None and loss is not None and prev.get("loss") is not None:
            rel = abs(loss - prev["loss"]) / max(abs(prev["loss"]), 1e-300)
            if rel <= self.loss:
                return f"loss: relative change {rel:.3g} <= {self.loss:g}"
        return None

    def describe(self) -> str:
        return ", ".join(f"{k} {getattr(self, k):g}" for k in TOLERANCE_KEYS if getattr(self, k) > 0) or "none"


def _last_change(history: Sequence[dict], loss: float | None) -> str:
    """The relative loss change of the last step (for the not-converged message)."""
    if history and loss is not None and history[-1].get("loss") is not None and history[-1].get("step") is not None:
        prev = history[-1]["loss"]
        return f"; the last step changed the loss by {(loss - prev) / max(abs(prev), 1e-300):+.3g} (relative)"
    return ""


def finish(tol: Tolerance, history: Sequence[dict], iterations: int, loss: float | None,
           stop: str | None, interrupted: bool = False, what: str = "fit",
           grad_norm: float | None = None) -> tuple[bool, str]:
    """(converged, stop_reason) of a fit that ends after ``iterations`` with ``loss`` (and
    gradient norm, where known) at its final point: ``stop`` (the criterion met in the loop),
    else the criterion met at the final point, else "budget: …" with a
    :class:`NotConvergedWarning`. An ``interrupted`` fit (``stop_after``) is not converged and
    not warned: it is resumed."""
    if stop is None and not interrupted:
        stop = tol.met(history, loss, grad_norm)
    if stop is not None:
        return True, f"{stop} after {iterations} iterations"
    if interrupted:
        return False, f"interrupted after {iterations} iterations (resume to continue)"
    reason = (f"budget: {iterations} iterations spent before the tolerance ({tol.describe()}) was met"
              + _last_change(history, loss))
    warnings.warn(NotConvergedWarning(f"{what} did not converge: {reason}; raise [fit] iterations or loosen "
                                      "[fit] tolerance"), stacklevel=3)
    return False, reason


# how close (relative to the value) a fitted value must come to a bound to be reported as on it
AT_BOUND = 0.05

# the human names of the §6 time-step bounds a fitted parameter can run into
LIMIT_NAMES = {"viscous": "explicit-viscosity stability limit", "diffusion": "diffusion sub-step stability limit",
               "elastic": "elastic-wave stability limit", "capillary": "capillary stability limit",
               "cohesion": "cohesion stability limit"}


@dataclass(frozen=True)
class StabilityLimit:
    """The value of a fitted parameter (SI) at which a stage's Δt bound (``bound``, the name in
    :func:`jaxpaint.timestep.dt_bounds`) equals the scene's Δt ``dt`` (s); ``side`` "upper" when
    larger values are unstable, "lower" when smaller ones are."""

    value: float
    bound: str
    side: str
    dt: float

    @property
    def name(self) -> str:
        return LIMIT_NAMES.get(self.bound, f"{self.bound} stability limit")


def _stage_bounds(cfg, params) -> dict[str, float]:
    """The compiled stages' Δt bounds (s) at ``params`` (the CFL bound, which depends on the
    speed and not on a parameter, left out)."""
    from ..physics import stages_for

    out: dict[str, float] = {}
    for stage in stages_for(cfg):
        for name, value in stage.dt_bounds(cfg, params).items():
            out[name] = min(out.get(name, math.inf), float(value))
    return out


def stability_limits(scene: Scene, space: ParamSpace) -> dict[str, tuple[StabilityLimit, ...]]:
    """For each fitted parameter of ``space`` whose search range holds a value at which one of
    the scene's stage bounds (docs/model.md §6, the stages' own ``dt_bounds``) falls below the
    scene's Δt: the value where it reaches Δt, found for each such bound by bisection in log
    value (to 1e-9 relative, then 1e-6 inside), the tightest per side (at most a lower and an
    upper limit, e.g. the explicit viscous bound above and the wicking bound, D_w ∝ r_c/μ, below).
    Each parameter is taken alone, the others at the scene's values: a bound that couples two
    fitted parameters (wicking) is guarded only along each one. Bounds are monotone in each
    parameter, so each one's unstable values lie on one side. A range with no stable value is
    a ValueError naming the bound."""
    cfg, params = scene.cfg, scene.params
    dt = float(cfg.dt)
    out: dict[str, tuple[StabilityLimit, ...]] = {}
    for k, lo, hi in zip(space.keys, space.lower, space.upper):
        def bounds_at(v, k=k):
            return _stage_bounds(cfg, params.set(k, v))

        b_lo, b_hi = bounds_at(lo), bounds_at(hi)
        sides: dict[str, StabilityLimit] = {}
        for n in sorted(set(b_lo) | set(b_hi)):
            bad_lo, bad_hi = b_lo.get(n, math.inf) < dt, b_hi.get(n, math.inf) < dt
            if not (bad_lo or bad_hi):
                continue
            if bad_lo and bad_hi:
                raise ValueError(f"{k}: every value in the search range [{lo:.4g}, {hi:.4g}] breaks the "
                                 f"{LIMIT_NAMES.get(n, n + ' stability limit')} at Δt = {dt:.4g} s (docs/model.md §6)")
            side = "upper" if bad_hi else "lower"
            a, b = (math.log(lo), math.log(hi)) if side == "upper" else (math.log(hi), math.log(lo))  # stable, unstable
            while abs(b - a) > 1e-9:
                m = 0.5 * (a + b)
                if bounds_at(math.exp(m)).get(n, math.inf) < dt:
                    b = m
                else:
                    a = m
            # a hair inside the stable side: the bounds are evaluated on float32 parameters
            lim = StabilityLimit(value=math.exp(a) * (1 - 1e-6 if side == "upper" else 1 + 1e-6), bound=n,
                                 side=side, dt=dt)
            old = sides.get(side)
            if old is None or (lim.value < old.value if side == "upper" else lim.value > old.value):
                sides[side] = lim
        if "lower" in sides and "upper" in sides and sides["lower"].value >= sides["upper"].value:
            raise ValueError(f"{k}: no value in [{lo:.4g}, {hi:.4g}] is stable at Δt = {dt:.4g} s: the "
                             f"{sides['lower'].name} needs ≥ {sides['lower'].value:.4g}, the {sides['upper'].name} "
                             f"≤ {sides['upper'].value:.4g} (docs/model.md §6)")
        if sides:
            out[k] = tuple(sides[s] for s in ("lower", "upper") if s in sides)
    return out


def guarded_space(scene: Scene, space: ParamSpace) -> tuple[ParamSpace, dict[str, tuple[StabilityLimit, ...]]]:
    """``space`` with each search range cut at its :func:`stability_limits` (a
    :class:`StabilityLimitWarning` names each cut), and the limits."""
    limits = stability_limits(scene, space)
    lower, upper = list(space.lower), list(space.upper)
    for k, lims in limits.items():
        i = space.keys.index(k)
        unit = unit_of(k)
        for lim in lims:
            old = (lower[i], upper[i])
            if lim.side == "upper":
                upper[i] = lim.value
            else:
                lower[i] = lim.value
            warnings.warn(StabilityLimitWarning(
                f"{k}: search range [{old[0]:.4g}, {old[1]:.4g}] {unit} cut to [{lower[i]:.4g}, {upper[i]:.4g}] at the "
                f"{lim.name} {lim.value:.3g} {unit} (Δt = {lim.dt * 1e3:.3g} ms, docs/model.md §6); "
                f"{_LIMIT_HINTS.get(lim.bound, _LIMIT_HINTS[''])}"), stacklevel=3)
    if not limits:
        return space, limits
    return replace(space, lower=tuple(lower), upper=tuple(upper)), limits


_LIMIT_HINTS = {"viscous": "implicit viscosity (Features.viscosity = 'implicit', fit.toml [scene] viscosity = "
                          "\"implicit\") has no such bound",
                "diffusion": "more diffusion sub-steps (SimConfig.diffusion_substeps) raise it",
                "": "a smaller Δt raises it"}


def bound_notes(space: ParamSpace, values: dict[str, float],
                limits: dict[str, tuple[StabilityLimit, ...]] | None = None,
                rel: float = AT_BOUND) -> dict[str, str | None]:
    """Per fitted parameter, None, or the bound its value sits on (within ``rel`` of it, relative):
    "at the explicit-viscosity stability limit 1.58 Pa s" (a :class:`StabilityLimit` of
    ``limits``, per key a tuple) before "at the upper search bound 5 Pa s" / "at the lower search bound …"."""
    limits = limits or {}
    out: dict[str, str | None] = {}
    for k, lo, hi in zip(space.keys, space.lower, space.upper):
        v = float(values[k])
        unit = unit_of(k)
        near_hi, near_lo = v >= hi * (1 - rel), v <= lo * (1 + rel)
        on = [lim for lim in limits.get(k, ()) if (near_hi if lim.side == "upper" else near_lo)]
        if on:
            out[k] = f"at the {on[0].name} {on[0].value:.3g} {unit} (Δt = {on[0].dt * 1e3:.3g} ms)"
        elif near_hi:
            out[k] = f"at the upper search bound {hi:.3g}{' ' * bool(unit)}{unit}"
        elif near_lo:
            out[k] = f"at the lower search bound {lo:.3g}{' ' * bool(unit)}{unit}"
        else:
            out[k] = None
    return out


def report_bounds(problem: FitProblem, values: dict[str, float]) -> dict[str, str | None]:
    """:func:`bound_notes` of ``values`` on ``problem``, with an :class:`AtBoundWarning` per
    parameter on a bound."""
    notes = bound_notes(problem.space, values, problem.stability)
    for k, note in notes.items():
        if note:
            warnings.warn(AtBoundWarning(f"{k} = {values[k]:.4g} ends {note}: the fit did not find an interior "
                                         "optimum; its value and std are those of the bound"), stacklevel=3)
    return notes


@dataclass
class FitProblem:
    """A scene to run, the parameters to fit, and the target to match (density kg/m², [H, W])."""

    scene: Scene
    space: ParamSpace
    steps: int
    target: np.ndarray
    extent: tuple[float, float, float, float]
    loss_weights: dict[str, float] = field(default_factory=lambda: {"l2": 1.0})
    radius: float | None = None
    levels: int = 3
    # "total" (deposited + wet, what a photo sees), "deposited" (paper only), "layers" (deposited
    # and wet stacked as two channels, [2H, W]: sees how much liquid the paper drank) or "dried"
    # (the paper once the liquid has evaporated, jaxpaint.film.drying: what a scan of a dry
    # painting sees) or "film" (the full pipeline: the SPH end state handed over to the film
    # phase on the target's grid, carried ``film_seconds`` on to dry, jaxpaint.film.phase)
    layer: str = "total"
    # for layer "film": simulated seconds of the film phase and its tries (a fixed-length scan;
    # a film that has not reached film_seconds in them gives a NaN loss, which a fit rejects; a
    # fit that starts or ends there raises FilmTriesError: check_film_tries)
    # The default 4000: the 3D watercolour drop's SPH end state took 2,573 tries (1,302 accepted)
    # for 600 s (`python -m jaxpaint.bench.drop --sensitivity --layers film`, docs/bench/README.md),
    # the 2D watercolour drop after 10 steps 718 for 60 s; the tries after the end are no-ops
    # (its value_and_grad: 0.88 s with 4000 tries, 0.76 s with 800, the same loss and gradient;
    # 2-core CPU at load 4); a brush deposit that starts in the film phase takes far fewer
    # (FilmFitProblem's 400)
    film_seconds: float = 600.0
    film_tries: int = 4000
    # for layer "dried": (Drying, volatile per material); default the scene's drying settings
    # (jaxpaint.render.drying_for), or every material evaporating with the default Drying()
    drying: tuple | None = None
    normalise: bool = False  # compare shapes only: scale the simulation to the target's total
    # the simulated image's [H, W] when it differs from the target's (statistics losses only:
    # the target, at the same pixel size, is then cut into tiles of this shape)
    image_shape: tuple[int, int] | None = None
    # grow the neighbour capacities to what a rollout at the start needs, with headroom
    # (:func:`sized_for`); a rollout that still overflows gives a NaN loss, never a wrong image
    size_lists: bool = True
    # the stability limits the search range was cut at (:func:`guarded_space`; set on creation)
    stability: dict = field(default_factory=dict)

    def __post_init__(self):
        t = np.asarray(self.target)
        if t.ndim != 2 or not np.all(np.isfinite(t)):
            raise ValueError(f"target must be a finite [H, W] density image, got shape {t.shape}")
        if self.steps < 1:
            raise ValueError(f"steps must be >= 1, got {self.steps}")
        for k in self.space.keys:
            self.scene.params.get(k)  # unknown material or parameter → ValueError
        # never search where an explicit stage is unstable at this Δt (explicit viscosity above
        # 0.125 ρ0 h²/Δt, ...): cut the range there, with a named warning
        self.space, self.stability = guarded_space(self.scene, self.space)
        if self.layer not in LAYERS:
            raise ValueError(f"layer must be one of {LAYERS}, got {self.layer!r}")
        if self.layer == "film" and not (self.film_seconds > 0 and self.film_tries >= 1):
            raise ValueError(f"layer 'film' needs film_seconds > 0 and film_tries >= 1, got {self.film_seconds!r}, "
                             f"{self.film_tries!r}")
        if self.layer in ("dried", "film") and self.drying is None:
            from ..film.drying import Drying
            from ..render import drying_for

            self.drying = drying_for(self.scene, params=self.scene.params) or (Drying(), None)
        if self.radius is None:
            self.radius = 2.0 * self.scene.cfg.spacing  # splat radius r_g = h (docs/model.md §8)
        if self.size_lists and self.scene.lists_sized_for < self.steps:
            self.scene = sized_for(self.scene, self.steps)  # (skipped for a scene already sized: replace())

    @property
    def shape(self) -> tuple[int, int]:
        """The rendered image's [H, W] (half the target's rows for ``layer="layers"``)."""
        if self.image_shape is not None:
            return tuple(int(v) for v in self.image_shape)
        h, w = np.asarray(self.target).shape
        if self.layer == "layers":
            if h % 2:
                raise ValueError(f"layer='layers' needs a target of two stacked [H, W] images, got {h} rows")
            h //= 2
        return h, w

    @property
    def pixel_size(self) -> float:
        x0, x1, _, _ = self.extent
        return (x1 - x0) / self.shape[1]

    def params_at(self, u):
        p = self.scene.params
        for k, v in zip(self.space.keys, self.space.values(u)):
            p = p.set(k, v)
        return p

    def observe_final(self, u):
        """(simulated density image [H, W] (kg/m², summed over pigments), final state) of the
        ``steps``-step rollout at coordinates ``u``."""
        params = self.params_at(u)
        state, _ = rollout(self.scene.cfg, params, self.scene.state, self.steps, checkpoint="step", throw=False)
        if self.layer == "film":
            return self.film_image(state, params), state
        return observe_state(state, self.extent, self.shape, self.radius, self.layer, self.drying), state

    @property
    def film_grid(self):
        """The film phase's grid for layer "film": the target's extent and shape, the scene's paper."""
        from ..film.phase import FilmGrid

        cfg = self.scene.cfg
        return FilmGrid(extent=tuple(map(float, self.extent)), shape=self.shape,
                        paper_thickness=float(cfg.paper_thickness), paper_porosity=float(cfg.paper_porosity),
                        deposit_fraction=float(cfg.deposit_fraction))

    def film_image(self, sph_state, params):
        """The dried paper [H, W] (kg/m², summed over pigments) after the film phase (layer
        "film"): :func:`jaxpaint.film.phase.hand_off` of the SPH end state (Eq. 36) and
        :func:`jaxpaint.film.phase.run` for ``film_seconds`` (Eqs. 31–41); NaN where the film did
        not reach its end within ``film_tries`` tries."""
        from ..film import phase

        return phase.dried_density(*self._film_run(sph_state, params), self.film_grid)

    def _film_run(self, sph_state, params):
        """(film state, :class:`~jaxpaint.film.phase.RunStats`) of layer "film" from an SPH end state."""
        from ..film import phase

        grid = self.film_grid
        ho = phase.hand_off(sph_state, params, grid, radius=self.radius, drying=self.drying[0])
        return phase.run(ho.state, self.film_seconds, ho.paint, grid, max_steps=self.film_tries)

    def film_stats(self, u):
        """Layer "film": the film run's :class:`~jaxpaint.film.phase.RunStats` at ``u`` (after the
        ``steps``-step rollout): whether it reached ``film_seconds`` within ``film_tries`` tries,
        and the time it reached (s)."""
        return self.film_end(u)[0]

    def film_end(self, u):
        """Layer "film": (:meth:`film_stats` at ``u``, the numbers of fluid particles whose position
        and whose velocity are not finite in the SPH end state the film started from, int32 [2]);
        what :func:`check_film_tries` reads where the loss is NaN."""
        params = self.params_at(u)
        state, _ = rollout(self.scene.cfg, params, self.scene.state, self.steps, checkpoint="step", throw=False)
        bad = jnp.stack([jnp.sum(~jnp.all(jnp.isfinite(a), axis=-1)) for a in (state.fluid.x, state.fluid.v)])
        return self._film_run(state, params)[1], bad

    def observe(self, u):
        """Simulated density image [H, W] (summed over pigments) at coordinates ``u``."""
        return self.observe_final(u)[0]

    def compare(self, u, target=None):
        """(the simulated image as compared with ``target``, final state). ``target`` is a
        density image (kg/m²), default the problem's own; a traced array batches over targets.
        With ``normalise`` the image is scaled to the target's total pigment (a photo's optical
        density is proportional to pigment, not equal): S·ΣT/ΣS, or S·mean(T)·HW/ΣS for a
        target of another shape (statistics losses)."""
        sim, state = self.observe_final(u)
        if self.normalise:
            t = self._target(target)
            same = tuple(t.shape) == tuple(sim.shape)
            if isinstance(t, np.ndarray):  # a fixed target: its total once, on the host
                total = float(np.sum(t)) if same else float(np.mean(t)) * sim.size
            else:
                total = jnp.sum(t) if same else jnp.mean(t) * sim.size
            sim = sim * (total / (jnp.sum(sim) + 1e-30))
        return sim, state

    def compared(self, u, target=None):
        """The simulated image as compared with ``target`` (scaled when ``normalise``)."""
        return self.compare(u, target)[0]

    def loss_and_state(self, u, target=None):
        """(the image loss at ``u`` against ``target`` (default the problem's), final state). The
        loss is NaN when a neighbour list overflowed in the rollout (pairs were dropped: the
        image is wrong and jumps with u), which :func:`run_fit` rejects and a batch fit re-runs
        with grown lists."""
        t = self._target(target)
        sim, state = self.compare(u, t)
        loss = image_loss(sim, t, self.pixel_size, self.loss_weights, self.levels)
        return jnp.where(overflowed(state), jnp.nan, loss), state

    def loss(self, u, target=None):
        """The image loss at ``u`` against ``target`` (default the problem's); see :meth:`loss_and_state`."""
        return self.loss_and_state(u, target)[0]

    def residuals(self, u, target=None):
        """Residual vector r(u), |r|² = :meth:`loss` (sum-of-squares terms; :func:`.losses.residuals`)."""
        t = self._target(target)
        sim, state = self.compare(u, t)
        r = residuals(sim, t, self.pixel_size, self.loss_weights, self.levels)
        return jnp.where(overflowed(state), jnp.nan, r)

    def _target(self, target):
        return np.asarray(self.target) if target is None else target

    def jitted(self, name: str):
        """The compiled ``"loss"``, ``"value_and_grad"``, ``"residuals"`` or ``"observe"`` of this
        problem, compiled once and kept (keyed by target, steps, space, layer and loss)."""
        fns = {"loss": lambda: self.loss, "value_and_grad": lambda: jax.value_and_grad(self.loss),
               "residuals": lambda: self.residuals, "observe": lambda: self.observe}
        if name not in fns:
            raise ValueError(f"no compiled {name!r}; choose from {sorted(fns)}")
        return compiled_on(self, name, lambda: jax.jit(fns[name]()))


LAYERS = ("total", "deposited", "layers", "dried", "film")


def overflowed(state):
    """True where the fluid or the boundary neighbour list of ``state`` overflowed its capacity."""
    return state.fluid_nbrs.overflow | state.boundary_nbrs.overflow


def observe_state(state, extent, shape, radius, layer: str = "total", drying: tuple | None = None):
    """The density image [H, W] (kg/m², summed over pigments) that ``layer`` names; for
    ``"layers"`` the deposited image on top of the wet one, [2H, W]; for ``"dried"`` the paper
    after :func:`jaxpaint.render.dried_layers` with ``drying = (Drying, volatile)``."""
    if layer == "total":
        return jnp.sum(density_image(state, extent, shape, radius), axis=-1)
    if layer == "dried":
        if drying is None:
            raise ValueError("layer 'dried' needs drying = (Drying, volatile)")
        dried = dried_layers(state, extent, shape, drying[0], drying[1], radius)
        return jnp.sum(dried["deposited"] + dried["wet"], axis=-1)
    dep, wet = density_layers(state, extent, shape, radius)
    if layer == "deposited":
        return jnp.sum(dep, axis=-1)
    return jnp.concatenate([jnp.sum(dep, axis=-1), jnp.sum(wet, axis=-1)], axis=0)


def differentiable(scene: Scene, pci_iterations: int = 4) -> Scene:
    """The scene with fixed-count PCISPH (``lax.scan``-able for reverse mode)."""
    return replace(scene, cfg=replace(scene.cfg, pci_fixed=True, pci_iterations=pci_iterations))


def with_viscosity(scene: Scene, solver: str) -> Scene:
    """The scene with viscosity (Eq. 4) solved by ``solver``: "implicit" (backward Euler, CG;
    no Δt bound) or "explicit" (Δt ≤ 0.125 ρ0 h²/μ, docs/model.md §6). A scene without
    viscosity (``"none"``) is returned as it is."""
    if solver not in ("explicit", "implicit"):
        raise ValueError(f"viscosity must be 'explicit' or 'implicit', got {solver!r}")
    feats = scene.cfg.features
    if feats.viscosity in ("none", solver):
        return scene
    return replace(scene, cfg=replace(scene.cfg, features=replace(feats, viscosity=solver)))


@dataclass
class FitResult:
    values: dict[str, float]
    std: dict[str, float]
    correlation: np.ndarray
    loss: float
    iterations: int
    history: list[dict]
    u: np.ndarray
    # per parameter None, or the search bound / stability limit its value ends on (:func:`bound_notes`)
    bound: dict = field(default_factory=dict)
    # whether a :class:`Tolerance` criterion was met before the budget ran out, and which one
    # ("loss: …", "step: …", "gradient: …") or why not ("budget: …", "interrupted …")
    converged: bool = False
    stop_reason: str = "not recorded"


def adam(lr: float, clip: float) -> optax.GradientTransformation:
    """Adam (optax defaults β₁ = 0.9, β₂ = 0.999, ε = 1e-8) on the gradient clipped to global
    norm ``clip``, with learning rate ``lr`` (per unit of the log-space coordinates u) held as a
    hyperparameter that :func:`adam_step` halves on a rejected step."""
    return optax.chain(optax.clip_by_global_norm(clip), optax.inject_hyperparams(optax.adam)(learning_rate=lr))


def adam_step(opt: optax.GradientTransformation, u, g, ok, state, u_good=None):
    """One step of ``opt`` (:func:`adam`) from coordinates ``u`` [p] with gradient ``g`` [p]:
    ``(u_next, state_next)``. Where ``ok`` is false (a non-finite loss or gradient at ``u``) the
    step is rejected: the optimiser state is kept, the learning rate is halved, and the fit goes
    back half-way from ``u`` to ``u_good`` (the last point whose loss was finite; without it,
    ``u`` is kept), so a NaN never propagates and a fit that stepped into a NaN region (a film
    not dry in its tries) leaves it. ``ok`` may be traced: ``jax.vmap`` of this is the batch fit's
    step, each element accepting or rejecting on its own."""
    upd, new = opt.update(jnp.where(ok, g, 0.0), state, u)
    new = jax.tree.map(lambda a, b: jnp.where(ok, a, b), new, state)
    lr = state[1].hyperparams["learning_rate"]
    new[1].hyperparams["learning_rate"] = jnp.where(ok, new[1].hyperparams["learning_rate"], lr * 0.5)
    back = u if u_good is None else u_good + 0.5 * (u - u_good)
    return jnp.where(ok, optax.apply_updates(u, upd), back), new


def iteration_record(iteration: int, keys: Sequence[str], values, loss, grad_norm, ok: bool, lr: float,
                     wall_s: float, step: float | None = None, trial_step: float | None = None) -> dict:
    """One line of ``history.jsonl``: the parameter ``values`` (SI) at which the iteration's
    ``loss`` and gradient norm (|∂loss/∂u|) were taken (None where the step was rejected), the
    learning rate (Adam) or damping λ (LM) used, its wall time in seconds, and the length
    max_i |Δu_i| of the step it took (``step``, None when it moved nothing) or, for an LM
    iteration with no improving step, of the last trial it refused (``trial_step``): what
    :meth:`Tolerance.met` reads."""
    rec = {"iteration": int(iteration), "loss": float(loss) if ok else None,
           "params": dict(zip(keys, map(float, values))), "grad_norm": float(grad_norm) if ok else None,
           "lr": float(lr), "rejected": not ok, "wall_s": float(wall_s),
           "step": None if step is None else float(step)}
    if trial_step is not None:
        rec["trial_step"] = float(trial_step)
    return rec


def _save_checkpoint(path: Path, it: int, u, opt_state, lr: float, how: str, keys):
    """Write the iteration, coordinates, optimiser state, step size (Adam's rate or LM's damping)
    and what made them: ``how`` (the method and Jacobian) and the fitted ``keys``."""
    leaves = jax.tree.leaves(opt_state)
    tmp = path.with_name(path.stem + ".tmp.npz")
    np.savez(tmp, iteration=it, u=np.asarray(u), lr=lr, how=np.asarray(how), keys=np.asarray(list(keys)),
             **{f"s{i}": np.asarray(x) for i, x in enumerate(leaves)})
    tmp.replace(path)


def _load_checkpoint(path: Path, opt_state, how: str, keys):
    """A checkpoint's (iteration, u, lr, optimiser state); a checkpoint made by another method or
    Jacobian, or of other keys, is a named error (resuming it would continue another fit)."""
    data = np.load(path)
    saved_how = str(data["how"]) if "how" in data else how  # (checkpoints before 2026-12-17 did not say)
    saved_keys = tuple(str(k) for k in data["keys"]) if "keys" in data else tuple(keys)
    if saved_how != how or saved_keys != tuple(keys):
        raise ValueError(f"{path}: this checkpoint is of a fit by {saved_how} of {', '.join(saved_keys)}; resuming "
                         f"it as a fit by {how} of {', '.join(keys)} would continue another fit: run without "
                         "--resume, or with the method, jacobian and params it was made with")
    leaves, treedef = jax.tree.flatten(opt_state)
    restored = [jnp.asarray(data[f"s{i}"], dtype=jnp.asarray(x).dtype) for i, x in enumerate(leaves)]
    return int(data["iteration"]), np.asarray(data["u"]), float(data["lr"]), jax.tree.unflatten(treedef, restored)


def _log_iteration(rec: dict, history: list, hist_path: Path | None, bar, save_checkpoint) -> None:
    """Append ``rec`` to the history and, when writing, flush it as a line of history.jsonl and
    save the checkpoint (after the line, so a resume never repeats a logged iteration)."""
    history.append(rec)
    if hist_path is not None:
        with hist_path.open("a") as fh:
            fh.write(json.dumps(rec) + "\n")
            fh.flush()
        save_checkpoint()
    if bar is not None:
        bar.update(1)
        if rec["loss"] is not None:
            bar.set_postfix(loss=f"{rec['loss']:.4g}", refresh=False)


def run_fit(problem: FitProblem, init: dict[str, float], iterations: int, *, lr: float = 0.1, clip: float = 1.0,
            out_dir: str | Path | None = None, resume: bool = False, starts: int = 1, probe_iterations: int = 3,
            start_spread: float = 2.0, progress: bool = False, uncertainty: bool = True,
            stop_after: int | None = None, method: str = "adam", damping: float = 1e-2,
            max_step: float = 0.25, tolerance: Tolerance | dict | None = None, jacobian: str = "ad",
            fd_step: float = 0.1) -> FitResult:
    """Fit ``problem.space.keys`` starting from ``init`` (values); see the module docstring.

    ``iterations`` is the budget: before each step the fit tests ``tolerance`` (a
    :class:`Tolerance` or a mapping of its fields; None: the defaults, loss 1e-4 and step 1e-4)
    at the current point and stops there when a criterion is met (``FitResult.converged``,
    ``stop_reason`` names it); a fit that spends the budget first tests the criteria once more
    at its final point (the gradient criterion there with Adam only) and, when none is met, warns
    :class:`NotConvergedWarning`. The test reads only ``history`` and the current point, so a
    resumed fit stops where a straight one does.

    ``starts > 1`` also tries the start scaled by ``start_spread^±1`` (alternating over the
    parameters) for ``probe_iterations`` each and continues the best. ``stop_after`` ends the
    run after that many iterations of this call (to test resuming).

    ``method="lm"`` is Levenberg–Marquardt on the residual vector of :meth:`FitProblem.residuals`
    (sum-of-squares losses only) instead of Adam: each iteration takes J = ∂r/∂u by forward mode
    (one pass for all parameters, r with it) and tries steps δ = −(JᵀJ + λ diag JᵀJ)⁻¹ Jᵀr,
    accepting the first that lowers the loss (λ /= 3) and raising λ ×4 on each refusal or
    non-finite trial (never applied). ``damping`` is the first λ. With correlated parameters of
    very different sensitivity (here K ∝ r_c/μ_v ties r_c to μ_v, and ω_D moves the image 100×
    less) Adam's per-coordinate steps wander; Gauss–Newton steps follow the valley.

    ``jacobian="fd"`` (LM only; issue 15 item 3): J by central differences of the residuals at
    ±``fd_step`` in each coordinate u (2p + 1 forward runs, no reverse or forward-mode pass),
    for images that are rough in a parameter on scales below the step (a film's adaptive steps,
    a particle crossing a cell), where the derivative at a point measures the roughness and not
    the trend; the Laplace std then takes its Jacobian (of the pixel residual S − T, or of the
    statistics' residuals) by central differences too.
    """
    space = problem.space
    missing = [k for k in space.keys if k not in init]
    if missing:
        raise ValueError(f"no start value for {missing}")
    if method not in ("adam", "lm"):
        raise ValueError(f"method must be 'adam' or 'lm', got {method!r}")
    tol = Tolerance.create(tolerance)
    if jacobian not in JACOBIANS:
        raise ValueError(f"jacobian must be one of {', '.join(JACOBIANS)}, got {jacobian!r}")
    if jacobian == "fd" and method != "lm":
        raise ValueError('jacobian = "fd" is for method = "lm" (Adam takes the reverse-mode gradient)')
    if isinstance(fd_step, bool) or not (isinstance(fd_step, (int, float, np.floating)) and float(fd_step) > 0):
        raise ValueError(f"fd_step must be a number > 0 (a step in the fit coordinates u), got {fd_step!r}")
    fd_step = float(fd_step)
    if method == "lm":
        return _run_lm(problem, init, iterations, damping=damping, max_step=max_step, out_dir=out_dir, resume=resume,
                       progress=progress, uncertainty=uncertainty, stop_after=stop_after, tol=tol,
                       fd_step=fd_step if jacobian == "fd" else None)
    value_and_grad = problem.jitted("value_and_grad")
    out = Path(out_dir) if out_dir else None
    hist_path = out / "history.jsonl" if out else None
    ckpt = out / "checkpoint.npz" if out else None
    if out:
        out.mkdir(parents=True, exist_ok=True)
    opt = adam(lr, clip)
    u0 = space.coords([init[k] for k in space.keys])
    history: list[dict] = []
    start_it = 0
    state = opt.init(jnp.asarray(u0))
    if resume and ckpt is not None and ckpt.exists():
        start_it, u_np, lr_now, state = _load_checkpoint(ckpt, state, "adam", space.keys)
        u = jnp.asarray(u_np)
        history = [json.loads(line) for line in hist_path.read_text().splitlines() if line.strip()][:start_it]
    else:
        if hist_path is not None:
            hist_path.write_text("")
        u = jnp.asarray(u0)
        if starts > 1:
            u = _multi_start(value_and_grad, opt, space, u0, starts, probe_iterations, start_spread)
            state = opt.init(u)
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=iterations, initial=start_it, unit="it", desc="fit", dynamic_ncols=True)
    it = start_it
    done_here = 0
    stop, final_loss, interrupted = None, None, False
    u_good = u  # the last point whose loss was finite (where a rejected step goes back towards)
    while it < iterations:
        if stop_after is not None and done_here >= stop_after:
            interrupted = True
            break
        t = time.perf_counter()
        loss, g = value_and_grad(u)
        loss_f = float(loss)
        if done_here == 0 and not math.isfinite(loss_f):  # where the fit starts: a film out of tries is named
            check_film_tries(problem, u)
        ok = math.isfinite(loss_f) and bool(jnp.all(jnp.isfinite(g)))
        gnorm = float(jnp.linalg.norm(g))
        stop = tol.met(history, loss_f if ok else None, gnorm if ok else None)
        if stop is not None:  # converged at u: no further step, its loss is the final one
            final_loss = loss_f
            break
        cur_lr = float(state[1].hyperparams["learning_rate"])
        if ok:
            u_good = u
        u_next, state = adam_step(opt, u, g, ok, state, u_good)
        rec = iteration_record(it, space.keys, np.asarray(space.values(u)), loss_f, gnorm, ok, cur_lr,
                               time.perf_counter() - t,
                               step=float(jnp.max(jnp.abs(u_next - u))) if ok else None)
        u = u_next
        it += 1
        done_here += 1
        _log_iteration(rec, history, hist_path, bar,
                       lambda: _save_checkpoint(ckpt, it, u, state, cur_lr, "adam", space.keys))
    if bar is not None:
        bar.close()
    def loss_and_grad_norm(at):  # (loss, |∂loss/∂u| or None where not finite) at coordinates ``at``
        loss, g = value_and_grad(at)
        return float(loss), (float(jnp.linalg.norm(g)) if bool(jnp.all(jnp.isfinite(g))) else None)

    final_grad = None
    if final_loss is None:  # the budget spent: the loss (and gradient, compiled already) at the final point
        final_loss, final_grad = loss_and_grad_norm(u)
        if not math.isfinite(final_loss) and u_good is not u:  # ended on a rejected point: the last finite one
            u = u_good
            final_loss, final_grad = loss_and_grad_norm(u)
    if not math.isfinite(final_loss):  # where the fit ends: a film out of tries is named, not a NaN result
        check_film_tries(problem, u)
    converged, reason = finish(tol, history, it, final_loss if math.isfinite(final_loss) else None, stop, interrupted,
                               grad_norm=final_grad)
    return _result(problem, u, final_loss, it, history, uncertainty and not interrupted, converged, reason)


def _result(problem: FitProblem, u, final_loss: float, it: int, history: list, uncertainty: bool, converged: bool,
            reason: str, fd_step: float | None = None) -> FitResult:
    """The :class:`FitResult` at coordinates ``u`` (the Gauss–Newton std when ``uncertainty``)."""
    space = problem.space
    values = dict(zip(space.keys, map(float, np.asarray(space.values(u)))))
    std = {k: float("nan") for k in space.keys}
    corr = np.full((len(space.keys),) * 2, np.nan)
    if uncertainty:
        std, corr = gauss_newton_std(problem, u, fd_step=fd_step)
    return FitResult(values=values, std=std, correlation=corr, loss=final_loss, iterations=it, history=history,
                     u=np.asarray(u), bound=report_bounds(problem, values), converged=converged, stop_reason=reason)


def fd_jacobian(fun, u, step: float) -> tuple[np.ndarray, np.ndarray]:
    """(J, r(u)): the Jacobian of the vector function ``fun`` at ``u`` [p] by central differences,
    J[:, k] = (r(u + h e_k) − r(u − h e_k)) / 2h with h = ``step`` (float64 results); where one
    side is not finite (a film that does not dry there, a list overflow) the one-sided difference
    of the other side, and NaN where neither is finite."""
    u = jnp.asarray(u)
    r = np.asarray(fun(u), np.float64)
    cols = []
    for k in range(u.shape[0]):
        e = jnp.zeros_like(u).at[k].set(step)
        hi, lo = np.asarray(fun(u + e), np.float64), np.asarray(fun(u - e), np.float64)
        ok_hi, ok_lo = bool(np.all(np.isfinite(hi))), bool(np.all(np.isfinite(lo)))
        if ok_hi and ok_lo:
            cols.append((hi - lo) / (2 * step))
        elif ok_hi or ok_lo:
            cols.append((hi - r) / step if ok_hi else (r - lo) / step)
        else:
            cols.append(np.full_like(r, np.nan))
    return np.stack(cols, axis=1), r


def _run_lm(problem: FitProblem, init, iterations, *, damping, max_step, out_dir, resume, progress, uncertainty,
            stop_after, tol: Tolerance, fd_step: float | None = None) -> FitResult:
    space = problem.space
    rfun = problem.jitted("residuals")
    if fd_step is None:
        jfun = compiled_on(problem, "jacobian", lambda: jax.jit(jax.jacfwd(lambda uu: (problem.residuals(uu),) * 2,
                                                                      has_aux=True)))
    else:
        blocked = getattr(problem, "fd_jacobian", None)  # a joint fit's, scan by scan (joint_fit.py)

        def jfun(uu):
            return blocked(uu, fd_step) if blocked is not None else fd_jacobian(rfun, uu, fd_step)
    out = Path(out_dir) if out_dir else None
    hist_path = out / "history.jsonl" if out else None
    ckpt = out / "checkpoint.npz" if out else None
    how = "lm with a forward-mode Jacobian" if fd_step is None else f"lm with central differences (fd_step {fd_step:g})"
    if out:
        out.mkdir(parents=True, exist_ok=True)
    u = jnp.asarray(space.coords([init[k] for k in space.keys]))
    lam = float(damping)
    history: list[dict] = []
    it = 0
    if resume and ckpt is not None and ckpt.exists():
        it, u_np, lam, _ = _load_checkpoint(ckpt, (), how, space.keys)
        u = jnp.asarray(u_np)
        history = [json.loads(line) for line in hist_path.read_text().splitlines() if line.strip()][:it]
    elif hist_path is not None:
        hist_path.write_text("")
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=iterations, initial=it, unit="it", desc="fit (LM)", dynamic_ncols=True)
    done_here = 0
    stop, final_loss, interrupted = None, None, False
    while it < iterations:
        if stop_after is not None and done_here >= stop_after:
            interrupted = True
            break
        t = time.perf_counter()
        J, r = jfun(u)
        J, r = np.asarray(J, np.float64), np.asarray(r, np.float64)
        loss = float(r @ r)
        if done_here == 0 and not math.isfinite(loss):  # where the fit starts: a film out of tries is named
            check_film_tries(problem, u)
        ok = math.isfinite(loss) and bool(np.all(np.isfinite(J)))
        gnorm = float(np.linalg.norm(2 * J.T @ r)) if ok else None
        stop = tol.met(history, loss if ok else None, gnorm)
        if stop is not None:  # converged at u: no further step, its loss is the final one
            final_loss = loss
            break
        lam_used = lam
        step = trial = None
        if ok:
            JtJ, g = J.T @ J, J.T @ r
            diag = np.maximum(np.diag(JtJ), 1e-12 * max(float(np.max(np.diag(JtJ))), 1e-300))
            for _ in range(6):
                delta = np.linalg.solve(JtJ + lam * np.diag(diag), -g)
                # trust region: at most max_step in u per step (u = 0.25 is a factor ≈ 1.8 in value
                # for the default bounds); a long Gauss–Newton step can leave the basin
                delta *= min(1.0, max_step / max(float(np.max(np.abs(delta))), 1e-300))
                rt = np.asarray(rfun(u + jnp.asarray(delta, u.dtype)), np.float64)
                lt = float(rt @ rt)
                if math.isfinite(lt) and lt < loss:
                    u_next = u + jnp.asarray(delta, u.dtype)
                    step = float(np.max(np.abs(np.asarray(u_next) - np.asarray(u))))
                    lam = max(lam / 3.0, 1e-9)
                    break
                lam *= 4.0
            else:
                u_next = u  # no improving step: stay (converged or stuck), λ keeps growing
                trial = float(np.max(np.abs(delta)))
        else:
            lam *= 4.0
            u_next = u
        rec = iteration_record(it, space.keys, np.asarray(space.values(u)), loss, gnorm, ok, lam_used,
                               time.perf_counter() - t, step=step, trial_step=trial)
        u = u_next
        it += 1
        done_here += 1
        _log_iteration(rec, history, hist_path, bar, lambda: _save_checkpoint(ckpt, it, u, (), lam, how, space.keys))
    if bar is not None:
        bar.close()
    if final_loss is None:
        r = np.asarray(rfun(u), np.float64)
        final_loss = float(r @ r)
    if not math.isfinite(final_loss):  # where the fit ends: a film out of tries is named, not a NaN result
        check_film_tries(problem, u)
    converged, reason = finish(tol, history, it, final_loss if math.isfinite(final_loss) else None, stop, interrupted)
    return _result(problem, u, final_loss, it, history, uncertainty and not interrupted, converged, reason, fd_step)


FILM_TRIES_OPTION = "film_tries ([fit] film_tries in fit.toml)"  # what a FilmTriesError tells the user to raise


def check_film_tries(problem, u):
    """Raise :class:`~jaxpaint.film.phase.FilmTriesError` where the film phase of ``problem``
    (layer "film") at coordinates ``u`` spent its ``film_tries`` tries before ``film_seconds``:
    the host boundary of a NaN loss (inside the compiled loss the run carries ``finished`` and
    the time reached as data, :class:`~jaxpaint.film.phase.RunStats`). Runs the film once more
    (compiled once); a no-op for other layers and for a film that finished (a NaN of another
    cause: a neighbour list overflowed, a non-finite stage). Where the film started from an SPH
    end state with non-finite particle positions or velocities (``problem.film_end``: layer
    "film" after an SPH run) it raises :class:`~jaxpaint.film.phase.FilmStartError` naming their
    counts instead: more tries would not help."""
    if getattr(problem, "layer", None) != "film" or not hasattr(problem, "film_stats"):
        return
    from ..film.phase import FilmStartError, tries_error

    u = jnp.asarray(u)
    bad = None
    if hasattr(problem, "film_end"):  # after an SPH run: its end state's non-finite particles too
        stats, bad = compiled_on(problem, "film_end", lambda: jax.jit(problem.film_end))(u)
    else:
        stats = compiled_on(problem, "film_stats", lambda: jax.jit(problem.film_stats))(u)
    err = tries_error(stats, problem.film_seconds, FILM_TRIES_OPTION, labels=getattr(problem, "film_labels", None))
    if err is None:
        return
    positions, velocities = (0, 0) if bad is None else (int(c) for c in np.asarray(bad))
    if positions or velocities:
        raise FilmStartError(err.tries, err.rejected, err.reached, err.seconds, positions, velocities,
                             int(problem.scene.n_fluid))
    raise err


def compiled_on(problem: FitProblem, name: str, make):
    """A compiled function of ``problem`` kept on it (keyed by its target and steps), so that
    repeated fits of one problem (resume, multi-start, uncertainty) compile once."""
    cache = problem.__dict__.setdefault("_compiled", {})
    t = np.asarray(problem.target)
    key = (name, problem.steps, t.shape, hash(t.tobytes()), problem.space, problem.layer,
           tuple(sorted(problem.loss_weights.items())), repr(problem.drying), problem.film_seconds, problem.film_tries)
    if key not in cache:
        cache[key] = make()
    return cache[key]


def _multi_start(value_and_grad, opt, space, u0, starts, probe_iterations, spread):
    p = len(space.keys)
    cands = [np.asarray(u0)]
    for s in range(1, starts):
        sign = np.array([1 if (s + i) % 2 else -1 for i in range(p)])
        factor = spread ** (sign * ((s + 1) // 2))
        vals = np.asarray(space.values(jnp.asarray(u0))) * factor
        cands.append(space.coords(vals))
    best, best_loss = None, math.inf
    for c in cands:
        u = jnp.asarray(c)
        st = opt.init(u)
        loss = math.inf
        for _ in range(probe_iterations):
            loss_v, g = value_and_grad(u)
            loss = float(loss_v)
            if not (math.isfinite(loss) and bool(jnp.all(jnp.isfinite(g)))):
                loss = math.inf
                break
            u, st = adam_step(opt, u, g, True, st)
        if loss < best_loss:
            best, best_loss = u, loss
    return best if best is not None else jnp.asarray(u0)


def gauss_newton_std(problem: FitProblem, u, fd_step: float | None = None) -> tuple[dict[str, float], np.ndarray]:
    """Laplace / Gauss–Newton standard deviations of the fitted values and their correlation.

    Residuals r = S(u) − T per pixel (for the statistics losses, :meth:`FitProblem.residuals`); J = ∂r/∂u (forward mode, one pass per parameter;
    with ``fd_step``, central differences at ±fd_step in u: :func:`fd_jacobian`);
    s² = |r|²/(n − p); Cov_u = s² (JᵀJ)⁻¹; std(v_k) = v_k · (dlog v/du)_k · √Cov_u[kk]. A parameter
    whose column of J is zero gets std = inf (undetermined) and NaN correlations.
    """
    target = jnp.asarray(problem.target)
    stats = any(problem.loss_weights.get(k, 0.0) for k in ("spectrum", "edge"))

    def residual(uu):
        if stats or tuple(target.shape) != tuple(problem.shape) and problem.layer != "layers":
            return problem.residuals(uu)  # statistics: the loss's own residual vector
        return (problem.compared(uu) - target).ravel()

    if fd_step is None:
        J, r = compiled_on(problem, "gn_jacobian", lambda: jax.jit(jax.jacfwd(lambda uu: (residual(uu),) * 2,
                                                                         has_aux=True)))(u)
    else:
        rfun = problem.jitted("residuals") if stats else compiled_on(problem, "gn_residual",
                                                                      lambda: jax.jit(residual))
        J, r = fd_jacobian(rfun, u, fd_step)
    n, p = J.shape
    s2 = float(jnp.sum(r * r)) / max(n - p, 1)
    if not (math.isfinite(s2) and bool(jnp.all(jnp.isfinite(J)))):
        # a non-finite image or derivative (a NaN gradient through a stage): no estimate, NaN
        # (null in params.json), instead of an SVD that does not converge
        return {k: float("nan") for k in problem.space.keys}, np.full((p, p), np.nan)
    JtJ = np.asarray(J.T @ J, np.float64)
    cov = s2 * np.linalg.pinv(JtJ)
    vals = np.asarray(problem.space.values(u), np.float64)
    scale = vals * np.asarray(problem.space.dlogv_du(u), np.float64)
    cov_v = cov * np.outer(scale, scale)
    std = np.sqrt(np.maximum(np.diag(cov_v), 0.0))
    d = np.where(std > 0, std, 1.0)
    corr = cov_v / np.outer(d, d)
    # a parameter the image does not depend on at all (its Jacobian column is exactly zero, e.g.
    # a capillary radius too small for any particle to reach the absorbed-fraction window
    # within the rollout) is undetermined: std = inf, not the 0 that the pseudo-inverse gives
    col = np.linalg.norm(np.asarray(J, np.float64), axis=0)
    flat = ~(col > 1e-12 * max(float(col.max(initial=0.0)), 1e-300))
    std = np.where(flat, np.inf, std)
    corr[flat, :] = np.nan
    corr[:, flat] = np.nan
    return dict(zip(problem.space.keys, map(float, std))), corr


__all__ = ["ParamSpace", "FitProblem", "FitResult", "run_fit", "gauss_newton_std", "fd_jacobian", "JACOBIANS", "differentiable", "adam",
           "adam_step", "iteration_record", "observe_state", "overflowed", "PARAMS", "StabilityLimit",
           "StabilityLimitWarning", "AtBoundWarning", "AT_BOUND", "stability_limits", "guarded_space", "bound_notes",
           "report_bounds", "with_viscosity", "Tolerance", "TOLERANCE_KEYS", "NotConvergedWarning", "finish"]
