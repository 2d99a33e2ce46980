"""What an image determines: per fitted parameter, a verdict in plain words (issue 15, item 1).

A fitted value is a result only with its verdict. For each parameter p_k of a
:class:`~jaxpaint.inverse.fit.FitProblem` at coordinates u this module measures

- the **finite-difference sensitivity** s_FD = |S(ln p + δ) − S(ln p − δ)| / (2 δ |S|): the
  relative change of the compared image S per unit ln p, at a step δ (default 0.3, a 35 %
  change) large enough that the roughness of an SPH image at 1–2 mm spacing does not dominate;
- the **AD sensitivity** s_AD = |∂S/∂ln p| / |S| (forward mode), the slope Adam and the
  Laplace std use;
- with the Laplace std σ_k (:func:`~jaxpaint.inverse.fit.gauss_newton_std`) and the bound or
  stability limit the value sits on (:func:`~jaxpaint.inverse.fit.report_bounds`),

and says **determined**, **weakly determined** or **not determined** by this image, and why:

- not determined: s_FD < :data:`INVISIBLE` (the image changes less than 1 % per unit ln p), or
  s_FD not finite (an image at ±δ is not: no slope is measured), or σ_k infinite, or σ_k > the
  value itself;
- not determined either where the image is rough at the scale of δ itself: when s_AD and s_FD
  differ by more than :data:`ROUGH`×, the difference is taken again at δ/:data:`FINE`, and if the
  image changes nearly as much for the smaller step (s_FD(δ/3) > :data:`FLOOR` × s_FD(δ), i.e.
  |ΔS(δ/3)| > ⅔ |ΔS(δ)|; an image linear in ln p over ±δ gives 1) **and** the finer slope still
  differs from s_AD by more than :data:`ROUGH`× (an image that is smooth but turns back or
  saturates within ±δ also gives a ratio above :data:`FLOOR`, but its finer slope moves towards
  the gradient's), the change is a floor that does not shrink with the step — the image is
  chaotic in p, as the 3D watercolour drop's pigment is after 300 steps in the solvent's μ and
  r_c, whose image changes by 18–24 % of itself for every step from ±0.01 to ±0.69 in ln p
  (docs/bench/drop_sensitivity.json) — and no trend is measured;
- weakly determined: s_FD < :data:`VISIBLE` (10 %), or σ_k > :data:`LOOSE` × the value, or the
  value on a search bound or stability limit, or s_AD and s_FD differ by more than
  :data:`ROUGH`× (the gradient measures roughness, not the trend), or (with the fit's
  correlation matrix) correlated by |ρ| > :data:`TIED` with a parameter that ends on a bound:
  the two trade off along the image's valley and the bound, not the image, holds the other;
- determined otherwise.

Norms are Euclidean over the image's pixels. Host-side; each sensitivity costs two forward
rollouts and one forward-mode pass per parameter, and two more rollouts for a rough one (one
more for the base image when any is rough).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import jax
import jax.numpy as jnp
import numpy as np

INVISIBLE = 0.01  # s_FD below this: the image does not see the parameter
VISIBLE = 0.1  # s_FD at least this: the image sees it clearly (issue 14's identifiability floor)
LOOSE = 0.25  # σ / value above this: only weakly pinned down
ROUGH = 3.0  # s_AD / s_FD outside [1/ROUGH, ROUGH]: the image is rough in the parameter
STEP = 0.3  # δ in ln p of the finite difference
TIED = 0.9  # |correlation| above this with a parameter on a bound: the bound, not the image, holds it
FINE = 3.0  # a rough parameter's second finite difference is at δ / FINE
FLOOR = 2.0  # s_FD(δ/FINE) above FLOOR × s_FD(δ): the image change does not shrink with the step (a floor)
NOT_DETERMINED = "not determined"  # the verdict whose parameter has no std to report (params.json: std null)


@dataclass(frozen=True)
class Verdict:
    """The verdict on one fitted parameter (see the module docstring for the rule)."""

    key: str
    value: float
    sensitivity_fd: float
    sensitivity_ad: float
    std: float
    bound: str | None
    verdict: str
    reason: str
    # s_FD at δ/FINE, taken for a rough parameter only (NaN otherwise)
    sensitivity_fd_fine: float = math.nan

    def as_dict(self) -> dict:
        return {k: (None if isinstance(v, float) and not math.isfinite(v) else v) for k, v in asdict(self).items()}


def sensitivities(problem, u, step: float = STEP) -> dict[str, tuple[float, float]]:
    """``{key: (s_FD, s_AD)}`` at coordinates ``u``: relative image change per unit ln p by
    central differences of ±``step`` in ln p, and by forward-mode AD."""
    observe = _observer(problem)
    u = jnp.asarray(u)
    norm = float(np.linalg.norm(np.asarray(observe(u), np.float64))) or 1.0
    dlog = np.asarray(problem.space.dlogv_du(u), np.float64)  # d ln p / du
    from .fit import compiled_on

    jvp = compiled_on(problem, "image_jvp", lambda: jax.jit(lambda uu, d: jax.jvp(problem.compared, (uu,), (d,))[1]))
    out = {}
    for k, key in enumerate(problem.space.keys):
        e = np.zeros(len(problem.space.keys))
        e[k] = 1.0
        if dlog[k] <= 0:
            out[key] = (0.0, 0.0)
            continue
        fd = _fd_slope(problem, observe, u, k, step, norm)
        tangent = np.asarray(jvp(u, jnp.asarray(e, u.dtype)), np.float64) / dlog[k]
        ad = float(np.linalg.norm(tangent)) / norm
        out[key] = (fd, ad if math.isfinite(ad) else math.nan)
    return out


def fine_sensitivities(problem, u, keys, step: float = STEP / FINE) -> dict[str, float]:
    """``{key: s_FD}`` for ``keys`` at coordinates ``u`` by central differences of ±``step`` in
    ln p (as :func:`sensitivities`; for the floor check of the rough parameters): one rollout
    for the base image and two per key."""
    keys = list(keys)
    if not keys:
        return {}
    observe = _observer(problem)
    u = jnp.asarray(u)
    norm = float(np.linalg.norm(np.asarray(observe(u), np.float64))) or 1.0
    return {key: _fd_slope(problem, observe, u, list(problem.space.keys).index(key), step, norm) for key in keys}


def _observer(problem):
    """What the fit compares: the image as normalised to a photo's total, or as the scan records
    it where the fit models the scan's blur and noise (observation.NAME); else the bare observation."""
    seen = (problem.normalise or any(k.startswith("observation.") for k in problem.space.keys)
            or any(float(v) > 0 for v in getattr(problem, "observation", {}).values()))
    return _compared(problem) if seen else problem.jitted("observe")


