"""Density summation with the Akinci boundary term (docs/model.md §2)."""

from __future__ import annotations

import jax.numpy as jnp
from jaxtyping import Array, Float, Int

from ..sph.kernels import Kernel
from ..sph.operators import Box, Pairs, gather, spread


def density(kernel: Kernel, ff: Pairs, fb: Pairs, mass_eff: Float[Array, " n"], rest_density: Float[Array, " n"],
            boundary_volume: Float[Array, " m"], self_mass: Float[Array, " n"] | None = None) -> Float[Array, " n"]:
    """ρ_i = m_i W(0) + Σ_j m_j W_ij + ρ0_i Σ_b V_b W_ib (kg/m³), with effective masses.

    ``self_mass`` (default ``mass_eff``) is the mass in a particle's own term m_i W(0): the full
    mass keeps a particle that is soaking into the paper (effective mass m_i(1 − a_i) → 0)
    seeing its own density, so that its pressure still holds it on the paper (docs/model.md §5).
    """
    own = mass_eff if self_mass is None else self_mass
    fluid = own * kernel.w0() + jnp.sum(gather(mass_eff, ff.j) * ff.w, axis=1)
    wall = rest_density * fb.spread(jnp.sum(gather(boundary_volume, fb.j) * fb.w, axis=1))
    return fluid + wall


def _distance_sq(box: Box, x: Float[Array, "n dim"], x_src: Float[Array, "m dim"], idx: Int[Array, "n k"]
                 ) -> Float[Array, "n k"]:
    """|x_i − x_j|² (m²) over the listed pairs, one axis at a time (see :class:`~jaxpaint.sph.operators.Pairs`)."""
    return sum(box.minimum_image_axis(d, x[:, d][:, None] - gather(x_src[:, d], idx)) ** 2 for d in range(x.shape[1]))


def density_at(kernel: Kernel, box: Box, x: Float[Array, "n dim"], idx_ff: Int[Array, "n k"],
               x_b: Float[Array, "m dim"], idx_fb: Int[Array, "r kb"], mass_eff: Float[Array, " n"],
               rest_density: Float[Array, " n"], boundary_volume: Float[Array, " m"],
               self_mass: Float[Array, " n"] | None = None, rows_fb: Int[Array, " r"] | None = None
               ) -> Float[Array, " n"]:
    """The same sum evaluated at (predicted) positions ``x`` over fixed neighbour lists;
    ``rows_fb``: the targets of ``idx_fb``'s rows when the wall list is compact."""
    own = mass_eff if self_mass is None else self_mass
    w_ff = kernel.w(_distance_sq(box, x, x, idx_ff)) * (idx_ff < x.shape[0])
    x_fb = x if rows_fb is None else gather(x, rows_fb)
    w_fb = kernel.w(_distance_sq(box, x_fb, x_b, idx_fb)) * (idx_fb < x_b.shape[0])
    fluid = own * kernel.w0() + jnp.sum(gather(mass_eff, idx_ff) * w_ff, axis=1)
    wall_sum = jnp.sum(gather(boundary_volume, idx_fb) * w_fb, axis=1)
    wall = rest_density * (wall_sum if rows_fb is None else spread(wall_sum, rows_fb, x.shape[0]))
    return fluid + wall
