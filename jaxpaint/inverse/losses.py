"""Image losses between a simulated and a target pigment-density image (issue 5, item 4).

- :func:`multiscale_l2`: mean squared difference over an image pyramid (2×2 average pooling per
  level), normalised by the target's mean square, so that a coarse level still compares
  blurred shapes when the fine ones do not overlap.
- :func:`sinkhorn`: entropic optimal-transport cost between the two images seen as mass
  distributions on the pixel grid (squared-Euclidean ground cost in metres). Its gradient is
  useful even when the shapes are disjoint: it tells the paint which way to move. The Gibbs
  kernel of a squared-Euclidean cost on a grid is separable, so one kernel application is two
  small matrix products (H×H and W×W), never an (HW)² matrix.
- :func:`mass_mismatch`: relative difference of total pigment.

All are smooth, jittable and differentiable; :func:`image_loss` combines them by weights.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

LOSSES = ("l2", "sinkhorn", "mass")


def _pool(img: Float[Array, "h w"]) -> Float[Array, "h2 w2"]:
    h, w = img.shape
    h2, w2 = h // 2, w // 2
    if h2 == 0 or w2 == 0:
        return img
    return img[: 2 * h2, : 2 * w2].reshape(h2, 2, w2, 2).mean(axis=(1, 3))


def multiscale_l2(sim: Float[Array, "h w"], target: Float[Array, "h w"], levels: int = 3) -> Float[Array, ""]:
    """Σ_levels mean((S_l − T_l)²) / mean(T_l²), S_l and T_l the level-l average-pooled images."""
    total = 0.0
    s, t = sim, target
    for _ in range(levels):
        total = total + jnp.mean((s - t) ** 2) / (jnp.mean(t * t) + 1e-30)
        s, t = _pool(s), _pool(t)
    return total / levels


def _gibbs(n: int, pixel: float, eps: float, dtype) -> Float[Array, "n n"]:
    c = jnp.arange(n, dtype=dtype) * pixel
    return jnp.exp(-((c[:, None] - c[None, :]) ** 2) / eps)


def sinkhorn(sim: Float[Array, "h w"], target: Float[Array, "h w"], pixel_size: float, blur: float | None = None,
             iterations: int = 60) -> Float[Array, ""]:
    """Entropic OT cost ⟨P, C⟩ (m²) between the normalised images (log-domain-free, scaled).

    ``blur`` (m) is the entropic length √ε (default 2 pixels). Masses are normalised to one,
    so the cost compares shapes and positions; :func:`mass_mismatch` compares amounts.
    """
    dtype = sim.dtype
    h, w = sim.shape
    blur = blur or 2.0 * pixel_size
    eps = blur * blur
    a = jnp.maximum(sim, 0.0)
    b = jnp.maximum(target, 0.0)
    a = a / (jnp.sum(a) + 1e-30) + 1e-12
    b = b / (jnp.sum(b) + 1e-30) + 1e-12
    Ky = _gibbs(h, pixel_size, eps, dtype)
    Kx = _gibbs(w, pixel_size, eps, dtype)

    def K(f):
        return Ky @ f @ Kx.T

    def body(_, uv):
        u, v = uv
        u = a / (K(v) + 1e-30)
        v = b / (K(u) + 1e-30)
        return u, v

    u, v = jax.lax.fori_loop(0, iterations, body, (jnp.ones_like(a), jnp.ones_like(b)))
    cy = (jnp.arange(h, dtype=dtype) * pixel_size)
    cx = (jnp.arange(w, dtype=dtype) * pixel_size)
    Cy = (cy[:, None] - cy[None, :]) ** 2
    Cx = (cx[:, None] - cx[None, :]) ** 2
    # ⟨P, C⟩ with P = diag(u) K diag(v) and C = Cy ⊕ Cx (separable sum)
    cost_y = jnp.sum(u * ((Ky * Cy) @ v @ Kx.T))
    cost_x = jnp.sum(u * (Ky @ v @ (Kx * Cx).T))
    return cost_y + cost_x


def mass_mismatch(sim: Float[Array, "h w"], target: Float[Array, "h w"]) -> Float[Array, ""]:
    """((Σ S − Σ T) / Σ T)²."""
    st = jnp.sum(target)
    return ((jnp.sum(sim) - st) / (st + 1e-30)) ** 2


def image_loss(sim: Float[Array, "h w"], target: Float[Array, "h w"], pixel_size: float,
               weights: dict[str, float] | None = None, levels: int = 3) -> Float[Array, ""]:
    """Weighted sum of the losses above; ``weights`` keys from ``LOSSES`` (default l2 only).

    The Sinkhorn term is divided by the image area so that it is dimensionless like the others.
    """
    weights = {"l2": 1.0} if weights is None else dict(weights)
    unknown = set(weights) - set(LOSSES)
    if unknown:
        raise ValueError(f"unknown loss term(s) {sorted(unknown)}; choose from {LOSSES}")
    total = 0.0
    if weights.get("l2", 0.0):
        total = total + weights["l2"] * multiscale_l2(sim, target, levels)
    if weights.get("sinkhorn", 0.0):
        area = (sim.shape[0] * pixel_size) * (sim.shape[1] * pixel_size)
        total = total + weights["sinkhorn"] * sinkhorn(sim, target, pixel_size) / area
    if weights.get("mass", 0.0):
        total = total + weights["mass"] * mass_mismatch(sim, target)
    return total
