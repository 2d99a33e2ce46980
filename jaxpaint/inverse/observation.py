"""How a scan records a dried image (docs/model.md §12.4, Eqs. 44a–c): the optics blur it and the
sensor adds noise. A fit that compares a simulated image with a scan's statistics compares them
as the scan would record them, so that a blurred or noisy scan is not read as paint that
disperses or mottles more than it does.

- ``blur``: the standard deviation σ_b (m) of a Gaussian point-spread function, applied to the
  simulated image (:func:`psf_blur`, Eq. 44c);
- ``noise``: the standard deviation σ_n of the scan's pixel noise relative to the image's mean
  density (dimensionless), added to the simulated statistics
  (:func:`jaxpaint.inverse.losses.simulated_statistic`, Eq. 44b).

Both may be fixed (``fit.toml [target] blur = ..., noise = ...``) or fitted with the paint as
``observation.blur`` / ``observation.noise`` (nuisance parameters, each with its verdict).
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

OBSERVATION = {"blur": 0.0, "noise": 0.0}  # what a fit assumes unless told: a sharp, noiseless scan
# a fitted observation parameter's default start and search range: blur in pixels of the
# simulated image (× its pixel size), noise as a share of the mean density
OBSERVATION_START = {"blur": 0.5, "noise": 0.02}
OBSERVATION_RANGE = {"blur": (0.05, 3.0), "noise": (1e-3, 0.5)}
OBSERVATION_UNITS = {"blur": "m", "noise": ""}  # (noise: a share of the mean density)


def psf_blur(image: Float[Array, "*k h w"], sigma, pixel_size: float) -> Float[Array, "*k h w"]:
    """``image`` (or a stack of them) seen through a Gaussian point-spread function of standard
    deviation ``sigma`` (m), Eq. 44c: Î(f) · exp(−2π² σ² |f|²) on the image mirrored about its
    edges (so the borders neither wrap nor darken), cropped back. Exact in the frequency domain,
    so smooth in ``sigma`` down to 0 (the image itself), also below a pixel."""
    image = jnp.asarray(image)
    h, w = image.shape[-2:]
    mirrored = jnp.concatenate([image, image[..., ::-1, :]], axis=-2)
    mirrored = jnp.concatenate([mirrored, mirrored[..., ::-1]], axis=-1)  # [.., 2h, 2w], periodic
    fy = np.fft.fftfreq(2 * h, d=pixel_size)[:, None]
    fx = np.fft.rfftfreq(2 * w, d=pixel_size)[None, :]
    f2 = jnp.asarray(fy ** 2 + fx ** 2, image.dtype)
    sigma = jnp.asarray(sigma, image.dtype)
    transfer = jnp.exp(-2.0 * jnp.pi ** 2 * sigma ** 2 * f2)
    out = jnp.fft.irfft2(jnp.fft.rfft2(mirrored) * transfer, s=(2 * h, 2 * w))
    return out[..., :h, :w].astype(image.dtype)


def observation_bounds(name: str, pixel_size: float) -> tuple[float, float]:
    """The default search range of a fitted ``observation.NAME`` (SI units)."""
    lo, hi = OBSERVATION_RANGE[name]
    scale = pixel_size if name == "blur" else 1.0
    return lo * scale, hi * scale


def observation_start(name: str, pixel_size: float) -> float:
    """The default start of a fitted ``observation.NAME`` (SI units)."""
    return OBSERVATION_START[name] * (pixel_size if name == "blur" else 1.0)


def noise_start(target, shape: tuple[int, int], pixel_size: float) -> float:
    """A start for a fitted ``observation.noise`` read off the scan itself: the σ_n whose white
    floor (Eq. 44b) equals the target's power spectrum in its two highest-frequency bins (an
    upper bound: the paint's own fine texture adds to that power), held inside the search range."""
    from .losses import noise_spectrum, spectrum_bins, target_statistic

    edges = spectrum_bins(shape, pixel_size)
    power = np.asarray(target_statistic("spectrum", target, shape, pixel_size), np.float64)
    floor = noise_spectrum(shape, pixel_size, edges)
    sigma = float(np.sqrt(np.mean(power[-2:] / floor[-2:])))
    lo, hi = OBSERVATION_RANGE["noise"]
    return float(np.clip(sigma, 1.01 * lo, 0.99 * hi)) if np.isfinite(sigma) else OBSERVATION_START["noise"]


__all__ = ["OBSERVATION", "OBSERVATION_RANGE", "OBSERVATION_START", "OBSERVATION_UNITS", "observation_bounds",
           "observation_start", "noise_start", "psf_blur"]
