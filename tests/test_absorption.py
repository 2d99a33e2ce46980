"""Absorption into the porous paper (docs/model.md §5, Eqs. 9–10 and 9a–9d; soft contact of §7)."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxpaint.physics.absorption import (contact_fraction, deposition_weights, penetration_update, uptake,
                                         washburn_coefficient)
from jaxpaint.sph.kernels import Kernel
from jaxpaint.sph.neighbors import allocate, make_grid, update
from jaxpaint.sph.operators import Box, make_pairs

_update = jax.jit(update, static_argnums=0)


@pytest.fixture
def x64():
    with jax.enable_x64(True):
        yield


def boundary_pairs(kernel: Kernel, x, xb, radius=None):
    """Fluid→boundary pairs from the package's neighbour list (list radius may exceed h)."""
    radius = kernel.h if radius is None else radius
    x, xb = np.asarray(x), np.asarray(xb)
    allp = np.concatenate([x, xb])
    grid = make_grid(allp.min(0), allp.max(0), radius)
    spec = allocate(x, xb, radius, grid, exclude_self=False)
    nl = _update(spec, jnp.asarray(x), jnp.asarray(xb))
    assert not bool(nl.overflow)
    return make_pairs(kernel, Box(length=(0.0,) * kernel.dim), jnp.asarray(x), jnp.asarray(xb), nl.idx)


def washburn_eq9(r_c, gamma_s, theta, eta, p_h):
    """K = r_c² (p_h + p_c)/(8η) with p_c = 2γ cosθ / r_c (Eqs. 9–10 as printed; r_c > 0)."""
    p_c = 2 * gamma_s * np.cos(theta) / r_c
    return r_c**2 * (p_h + p_c) / (8 * eta)


def test_washburn_coefficient(x64):
    r_c = np.array([2.5e-5, 2.5e-4, 1e-6, 3e-5])
    gam = np.array([0.07275, 0.028, 0.07275, 0.05])
    th = np.array([0.0, 0.3, 1.2, 2.0])
    eta = np.array([5.0, 1e-3, 10.0, 1e-2])
    ph = np.array([0.0, 50.0, 1e3, 10.0])
    K = np.asarray(washburn_coefficient(*map(jnp.asarray, (r_c, gam, th, eta, ph))))
    np.testing.assert_allclose(K, washburn_eq9(r_c, gam, th, eta, ph), rtol=1e-12)
    assert K[0] == pytest.approx(9.09375e-8, rel=1e-12)  # docs/model.md §5 timescale check (≈ 9e-8 m²/s)
    assert K[3] < 0  # θ > 90°: no capillary suction
    # r_c = 0: K = 0 exactly, dK/dr_c = 2 γ cosθ/(8η) (no 1/r_c pole)
    K0 = washburn_coefficient(jnp.zeros(1), jnp.full(1, 0.07275), jnp.zeros(1), jnp.full(1, 5.0), jnp.full(1, 100.0))
    assert float(K0[0]) == 0.0
    dK = jax.grad(lambda r: washburn_coefficient(r, 0.07275, 0.0, 5.0, 100.0))(0.0)
    assert float(dK) == pytest.approx(2 * 0.07275 / 40.0, rel=1e-12)
    # inviscid with r_c = 0 is 0, not NaN
    assert float(washburn_coefficient(0.0, 0.07, 0.0, 0.0, 0.0)) == 0.0


def _rollout(l0, K, chi, dt, steps):
    def body(l, _):
        l = penetration_update(l, K, chi, dt)
        return l, l
    return jax.lax.scan(body, l0, None, length=steps)


