"""A pour from a moving nozzle: paint held in a can that a hand carries, let go at the nozzle's
exit (docs/model.md §10c, our addition, not the paper's).

All the paint that will be poured exists from t = 0, as a column held in the nozzle above the
exit plane z = z_e. The hand carries the nozzle along the path (m, the horizontal axes: x in
2D, x–y in 3D)

    H(t) = c + w t + a ⊙ sin(ω ⊙ t + φ)                                          (§10c, Eq. N1)

(a drift ``w`` plus a Lissajous figure; the preset's figure of eight is a = (A, 0.4 A), ω = (Ω, 2Ω)).
A particle is *held* while it is above the exit plane and within ``radius`` of the nozzle's
axis, |x_h − H(t)| ≤ r_n and z > z_e; a held particle's motion is prescribed, over the step
from t to t + Δt,

    v_i^{n+1} = ((H(t + Δt) − H(t)) / Δt, −u_e)                                  (Eq. N2)

(the secant of the path, so that the held column's positions follow H exactly step by step,
and the exit speed u_e downwards): the held column translates rigidly with the hand while
flowing out at u_e. The stage replaces a held particle's non-pressure and pressure
accelerations by (v^{n+1} − v^n)/Δt and 0, and resets its elastic strain to 0 (paint at rest in
the can). A particle that has crossed the exit plane is free: gravity, pressure, viscosity and
elasticity act on it as on any other, and its neighbours still in the nozzle hold it by
viscosity and elasticity (the thread hangs from the nozzle).

The held column's prescribed motion is an external constraint: it adds momentum (and energy)
to the paint, as a hand does; no particle is created or destroyed and no mass changes, so mass
is conserved exactly. Held particles keep their place in every SPH sum (the free paint below
the exit sees them as paint), so the pour costs the whole column's particles from the first
step.

The stage runs last in the ``transport`` phase (after the pressure solve), so that it overrides
what the force and pressure stages gave the held particles. An approximation: the implicit
viscosity and the pressure solves before it treat held particles as free unknowns (not as
prescribed, boundary-like velocities), so the free paint just below the exit sees the solved
velocities of its held neighbours, and the pressure reaction on the column is discarded — the
pull of the nozzle on the hanging thread is weaker than a true constraint's; it has no Δt bound of its own (the
held column's speed |v| enters the CFL bound through the particles' velocities).
"""

from __future__ import annotations

from typing import ClassVar

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float

from .base import Stage, StepContext, StepUpdate


class Nozzle(Stage):
    """The moving nozzle of §10c: holds the paint above the exit plane z_e = ``exit_height`` (m)
    within ``radius`` (m) of the hand's path H(t) (Eq. N1: ``centre`` c (m), ``drift`` w (m/s),
    ``amplitude`` a (m), ``frequency`` ω (rad/s), ``offset`` φ (rad), one entry per horizontal
    axis) and moves it with the hand and out at ``exit_speed`` u_e (m/s, Eq. N2)."""

    phase: ClassVar[str] = "transport"
    name: ClassVar[str] = "nozzle"
    exit_height: float = eqx.field(static=True)
    exit_speed: float = eqx.field(static=True)
    radius: float = eqx.field(static=True)
    centre: tuple[float, ...] = eqx.field(static=True)
    drift: tuple[float, ...] = eqx.field(static=True, default=())
    amplitude: tuple[float, ...] = eqx.field(static=True, default=())
    frequency: tuple[float, ...] = eqx.field(static=True, default=())
    offset: tuple[float, ...] = eqx.field(static=True, default=())

    def __post_init__(self):
        object.__setattr__(self, "centre", tuple(float(v) for v in self.centre))  # hashable, as static fields must be
        k = len(self.centre)
        if k not in (1, 2):
            raise ValueError(f"centre has one entry per horizontal axis (1 in 2D, 2 in 3D), got {self.centre}")
        for name in ("drift", "amplitude", "frequency", "offset"):
            value = tuple(float(v) for v in getattr(self, name)) or (0.0,) * k
            if len(value) != k:
                raise ValueError(f"{name} needs {k} entries like centre, got {value}")
            object.__setattr__(self, name, value)
        if not (self.exit_speed >= 0 and self.radius > 0):
            raise ValueError(f"exit_speed must be >= 0 and radius > 0, got {self.exit_speed}, {self.radius}")

    def hand(self, t) -> Float[Array, " k"]:
        """The hand's position H(t) (m) on the horizontal axes at time ``t`` (s), Eq. N1."""
        t = jnp.asarray(t, jnp.result_type(float))  # (an integer time would cast the path's numbers to int)
        c, w, a, om, ph = (jnp.asarray(v, t.dtype) for v in (self.centre, self.drift, self.amplitude,
                                                             self.frequency, self.offset))
        return c + w * t + a * jnp.sin(om * t + ph)

    def held(self, x: Float[Array, "n dim"], t) -> Bool[Array, " n"]:
        """Which particles at positions ``x`` (m) the nozzle holds at time ``t`` (s): above the exit
        plane and within ``radius`` of the nozzle's axis."""
        off = x[:, :-1] - self.hand(t).astype(x.dtype)
        return (x[:, -1] > self.exit_height) & (jnp.sum(off * off, -1) <= self.radius ** 2)

    def velocity(self, t, dt) -> Float[Array, " dim"]:
        """The held paint's velocity (m/s) over the step from ``t`` to ``t + dt`` (s), Eq. N2."""
        horizontal = (self.hand(t + dt) - self.hand(t)) / dt
        return jnp.concatenate([horizontal, -jnp.full((1,), self.exit_speed, horizontal.dtype)])

    def __call__(self, ctx: StepContext, update: StepUpdate) -> StepUpdate:
        f, dt = ctx.fluid, ctx.dt
        held = self.held(f.x, ctx.time)[:, None]
        v_new = self.velocity(ctx.time, dt).astype(f.x.dtype)
        accel = jnp.where(held, (v_new - f.v) / dt, update.accel)
        pressure = jnp.where(held, 0.0, update.pressure_accel)
        fluid = update.fluid
        if fluid.strain is not None:
            fluid = eqx.tree_at(lambda q: q.strain, fluid, jnp.where(held[:, :, None], 0.0, fluid.strain))
        return eqx.tree_at(lambda u: (u.accel, u.pressure_accel, u.fluid), update, (accel, pressure, fluid))
