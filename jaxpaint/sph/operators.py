"""SPH sums over a fixed-capacity neighbour list (no paint knowledge).

A :class:`Pairs` holds, for every target ``i`` and slot ``k``, the source index, a 0/1 mask,
the separation ``x_i - x_j`` and the kernel values that several stages of a step share; it is
computed once per step. Gathers use ``mode="fill"`` so that the padding index reads zero.
"""

from __future__ import annotations

import math

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, Float, Int

from .kernels import Kernel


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

    def minimum_image_axis(self, axis: int, d: Float[Array, "..."]) -> Float[Array, "..."]:
        """Displacements ``d`` (m) along one axis, wrapped to the nearest image if it is periodic."""
        length = self.length[axis] if axis < len(self.length) else 0.0
        if not length > 0:
            return d
        return d - length * jnp.round(d / length)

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


def spread(values: Array, rows: Int[Array, " r"], n: int) -> Array:
    """Per-row ``values`` [r, ...] of a compact list put at their targets ``rows`` of ``n``
    targets (zeros at the targets not listed; the padding row index ``n`` is dropped)."""
    out = jnp.zeros((n,) + values.shape[1:], values.dtype)
    return out.at[rows].add(values, mode="drop")


class Pairs(eqx.Module):
    """Geometry of target–source pairs over a neighbour list (one step's worth).

    Vectors per pair are stored by component (``rij_c[d]``, ``grad_c[d]``, each [n, k]): XLA on
    the CPU sums a contiguous [n, k] array over its last axis several times faster than the
    middle axis of an [n, k, dim] one, and every pair sum of a step is a sum over k
    (:func:`component_sum`). ``rij`` and ``grad_w`` give the stacked [n, k, dim] views.

    Over a compact list (:attr:`~jaxpaint.sph.neighbors.NeighborSpec.target_capacity`) row ``k``
    is target ``rows[k]`` (``n_targets`` is the padding); a stage reads per-target values at the
    rows with :meth:`own` and puts per-row sums back with :meth:`spread` (both the identity for a
    list of every target)."""

    j: Int[Array, "r k"]
    mask: Float[Array, "r k"]
    r: Float[Array, "r k"]
    w: Float[Array, "r k"]
    rij_c: tuple[Float[Array, "r k"], ...]
    grad_c: tuple[Float[Array, "r k"], ...]
    rows: Int[Array, " r"] | None = None
    n_targets: int = eqx.field(static=True, default=0)

    def own(self, values: Array) -> Array:
        """Per-target ``values`` [n, ...] at the pairs' rows [r, ...] (0 at padding rows)."""
        return values if self.rows is None else gather(values, self.rows)

    def spread(self, values: Array) -> Array:
        """Per-row ``values`` [r, ...] (sums over a row's pairs) at every target [n, ...]; 0 at
        the targets a compact list does not list (they have no pairs)."""
        return values if self.rows is None else spread(values, self.rows, self.n_targets)

    def put(self, values: Array, base: Array) -> Array:
        """Per-row ``values`` [r, ...] written over per-target ``base`` [n, ...] at the listed
        targets (the others keep ``base``): a stage's new per-target field, exactly."""
        return values if self.rows is None else base.at[self.rows].set(values, mode="drop")

    @property
    def rij(self) -> Float[Array, "n k dim"]:
        """Separations x_i − x_j (m), stacked."""
        return jnp.stack(self.rij_c, axis=-1)

    @property
    def grad_w(self) -> Float[Array, "n k dim"]:
        """Kernel gradients ∇_i W_ij (1/m^{dim+1}), stacked; 0 beyond h."""
        return jnp.stack(self.grad_c, axis=-1)


