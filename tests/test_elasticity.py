"""Viscoelastic strain (docs/model.md §3.1, A.3–A.7) and elastic force (Eq. 5)."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxpaint.physics.elasticity import elastic_accel, update_strain, velocity_gradient
from jaxpaint.sph.kernels import Kernel, lattice_volume
from jaxpaint.sph.neighbors import allocate, make_grid, update
from jaxpaint.sph.operators import Box, make_pairs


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


def spiky_dwdr(r, h, dim):
    """Müller spiky dW/dr written out independently of the package (docs/model.md §2)."""
    c = 10.0 / (math.pi * h**5) if dim == 2 else 15.0 / (math.pi * h**6)
    return np.where(r < h, -3.0 * c * (h - r) ** 2, 0.0)


def spiky_moment(dim, dp, h):
    """λ = (1/dim) Σ_j V r_j (-W'(r_j)) over the lattice, with V = 1/Σ W_poly6 (independent)."""
    n = int(math.ceil(h / dp)) + 1
    pts = lattice(dim, 2 * n + 1, dp) - n * dp
    r = np.linalg.norm(pts, axis=1)
    c6 = 4.0 / (math.pi * h**8) if dim == 2 else 315.0 / (64.0 * math.pi * h**9)
    vol = 1.0 / np.sum(np.where(r < h, c6 * (h * h - r * r) ** 3, 0.0))
    keep = (r > 0) & (r < h)
    return np.sum(vol * r[keep] * -spiky_dwdr(r[keep], h, dim)) / dim


def _run_strain(grad_v, steps, dt, alpha, gamma, elastic, smooth, eps0=None):
    n, d, _ = grad_v.shape
    e0 = jnp.zeros((n, d, d), grad_v.dtype) if eps0 is None else eps0

    @jax.jit
    def run(e0):
        def body(e, _):
            e = update_strain(e, grad_v, dt, alpha, gamma, elastic, smooth)
            return e, e
        return jax.lax.scan(body, e0, None, length=steps)

    return run(e0)


def _dev_norm(e):
    d = e.shape[-1]
    dev = e - np.trace(e, axis1=-2, axis2=-1)[..., None, None] / d * np.eye(d)
    return np.sqrt(np.sum(dev**2, axis=(-2, -1))), dev


@pytest.mark.parametrize("dim", [2, 3])
@pytest.mark.parametrize("smooth", [0.0, 1e-3])
def test_plastic_saturation(x64, dim, smooth):
    """Constant deviatoric rate D' (plus a trace part): ‖ε'‖_F → γ_Y + ‖D'‖_F/α (A.6–A.7)."""
    rng = np.random.default_rng(0)
    dev = rng.normal(size=(dim, dim))
    dev = dev - np.trace(dev) / dim * np.eye(dim)  # traceless, with an antisymmetric part too
    G = np.stack([3.0 * dev + 0.7 * np.eye(dim), 1.5 * dev, 3.0 * dev])
    alpha = np.array([25.0, 60.0, 25.0])
    gamma = np.array([0.1, 0.3, 0.1])
    elastic = np.array([True, True, False])
    steps, dt = 2000, 1e-3  # t = 2 s ≫ 1/α
    e_final, _ = _run_strain(jnp.asarray(G), steps, dt, jnp.asarray(alpha), jnp.asarray(gamma),
                             jnp.asarray(elastic), smooth)
    e_final = np.asarray(e_final)
    Dsym = 0.5 * (G + np.swapaxes(G, 1, 2))
    Ddev = Dsym - np.trace(Dsym, axis1=1, axis2=2)[:, None, None] / dim * np.eye(dim)
    target = gamma + np.sqrt(np.sum(Ddev**2, axis=(1, 2))) / alpha
    norm, edev = _dev_norm(e_final)
    for i in range(2):
        assert abs(norm[i] - target[i]) <= 0.01 * target[i], (norm[i], target[i])
        # the deviator aligns with D'
        cos = np.sum(edev[i] * Ddev[i]) / (norm[i] * np.sqrt(np.sum(Ddev[i] ** 2)))
        assert cos > 0.9999
        # the trace part is never relaxed: tr ε = t tr D
        assert np.trace(e_final[i]) == pytest.approx(steps * dt * np.trace(Dsym[i]), rel=1e-9, abs=1e-12)
        assert np.allclose(e_final[i], e_final[i].T, atol=1e-14)
    # non-elastic particle keeps exactly zero strain
    assert np.all(e_final[2] == 0.0)


def test_no_plasticity_grows_linearly(x64):
    """α = 0: ε(t) = t D with D = sym(∇v) (A.3); the spin is discarded."""
    rng = np.random.default_rng(1)
    G = rng.normal(size=(4, 3, 3))
    steps, dt = 500, 2e-3
    _, traj = _run_strain(jnp.asarray(G), steps, dt, jnp.zeros(4), jnp.full(4, 0.1), jnp.ones(4), 0.0)
    traj = np.asarray(traj)
    Dsym = 0.5 * (G + np.swapaxes(G, 1, 2))
    for n in (1, 17, steps):
        np.testing.assert_allclose(traj[n - 1], n * dt * Dsym, rtol=1e-10, atol=1e-14)


def test_below_yield_is_constant(x64):
    """D = 0 and ‖ε'‖ ≤ γ_Y: ε does not change (exact max); above it, ‖ε'‖ relaxes towards γ_Y."""
    rng = np.random.default_rng(2)
    A = rng.normal(size=(3, 3, 3))
    A = 0.5 * (A + np.swapaxes(A, 1, 2))
    n0, _ = _dev_norm(A)
    gamma = np.array([1.01 * n0[0], 1.0 * n0[1] + 1e-12, 0.5 * n0[2]])
    e_final, traj = _run_strain(jnp.zeros((3, 3, 3)), 300, 1e-3, jnp.full(3, 25.0), jnp.asarray(gamma),
                                jnp.ones(3), 0.0, eps0=jnp.asarray(A))
    traj = np.asarray(traj)
    assert np.array_equal(traj[:, 0], np.broadcast_to(A[0], traj[:, 0].shape))
    np.testing.assert_allclose(traj[:, 1], np.broadcast_to(A[1], traj[:, 1].shape), rtol=1e-12)
    # third particle starts above yield: its deviator decreases monotonically, stays ≥ γ_Y, trace kept
    n_traj, _ = _dev_norm(traj[:, 2])
    assert np.all(np.diff(n_traj) < 0) and np.all(n_traj >= gamma[2] * (1 - 1e-12))
    np.testing.assert_allclose(np.trace(traj[:, 2], axis1=1, axis2=2), np.trace(A[2]), rtol=1e-12)


@pytest.mark.parametrize("dim,n", [(2, 12), (3, 7)])
def test_velocity_gradient_linear_field(x64, dim, n):
    """v = G x + v0 on a lattice: (∇v)_i = λ G for interior particles, λ the kernel's lattice moment."""
    dp = 1e-2
    kernel = Kernel("muller", dim, 2.0 * dp)
    x = lattice(dim, n, dp)
    rng = np.random.default_rng(3)
    G = rng.normal(size=(dim, dim))
    v = x @ G.T + rng.normal(size=dim)
    ff = fluid_pairs(kernel, x)
    rho0 = 1000.0
    m = jnp.full(len(x), rho0 * lattice_volume(kernel, dp))
    gv = np.asarray(velocity_gradient(ff, jnp.asarray(v), m, jnp.full(len(x), rho0)))
    lam = spiky_moment(dim, dp, kernel.h)
    assert 0.8 < lam < 1.0
    interior = np.all((x >= kernel.h - 1e-12) & (x <= (n - 1) * dp - kernel.h + 1e-12), axis=1)
    assert interior.sum() >= 8
    np.testing.assert_allclose(gv[interior], np.broadcast_to(lam * G, gv[interior].shape), rtol=1e-8, atol=1e-10)


def _cloud(dim, n, seed, spacing=1e-2):
    rng = np.random.default_rng(seed)
    side = spacing * n ** (1 / dim)
    return rng.uniform(0, side, size=(n, dim)), rng


def test_elastic_force_conserves_momentum(x64):
    """Σ_i m_i a_i = 0 to round-off with binder and solvent mixed (Eq. 5 on all receivers)."""
    dim = 2
    x, rng = _cloud(dim, 150, 4)
    kernel = Kernel("muller", dim, 2.5e-2)
    ff = fluid_pairs(kernel, x)
    n = len(x)
    m = rng.uniform(0.05, 0.15, n)
    rho = rng.uniform(800, 1200, n)
    A = rng.normal(size=(n, dim, dim)) * 0.1
    eps = 0.5 * (A + np.swapaxes(A, 1, 2))
    binder = rng.uniform(size=n) < 0.5
    mu_e = np.where(binder, rng.uniform(100, 1000, n), 0.0)
    eps = np.where(binder[:, None, None], eps, 0.0)
    a = np.asarray(elastic_accel(ff, jnp.asarray(eps), jnp.asarray(mu_e), jnp.asarray(m), jnp.asarray(rho)))
    scale = np.sum(np.abs(m[:, None] * a))
    assert scale > 0
    assert np.all(np.abs(np.sum(m[:, None] * a, 0)) <= 1e-12 * scale)
    # the solvent does receive the reaction force
    assert np.max(np.abs(a[~binder])) > 1e-3 * np.max(np.abs(a[binder]))
    # negative control: restricting receivers to binder breaks action–reaction
    a_b = a * binder[:, None]
    assert np.max(np.abs(np.sum(m[:, None] * a_b, 0))) > 1e-6 * scale


def test_elastic_sign_matches_pressure(x64):
    """σ = -p I reproduces Eq. (3), written out here by brute force."""
    dim = 2
    x, rng = _cloud(dim, 60, 5)
    h = 2.5e-2
    kernel = Kernel("muller", dim, h)
    ff = fluid_pairs(kernel, x)
    n = len(x)
    m = rng.uniform(0.05, 0.15, n)
    rho = rng.uniform(800, 1200, n)
    p = rng.uniform(0, 500, n)
    mu_e = rng.uniform(100, 1000, n)
    eps = -(p / mu_e)[:, None, None] * np.eye(dim)
    a = np.asarray(elastic_accel(ff, jnp.asarray(eps), jnp.asarray(mu_e), jnp.asarray(m), jnp.asarray(rho)))
    ref = np.zeros((n, dim))
    for i in range(n):
        for j in range(n):
            rij = x[i] - x[j]
            r = np.linalg.norm(rij)
            if i == j or r >= h:
                continue
            gw = spiky_dwdr(r, h, dim) * rij / r
            ref[i] -= m[j] * (p[i] / rho[i] ** 2 + p[j] / rho[j] ** 2) * gw
    np.testing.assert_allclose(a, ref, rtol=1e-9, atol=1e-9 * np.max(np.abs(ref)))


def test_elastic_force_is_stress_divergence(x64):
    """σ_xx = μ_e β x on a lattice: interior a_x = λ μ_e β/ρ0 > 0, a_y = 0 (Eq. 5 ≈ (1/ρ)∇·σ)."""
    dim, n, dp = 2, 12, 1e-2
    kernel = Kernel("muller", dim, 2.0 * dp)
    x = lattice(dim, n, dp)
    ff = fluid_pairs(kernel, x)
    rho0, mu, beta = 1000.0, 500.0, 3.0
    m = jnp.full(len(x), rho0 * lattice_volume(kernel, dp))
    eps = np.zeros((len(x), dim, dim))
    eps[:, 0, 0] = beta * x[:, 0]
    a = np.asarray(elastic_accel(ff, jnp.asarray(eps), jnp.full(len(x), mu), m, jnp.full(len(x), rho0)))
    lam = spiky_moment(dim, dp, kernel.h)
    interior = np.all((x >= kernel.h - 1e-12) & (x <= (n - 1) * dp - kernel.h + 1e-12), axis=1)
    np.testing.assert_allclose(a[interior, 0], lam * mu * beta / rho0, rtol=1e-8)
    np.testing.assert_allclose(a[interior, 1], 0.0, atol=1e-10 * mu * beta / rho0)


def test_gradients_finite_at_zero_strain():
    """Safe norm and softplus: d/d(γ_Y, α, μ_e) are finite at ε = 0 (docs/model.md §7)."""
    dim = 2
    x, rng = _cloud(dim, 40, 6)
    kernel = Kernel("muller", dim, 2.5e-2)
    ff = fluid_pairs(kernel, jnp.asarray(x, jnp.float32))
    n = len(x)
    v = jnp.asarray(rng.normal(size=(n, dim)), jnp.float32)
    m = jnp.full(n, 0.1)
    rho = jnp.full(n, 1000.0)

    def loss(gamma, alpha, mu_e):
        gv = velocity_gradient(ff, v, m, rho)
        e = update_strain(jnp.zeros((n, dim, dim)), gv, 1e-3, alpha, gamma, jnp.ones(n), smooth=1e-3)
        e = update_strain(e, gv, 1e-3, alpha, gamma, jnp.ones(n), smooth=1e-3)
        return jnp.sum(elastic_accel(ff, e, mu_e, m, rho) ** 2)

    g = jax.jit(jax.grad(loss, argnums=(0, 1, 2)))(jnp.full(n, 0.1), jnp.full(n, 25.0), jnp.full(n, 1000.0))
    for gi in g:
        assert np.all(np.isfinite(np.asarray(gi)))
    assert np.any(np.asarray(g[2]) != 0)
