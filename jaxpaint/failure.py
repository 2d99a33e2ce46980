"""Failures of a rollout as a named enumeration, carried as data inside ``jit`` and raised at the boundary.

The step records the first broken limit in ``state.health`` (:class:`~jaxpaint.state.Health`:
step, :class:`Failure` code, particle count); neighbour-list overflow is carried by the lists
themselves. :func:`raise_if_failed` turns either into an exception where the caller wants one
(``rollout(..., throw=True)``, as diffrax raises a failed solve at the boundary); the driver
(:mod:`jaxpaint.driver`) grows overflowing lists instead and raises
:class:`~jaxpaint.driver.SimulationError` with a suggested Δt for the rest.
"""

from __future__ import annotations

import enum

import equinox as eqx
import jax.numpy as jnp


class Failure(enum.IntEnum):
    """Why a rollout is no longer trustworthy (``Health.bad_code``)."""

    NONE = 0
    NON_FINITE = 1
    COMPRESSION = 2
    SPEED = 3
    SOLVER_NOT_CONVERGED = 4
    NEIGHBOUR_OVERFLOW = 5

    @property
    def description(self) -> str:
        """The failure in words, as error messages name it."""
        return DESCRIPTIONS[self]


DESCRIPTIONS = {
    Failure.NONE: "no failure",
    Failure.NON_FINITE: "non-finite position or velocity (NaN/Inf)",
    Failure.COMPRESSION: "density error past the limit",
    Failure.SPEED: "speed past the limit",
    Failure.SOLVER_NOT_CONVERGED: "implicit solve not converged (relative residual past the limit)",
    Failure.NEIGHBOUR_OVERFLOW: "neighbour list overflow (more neighbours than the lists hold; "
                                "jaxpaint.simulate grows the lists and re-runs)",
}


def describe(code: int) -> str:
    """The words for failure code ``code`` (an unknown code is named as such)."""
    try:
        return Failure(int(code)).description
    except ValueError:
        return f"failure code {int(code)}"


def raise_if_failed(state):
    """``state``, with a runtime error attached (``equinox.branched_error_if``) that fires if the
    health record holds a failure or a neighbour list overflowed. Works inside and outside
    ``jit``, under ``vmap`` (if any element failed) and under ``grad``."""
    h = state.health
    overflow = state.fluid_nbrs.overflow | state.boundary_nbrs.overflow
    code = jnp.where(h.bad_step >= 0, h.bad_code, jnp.where(overflow, int(Failure.NEIGHBOUR_OVERFLOW), 0))
    msgs = [f"rollout failed: {describe(c)}" + ("" if c in (Failure.NONE, Failure.NEIGHBOUR_OVERFLOW) else
                                                 "; state.health.bad_step holds the first step (run with "
                                                 "throw=False to inspect it, or use jaxpaint.simulate for a "
                                                 "suggested time step)")
            for c in range(len(Failure))]
    return eqx.branched_error_if(state, code > 0, code, msgs)
