"""SPH sums over a fixed-capacity neighbour list (no paint knowledge).

A :class:`Pairs` holds, for every target ``i`` and slot ``k``, the source index, a 0/1 mask,
the separation ``x_i - x_j`` and the kernel values that several stages of a step share; it is
computed once per step. Gathers use ``mode="fill"`` so that the padding index reads zero.
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, Float, Int

from .kernels import Kernel, safe_norm


class Box(eqx.Module):
    """Periodic box (static): ``length[d] > 0`` where axis ``d`` is periodic, else 0."""

    length: tuple[float, ...] = eqx.field(static=True)

    def minimum_image(self, rij: Float[Array, "... dim"]) -> Float[Array, "... dim"]:
        """Displacements ``d`` (m) wrapped to the nearest periodic image on periodic axes."""
        if not any(self.length):
            return rij
        L = jnp.asarray(self.length, rij.dtype)
        safe = jnp.where(L > 0, L, 1.0)
        return jnp.where(L > 0, rij - safe * jnp.round(rij / safe), rij)

    def wrap(self, x: Float[Array, "n dim"], origin: tuple[float, ...]) -> Float[Array, "n dim"]:
        """Positions ``x`` (m) wrapped into the box on periodic axes."""
        if not any(self.length):
            return x
        L = jnp.asarray(self.length, x.dtype)
        o = jnp.asarray(origin, x.dtype)
        safe = jnp.where(L > 0, L, 1.0)
        return jnp.where(L > 0, o + jnp.mod(x - o, safe), x)


def gather(field: Array, idx: Int[Array, "n k"]) -> Array:
    """``field[idx]`` with zeros where ``idx`` is the padding index (out of range)."""
    if field.shape[0] == 0:
        return jnp.zeros(idx.shape + field.shape[1:], field.dtype)
    return jnp.take(field, idx, axis=0, mode="fill", fill_value=0)


class Pairs(eqx.Module):
    """Geometry of target–source pairs over a neighbour list (one step's worth)."""

    j: Int[Array, "n k"]
    mask: Float[Array, "n k"]
    rij: Float[Array, "n k dim"]
    r: Float[Array, "n k"]
    w: Float[Array, "n k"]
    grad_w: Float[Array, "n k dim"]


def make_pairs(kernel: Kernel, box: Box, x_t: Float[Array, "n dim"], x_src: Float[Array, "m dim"],
               idx: Int[Array, "n k"]) -> Pairs:
    """Separations and kernel values for every listed pair; entries beyond ``h`` get weight 0."""
    n_src = x_src.shape[0]
    valid = idx < n_src
    xj = gather(x_src, idx)
    rij = box.minimum_image(x_t[:, None, :] - xj)
    r2 = jnp.sum(rij * rij, -1)
    inside = valid & (r2 < kernel.h * kernel.h)
    mask = inside.astype(x_t.dtype)
    r = safe_norm(rij, kernel.eps)
    w = kernel.w(r2) * mask
    gw = kernel.grad_w(rij) * mask[..., None]
    return Pairs(j=idx, mask=mask, rij=rij, r=r, w=w, grad_w=gw)


def gradient_sum(pairs: Pairs, source_weight: Float[Array, " m"]) -> Float[Array, "n dim"]:
    """Σ_j s_j ∇_i W_ij over the listed pairs (``source_weight`` s is per source particle)."""
    return jnp.einsum("nk,nkd->nd", gather(source_weight, pairs.j), pairs.grad_w)


def difference_sum(coeff: Float[Array, "n k ..."], j: Int[Array, "n k"], field: Float[Array, "n ..."]
                   ) -> Float[Array, "n ..."]:
    """Σ_j c_ij (f_j − f_i): the symmetric pair sum of the viscosity, diffusion and implicit
    operators. ``coeff`` is [n, k] (one coefficient for every component of ``field``) or has
    ``field``'s trailing shape (one per component)."""
    diff = gather(field, j) - field[:, None]
    if coeff.ndim == diff.ndim:
        return jnp.sum(coeff * diff, axis=1)
    return jnp.einsum("nk,nk...->n...", coeff, diff)
