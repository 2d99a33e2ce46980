"""Fits of a paint to a dried image through the film phase alone (issue 14): a stroke or a wash
that starts as a brush deposit of physical thickness on the paper (no SPH phase), carried wet to
dry by :func:`jaxpaint.film.phase.run` and compared with the target as the dried pigment density
(kg/m², summed over pigments; docs/model.md §12.2, Eqs. 36–41).

:class:`FilmFitProblem` has the interface of :class:`~jaxpaint.inverse.fit.FitProblem` that
:func:`~jaxpaint.inverse.fit.run_fit` (Adam or Levenberg–Marquardt, tolerances, checkpoints),
:func:`~jaxpaint.inverse.fit.gauss_newton_std` and :func:`~jaxpaint.inverse.identifiability.verdicts`
use, so a film fit ends with the same verdicts and stds as an SPH fit. Its parameters are keyed
``paint.NAME`` with NAME one of :data:`FILM_KEYS` (``diffusivity_weight`` is the film's pigment
dispersion ω_D, the SPH phase's name for it).

For the full pipeline (SPH phase, hand-off, film phase) use ``FitProblem(layer="film")``.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import jax
import numpy as np
from jaxtyping import Array, Float

from ..film import phase
from .fit import ParamSpace, compiled_on
from .losses import image_loss, residuals

# fitted key (MATERIAL.PARAM's PARAM) → FilmPaint field
FILM_KEYS = {"diffusivity_weight": "diffusivity", "viscosity": "viscosity", "capillary_radius": "capillary_radius",
             "surface_tension": "surface_tension", "contact_angle": "contact_angle"}


@dataclass
class FilmFitProblem:
    """A brush deposit to dry, the paint parameters to fit, and the dried image to match.

    ``deposit`` (:class:`~jaxpaint.film.phase.FilmState`) on ``grid`` is carried ``film_seconds``
    (s) on with ``paint`` (:class:`~jaxpaint.film.phase.FilmPaint`) except the fitted keys of
    ``space``; ``target`` is a density image [H, W] (kg/m²) on the grid's cells. A film that
    does not reach ``film_seconds`` within ``film_tries`` tries gives a NaN image (a fit rejects
    the step)."""

    deposit: phase.FilmState
    grid: phase.FilmGrid
    paint: phase.FilmPaint
    space: ParamSpace
    target: np.ndarray
    film_seconds: float = 600.0
    film_tries: int = 400
    loss_weights: dict[str, float] = field(default_factory=lambda: {"l2": 1.0})
    levels: int = 3
    # what FitProblem's callers read: a film fit compares densities on its own grid, no bounds
    # other than the search range, no stability limits
    layer: str = "film"
    normalise: bool = False
    drying: tuple | None = None
    stability: dict = field(default_factory=dict)

    def __post_init__(self):
        t = np.asarray(self.target)
        if t.shape != tuple(self.grid.shape) or not np.all(np.isfinite(t)):
            raise ValueError(f"target must be a finite density image of the grid's shape {tuple(self.grid.shape)}, "
                             f"got shape {t.shape}")
        if not (self.film_seconds > 0 and self.film_tries >= 1):
            raise ValueError(f"film_seconds > 0 and film_tries >= 1 are required, got {self.film_seconds!r}, "
                             f"{self.film_tries!r}")
        for k in self.space.keys:
            mat, name = k.split(".")
            if mat != "paint" or name not in FILM_KEYS:
                raise ValueError(f"a film fit's parameters are paint.NAME with NAME one of {', '.join(FILM_KEYS)}; "
                                 f"got {k!r}")
        if tuple(self.deposit.height.shape) != tuple(self.grid.shape):
            raise ValueError(f"the deposit's fields are {tuple(self.deposit.height.shape)}, the grid is "
                             f"{tuple(self.grid.shape)}")

    @property
    def steps(self) -> int:  # (the key of compiled functions: the film's tries)
        return self.film_tries

    @property
    def shape(self) -> tuple[int, int]:
        return tuple(self.grid.shape)

    @property
    def extent(self) -> tuple[float, float, float, float]:
        return tuple(self.grid.extent)

    @property
    def pixel_size(self) -> float:
        return self.grid.dx

    def paint_at(self, u) -> phase.FilmPaint:
        """The film's paint with the fitted parameters at coordinates ``u``."""
        values = self.space.values(u)
        changes = {FILM_KEYS[k.split(".")[1]]: values[i] for i, k in enumerate(self.space.keys)}
        return dataclasses.replace(self.paint, **changes)

    def dried_state(self, u) -> tuple[phase.FilmState, phase.RunStats]:
        """The film at ``film_seconds`` from the deposit, with the paint at ``u``."""
        return phase.run(self.deposit, self.film_seconds, self.paint_at(u), self.grid, max_steps=self.film_tries)

    def observe(self, u) -> Float[Array, "h w"]:
        """The dried image [H, W] (kg/m², summed over pigments; NaN if the film did not finish)."""
        return phase.dried_density(*self.dried_state(u), self.grid)

    def compare(self, u, target=None):
        return self.observe(u), None

    def compared(self, u, target=None):
        return self.observe(u)

    def _target(self, target):
        return np.asarray(self.target) if target is None else target

    def loss(self, u, target=None):
        """The image loss of :func:`jaxpaint.inverse.losses.image_loss` against ``target``."""
        return image_loss(self.observe(u), self._target(target), self.pixel_size, self.loss_weights, self.levels)

    def residuals(self, u, target=None):
        """Residual vector r(u) with |r|² = :meth:`loss`."""
        return residuals(self.observe(u), self._target(target), self.pixel_size, self.loss_weights, self.levels)

    def jitted(self, name: str):
        """The compiled ``"loss"``, ``"value_and_grad"``, ``"residuals"`` or ``"observe"``."""
        fns = {"loss": lambda: self.loss, "value_and_grad": lambda: jax.value_and_grad(self.loss),
               "residuals": lambda: self.residuals, "observe": lambda: self.observe}
        if name not in fns:
            raise ValueError(f"no compiled {name!r}; choose from {sorted(fns)}")
        return compiled_on(self, name, lambda: jax.jit(fns[name]()))


def film_space(truth_or_start: dict[str, float], spread: float = 10.0) -> ParamSpace:
    """Log-space search bounds [v/spread, v·spread] around each ``paint.NAME`` value."""
    return ParamSpace.create(tuple(truth_or_start), bounds={k: (v / spread, v * spread)
                                                            for k, v in truth_or_start.items()})


__all__ = ["FILM_KEYS", "FilmFitProblem", "film_space"]