def test_lucas_washburn_law(x64):
    """Constant K: l(t) = sqrt(l0² + 2 χ K t) after many steps; l never decreases; K < 0 is no flow."""
    K = jnp.array([9.09375e-8, 1e-4, 3e-6, 3e-6, -1e-6, 0.0])
    chi = jnp.array([1.0, 1.0, 1.0, 0.5, 1.0, 1.0])
    l0 = jnp.array([0.0, 0.0, 0.0, 2e-3, 1e-3, 0.0])
    dt, steps = 2e-4, 20000
    lf, traj = jax.jit(_rollout, static_argnums=(4,))(l0, K, chi, dt, steps)
    t = dt * steps
    ref = np.sqrt(np.asarray(l0) ** 2 + 2 * np.asarray(chi) * np.maximum(np.asarray(K), 0) * t)
    np.testing.assert_allclose(np.asarray(lf), ref, rtol=1e-6, atol=0)
    tt = dt * np.arange(1, steps + 1)
    np.testing.assert_allclose(np.asarray(traj[:, 0]), np.sqrt(2 * float(K[0]) * tt), rtol=1e-6)
    assert np.all(np.diff(np.asarray(traj), axis=0) >= 0)
    assert float(lf[5]) == 0.0


def test_zero_capillary_radius_and_gradients(x64):
    """r_c = 0: l ≡ 0 with a finite gradient; for r_c > 0 from l = 0, dl/dr_c matches FD and the law."""
    gam, th, eta, ph, dt, steps = 0.07275, 0.0, 5.0, 80.0, 1e-2, 5

    def l_after(r_c, chi=1.0):
        K = washburn_coefficient(r_c, gam, th, eta, ph)
        l = jnp.zeros(())
        for _ in range(steps):
            l = penetration_update(l, K, chi, dt)
        return l

    f = jax.jit(l_after)
    g = jax.jit(jax.grad(l_after))
    assert float(f(0.0)) == 0.0
    g0 = float(g(0.0))
    assert math.isfinite(g0)
    r_c = 2.5e-5
    gr = float(g(r_c))
    h = 1e-4 * r_c
    fd = (float(f(r_c + h)) - float(f(r_c - h))) / (2 * h)
    assert math.isfinite(gr) and gr > 0
    assert gr == pytest.approx(fd, rel=1e-6)
    # analytic: l = sqrt(2 K T), dl/dr_c = T dK/dr_c / l
    T = steps * dt
    K = washburn_eq9(r_c, gam, th, eta, ph)
    dK = (2 * r_c * ph + 2 * gam * math.cos(th)) / (8 * eta)
    assert gr == pytest.approx(T * dK / math.sqrt(2 * K * T), rel=1e-9)
    # gradient through the contact fraction at l = 0 is finite too
    gchi = jax.grad(lambda c: l_after(r_c, c))(0.0)
    assert math.isfinite(float(gchi))


def _paper_scene(dp=1e-3):
    """A paper line at y = 0 (x in [0, 30 dp]), non-paper wall particles at x < 0, fluid above."""
    xb_paper = np.stack([np.arange(31) * dp, np.zeros(31)], -1)
    xb_wall = np.stack([np.full(6, -2 * dp), np.arange(6) * dp], -1)
    xb = np.concatenate([xb_paper, xb_wall])
    paper = np.array([True] * 31 + [False] * 6)
    return xb, paper


