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
- Statistics, for targets that only share texture with the simulation (the scanned washes were
  edited to tile, so no pixel of them corresponds to a simulated pixel):

  - :func:`spectrum_loss` compares the radially averaged power spectra of the relative density
    fluctuation d/mean(d) − 1 (Hann-windowed, so a non-periodic simulated patch does not leak
    its borders into every frequency), binned in physical frequency (cycles/m), in log space;
  - :func:`edge_loss` compares edge-darkening profiles: the mean relative density d/mean(d) as
    a function of the signed distance (m) to the contour where d crosses its own median (dark
    side positive), so a tide line is a peak just on the dark side of the contour.

  A target of another shape than the simulated image (at the same pixel size) is cut into
  tiles of the simulated image's size (half-tile strides, wrapping around: the target is taken
  as periodic) and its statistics averaged over the tiles (Welch's method), so both sides are
  measured on patches of the same physical size and pixel.

All are smooth, jittable and differentiable in the simulated image (the contour mask and the
distances of :func:`edge_profile` are held constant, the densities carry the gradient);
:func:`image_loss` combines them by weights (``fit.toml``: ``loss = { spectrum = 1.0, edge = 1.0 }``).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

import numpy as np

LOSSES = ("l2", "sinkhorn", "mass", "spectrum", "edge")
PIXEL_LOSSES = ("l2", "sinkhorn")  # the terms that compare pixels: the target on the simulated image's grid
STATISTICS = ("spectrum", "edge")  # the terms that compare statistics: any target at the same pixel size
NOISE_SEED = 20261217  # the fixed draws of a simulated scan's noise (common random numbers: Eq. 44b)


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


def _sq_dist(n: int, pixel: float, dtype) -> Float[Array, "n n"]:
    c = jnp.arange(n, dtype=dtype) * pixel
    return (c[:, None] - c[None, :]) ** 2


def _lse_sep(phi: Float[Array, "h w"], ly: Float[Array, "h h"], lx: Float[Array, "w w"]) -> Float[Array, "h w"]:
    """log Σ_{y', x'} exp(φ(y', x') + ly(y, y') + lx(x, x')), one axis at a time."""
    inner = jax.scipy.special.logsumexp(phi[:, None, :] + lx[None, :, :], axis=2)  # [y', x]
    return jax.scipy.special.logsumexp(inner[None, :, :] + ly[:, :, None], axis=1)  # [y, x]


def sinkhorn(sim: Float[Array, "h w"], target: Float[Array, "h w"], pixel_size: float, blur: float | None = None,
             iterations: int = 60) -> Float[Array, ""]:
    """Entropic optimal-transport cost ⟨P, C⟩ (m²) between the normalised images.

    C = |x − x'|² between pixel centres, ε = ``blur``² (``blur`` in m, default 2 pixels), and P
    the entropic plan found by ``iterations`` Sinkhorn sweeps in the log domain, each applied
    separably along y and x (O(h w (h + w)) per sweep). The log domain matters: the Gibbs kernel
    exp(−C/ε) underflows float32 for shapes more than ~9 blur lengths apart, exactly the case
    this loss exists for. Masses are normalised to one, so the cost compares shapes and
    positions; :func:`mass_mismatch` compares amounts.
    """
    dtype = sim.dtype
    h, w = sim.shape
    blur = blur or 2.0 * pixel_size
    eps = blur * blur
    a = jnp.maximum(sim, 0.0)
    b = jnp.maximum(target, 0.0)
    log_a = jnp.log(a / (jnp.sum(a) + 1e-30) + 1e-12)
    log_b = jnp.log(b / (jnp.sum(b) + 1e-30) + 1e-12)
    Cy, Cx = _sq_dist(h, pixel_size, dtype), _sq_dist(w, pixel_size, dtype)
    ly, lx = -Cy / eps, -Cx / eps

    def body(_, fg):
        f, g = fg
        f = log_a - _lse_sep(g, ly, lx)
        g = log_b - _lse_sep(f, ly, lx)  # C is symmetric
        return f, g

    f, g = jax.lax.fori_loop(0, iterations, body, (jnp.zeros_like(log_a), jnp.zeros_like(log_b)))
    # ⟨P, C⟩ with log P = f ⊕ g − C/ε and C = Cy ⊕ Cx: weight one axis' kernel by its cost
    # (log C = −inf on the diagonal, which logsumexp handles)
    log_cy, log_cx = jnp.log(Cy + 0.0), jnp.log(Cx + 0.0)
    cost_y = jnp.sum(jnp.exp(f + _lse_sep(g, ly + log_cy, lx)))
    cost_x = jnp.sum(jnp.exp(f + _lse_sep(g, ly, lx + log_cx)))
    return cost_y + cost_x


def mass_mismatch(sim: Float[Array, "h w"], target: Float[Array, "h w"]) -> Float[Array, ""]:
    """((Σ S − Σ T) / Σ T)²."""
    st = jnp.sum(target)
    return ((jnp.sum(sim) - st) / (st + 1e-30)) ** 2


def _hann(n: int, dtype) -> Float[Array, " n"]:
    return (0.5 - 0.5 * jnp.cos(2 * jnp.pi * (jnp.arange(n, dtype=dtype) + 0.5) / n)).astype(dtype)


def spectrum_bins(shape: tuple[int, int], pixel_size: float, n_bins: int | None = None) -> np.ndarray:
    """Edges (cycles/m) of the radial frequency bins of an [H, W] image with square pixels
    (``pixel_size`` m): from the lowest non-zero frequency to Nyquist, log-spaced."""
    h, w = shape
    f_lo = 1.0 / (max(h, w) * pixel_size)
    f_hi = 0.5 / pixel_size
    n_bins = n_bins or max(3, int(np.log2(min(h, w))) * 2)
    return np.geomspace(f_lo, f_hi * (1 + 1e-9), n_bins + 1)


def radial_spectrum(img: Float[Array, "h w"], pixel_size: float, edges) -> Float[Array, " b"]:
    """Radially averaged power spectrum of the relative fluctuation d/mean(d) − 1 of ``img``,
    Hann-windowed, averaged over the frequencies in each bin of ``edges`` (cycles/m). The
    spectrum is dimensionless and independent of the density's unit (kg/m² or optical density).
    """
    img = jnp.asarray(img)
    h, w = img.shape
    rel = img / (jnp.mean(img) + 1e-30) - 1.0
    win = _hann(h, img.dtype)[:, None] * _hann(w, img.dtype)[None, :]
    F = jnp.fft.fft2(rel * win)
    power = (jnp.real(F) ** 2 + jnp.imag(F) ** 2) / jnp.sum(win * win)
    fy = np.fft.fftfreq(h, d=pixel_size)
    fx = np.fft.fftfreq(w, d=pixel_size)
    fr = np.sqrt(fy[:, None] ** 2 + fx[None, :] ** 2)
    edges = np.asarray(edges)
    idx = np.digitize(fr, edges) - 1  # bin of each frequency (−1 or len−1: outside)
    onehot = np.stack([(idx == b) for b in range(len(edges) - 1)]).astype(np.float64)  # [b, h, w]
    counts = np.maximum(onehot.sum(axis=(1, 2)), 1.0)
    return jnp.einsum("bhw,hw->b", jnp.asarray(onehot / counts[:, None, None], img.dtype), power)


def tiles(img: np.ndarray, shape: tuple[int, int]) -> list[np.ndarray]:
    """Tiles of ``shape`` cut from ``img`` at half-tile strides, wrapping periodically around
    its edges (statistics targets are taken as periodic: the scanned washes tile seamlessly),
    so that a target smaller than one tile still gives one."""
    h, w = shape
    H, W = img.shape
    sy, sx = max(1, h // 2), max(1, w // 2)
    out = []
    for i in range(max(1, H // sy)):
        rows = np.arange(i * sy, i * sy + h) % H
        for j in range(max(1, W // sx)):
            cols = np.arange(j * sx, j * sx + w) % W
            out.append(img[np.ix_(rows, cols)])
    return out


_STAT_CACHE: dict = {}


def target_statistic(kind: str, target, shape: tuple[int, int], pixel_size: float) -> Array:
    """The ``kind`` ("spectrum" | "edge") statistic of ``target`` averaged over its tiles of the
    simulated image's ``shape``; computed once per target (cached), as a constant."""
    t = np.asarray(target, np.float64)
    key = (kind, tuple(shape), float(pixel_size), t.shape, hash(t.tobytes()))
    if key not in _STAT_CACHE:
        if kind == "spectrum":
            edges = spectrum_bins(shape, pixel_size)
            fn = jax.jit(lambda x: radial_spectrum(x, pixel_size, edges))
        else:
            edges = edge_bins(pixel_size)
            fn = jax.jit(lambda x: edge_profile(x, pixel_size, edges))
        with jax.ensure_compile_time_eval():
            parts = [t] if t.shape == tuple(shape) else tiles(t, shape)
            _STAT_CACHE[key] = np.mean([np.asarray(fn(jnp.asarray(x))) for x in parts], axis=0)
    return _STAT_CACHE[key]


def _members(sim) -> Array:
    """``sim`` as a stack [K, H, W] of simulated images (one image: K = 1)."""
    sim = jnp.asarray(sim)
    return sim[None] if sim.ndim == 2 else sim


def is_zero(noise) -> bool:
    """Whether ``noise`` is the Python number 0 (no draws to add; a traced value is not)."""
    return isinstance(noise, (int, float)) and noise == 0.0


def with_noise(sim: Float[Array, "*k h w"], noise) -> Float[Array, "*k h w"]:
    """``sim`` as a scan with pixel noise records it (Eq. 44b): each image plus ``noise`` × its
    mean times a fixed standard Gaussian draw per pixel (seed :data:`NOISE_SEED`, the same draws
    at every call: common random numbers, so the result is smooth in ``noise``)."""
    sim = jnp.asarray(sim)
    draws = jnp.asarray(np.random.default_rng(NOISE_SEED).standard_normal(sim.shape), sim.dtype)
    return sim + jnp.asarray(noise, sim.dtype) * jnp.mean(sim, axis=(-2, -1), keepdims=True) * draws


def noise_spectrum(shape: tuple[int, int], pixel_size: float, edges) -> np.ndarray:
    """The expected :func:`radial_spectrum` of white noise of unit relative variance on an image
    of ``shape`` (Eq. 44b), per bin of ``edges``: 1 − |W(f)|²/(N Σw²) at each frequency, W the
    Hann window's transform and N the pixel count — the noise's own mean is removed with the
    image's (d/mean − 1), which takes power from the frequencies the window leaks DC into."""
    h, w = shape
    hann = [0.5 - 0.5 * np.cos(2 * np.pi * (np.arange(n) + 0.5) / n) for n in (h, w)]  # as _hann
    win = np.outer(*hann)
    leak = np.abs(np.fft.fft2(win)) ** 2 / (h * w * np.sum(win * win))
    fy, fx = np.fft.fftfreq(h, d=pixel_size), np.fft.fftfreq(w, d=pixel_size)
    fr = np.sqrt(fy[:, None] ** 2 + fx[None, :] ** 2)
    idx = np.digitize(fr, np.asarray(edges)) - 1
    per = 1.0 - leak
    return np.array([per[idx == b].mean() if np.any(idx == b) else 0.0 for b in range(len(edges) - 1)])


def simulated_statistic(kind: str, sim: Float[Array, "*k h w"], pixel_size: float, noise=0.0) -> Float[Array, " b"]:
    """The ``kind`` ("spectrum" | "edge") statistic of the simulated image ``sim`` [H, W], or of
    an ensemble of them [K, H, W] (washes from K deposits of one kind: their mean statistic, the
    expectation a single scan's statistic scatters about; docs/model.md Eq. 44a), as a scan with
    pixel noise of standard deviation ``noise`` × the image's mean would record it (Eq. 44b):
    the spectrum is the members' mean :func:`radial_spectrum` plus noise² times
    :func:`noise_spectrum` (the expected power of white noise of that relative variance under
    the Hann window, less what removing its mean takes near zero frequency); the edge
    profile is the members' mean :func:`edge_profile`, each member with its own fixed Gaussian
    draw (seed :data:`NOISE_SEED`) scaled by ``noise`` (so the contour moves with the noise as a
    scan's does, and the statistic is smooth in ``noise``). ``noise`` may be traced (a fitted
    ``observation.noise``); 0 (a Python number) skips the draws."""
    sims = _members(sim)
    shape = sims.shape[1:]
    noisy = not is_zero(noise)
    if kind == "spectrum":
        edges = spectrum_bins(shape, pixel_size)
        power = jnp.mean(jnp.stack([radial_spectrum(s, pixel_size, edges) for s in sims]), axis=0)
        if not noisy:
            return power
        return power + jnp.asarray(noise, power.dtype) ** 2 * jnp.asarray(noise_spectrum(shape, pixel_size, edges),
                                                                           power.dtype)
    if kind != "edge":
        raise ValueError(f"no statistic {kind!r}; choose from {', '.join(STATISTICS)}")
    edges = edge_bins(pixel_size)
    if noisy:
        sims = with_noise(sims, noise)
    return jnp.mean(jnp.stack([edge_profile(s, pixel_size, edges) for s in sims]), axis=0)


def spectrum_loss(sim: Float[Array, "*k h w"], target, pixel_size: float, floor: float = 1e-8,
                  noise=0.0) -> Float[Array, ""]:
    """mean over frequency bins of (log(P_sim + floor) − log(P_target + floor))², P the
    :func:`radial_spectrum` of each image (the target's averaged over tiles, see module; the
    simulated one as :func:`simulated_statistic` with ``noise``, of one image or an ensemble)."""
    sims = _members(sim)
    ps = simulated_statistic("spectrum", sims, pixel_size, noise)
    pt = jnp.asarray(target_statistic("spectrum", target, sims.shape[1:], pixel_size), ps.dtype)
    return jnp.mean((jnp.log(ps + floor) - jnp.log(pt + floor)) ** 2)


def _signed_distance(mask: np.ndarray | Array, pixel_size: float) -> Array:
    """Signed distance (m) of each pixel centre to the nearest pixel of the other class,
    positive inside ``mask`` (brute force over pixel pairs: images here are ≤ ~64²)."""
    mask = jnp.asarray(mask)
    h, w = mask.shape
    yy, xx = jnp.meshgrid(jnp.arange(h), jnp.arange(w), indexing="ij")
    pts = jnp.stack([yy.ravel(), xx.ravel()], -1).astype(jnp.float32)
    m = mask.ravel()
    d2 = jnp.sum((pts[:, None, :] - pts[None, :, :]) ** 2, -1)
    other = m[:, None] != m[None, :]
    dmin = jnp.sqrt(jnp.min(jnp.where(other, d2, jnp.inf), axis=1))
    dmin = jnp.where(jnp.isfinite(dmin), dmin, 0.0)
    return (jnp.where(m, dmin - 0.5, -(dmin - 0.5)) * pixel_size).reshape(h, w)


def edge_profile(img: Float[Array, "h w"], pixel_size: float, edges) -> Float[Array, " b"]:
    """Edge-darkening profile: mean of d/mean(d) over the pixels in each bin of ``edges`` of
    signed distance (m) to the median contour (positive on the dark side), with one
    pseudo-pixel of value 1 per bin. The contour mask
    and the distances are constants (no gradient); the densities carry the gradient."""
    img = jnp.asarray(img)
    rel = img / (jnp.mean(img) + 1e-30)
    ref = jax.lax.stop_gradient(rel)
    sd = jax.lax.stop_gradient(_signed_distance(ref > jnp.median(ref), pixel_size))
    e = jnp.asarray(edges, img.dtype)
    inbin = ((sd[None] >= e[:-1, None, None]) & (sd[None] < e[1:, None, None])).astype(img.dtype)  # [b,h,w]
    # one pseudo-pixel at the mean (d/mean = 1) per bin: a bin that few or no pixels reach (far
    # from any contour in a small image) reads ≈ 1 instead of jumping with one pixel
    return (jnp.sum(inbin * rel[None], axis=(1, 2)) + 1.0) / (jnp.sum(inbin, axis=(1, 2)) + 1.0)


def edge_bins(pixel_size: float, reach: int = 6) -> np.ndarray:
    """Signed-distance bin edges (m): one pixel wide, ``reach`` pixels to each side."""
    return (np.arange(-reach, reach + 1) * pixel_size).astype(np.float64)


def edge_loss(sim: Float[Array, "*k h w"], target, pixel_size: float, noise=0.0) -> Float[Array, ""]:
    """mean over bins of (profile_sim − profile_target)², :func:`edge_profile` of each (the
    target's averaged over tiles; the simulated one as :func:`simulated_statistic`)."""
    sims = _members(sim)
    ps = simulated_statistic("edge", sims, pixel_size, noise)
    pt = jnp.asarray(target_statistic("edge", target, sims.shape[1:], pixel_size), ps.dtype)
    return jnp.mean((ps - pt) ** 2)


def _check_terms(sim, target, weights: dict, noise) -> None:
    """Loss term names known; the pixel terms (and ``mass``) only for one image on the target's
    grid; ``noise`` only with statistics."""
    unknown = set(weights) - set(LOSSES)
    if unknown:
        raise ValueError(f"unknown loss term(s) {sorted(unknown)}; choose from {LOSSES}")
    used = {k for k, v in weights.items() if v}
    if jnp.ndim(sim) == 3 and used - set(STATISTICS):
        raise ValueError(f"an ensemble of simulated images ({jnp.shape(sim)[0]} members) is compared by its "
                         f"statistics (spectrum, edge) only, got {sorted(used - set(STATISTICS))}")
    if not is_zero(noise) and used - set(STATISTICS):
        raise ValueError(f"a scan's noise enters the statistics (spectrum, edge) only; loss term(s) "
                         f"{sorted(used - set(STATISTICS))} compare pixels")
    if tuple(np.shape(target)) != tuple(jnp.shape(sim)[-2:]):
        pixel = [k for k in PIXEL_LOSSES if weights.get(k, 0.0)]
        if pixel:
            raise ValueError(f"loss term(s) {pixel} compare pixels and need the target on the simulated "
                             f"image's grid {tuple(jnp.shape(sim)[-2:])}, got {tuple(np.shape(target))}; "
                             "use the statistics 'spectrum' and 'edge'")


def image_loss(sim: Float[Array, "*k h w"], target: Float[Array, "h w"], pixel_size: float,
               weights: dict[str, float] | None = None, levels: int = 3, noise=0.0) -> Float[Array, ""]:
    """Weighted sum of the losses above; ``weights`` keys from ``LOSSES`` (default l2 only).

    The Sinkhorn term is divided by the image area so that it is dimensionless like the others.
    ``spectrum`` and ``edge`` accept a target larger than ``sim`` (same pixel size; statistics
    averaged over tiles), an ensemble ``sim`` [K, H, W] and a scan's ``noise`` (relative to the
    mean density: :func:`simulated_statistic`); the pixel terms (``l2``, ``sinkhorn``) and
    ``mass`` need one image of the target's shape.
    """
    weights = {"l2": 1.0} if weights is None else dict(weights)
    _check_terms(sim, target, weights, noise)
    total = 0.0
    if weights.get("l2", 0.0):
        total = total + weights["l2"] * multiscale_l2(sim, target, levels)
    if weights.get("sinkhorn", 0.0):
        area = (sim.shape[0] * pixel_size) * (sim.shape[1] * pixel_size)
        total = total + weights["sinkhorn"] * sinkhorn(sim, target, pixel_size) / area
    if weights.get("mass", 0.0):
        total = total + weights["mass"] * mass_mismatch(sim, target)
    if weights.get("spectrum", 0.0):
        total = total + weights["spectrum"] * spectrum_loss(sim, target, pixel_size, noise=noise)
    if weights.get("edge", 0.0):
        total = total + weights["edge"] * edge_loss(sim, target, pixel_size, noise=noise)
    return total


def residuals(sim: Float[Array, "*k h w"], target, pixel_size: float, weights: dict[str, float] | None = None,
              levels: int = 3, noise=0.0) -> Float[Array, " r"]:
    """A residual vector r with |r|² = :func:`image_loss` for the sum-of-squares terms (``l2``,
    ``mass``, ``spectrum``, ``edge``), for Gauss–Newton / Levenberg–Marquardt steps and the
    Laplace uncertainty. ``sinkhorn`` is not a sum of squares: a ``ValueError``."""
    weights = {"l2": 1.0} if weights is None else dict(weights)
    if weights.get("sinkhorn", 0.0):
        raise ValueError("the 'sinkhorn' loss is not a sum of squares: no residual vector (use Adam)")
    _check_terms(sim, target, weights, noise)
    parts = []
    if weights.get("l2", 0.0):
        s, t = sim, jnp.asarray(target)
        for _ in range(levels):
            scale = jnp.sqrt(weights["l2"] / (levels * s.size * (jnp.mean(t * t) + 1e-30)))
            parts.append(((s - t) * scale).ravel())
            s, t = _pool(s), _pool(t)
    if weights.get("mass", 0.0):
        st = jnp.sum(jnp.asarray(target))
        parts.append(jnp.sqrt(weights["mass"]) * ((jnp.sum(sim) - st) / (st + 1e-30))[None])
    shape = tuple(jnp.shape(sim)[-2:])
    if weights.get("spectrum", 0.0):
        ps = simulated_statistic("spectrum", sim, pixel_size, noise)
        pt = jnp.asarray(target_statistic("spectrum", target, shape, pixel_size), ps.dtype)
        parts.append(jnp.sqrt(weights["spectrum"] / ps.size) * (jnp.log(ps + 1e-8) - jnp.log(pt + 1e-8)))
    if weights.get("edge", 0.0):
        ps = simulated_statistic("edge", sim, pixel_size, noise)
        pt = jnp.asarray(target_statistic("edge", target, shape, pixel_size), ps.dtype)
        parts.append(jnp.sqrt(weights["edge"] / ps.size) * (ps - pt))
    return jnp.concatenate(parts)