def make_pairs(kernel: Kernel, box: Box, x_t: Float[Array, "n dim"], x_src: Float[Array, "m dim"],
               idx: Int[Array, "r k"], rows: Int[Array, " r"] | None = None) -> Pairs:
    """Separations and kernel values for every listed pair; entries beyond ``h`` get weight 0.
    ``rows`` (a compact list's :attr:`~jaxpaint.sph.neighbors.NeighborList.rows`): row ``k`` of
    ``idx`` belongs to target ``rows[k]``."""
    n_targets = x_t.shape[0]
    if rows is not None:
        x_t = gather(x_t, rows)
    n_src = x_src.shape[0]
    valid = idx < n_src
    rij_c = tuple(box.minimum_image_axis(d, x_t[:, d][:, None] - gather(x_src[:, d], idx))
                  for d in range(x_t.shape[1]))
    r2 = sum(c * c for c in rij_c)
    inside = valid & (r2 < kernel.h * kernel.h)
    mask = inside.astype(x_t.dtype)
    r = jnp.sqrt(r2 + kernel.eps * kernel.eps)  # safe_norm of the separation
    w = kernel.w(r2) * mask
    radial = kernel.grad_factor(r) * mask
    return Pairs(j=idx, mask=mask, r=r, w=w, rij_c=rij_c, grad_c=tuple(c * radial for c in rij_c), rows=rows,
                 n_targets=n_targets if rows is not None else 0)


def gather_components(field: Float[Array, "m dim"], idx: Int[Array, "n k"]) -> tuple[Float[Array, "n k"], ...]:
    """``field[idx]`` component by component (zeros at the padding index), one [n, k] per axis."""
    return tuple(gather(field[:, d], idx) for d in range(field.shape[1]))


def component_sum(coeff: Float[Array, "n k"], vectors: tuple[Float[Array, "n k"], ...]) -> Float[Array, "n dim"]:
    """Σ_k c_ik v_ik (a vector per target) for pair vectors stored by component."""
    return jnp.stack([jnp.sum(coeff * v, axis=1) for v in vectors], axis=-1)


def dot_sum(a: tuple[Float[Array, "n k"], ...], b: tuple[Float[Array, "n k"], ...]) -> Float[Array, " n"]:
    """Σ_k a_ik · b_ik (a scalar per target) for pair vectors stored by component."""
    return jnp.sum(sum(x * y for x, y in zip(a, b)), axis=1)


def gradient_sum(pairs: Pairs, source_weight: Float[Array, " m"]) -> Float[Array, "n dim"]:
    """Σ_j s_j ∇_i W_ij over the listed pairs (``source_weight`` s is per source particle)."""
    return component_sum(gather(source_weight, pairs.j), pairs.grad_c)


def difference_sum(coeff: Float[Array, "n k ..."], j: Int[Array, "n k"], field: Float[Array, "m ..."],
                   target: Float[Array, "n ..."] | None = None) -> Float[Array, "n ..."]:
    """Σ_j c_ij (f_j − f_i): the symmetric pair sum of the viscosity, diffusion and implicit
    operators. ``coeff`` is [n, k] (one coefficient for every component of ``field``) or has
    ``field``'s trailing shape (one per component). ``target`` (default ``field``) holds the f_i
    when the sources are other particles (the walls). Summed one component at a time (see
    :class:`Pairs`)."""
    own = field if target is None else target
    n, m = own.shape[0], field.shape[0]
    if field.ndim == 1:
        return jnp.sum(coeff * (gather(field, j) - own[:, None]), axis=1)
    width = math.prod(field.shape[1:])
    if width == 0:
        return jnp.zeros(own.shape, jnp.result_type(coeff, field))
    src, tgt = field.reshape(m, width), own.reshape(n, width)
    per_component = coeff.ndim == field.ndim + 1
    cols = jnp.broadcast_to(coeff, coeff.shape[:2] + field.shape[1:]).reshape(coeff.shape[:2] + (width,)) \
        if per_component else None
    out = [jnp.sum((cols[..., c] if per_component else coeff) * (gather(src[:, c], j) - tgt[:, c][:, None]), axis=1)
           for c in range(src.shape[1])]
    return jnp.stack(out, axis=-1).reshape(own.shape)
