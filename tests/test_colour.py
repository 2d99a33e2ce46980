"""Kubelka–Munk colour (docs/model.md §9.1): layer optics, compositing, pigments, sRGB."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxpaint import colour as km


@pytest.fixture
def x64():
    with jax.enable_x64(True):
        yield


def textbook_layer(K, S):
    """Kubelka–Munk layer as printed (docs/model.md §9.1): a = 1 + K/S, b = √(a²−1),
    c = a sinh(bS) + b cosh(bS), R = sinh(bS)/c, T = b/c (needs S > 0)."""
    a = 1.0 + K / S
    b = np.sqrt(a * a - 1.0)
    c = a * np.sinh(b * S) + b * np.cosh(b * S)
    return np.sinh(b * S) / c, b / c


def textbook_over(K, S, Rg):
    """Reflectance of a KM layer of optical thickness (K, S) over a background Rg (the
    classical hyperbolic solution, Kubelka & Munk 1931)."""
    a = 1.0 + K / S
    b = np.sqrt(a * a - 1.0)
    cth = 1.0 / np.tanh(b * S)
    return (1.0 - Rg * (a - b * cth)) / (a - Rg + b * cth)


# --------------------------------------------------------------------------------------------
# sRGB
# --------------------------------------------------------------------------------------------

def test_srgb_transfer_reference_values(x64):
    lin = jnp.array([0.0, 0.0031308, 0.5, 1.0, 0.2, 1.7, -0.1])
    out = np.asarray(km.to_srgb(lin))
    ref = [0.0, 12.92 * 0.0031308, 1.055 * 0.5 ** (1 / 2.4) - 0.055, 1.0, 1.055 * 0.2 ** (1 / 2.4) - 0.055, 1.0, 0.0]
    np.testing.assert_allclose(out, ref, rtol=1e-12, atol=1e-15)
    assert out[2] == pytest.approx(0.7353569830524495, abs=1e-12)  # the standard sRGB value of linear 0.5
    c = jnp.linspace(0.0, 1.0, 257)
    np.testing.assert_allclose(np.asarray(km.to_srgb(km.from_srgb(c))), np.asarray(c), atol=1e-12)
    g = jax.grad(lambda x: jnp.sum(km.to_srgb(x)))(jnp.array([0.0, 1e-9, 0.3]))
    assert np.all(np.isfinite(np.asarray(g)))


# --------------------------------------------------------------------------------------------
# One layer and compositing
# --------------------------------------------------------------------------------------------

def test_layer_matches_textbook_formula(x64):
    rng = np.random.default_rng(1)
    K = rng.uniform(0.01, 5.0, 200)
    S = rng.uniform(0.01, 5.0, 200)
    R, T = (np.asarray(v) for v in km.layer(jnp.asarray(K), jnp.asarray(S)))
    Rt, Tt = textbook_layer(K, S)
    np.testing.assert_allclose(R, Rt, rtol=1e-11)
    np.testing.assert_allclose(T, Tt, rtol=1e-11)
    # over a background: composite with an opaque ground equals the classical solution
    for Rg in (0.0, 0.5, 0.88, 1.0):
        np.testing.assert_allclose(np.asarray(km.over(R, T, Rg)), textbook_over(K, S, Rg), rtol=1e-10)


def test_layer_limits(x64):
    tk = jnp.array([0.0, 0.3, 2.0, 7.0])
    # no scattering: Beer–Lambert, no reflection
    R, T = km.layer(tk, jnp.zeros(4))
    np.testing.assert_array_equal(np.asarray(R), 0.0)
    np.testing.assert_allclose(np.asarray(T), np.exp(-np.asarray(tk)), rtol=1e-13)
    # no absorption: R = S/(1+S), T = 1/(1+S) (pure scatterer)
    ts = jnp.array([0.0, 1e-6, 0.5, 3.0, 50.0])
    R, T = km.layer(jnp.zeros(5), ts)
    np.testing.assert_allclose(np.asarray(R), np.asarray(ts) / (1 + np.asarray(ts)), rtol=1e-13)
    np.testing.assert_allclose(np.asarray(T), 1 / (1 + np.asarray(ts)), rtol=1e-13)
    # nothing: exactly transparent
    R, T = km.layer(0.0, 0.0)
    assert float(R) == 0.0 and float(T) == 1.0
    # infinitely thick: R_inf = 1 + K/S - sqrt((K/S)^2 + 2K/S), no overflow
    for ratio in (0.01, 1.0, 30.0):
        R, T = km.layer(1e5 * ratio, 1e5)
        rinf = 1 + ratio - math.sqrt(ratio * ratio + 2 * ratio)
        assert float(R) == pytest.approx(rinf, rel=1e-12)
        assert float(T) == 0.0
    # continuity across the series/closed-form switch (|β²| = 1e-4)
    q = np.array([0.999e-4, 1.001e-4])
    tkq = np.sqrt(q)
    R, T = km.layer(jnp.asarray(tkq), jnp.zeros(2))
    np.testing.assert_allclose(np.asarray(T), np.exp(-tkq), rtol=1e-14)


def test_splitting_a_layer_in_two_changes_nothing(x64):
    """Kubelka (1954): two halves of a homogeneous layer composite to the whole layer."""
    rng = np.random.default_rng(2)
    tk = jnp.asarray(rng.uniform(0.0, 4.0, 100))
    ts = jnp.asarray(rng.uniform(0.0, 4.0, 100))
    r, t = km.layer(tk, ts)
    rh, th = km.layer(tk / 2, ts / 2)
    r2, t2 = km.composite(rh, th, rh, th)
    np.testing.assert_allclose(np.asarray(r2), np.asarray(r), rtol=1e-11, atol=1e-15)
    np.testing.assert_allclose(np.asarray(t2), np.asarray(t), rtol=1e-11, atol=1e-15)


# --------------------------------------------------------------------------------------------
# Pigments and images
# --------------------------------------------------------------------------------------------

def test_library_pigments_and_hues():
    for name in ("ultramarine blue", "cadmium red", "hansa yellow", "black", "burnt sienna"):
        assert name in km.LIBRARY_NAMES
    lib = km.pigments(*km.LIBRARY_NAMES)
    assert np.all(np.asarray(lib.absorption) > 0) and np.all(np.asarray(lib.scattering) > 0)
    sw = {n: np.asarray(km.pigment(n).swatch(paper_reflectance=1.0))[0] for n in km.LIBRARY_NAMES}
    b = sw["ultramarine blue"]
    assert b[2] > 1.5 * max(b[0], b[1])
    r = sw["cadmium red"]
    assert r[0] > 2 * max(r[1], r[2])
    y = sw["hansa yellow"]
    assert min(y[0], y[1]) > 3 * y[2]
    s = sw["burnt sienna"]
    assert s[0] > s[1] > s[2]
    k = sw["black"]
    assert k.max() < 0.03 and k.max() - k.min() < 0.01
    assert km.pigment("blue").names == ("ultramarine blue",)
    with pytest.raises(ValueError, match="unknown pigment"):
        km.pigment("unobtainium")


def test_no_pigment_gives_exactly_the_paper():
    pig = km.pigments("ultramarine blue", "burnt sienna", "black")
    paper = jnp.array([0.9, 0.87, 0.8])
    zero = jnp.zeros((5, 7, 3))
    np.testing.assert_array_equal(np.asarray(km.render_colour(zero, pig, paper)), np.broadcast_to(np.asarray(paper), (5, 7, 3)))
    np.testing.assert_array_equal(np.asarray(km.render_layers(zero, zero, pig, 0.88)), np.float32(0.88))
    with jax.enable_x64(True):
        pig64 = km.pigments("hansa yellow", reference_density=0.02)
        out = km.render_colour(jnp.zeros((2, 2, 1)), pig64, 0.85)
        assert out.dtype == jnp.float64
        np.testing.assert_array_equal(np.asarray(out), 0.85)


def test_more_pigment_is_darker_in_absorbing_bands(x64):
    for name in km.LIBRARY_NAMES:
        p = km.pigment(name)
        k, s = np.asarray(p.absorption[0]), np.asarray(p.scattering[0])
        # up to an absorption optical thickness of 10 in the strongest band (beyond it the
        # change per step drops below round-off)
        dens = jnp.linspace(0.0, 10.0 / k.max(), 81)
        rgb = np.asarray(km.render_colour(dens[:, None], p, 0.88))  # [81, 3]
        absorbing = k >= s  # then R_inf <= 2 - sqrt(3) < paper reflectance
        assert absorbing.any() or name == "titanium white", name  # the white absorbs in no band
        for band in np.flatnonzero(absorbing):
            assert np.all(np.diff(rgb[:, band]) < 0), (name, band)
        # a very thick layer shows the pigment's own R_inf = 1 + k/s - sqrt((k/s)^2 + 2k/s)
        thick = np.asarray(km.render_colour(jnp.array([1e4 / s.min()]), p, 0.88))
        q = k / s
        np.testing.assert_allclose(thick, 1 + q - np.sqrt(q * q + 2 * q), rtol=1e-9)


def test_glazing_is_not_rgb_averaging(x64):
    pig = km.pigments("ultramarine blue", "hansa yellow")
    sref = km.DEFAULT_REFERENCE_DENSITY
    blue = jnp.array([sref, 0.0])
    yellow = jnp.array([0.0, sref])
    c_blue = np.asarray(km.render_colour(blue, pig))
    c_yellow = np.asarray(km.render_colour(yellow, pig))
    glaze = np.asarray(km.glaze([yellow, blue], pig))  # blue glazed over dry yellow
    average = 0.5 * (c_blue + c_yellow)
    assert np.max(np.abs(glaze - average)) > 0.1
    # light that crosses both layers is absorbed by both: darker than either alone in R and G
    assert np.all(glaze[:2] < np.minimum(c_blue, c_yellow)[:2])
    # a greenish blue glazed over yellow is green, while the RGB average is grey-beige
    cer = km.pigments("cerulean blue", "hansa yellow")
    green = np.asarray(km.glaze([yellow, blue], cer))
    assert green[1] > 1.5 * max(green[0], green[2])
    avg = 0.5 * (np.asarray(km.render_colour(blue, cer)) + np.asarray(km.render_colour(yellow, cer)))
    assert avg[1] < 1.5 * max(avg[0], avg[2])
    # with weak scattering the two glaze orders nearly agree, but they are not the same
    other = np.asarray(km.glaze([blue, yellow], pig))
    assert np.max(np.abs(other - glaze)) > 1e-4
    # glazing a layer in two equal coats is the same as one coat of the whole
    halves = np.asarray(km.glaze([blue / 2, blue / 2], pig))
    np.testing.assert_allclose(halves, c_blue, rtol=1e-12)


@pytest.mark.parametrize("sref", [1e-3, 0.05])
def test_pigment_from_colour_reproduces_it(x64, sref):
    cases = [((0.45, 0.55, 0.85), (0.05, 0.08, 0.20)),
             ((0.85, 0.30, 0.20), (0.30, 0.05, 0.02)),
             ((0.95, 0.85, 0.25), (0.50, 0.40, 0.01)),
             ((0.30, 0.30, 0.30), (0.02, 0.02, 0.02)),
             ((0.72, 0.36, 0.18), (0.16, 0.07, 0.04))]
    for w, b in cases:
        p = km.pigment_from_colour(w, b, reference_density=sref)
        dens = jnp.array([sref])
        over_white = np.asarray(km.to_srgb(km.render_colour(dens, p, 1.0)))
        over_black = np.asarray(km.to_srgb(km.render_colour(dens, p, 0.0)))
        assert np.max(np.abs(over_white - np.asarray(w))) < 1 / 255, (w, over_white)
        assert np.max(np.abs(over_black - np.asarray(b))) < 1 / 255, (b, over_black)
    # the inversion recovers Curtis's K and S from the colours they produce
    ks = km.pigment("quinacridone rose", reference_density=sref)
    one = jnp.array([sref])
    rw = km.render_colour(one, ks, 1.0)
    rb = km.render_colour(one, ks, 0.0)
    back = km.pigment_from_colour(rw, rb, reference_density=sref, srgb=False)
    np.testing.assert_allclose(np.asarray(back.absorption), np.asarray(ks.absorption), rtol=1e-6)
    np.testing.assert_allclose(np.asarray(back.scattering), np.asarray(ks.scattering), rtol=1e-6)


def test_gradients_finite_and_exact_as_scattering_vanishes(x64):
    """∂colour/∂σ at σ = 0 and for pure absorbers (τ_S ≡ 0) matches central differences."""
    absorber = km.Pigments(jnp.array([[40.0, 80.0, 5.0]]), jnp.zeros((1, 3)), ("ink",))
    mixed = km.pigments("ultramarine blue", "burnt sienna")
    for pig, d0 in ((absorber, jnp.array([0.0])), (absorber, jnp.array([3e-3])),
                    (mixed, jnp.array([0.0, 0.0])), (mixed, jnp.array([1e-12, 0.0])), (mixed, jnp.array([4e-3, 1e-2]))):
        wts = jnp.array([0.3, -0.5, 0.9])
        f = lambda d: jnp.sum(wts * km.to_srgb(km.render_colour(d, pig, 0.88)))  # noqa: E731
        g = np.asarray(jax.grad(f)(d0))
        assert np.all(np.isfinite(g))
        for i in range(d0.shape[0]):
            e = jnp.zeros_like(d0).at[i].set(1e-7)
            fd = (f(d0 + e) - f(d0 - e)) / 2e-7
            assert g[i] == pytest.approx(float(fd), rel=1e-4, abs=1e-6)
    # gradient with respect to the optics
    gk = jax.grad(lambda p: jnp.sum(km.render_colour(jnp.array([1e-2, 2e-3]), p)))(mixed)
    assert np.all(np.isfinite(np.asarray(gk.absorption))) and np.all(np.isfinite(np.asarray(gk.scattering)))
    assert np.all(np.asarray(gk.absorption) < 0)  # more absorption, less light


def test_render_colour_jit_and_vmap():
    pig = km.pigments("ultramarine blue", "cadmium red", "black")
    rng = np.random.default_rng(3)
    dens = jnp.asarray(rng.uniform(0, 0.03, (4, 6, 5, 3)), jnp.float32)
    eager = km.render_colour(dens, pig)
    jitted = jax.jit(km.render_colour)(dens, pig)
    mapped = jax.vmap(lambda d: km.render_colour(d, pig))(dens)
    np.testing.assert_allclose(np.asarray(jitted), np.asarray(eager), rtol=1e-6)
    np.testing.assert_allclose(np.asarray(mapped), np.asarray(eager), rtol=1e-6)
    assert eager.shape == (4, 6, 5, 3) and np.all((np.asarray(eager) >= 0) & (np.asarray(eager) <= 1))
