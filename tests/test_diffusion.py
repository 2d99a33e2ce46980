"""Pigment diffusion (docs/model.md §4: Eq. 7 and the Eq. 8 proposal)."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxpaint.physics.diffusion import (diffuse, diffusion_number, diffusivity, laplacian_lattice_scale,
                                        pigment_rate, stable_substeps)
from jaxpaint.sph.kernels import Kernel, lattice_volume
from jaxpaint.sph.neighbors import allocate, make_grid, update
from jaxpaint.sph.operators import Box, gather, make_pairs


_update = jax.jit(update, static_argnums=0)


@pytest.fixture
def x64():
    with jax.enable_x64(True):
        yield


def fluid_pairs(kernel: Kernel, x):
    x = jnp.asarray(x)
    xn = np.asarray(x)
    grid = make_grid(xn.min(0), xn.max(0), kernel.h)
    spec = allocate(xn, xn, kernel.h, grid, exclude_self=True)
    nl = _update(spec, x, x)
    assert not bool(nl.overflow)
    return make_pairs(kernel, Box(length=(0.0,) * kernel.dim), x, x, nl.idx)


def lattice(dim, n, dp):
    g = np.meshgrid(*([np.arange(n) * dp] * dim), indexing="ij")
    return np.stack([a.ravel() for a in g], -1)


def summed_density(kernel, ff, m):
    return m * kernel.w0() + jnp.sum(gather(m, ff.j) * ff.w, axis=1)


def spiky_dwdr(r, h, dim):
    c = 10.0 / (math.pi * h**5) if dim == 2 else 15.0 / (math.pi * h**6)
    return np.where(r < h, -3.0 * c * (h - r) ** 2, 0.0)


def brookshaw_lattice_factor(dim, dp, h, reg=0.01):
    """(1/dim) Σ_j V (-r W'(r)) r²/(r² + reg h²) over the lattice, V = 1/Σ W_poly6 (independent)."""
    n = int(math.ceil(h / dp)) + 1
    pts = lattice(dim, 2 * n + 1, dp) - n * dp
    r = np.linalg.norm(pts, axis=1)
    c6 = 4.0 / (math.pi * h**8) if dim == 2 else 315.0 / (64.0 * math.pi * h**9)
    vol = 1.0 / np.sum(np.where(r < h, c6 * (h * h - r * r) ** 3, 0.0))
    r = r[(r > 0) & (r < h)]
    return np.sum(vol * r * -spiky_dwdr(r, h, dim) * r**2 / (r**2 + reg * h * h)) / dim


@pytest.mark.parametrize("dim", [2, 3])
@pytest.mark.parametrize("harmonic", [True, False])
def test_pigment_mass_conserved(x64, dim, harmonic):
    """Σ_i m_i dC_i/dt = 0 to round-off with variable D (Eq. 8) and mixed materials (Eq. 7)."""
    rng = np.random.default_rng(10 + dim)
    n = 150
    x = rng.uniform(0, 1e-2 * n ** (1 / dim), size=(n, dim))
    h = 2.5e-2
    kernel = Kernel("muller", dim, h)
    ff = fluid_pairs(kernel, x)
    m = jnp.asarray(rng.uniform(0.5, 1.5, n) * 1e-3)
    rho = summed_density(kernel, ff, m)
    C = jnp.asarray(rng.uniform(0, 1, (n, 2)) * (rng.uniform(size=(n, 1)) < 0.6))
    omega = jnp.asarray(np.where(rng.uniform(size=n) < 0.5, 1e-6, 3e-6))
    D = diffusivity(ff, C, m, rho, h, omega, curvature_coeff=1.0)
    assert np.all(np.asarray(D) >= np.asarray(omega)[:, None]) and np.all(np.asarray(D) <= 4 * np.asarray(omega)[:, None])
    assert np.ptp(np.asarray(D / omega[:, None])) > 0.1  # D really varies
    rate = pigment_rate(ff, C, D, m, rho, h, harmonic=harmonic)
    total = np.asarray(jnp.sum(m[:, None] * rate, 0))
    scale = np.asarray(jnp.sum(jnp.abs(m[:, None] * rate), 0))
    assert np.all(scale > 0) and np.all(np.abs(total) <= 1e-13 * scale)
    dt = 0.9 / float(diffusion_number(ff, D, m, rho, h, 1.0, harmonic=harmonic)) * 5
    C5 = diffuse(ff, C, D, m, rho, h, dt, substeps=5, harmonic=harmonic)
    np.testing.assert_allclose(np.asarray(jnp.sum(m[:, None] * C5, 0)), np.asarray(jnp.sum(m[:, None] * C, 0)),
                               rtol=1e-13)


@pytest.mark.parametrize("harmonic", [True, False])
def test_two_particle_rate(x64, harmonic):
    """Two particles: Eq. (7) written out by hand, harmonic and arithmetic K_ij."""
    h = 1e-2
    kernel = Kernel("muller", 2, h)
    x = np.array([[0.0, 0.0], [0.6 * h, 0.0]])
    ff = fluid_pairs(kernel, x)
    m = np.array([1e-3, 2e-3])
    rho = np.array([900.0, 1100.0])
    D = np.array([[1e-6], [4e-6]])
    C = np.array([[0.8], [0.1]])
    rate = np.asarray(pigment_rate(ff, jnp.asarray(C), jnp.asarray(D), jnp.asarray(m), jnp.asarray(rho), h,
                                   harmonic=harmonic))
    r = 0.6 * h
    xdotg = r * spiky_dwdr(r, h, 2)  # x_ij·∇_i W_ij = r W'(r)
    a, b = rho[0] * D[0, 0], rho[1] * D[1, 0]
    K = 4 * a * b / (a + b) if harmonic else a + b
    ref0 = m[1] / (rho[0] * rho[1]) * K * (C[0, 0] - C[1, 0]) * xdotg / (r * r + 0.01 * h * h)
    ref1 = m[0] / (rho[0] * rho[1]) * K * (C[1, 0] - C[0, 0]) * xdotg / (r * r + 0.01 * h * h)
    np.testing.assert_allclose(rate[:, 0], [ref0, ref1], rtol=1e-9)
    assert rate[0, 0] < 0 < rate[1, 0]  # from high to low concentration


def test_harmonic_mean_blocks_zero_diffusivity(x64):
    """D = 0 on one side: harmonic K_ij = 0 (no flux), arithmetic K_ij = ρD of the other side."""
    h = 1e-2
    kernel = Kernel("muller", 2, h)
    x = np.array([[0.0, 0.0], [0.5 * h, 0.0]])
    ff = fluid_pairs(kernel, x)
    m, rho = jnp.full(2, 1e-3), jnp.full(2, 1000.0)
    D = jnp.array([[0.0], [1e-6]])
    C = jnp.array([[0.0], [1.0]])
    assert np.all(np.asarray(pigment_rate(ff, C, D, m, rho, h, harmonic=True)) == 0.0)
    assert np.all(np.abs(np.asarray(pigment_rate(ff, C, D, m, rho, h, harmonic=False))) > 0)


def test_diffusivity_constant_and_flat_fields(x64):
    """c_κ = 0 gives D = ω_D exactly; κ = 0 (constant or linear C, interior) gives D = ω_D."""
    dim, n, dp = 2, 14, 1e-3
    h = 2 * dp
    kernel = Kernel("muller", dim, h)
    x = lattice(dim, n, dp)
    ff = fluid_pairs(kernel, x)
    m = jnp.full(len(x), 1000.0 * lattice_volume(kernel, dp))
    rho = summed_density(kernel, ff, m)
    omega = jnp.asarray(np.linspace(1e-7, 2e-7, len(x)))
    rng = np.random.default_rng(3)
    C_rand = jnp.asarray(rng.uniform(size=(len(x), 2)))
    D0 = diffusivity(ff, C_rand, m, rho, h, omega, curvature_coeff=0.0)
    assert np.array_equal(np.asarray(D0), np.broadcast_to(np.asarray(omega)[:, None], (len(x), 2)))
    C_lin = jnp.asarray(np.stack([0.3 + 40.0 * x[:, 0], 0.2 + 10.0 * (x[:, 0] + x[:, 1])], -1))
    diffusivity_j = jax.jit(diffusivity, static_argnums=(4,), static_argnames=("curvature_coeff",))
    D_const = diffusivity_j(ff, jnp.full((len(x), 2), 0.4), m, rho, h, omega, curvature_coeff=1.0)
    np.testing.assert_array_equal(np.asarray(D_const), np.asarray(D0))
    D_lin = np.asarray(diffusivity_j(ff, C_lin, m, rho, h, omega, curvature_coeff=1.0))
    interior = np.all((x >= h - 1e-12) & (x <= (n - 1) * dp - h + 1e-12), axis=1)
    np.testing.assert_allclose(D_lin[interior], np.asarray(D0)[interior], rtol=1e-9)
    # a curved field raises D somewhere, within the bound (1 + c κ̂_max) ω_D
    C_q = jnp.asarray(((x - x.mean(0)) ** 2).sum(1, keepdims=True) / dp**2)
    Dq = np.asarray(diffusivity_j(ff, C_q, m, rho, h, omega, curvature_coeff=1.0))
    w = np.asarray(omega)[:, None]
    assert np.all(Dq >= w) and np.all(Dq <= 4 * w) and np.any(Dq[interior] > 1.5 * w[interior])


def test_gaussian_spreading_and_maximum_principle(x64):
    """Constant D on a static 2D lattice: var_d(t) = var_d(0) + 2Dt per axis, min C0 ≤ C ≤ max C0."""
    dim, n, dp = 2, 40, 1e-3
    h = 2 * dp
    kernel = Kernel("muller", dim, h)
    x = lattice(dim, n, dp)
    x = x - x.mean(0)
    ff = fluid_pairs(kernel, x)
    m = jnp.full(len(x), 1000.0 * lattice_volume(kernel, dp))
    rho = summed_density(kernel, ff, m)
    sigma0 = 3 * dp
    C0 = np.exp(-np.sum(x**2, 1) / (2 * sigma0**2))[:, None]
    omega = 1e-6
    D = diffusivity(ff, jnp.asarray(C0), m, rho, h, jnp.full(len(x), omega), curvature_coeff=0.0)
    t = 0.5 * sigma0**2 / omega  # variance doubles

    lat = brookshaw_lattice_factor(dim, dp, h)
    assert 0.8 < lat < 0.9
    assert laplacian_lattice_scale(kernel, dp) == pytest.approx(1.0 / lat, rel=1e-6)

    def variance(C):
        w = np.asarray(m)[:, None] * np.asarray(C)
        mean = (w * x).sum(0) / w.sum()
        return (w * (x - mean) ** 2).sum(0) / w.sum()

    v0 = variance(C0)
    for scale, expect in ((1.0 / lat, 1.0), (1.0, lat)):
        nsub = int(stable_substeps(ff, D, m, rho, h, t, laplacian_scale=scale))
        assert float(diffusion_number(ff, D, m, rho, h, t / nsub, laplacian_scale=scale)) <= 1.0
        C = np.asarray(jax.jit(lambda c: diffuse(ff, c, D, m, rho, h, t, nsub, laplacian_scale=scale))(jnp.asarray(C0)))
        growth = variance(C) - v0
        np.testing.assert_allclose(growth, expect * 2 * omega * t, rtol=0.02)
        tol = 1e-12 * C0.max()
        assert C.min() >= C0.min() - tol and C.max() <= C0.max() + tol
    # negative control: for a spike, one Euler step 3x beyond the bound breaks the maximum principle
    nsub = int(stable_substeps(ff, D, m, rho, h, t))
    assert nsub > 3
    spike = np.zeros_like(C0)
    spike[np.argmin(np.sum(x**2, 1))] = 1.0
    C_bad = np.asarray(diffuse(ff, jnp.asarray(spike), D, m, rho, h, 3 * t / nsub, 1))
    assert C_bad.min() < -0.5


def test_gradient_wrt_diffusivity_weight(x64):
    """d/dω_D of the second moment after a few sub-steps matches central differences."""
    dim, n, dp = 2, 12, 1e-3
    h = 2 * dp
    kernel = Kernel("muller", dim, h)
    x = lattice(dim, n, dp)
    x = x - x.mean(0)
    ff = fluid_pairs(kernel, x)
    m = jnp.full(len(x), 1000.0 * lattice_volume(kernel, dp))
    rho = summed_density(kernel, ff, m)
    C0 = jnp.asarray(np.exp(-np.sum(x**2, 1) / (2 * (1.5 * dp) ** 2))[:, None])
    xx = jnp.asarray(np.sum(x**2, 1))

    def moment(omega):
        D = diffusivity(ff, C0, m, rho, h, jnp.full(len(x), omega), curvature_coeff=1.0)
        C = diffuse(ff, C0, D, m, rho, h, 0.5, 4)
        return jnp.sum(m * C[:, 0] * xx)

    w0 = 1e-7
    g = float(jax.jit(jax.grad(moment))(w0))
    moment = jax.jit(moment)
    fd = (float(moment(w0 * (1 + 1e-5))) - float(moment(w0 * (1 - 1e-5)))) / (2e-5 * w0)
    assert np.isfinite(g) and g > 0
    assert g == pytest.approx(fd, rel=1e-6)


def test_simulate_raises_the_diffusion_substeps_for_a_diffusivity_set_after_the_build():
    """A larger ω_D set after the preset was built would break the explicit limit of Eq. (7)
    silently; simulate adds sub-steps (with a warning) and the maximum principle holds."""
    import warnings

    import jaxpaint as jp
    from jaxpaint.timestep import diffusion_substeps_needed

    # every preset as built is within the bound (simulate warns about none); flower's Δt sits
    # exactly on it (40 sub-steps in 2D), where float32 parameters must not tip the count over
    for name, dim in [(n, 2) for n in ("watercolor_drop", "watercolor_stroke", "watercolor_wash", "pollock_pour",
                                       "flower", "logo_drop", "viscoelastic_compare")] + [("flower", 3)]:
        built = jp.make_scene(name, dim=dim)
        assert diffusion_substeps_needed(built.cfg, built.params) <= built.cfg.diffusion_substeps, (name, dim)
    scene = jp.make_scene("watercolor_drop", dim=2)
    fast = scene.with_params(scene.params.set("binder.diffusivity_weight", 2e-4))
    need = diffusion_substeps_needed(fast.cfg, fast.params)
    assert need > scene.cfg.diffusion_substeps
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        res = jp.simulate(fast, 20, chunk=20)
    assert any("diffusion sub-steps" in str(w.message) for w in caught)
    assert res.scene.cfg.diffusion_substeps == need
    c = np.asarray(res.state.fluid.pigment)
    assert c.min() >= -1e-6 and c.max() <= float(np.asarray(scene.state.fluid.pigment).max()) + 1e-6