def test_contact_fraction(x64):
    dp = 1e-3
    h = 2 * dp
    kernel = Kernel("muller", 2, h)
    xb, paper = _paper_scene(dp)
    heights = np.array([0.3, 0.8, 1.2, 1.6, 1.9, 2.5, 5.0]) * dp
    x = np.stack([np.full(len(heights), 10.3 * dp), heights], -1)
    x = np.concatenate([x, [[-2.5 * dp, 2.0 * dp]]])  # near the wall only: no paper in reach
    fb = boundary_pairs(kernel, x, xb)
    pm = jnp.asarray(paper)
    d_c = 1.5 * dp
    hard = np.asarray(contact_fraction(fb, pm, d_c, 0.0))
    dmin = np.array([np.min(np.where(paper & (np.linalg.norm(xb - xi, axis=1) < h), np.linalg.norm(xb - xi, axis=1),
                                     np.inf)) for xi in x])
    np.testing.assert_array_equal(hard, (dmin <= d_c).astype(float))
    tau = 0.05 * dp
    soft = np.asarray(contact_fraction(fb, pm, d_c, tau))
    assert soft[-1] == 0.0 and soft[-2] == 0.0  # no paper neighbour → exactly 0
    assert np.all(np.diff(soft[:-2]) < 0)  # farther from the paper, less contact
    # d̃ ∈ [dmin - τ log N, dmin] ⇒ σ((d_c - dmin)/τ) ≤ χ ≤ σ((d_c - dmin + τ log N)/τ)
    npap = np.array([np.sum(paper & (np.linalg.norm(xb - xi, axis=1) < h)) for xi in x])
    sig = lambda z: 1 / (1 + np.exp(-z))
    ok = npap > 0
    lo = sig((d_c - dmin[ok]) / tau)
    hi = sig((d_c - dmin[ok] + tau * np.log(npap[ok])) / tau)
    # (1e-9: the package measures r with the safe norm sqrt(r² + (1e-6 h)²))
    assert np.all(soft[ok] >= lo * (1 - 1e-9)) and np.all(soft[ok] <= hi * (1 + 1e-9))
    # τ → 0 recovers the hard rule (away from the threshold)
    sharp = np.asarray(contact_fraction(fb, pm, d_c, 1e-3 * dp))
    np.testing.assert_allclose(sharp, hard, atol=1e-6)
    # differentiable in positions and d_c, finite
    g = jax.grad(lambda dc: jnp.sum(contact_fraction(fb, pm, dc, tau)))(d_c)
    assert np.isfinite(float(g)) and float(g) > 0


def poly6_2d(r2, h):
    return np.where(r2 < h * h, 4.0 / (math.pi * h**8) * (h * h - r2) ** 3, 0.0)


def _film_over_paper(dp, n_layers=2):
    """Fluid lattice rows above the paper line of :func:`_paper_scene` (x in [5, 25] dp)."""
    xs = np.arange(5, 26) * dp
    return np.concatenate([np.stack([xs, np.full(len(xs), (k + 0.7) * dp)], -1) for k in range(n_layers)])


@pytest.mark.parametrize("f_dep", [1.0, 0.7])
def test_uptake_budgets_and_washburn_depth(x64, f_dep):
    """Σ pore liquid = what the particles gave, pigment split f_dep : 1 − f_dep, walls get nothing,
    and a covered column's depth advances exactly by sqrt(l² + 2KΔt) (Eq. 9c)."""
    dp, H, phi = 1e-3, 5e-3, 0.5
    kernel = Kernel("muller", 2, 2 * dp)
    xb, paper = _paper_scene(dp)
    x = _film_over_paper(dp)
    fb = boundary_pairs(kernel, x, xb, radius=1.5 * kernel.h)
    n = len(x)
    pore_volume = jnp.asarray(np.where(paper, phi * H * dp, 0.0))
    V = jnp.full(n, dp * dp)
    rng = np.random.default_rng(3)
    pig = jnp.asarray(rng.uniform(0, 0.4, (n, 2)))
    material = jnp.asarray(rng.integers(0, 2, n))
    rho0 = jnp.where(material == 0, 1000.0, 1200.0)
    chi = contact_fraction(fb, pore_volume > 0, 1.5 * dp, 0.1 * dp)
    K, dt = jnp.full(n, 2e-5), 1e-3
    sat0 = jnp.asarray(np.where(paper, 0.2, 0.0))
    a0 = jnp.zeros(n)
    out = uptake(fb, pore_volume, sat0, V, a0, chi, K, rho0, pig, material, 2, dp, H, phi, dt, f_dep)
    gave = (np.asarray(out.absorbed) - 0) * dp * dp  # m³ per particle
    np.testing.assert_allclose(np.asarray(out.pore_liquid).sum(0),
                               [gave[np.asarray(material) == k].sum() for k in (0, 1)], rtol=1e-12)
    mass = gave * np.asarray(rho0)
    np.testing.assert_allclose(np.asarray(out.absorbed_mass).sum(), mass.sum(), rtol=1e-12)
    pin = (mass[:, None] * np.asarray(pig)).sum(0)
    np.testing.assert_allclose(np.asarray(out.surface_pigment).sum(0), f_dep * pin, rtol=1e-12)
    np.testing.assert_allclose(np.asarray(out.pore_pigment).sum(0), (1 - f_dep) * pin, rtol=1e-12, atol=1e-30)
    assert np.all(np.asarray(out.absorbed_mass)[~paper] == 0)
    # a column well inside the film is covered: its depth follows Eq. (9c) to round-off
    l0 = 0.2 * H
    inner = np.flatnonzero(paper & (xb[:, 0] > 10 * dp) & (xb[:, 0] < 20 * dp))
    np.testing.assert_allclose(np.asarray(out.depth)[inner], np.sqrt(l0 ** 2 + 2 * 2e-5 * dt), rtol=1e-6)
    # no particle gave more than it offered (its contact share of its liquid)
    assert np.all(np.asarray(out.absorbed) <= np.asarray(chi) * (1 + 1e-12))


