"""Smoothing kernels in 2D and 3D (docs/model.md §2).

Two families, selected by name in the static configuration:

- ``"muller"``: Müller et al. (2003): poly6 for densities and interpolation, the spiky
  gradient for every gradient, the viscosity Laplacian for Eq. (4).
- ``"wendland"``: Wendland C2 for densities and gradients; the viscosity Laplacian is the same
  as in the Müller family (it only enters Eq. 4).

All kernels have compact support ``h`` (the support radius, docs/model.md's ``h``) and are
normalised so that their integral over R^dim is one (the Laplacian is normalised so that
``∫ r² ∇²W dV = 2·dim``, which makes it consistent for quadratic fields). Lengths in metres,
kernel values in m^-dim, gradients in m^-(dim+1).
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

KERNEL_NAMES = ("muller", "wendland")


def safe_norm(r: Float[Array, "... dim"], eps: float) -> Float[Array, "..."]:
    """``sqrt(|r|² + eps²)``: a norm with a finite gradient at r = 0 (docs/model.md §7)."""
    return jnp.sqrt(jnp.sum(r * r, axis=-1) + eps * eps)


@dataclass(frozen=True)
class Kernel:
    """A kernel family at a given dimension and support radius (static, hashable)."""

    name: str
    dim: int
    h: float
    grad_scale: float = 1.0
    lap_scale: float = 1.0

    def __post_init__(self):
        if self.name not in KERNEL_NAMES:
            raise ValueError(f"unknown kernel {self.name!r}; choose one of {KERNEL_NAMES}")
        if self.dim not in (2, 3):
            raise ValueError(f"kernel dimension must be 2 or 3, got {self.dim}")
        if not (self.h > 0 and math.isfinite(self.h)):
            raise ValueError(f"kernel support radius must be positive, got {self.h}")

    # ---- normalisation constants -------------------------------------------------------
    @property
    def _poly6_c(self) -> float:
        h = self.h
        return 4.0 / (math.pi * h**8) if self.dim == 2 else 315.0 / (64.0 * math.pi * h**9)

    @property
    def _spiky_c(self) -> float:
        # W_spiky = c (h - r)^3 ; grad = -3 c (h - r)^2 r_hat
        h = self.h
        return 10.0 / (math.pi * h**5) if self.dim == 2 else 15.0 / (math.pi * h**6)

    @property
    def _wendland_c(self) -> float:
        h = self.h
        return 7.0 / (math.pi * h**2) if self.dim == 2 else 21.0 / (2.0 * math.pi * h**3)

    @property
    def _lap_c(self) -> float:
        h = self.h
        return 40.0 / (math.pi * h**5) if self.dim == 2 else 45.0 / (math.pi * h**6)

    @property
    def eps(self) -> float:
        """Length used to guard r = 0 in gradients (1e-6 h)."""
        return 1e-6 * self.h

    # ---- kernel values ------------------------------------------------------------------
    def w(self, r2: Float[Array, "..."]) -> Float[Array, "..."]:
        """Density kernel W(r) from the squared distance ``r2`` (m²); zero for r ≥ h."""
        h = self.h
        if self.name == "muller":
            d = jnp.maximum(h * h - r2, 0.0)
            return self._poly6_c * d * d * d
        q = jnp.sqrt(jnp.maximum(r2, 0.0)) / h
        t = jnp.maximum(1.0 - q, 0.0)
        return self._wendland_c * t**4 * (1.0 + 4.0 * q)

    def w0(self) -> float:
        """W(0), the self contribution to a density sum."""
        return self._poly6_c * self.h**6 if self.name == "muller" else self._wendland_c

    def dwdr(self, r: Float[Array, "..."]) -> Float[Array, "..."]:
        """Radial derivative dW/dr of the gradient kernel (spiky or Wendland), ≤ 0."""
        h = self.h
        if self.name == "muller":
            t = jnp.maximum(h - r, 0.0)
            return -3.0 * self._spiky_c * t * t
        q = r / h
        t = jnp.maximum(1.0 - q, 0.0)
        return self._wendland_c * (-20.0 * q * t**3) / h

    def grad_factor(self, r: Float[Array, "..."]) -> Float[Array, "..."]:
        """F(r) = dW/dr / r (1/m^{dim+2}, with ``grad_scale``), so that ∇_i W_ij = F(r) (x_i − x_j);
        ``r`` is the guarded norm of :func:`safe_norm`."""
        return self.grad_scale * self.dwdr(r) / r

    def grad_w(self, rij: Float[Array, "... dim"]) -> Float[Array, "... dim"]:
        """∇_i W(x_i - x_j) for ``rij = x_i - x_j``: spiky (Müller) or Wendland gradient."""
        return self.grad_factor(safe_norm(rij, self.eps))[..., None] * rij

    def lap_visc(self, r: Float[Array, "..."]) -> Float[Array, "..."]:
        """Viscosity-kernel Laplacian ∇²W_visc(r) = c (h - r) for r < h (Eq. 4)."""
        return self.lap_scale * self._lap_c * jnp.maximum(self.h - r, 0.0)


def lattice_offsets(dim: int, spacing: float, radius: float, include_self: bool = False):
    """Offsets (numpy, [n, dim]) of a simple cubic lattice of ``spacing`` with 0 < |x| < radius."""
    import numpy as np

    n = int(math.ceil(radius / spacing)) + 1
    rng = np.arange(-n, n + 1)
    grids = np.meshgrid(*([rng] * dim), indexing="ij")
    pts = np.stack([g.ravel() for g in grids], axis=-1).astype(np.float64) * spacing
    r = np.linalg.norm(pts, axis=-1)
    keep = (r < radius) & ((r > 0) | include_self)
    return pts[keep]


@functools.lru_cache(maxsize=256)
def lattice_volume(kernel: Kernel, spacing: float) -> float:
    """Particle volume V = 1 / Σ_lattice W (docs/model.md §1): a cubic lattice then has ρ = ρ0."""
    import numpy as np

    pts = lattice_offsets(kernel.dim, spacing, kernel.h, include_self=True)
    with jax.ensure_compile_time_eval():
        w = np.asarray(kernel.w(jnp.asarray(np.sum(pts**2, -1))), np.float64)
    return float(1.0 / np.sum(w))


@functools.lru_cache(maxsize=256)
def lattice_gradient_sums(kernel: Kernel, spacing: float) -> tuple[float, float]:
    """(|Σ_j ∇W_ij|², Σ_j |∇W_ij|²) over a filled lattice neighbourhood (PCISPH prototype)."""
    import numpy as np

    pts = lattice_offsets(kernel.dim, spacing, kernel.h)
    with jax.ensure_compile_time_eval():
        g = np.asarray(kernel.grad_w(jnp.asarray(-pts)), np.float64)
    s = g.sum(0)
    return float(s @ s), float(np.sum(g * g))


@functools.lru_cache(maxsize=256)
def lattice_corrected(kernel: Kernel, spacing: float) -> Kernel:
    """The kernel with its gradient and Laplacian rescaled to be exact on a cubic lattice.

    Discrete SPH sums over a lattice at h = 2 d_p miss the continuum normalisation: the
    symmetric pressure gradient of a linear field comes out at ``|L|`` times the true one
    (L = Σ_j V (x_i − x_j)_x ∂_x W_ij; 0.94 for Wendland, 0.87 for spiky) and the viscosity
    Laplacian of a quadratic field likewise. One scalar per operator, fixed by the lattice as
    the particle mass is (docs/model.md §1), makes both exact there: a resting column then feels
    exactly ρ0 g of pressure gradient and a Poiseuille profile has the right curvature.
    """
    import numpy as np

    base = Kernel(kernel.name, kernel.dim, kernel.h)
    vol = lattice_volume(base, spacing)
    pts = lattice_offsets(kernel.dim, spacing, kernel.h)
    with jax.ensure_compile_time_eval():
        g = np.asarray(base.grad_w(jnp.asarray(-pts)), np.float64)
        lap = np.asarray(base.lap_visc(jnp.asarray(np.linalg.norm(pts, axis=-1))), np.float64)
    L = float(np.sum(vol * (-pts[:, 0]) * g[:, 0]))
    Q = float(np.sum(vol * pts[:, 0] ** 2 * lap))
    return Kernel(kernel.name, kernel.dim, kernel.h, grad_scale=-1.0 / L, lap_scale=2.0 / Q)