def _fd_slope(problem, observe, u, k: int, step: float, norm: float) -> float:
    """|S(ln p_k + step) − S(ln p_k − step)| / (span |S|), the span being what the coordinates
    allow (they are a sigmoid of ln p: a step near a bound is clipped there); NaN if not finite."""
    lo, hi = _coords_step(problem, u, k, -step), _coords_step(problem, u, k, +step)
    span = float(np.log(problem.space.values(hi)[k]) - np.log(problem.space.values(lo)[k]))
    diff = np.asarray(observe(hi), np.float64) - np.asarray(observe(lo), np.float64)
    fd = float(np.linalg.norm(diff)) / (max(span, 1e-12) * norm)
    return fd if math.isfinite(fd) else math.nan


def _compared(problem):
    from .fit import compiled_on

    return compiled_on(problem, "compared", lambda: jax.jit(problem.compared))


def _coords_step(problem, u, k: int, step: float):
    """Coordinates with parameter k moved by ``step`` in ln p (held just inside its bounds)."""
    values = np.asarray(problem.space.values(u), np.float64).copy()
    values[k] *= math.exp(step)
    return jnp.asarray(problem.space.coords(values), jnp.asarray(u).dtype)


def rough(fd: float, ad: float) -> bool:
    """Whether the AD slope ``ad`` and the finite-difference slope ``fd`` differ by more than
    :data:`ROUGH`× (the gradient measures roughness, not the trend)."""
    return math.isfinite(ad) and fd > 0 and not (1.0 / ROUGH <= ad / fd <= ROUGH)


