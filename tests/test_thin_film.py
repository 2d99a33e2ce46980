"""Thin-film flow on the paper grid (jaxpaint.film.thin_film, docs/model.md §12.1, Eqs. 31–35).

Specifications: a small cosine mode of a flat film decays at the analytic linear rate
(h0³/3μ)(γ k⁴ + ρ g k²), in 1D with gravity and in 2D without; a fixed-volume gravity current
spreads as Huppert's (1982) similarity solution, front ∝ t^(1/5) with its prefactor, over a
decade of time under the adaptive step; liquid is conserved to round-off over a long run at
Δt = 1 s with paint parameters; the gradient of a scalar of the final film in μ and γ matches
central differences; Washburn uptake follows l = √(2Kt), stops at saturation and keeps
h + φ l; pigment carried by the flux is conserved."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxpaint.film import thin_film as tf


@pytest.fixture(scope="module", autouse=True)
def x64():
    with jax.enable_x64(True):
        yield


def centres(n, dx):
    return (np.arange(n) + 0.5) * dx


# --------------------------------------------------------------------------- (1) capillary modes

def mode_amplitude(h, h0, shape_fn):
    """Projection of h − h0 on the mode (least squares)."""
    return float(np.sum((np.asarray(h) - h0) * shape_fn) / np.sum(shape_fn * shape_fn))


@pytest.mark.parametrize("case", ["1d_gravity_capillary", "2d_capillary"])
def test_small_mode_decays_at_the_linear_rate(case):
    mu, gamma, rho, h0, eps = 0.1, 0.07, 1000.0, 1e-4, 1e-3
    if case == "1d_gravity_capillary":
        g, n_y, n_x, length = 9.81, 1, 64, 0.016
        x = centres(n_x, length / n_x)
        k = math.pi * 4 / length  # a cosine mode of the no-flux box
        mode = np.cos(k * x)[None, :]
    else:
        g, n_y, n_x, length = 0.0, 24, 32, 0.008
        dx = length / n_x
        x, y = np.meshgrid(centres(n_x, dx), centres(n_y, dx))
        kx, ky = math.pi * 3 / length, math.pi * 2 / (n_y * dx)
        k = math.hypot(kx, ky)
        mode = np.cos(kx * x) * np.cos(ky * y)
    dx = length / n_x
    rate = h0 ** 3 / (3 * mu) * (gamma * k ** 4 + rho * g * k ** 2)  # analytic (Oron et al. 1997)
    film = tf.ThinFilm(viscosity=mu, surface_tension=gamma, density=rho, gravity=g)
    t_end, n = 1.0 / rate, 200
    h_init = jnp.asarray(h0 * (1 + eps * mode))
    h_end = jax.jit(lambda h, d: tf.simulate_fixed(h, d, film, dx))(h_init, jnp.full(n, t_end / n))
    measured = -math.log(mode_amplitude(h_end, h0, mode) / (h0 * eps)) / t_end
    assert abs(measured / rate - 1) < 0.02, (measured, rate)


# --------------------------------------------------------------------------- (2) gravity current

def huppert(volume, c):
    """Source solution of h_t = c (h³ h_x)_x of area ``volume`` (m²): (front x_f(t), profile h(x, t)).

    With τ = c t / 4 it is the porous-medium equation u_τ = (u⁴)_xx, whose Barenblatt solution is
    u = τ^(-1/5) (C − (3/40) x² τ^(-2/5))^(1/3); the area fixes C through B(1/2, 4/3)."""
    kk = 3.0 / 40.0
    beta = math.gamma(0.5) * math.gamma(4 / 3) / math.gamma(11 / 6)
    cc = (volume * math.sqrt(kk) / beta) ** (6 / 5)

    def front(t):
        return math.sqrt(cc / kk) * (c * t / 4) ** 0.2

    def profile(x, t):
        tau = c * t / 4
        return tau ** -0.2 * np.maximum(cc - kk * x ** 2 * tau ** -0.4, 0.0) ** (1 / 3)

    return front, profile


@pytest.mark.parametrize("controller", [tf.Controller(), tf.Controller(doubling=True, change=0.01)],
                         ids=["change_per_step", "step_doubling"])
def test_gravity_current_spreads_as_huppert_1982_over_a_decade(controller):
    mu, rho, g, volume, hp = 0.1, 1000.0, 9.81, 5e-6, 1e-6
    c = rho * g / (3 * mu)
    front, profile = huppert(volume, c)
    # Huppert's planar prefactor: x_f = 1.411 (ρ g (A/2)³ t / 3μ)^(1/5) for the half-area A/2
    assert front(1.0) == pytest.approx(1.411 * (c * (volume / 2) ** 3) ** 0.2, rel=1e-3)
    t0 = (3e-3 / front(1.0)) ** 5  # front at 3 mm
    n, half = 200, 8e-3
    dx = 2 * half / n
    x = centres(n, dx) - half
    h_init = jnp.asarray(np.maximum(profile(x, t0), hp)[None, :])
    film = tf.ThinFilm(viscosity=mu, surface_tension=0.0, density=rho, gravity=g, precursor=hp)
    run = jax.jit(lambda h, t: tf.simulate(h, t, film, dx, dt0=1e-3, controller=controller, max_steps=600))
    ratio = 3.0 / 11.0  # ⟨x²⟩ / x_f² of the similarity profile: B(3/2, 4/3) / B(1/2, 4/3)
    h, t = h_init, t0
    for t_next in (2 * t0, 5 * t0, 10 * t0):
        out = run(h, t_next - t)
        assert bool(out.finished)
        h, t = out.h, t_next
        excess = np.asarray(h[0]) - hp
        x_f = math.sqrt(np.sum(x ** 2 * excess) / np.sum(excess) / ratio)
        assert abs(x_f / front(t) - 1) < 0.05, (t / t0, x_f, front(t))
    assert float(jnp.sum(h)) == pytest.approx(float(jnp.sum(h_init)), rel=1e-12)


# --------------------------------------------------------------------------- (3) mass at large Δt

def paint_blob(shape, dx, thickness=1e-4, hp=2e-6):
    """A rounded oblong blob of paint in the middle third of the grid, on a precursor ``hp``."""
    n_y, n_x = shape
    x, y = np.meshgrid(centres(n_x, dx), centres(n_y, dx))
    half_x, half_y, edge = n_x * dx / 6, n_y * dx / 12, n_y * dx / 6
    d = np.hypot(np.maximum(np.abs(x - x.mean()) - half_x, 0), np.maximum(np.abs(y - y.mean()) - half_y, 0))
    return np.maximum(thickness * np.clip(1 - d / edge, 0, 1), hp)


def test_liquid_is_conserved_to_round_off_at_one_second_steps():
    dx = 2.5e-4
    h_init = jnp.asarray(paint_blob((30, 40), dx))
    film = tf.ThinFilm(viscosity=0.1, surface_tension=0.07, solver_tolerance=1e-6)
    h_end = jax.jit(lambda h, d: tf.simulate_fixed(h, d, film, dx))(h_init, jnp.full(60, 1.0))
    assert bool(jnp.all(jnp.isfinite(h_end)))
    assert float(jnp.max(h_end)) < 0.9 * float(jnp.max(h_init))  # it has flowed (spread)
    assert abs(float(jnp.sum(h_end)) / float(jnp.sum(h_init)) - 1) < 1e-12


# --------------------------------------------------------------------------- (4) gradients

def test_gradient_in_viscosity_and_surface_tension_matches_central_differences():
    dx = 2.5e-4
    h_init = jnp.asarray(paint_blob((8, 12), dx, hp=5e-6))
    dts = jnp.full(4, 0.1)

    def objective(log_mu, log_gamma):
        film = tf.ThinFilm(viscosity=jnp.exp(log_mu), surface_tension=jnp.exp(log_gamma), solver_tolerance=1e-13)
        h = tf.simulate_fixed(h_init, dts, film, dx)
        return jnp.sum(h * h) / jnp.sum(h_init * h_init)  # falls as the film spreads

    args = (jnp.log(0.1), jnp.log(0.07))
    value_and_grad = jax.jit(jax.value_and_grad(objective, argnums=(0, 1)))  # one compilation for both

    def f(*a):
        return value_and_grad(*a)[0]

    grad = value_and_grad(*args)[1]
    e = 1e-4
    fd = ((f(args[0] + e, args[1]) - f(args[0] - e, args[1])) / (2 * e),
          (f(args[0], args[1] + e) - f(args[0], args[1] - e)) / (2 * e))
    for g_ad, g_fd in zip(grad, fd):
        assert abs(float(g_fd)) > 1e-4  # the scalar does depend on both
        assert float(g_ad) == pytest.approx(float(g_fd), rel=1e-5)


# --------------------------------------------------------------------------- optional terms

def test_washburn_uptake_follows_root_t_and_stops_at_saturation():
    K, H, phi, dt = 1e-8, 2e-4, 0.5, 0.01
    h = jnp.asarray([[1e-3, 5e-5]])  # a deep film and one too thin to saturate the paper
    l = jnp.zeros_like(h)
    total = h + phi * l
    for i in range(200):
        h, l = tf.washburn_uptake(h, l, K, H, phi, dt)
        if i == 49:  # t = 0.5 s: free Washburn in the deep column
            assert float(l[0, 0]) == pytest.approx(math.sqrt(2 * K * 0.5), rel=1e-12)
    np.testing.assert_allclose(np.asarray(h + phi * l), np.asarray(total), rtol=0, atol=1e-18)
    assert float(l[0, 0]) == pytest.approx(H, rel=1e-12)  # saturated at H: it drinks no more
    assert float(h[0, 1]) == pytest.approx(0.0, abs=1e-18)  # the thin film drank all it had
    assert float(l[0, 1]) == pytest.approx(5e-5 / phi, rel=1e-12)


def test_pigment_carried_by_the_film_flux_is_conserved_and_moves_with_the_liquid():
    dx = 2.5e-4
    h = jnp.asarray(paint_blob((12, 16), dx))
    sigma = jnp.stack([h * 2.0, jnp.ones_like(h) * 1e-6], axis=-1)  # a uniform concentration, and not
    film = tf.ThinFilm(viscosity=0.1, surface_tension=0.07)

    @jax.jit
    def flow(h, sigma):
        def one(carry, _):
            h, sigma = carry
            r = tf.step(h, 0.05, film, dx)
            return (r.h, tf.advect_pigment(sigma, h, r.qx, r.qy, 0.05, dx)), None
        return jax.lax.scan(one, (h, sigma), None, length=5)[0]

    h, sigma = flow(h, sigma)
    np.testing.assert_allclose(np.asarray(jnp.sum(sigma, axis=(0, 1))),
                               [2.0 * float(jnp.sum(paint_blob((12, 16), dx))), 1e-6 * 12 * 16], rtol=1e-12)
    assert float(jnp.min(sigma)) >= 0
    # a uniform concentration stays uniform to first order where the liquid goes (σ/h ≈ 2)
    wet = np.asarray(h) > 2e-5
    np.testing.assert_allclose(np.asarray(sigma[..., 0])[wet] / np.asarray(h)[wet], 2.0, rtol=0.05)


# --------------------------------------------------------------------------- (6) pinning, Eq. 33a

@pytest.fixture(scope="module")
def spreading_stroke():
    """A 1D stroke section 0.1 mm thick and 4 mm wide with 0.25 mm soft edges on 16 mm of dry
    paper (2 µm precursor), flowed 60 s at μ = 0.05 Pa s with and without pinning (ℓ_pin = 5 µm):
    13 times the decay time of its slowest mode (4.5 s)."""
    n, length, hp = 128, 16e-3, 2e-6
    dx = length / n
    x = centres(n, dx) - length / 2
    h0 = jnp.asarray((hp + 1e-4 * 0.5 * (1 - np.tanh((np.abs(x) - 2e-3) / 0.25e-3)))[None, :])
    out = {}
    for pin in (0.0, 5e-6):
        film = tf.ThinFilm(viscosity=0.05, surface_tension=0.07, precursor=hp, pin_thickness=pin)
        out[pin] = tf.simulate(h0, 60.0, film, dx, max_steps=400)
    return x, dx, hp, h0, out


def _wet_width(h, hp, dx):
    return float(np.sum(np.asarray(h)[0] - hp > 1e-6)) * dx


def test_a_pinned_stroke_keeps_its_edge_where_an_unpinned_one_spreads_over_the_precursor(spreading_stroke):
    x, dx, hp, h0, out = spreading_stroke
    free, pinned = out[0.0], out[5e-6]
    assert bool(free.finished) and bool(pinned.finished)
    w0 = _wet_width(h0, hp, dx)
    assert _wet_width(free.h, hp, dx) > w0 + 8 * dx  # spreads by more than 1 mm in 60 s
    assert abs(_wet_width(pinned.h, hp, dx) - w0) <= 2 * dx  # the edge stays within a cell of where it was


def test_a_pinned_stroke_conserves_its_liquid_and_rests_as_the_gravity_capillary_meniscus(spreading_stroke):
    # at rest p = ρ g h − γ h'' is uniform: h = α − β cosh(x/ℓ_c), ℓ_c = √(γ/ρg) = 2.67 mm (the
    # meniscus of a ridge pinned at its edges), fitted over the middle 3 mm
    x, dx, hp, h0, out = spreading_stroke
    pinned = np.asarray(out[5e-6].h)[0]
    assert np.sum(pinned) == pytest.approx(float(np.sum(h0)), rel=1e-12)
    lc = math.sqrt(0.07 / (1000.0 * 9.81))
    mid = np.abs(x) < 1.5e-3
    basis = np.stack([np.ones(mid.sum()), np.cosh(x[mid] / lc)], 1)
    coef, *_ = np.linalg.lstsq(basis, pinned[mid], rcond=None)
    assert coef[1] < 0  # a cap: thickest in the middle
    assert np.abs(basis @ coef - pinned[mid]).max() < 1e-3 * pinned.max()