def test_a_saturated_column_takes_nothing(x64):
    dp, H, phi = 1e-3, 5e-3, 0.5
    kernel = Kernel("muller", 2, 2 * dp)
    xb, paper = _paper_scene(dp)
    x = _film_over_paper(dp)
    fb = boundary_pairs(kernel, x, xb)
    n = len(x)
    pore_volume = jnp.asarray(np.where(paper, phi * H * dp, 0.0))
    chi = contact_fraction(fb, pore_volume > 0, 1.5 * dp, 0.1 * dp)
    out = uptake(fb, pore_volume, jnp.asarray(paper, float), jnp.full(n, dp * dp), jnp.zeros(n), chi,
                 jnp.full(n, 2e-5), jnp.full(n, 1000.0), jnp.zeros((n, 1)), jnp.zeros(n, int), 1, dp, H, phi, 1e-3)
    assert float(jnp.max(out.absorbed)) == 0.0 and float(jnp.sum(out.pore_liquid)) == 0.0


def test_deposition_weights_are_normalised_poly6(x64):
    dp = 1e-3
    h = 2 * dp
    kernel = Kernel("muller", 2, h)
    xb, paper = _paper_scene(dp)
    x = np.array([[10.3 * dp, 0.8 * dp], [15 * dp, 2.5 * dp], [-2.5 * dp, 2.0 * dp]])
    fb = boundary_pairs(kernel, x, xb, radius=1.5 * h)
    w, has = deposition_weights(fb, jnp.asarray(paper))
    j, w = np.asarray(fb.j), np.asarray(w)
    for i in (0, 1):
        full = np.zeros(len(xb) + 1)
        np.add.at(full, j[i], w[i])
        r2 = np.sum((xb - x[i]) ** 2, 1)
        ref = poly6_2d(r2, h) * paper
        if ref.sum() > 0:
            ref = ref / ref.sum()
        else:  # only beyond h: the nearest paper particle in the list
            ref = np.zeros(len(xb))
            ref[np.argmin(np.where(paper, r2, np.inf))] = 1.0
        np.testing.assert_allclose(full[:-1], ref, rtol=1e-12, atol=1e-15)
    assert list(np.asarray(has)) == [True, True, False] and np.all(w[2] == 0)


def test_uptake_is_differentiable_in_the_washburn_coefficient():
    """From the first contact (l = 0) the drawn liquid depends on K (r_c) smoothly (float32)."""
    dp, H, phi = 1e-3, 5e-3, 0.5
    kernel = Kernel("muller", 2, 2 * dp)
    xb, paper = _paper_scene(dp)
    x = _film_over_paper(dp, 1)
    fb = boundary_pairs(kernel, x.astype(np.float32), xb.astype(np.float32))
    n = len(x)
    pv = jnp.asarray(np.where(paper, phi * H * dp, 0.0), jnp.float32)
    chi = contact_fraction(fb, pv > 0, 1.5 * dp, 0.1 * dp)

    def drawn(K):
        out = uptake(fb, pv, jnp.zeros_like(pv), jnp.full(n, dp * dp), jnp.zeros(n), chi, jnp.full(n, K),
                     jnp.full(n, 1000.0), jnp.full((n, 1), 0.3), jnp.zeros(n, int), 1, dp, H, phi, 1e-3)
        return jnp.sum(out.surface_pigment)

    g = float(jax.grad(drawn)(2e-5))
    assert math.isfinite(g) and g > 0
