"""Density summation with the Akinci boundary term (MODEL.md §2)."""

from __future__ import annotations

import jax.numpy as jnp
from jaxtyping import Array, Float, Int

from ..sph.kernels import Kernel
from ..sph.operators import Box, Pairs, gather


def density(kernel: Kernel, ff: Pairs, fb: Pairs, mass_eff: Float[Array, " n"], rest_density: Float[Array, " n"],
            boundary_volume: Float[Array, " m"]) -> Float[Array, " n"]:
    """ρ_i = m_i W(0) + Σ_j m_j W_ij + ρ0_i Σ_b V_b W_ib (kg/m³), with effective masses."""
    fluid = mass_eff * kernel.w0() + jnp.sum(gather(mass_eff, ff.j) * ff.w, axis=1)
    wall = rest_density * jnp.sum(gather(boundary_volume, fb.j) * fb.w, axis=1)
    return fluid + wall


def density_at(kernel: Kernel, box: Box, x: Float[Array, "n dim"], idx_ff: Int[Array, "n k"],
               x_b: Float[Array, "m dim"], idx_fb: Int[Array, "n kb"], mass_eff: Float[Array, " n"],
               rest_density: Float[Array, " n"], boundary_volume: Float[Array, " m"]) -> Float[Array, " n"]:
    """The same sum evaluated at (predicted) positions ``x`` over fixed neighbour lists."""
    rij = box.minimum_image(x[:, None, :] - gather(x, idx_ff))
    w_ff = kernel.w(jnp.sum(rij * rij, -1)) * (idx_ff < x.shape[0])
    rib = box.minimum_image(x[:, None, :] - gather(x_b, idx_fb))
    w_fb = kernel.w(jnp.sum(rib * rib, -1)) * (idx_fb < x_b.shape[0])
    fluid = mass_eff * kernel.w0() + jnp.sum(gather(mass_eff, idx_ff) * w_ff, axis=1)
    wall = rest_density * jnp.sum(gather(boundary_volume, idx_fb) * w_fb, axis=1)
    return fluid + wall