def judge(key: str, value: float, fd: float, ad: float, std: float, bound: str | None,
          fd_fine: float | None = None) -> Verdict:
    """The verdict for one parameter from its sensitivities, Laplace std and bound note;
    ``fd_fine``: s_FD at δ/:data:`FINE` where it was taken (a rough parameter), for the floor check."""
    rel = std / value if value > 0 and math.isfinite(std) else math.inf
    fine = math.nan if fd_fine is None else float(fd_fine)
    weak = []
    if not math.isfinite(fd):  # (_fd_slope's NaN: an image at ±δ was not finite)
        return Verdict(key, value, fd, ad, std, bound, NOT_DETERMINED,
                       f"the image at ln {key} ± {STEP:g} is not finite (a film out of its tries, a rollout whose "
                       "neighbour lists overflowed): no slope was measured", fine)
    if fd < INVISIBLE:
        return Verdict(key, value, fd, ad, std, bound, NOT_DETERMINED,
                       f"the image changes {100 * fd:.2g} % per unit ln {key} (below {100 * INVISIBLE:g} %)", fine)
    if rough(fd, ad) and math.isfinite(fine) and fine > FLOOR * fd and rough(fine, ad):
        return Verdict(key, value, fd, ad, std, bound, NOT_DETERMINED,
                       f"the image changes by {100 * 2 * STEP * fd:.2g} % of itself for ±{STEP:g} in ln {key} and by "
                       f"{100 * 2 * STEP / FINE * fine:.2g} % for ±{STEP / FINE:.2g}: a floor that does not shrink with "
                       "the step (the image is chaotic in it at this scale), not a trend; its std, from the "
                       f"gradient ({ad / fd:.2g}× the finite-difference slope), measures the roughness", fine)
    if not math.isfinite(rel) or rel > 1.0:
        what = "infinite" if not math.isfinite(std) else f"{rel:.2g}× the value"
        return Verdict(key, value, fd, ad, std, bound, NOT_DETERMINED, f"its std is {what}", fine)
    if fd < VISIBLE:
        weak.append(f"the image changes only {100 * fd:.2g} % per unit ln {key}")
    if rel > LOOSE:
        weak.append(f"its std is {rel:.2g}× the value")
    if bound:
        weak.append(f"it ends {bound}")
    if rough(fd, ad):
        weak.append(f"the gradient's slope is {ad / fd:.2g}× the finite-difference slope over ±{STEP:g} in ln p "
                    "(the image is rough in it)")
    if weak:
        return Verdict(key, value, fd, ad, std, bound, "weakly determined", "; ".join(weak), fine)
    return Verdict(key, value, fd, ad, std, bound, "determined",
                   f"the image changes {100 * fd:.2g} % per unit ln {key}, std {100 * rel:.2g} % of the value", fine)


def verdicts(problem, u, std: dict[str, float], bounds: dict[str, str | None] | None = None,
             step: float = STEP, correlation=None) -> dict[str, Verdict]:
    """The verdict of every fitted parameter at coordinates ``u`` (the fit's end), from the
    Laplace stds ``std``, the bound notes ``bounds`` (key → note or None) and, when given, the
    fit's ``correlation`` matrix (in the order of ``problem.space.keys``; :func:`tied_to_bounds`)."""
    bounds = bounds or {}
    sens = sensitivities(problem, u, step)
    values = np.asarray(problem.space.values(jnp.asarray(u)), np.float64)
    # a rough parameter's image change taken again at a third of the step: a floor or a trend
    rough_keys = [key for key, (fd, ad) in sens.items() if fd >= INVISIBLE and rough(fd, ad)]
    fine = fine_sensitivities(problem, u, rough_keys, step / FINE)
    found = {key: judge(key, float(values[k]), *sens[key], float(std.get(key, math.inf)), bounds.get(key),
                        fine.get(key)) for k, key in enumerate(problem.space.keys)}
    return found if correlation is None else tied_to_bounds(found, correlation)


def tied_to_bounds(found: dict[str, Verdict], correlation, limit: float = TIED) -> dict[str, Verdict]:
    """``found`` with each "determined" parameter correlated by |ρ| > ``limit`` with one that
    ends on a bound made "weakly determined", saying with which (``correlation``: the matrix in
    the order of ``found``'s keys)."""
    keys = list(found)
    rho = np.asarray(correlation, np.float64)
    out = dict(found)
    for i, key in enumerate(keys):
        v = found[key]
        if v.verdict != "determined":
            continue
        ties = [(keys[j], rho[i, j]) for j in range(len(keys))
                if j != i and found[keys[j]].bound and math.isfinite(rho[i, j]) and abs(rho[i, j]) > limit]
        if ties:
            other, r = max(ties, key=lambda t: abs(t[1]))
            out[key] = Verdict(v.key, v.value, v.sensitivity_fd, v.sensitivity_ad, v.std, v.bound, "weakly determined",
                               f"it is correlated (ρ = {r:.2f}) with {other}, which ends {found[other].bound}: the "
                               f"bound, not the image, holds their trade-off ({v.reason})", v.sensitivity_fd_fine)
    return out
