"""Specification tests for the SPH smoothing kernels (jaxpaint/sph/kernels.py, docs/model.md §2).

Every "expected" value here comes from an independent source: a numerical quadrature done in
this file with numpy (float64), a kernel formula written out in this file, or ``jax.grad`` of
such a formula. Nothing is compared against a number produced by the code under test.
"""

from __future__ import annotations

import functools
import math
import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxpaint.sph.kernels import Kernel, lattice_corrected, lattice_volume

FAMILIES = ("muller", "wendland")
DIMS = (2, 3)
# a realistic support radius (paint at millimetre resolution) and a unit one
H_VALUES = (1.0, 2.5e-3)
# a non-unit h everywhere (a wrong power of h in a constant shows), both h for the integrals
CASES = [(name, dim, 2.5e-3) for name in FAMILIES for dim in DIMS]
CASES_BOTH_H = [(name, dim, h) for name in FAMILIES for dim in DIMS for h in H_VALUES]


def case_id(c):
    return f"{c[0]}-{c[1]}d-h{c[2]:g}"


def sphere_area(dim: int, r):
    """Surface measure of the sphere of radius r in R^dim (2πr or 4πr²)."""
    return 2.0 * math.pi * r if dim == 2 else 4.0 * math.pi * r * r


def radial_integral(f, h: float, dim: int, n: int = 96) -> float:
    """∫_{|x|<h} f(|x|) dV by Gauss-Legendre in r (exact for polynomials of degree < 2n)."""
    t, wq = np.polynomial.legendre.leggauss(n)
    r = 0.5 * h * (t + 1.0)
    vals = np.asarray(f(r), np.float64)
    return float(0.5 * h * np.sum(wq * vals * sphere_area(dim, r)))


# ---- independent reference formulas (docs/model.md §2 and the brief) ----------------------------

def poly6_ref(r, h, dim):
    c = 4.0 / (np.pi * h**8) if dim == 2 else 315.0 / (64.0 * np.pi * h**9)
    return np.where(r < h, c * (h * h - r * r) ** 3, 0.0)


def wendland_ref(r, h, dim):
    c = 7.0 / (np.pi * h**2) if dim == 2 else 21.0 / (2.0 * np.pi * h**3)
    q = r / h
    return np.where(q < 1.0, c * (1.0 - q) ** 4 * (1.0 + 4.0 * q), 0.0)


def spiky_scalar(x, h, dim):
    """W_spiky(x) = c (h - |x|)^3, written here (jax, for jax.grad)."""
    c = 10.0 / (math.pi * h**5) if dim == 2 else 15.0 / (math.pi * h**6)
    r = jnp.sqrt(jnp.sum(x * x))
    return c * jnp.maximum(h - r, 0.0) ** 3


def random_offsets(rng, n, dim, h, rmin=0.05, rmax=0.98):
    """n random vectors with rmin·h < |x| < rmax·h, in random directions."""
    d = rng.normal(size=(n, dim))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    r = rng.uniform(rmin, rmax, size=(n, 1)) * h
    return d * r


# ---- normalisation ----------------------------------------------------------------------

@pytest.mark.parametrize("case", CASES_BOTH_H, ids=case_id)
def test_density_kernel_integrates_to_one_radial(case):
    name, dim, h = case
    k = Kernel(name, dim, h)
    with jax.enable_x64(True):
        total = radial_integral(lambda r: k.w(jnp.asarray(r * r)), h, dim)
    assert total == pytest.approx(1.0, rel=1e-9)


@pytest.mark.parametrize("name", FAMILIES)
@pytest.mark.parametrize("dim", DIMS)
def test_density_kernel_integrates_to_one_cartesian(name, dim):
    """Midpoint rule on a Cartesian grid: checks that ``w`` takes the *squared* distance of
    actual vectors (not only radial samples)."""
    h = 0.7
    n = 400 if dim == 2 else 90
    dx = 2.0 * h / n
    ax = -h + dx * (np.arange(n) + 0.5)
    grids = np.meshgrid(*([ax] * dim), indexing="ij")
    r2 = sum(g**2 for g in grids).ravel()
    k = Kernel(name, dim, h)
    with jax.enable_x64(True):
        total = float(np.sum(np.asarray(k.w(jnp.asarray(r2)))) * dx**dim)
    assert total == pytest.approx(1.0, rel=2e-3)


@pytest.mark.parametrize("case", CASES, ids=case_id)
def test_density_kernel_matches_reference_formula(case):
    name, dim, h = case
    k = Kernel(name, dim, h)
    r = np.linspace(0.0, 1.5 * h, 301)
    ref = poly6_ref(r, h, dim) if name == "muller" else wendland_ref(r, h, dim)
    with jax.enable_x64(True):
        got = np.asarray(k.w(jnp.asarray(r * r)))
    np.testing.assert_allclose(got, ref, rtol=1e-12, atol=1e-12 * ref.max())


@pytest.mark.parametrize("case", CASES, ids=case_id)
def test_w0_is_w_at_zero(case):
    name, dim, h = case
    k = Kernel(name, dim, h)
    ref = poly6_ref(np.array(0.0), h, dim) if name == "muller" else wendland_ref(np.array(0.0), h, dim)
    assert k.w0() == pytest.approx(float(ref), rel=1e-12)


@pytest.mark.parametrize("case", CASES, ids=case_id)
def test_density_kernel_positive_and_decreasing_inside_support(case):
    name, dim, h = case
    k = Kernel(name, dim, h)
    r = np.linspace(0.0, 0.999 * h, 200)
    with jax.enable_x64(True):
        w = np.asarray(k.w(jnp.asarray(r * r)))
    assert np.all(w > 0)
    assert np.all(np.diff(w) < 0)


# ---- gradient ---------------------------------------------------------------------------

@pytest.mark.parametrize("case", CASES, ids=case_id)
def test_grad_w_equals_autodiff_of_gradient_kernel(case):
    """Müller: the spiky kernel W = c (h - r)^3 (written here). Wendland: kernel.w itself."""
    name, dim, h = case
    k = Kernel(name, dim, h)
    rng = np.random.default_rng(1 + dim)
    with jax.enable_x64(True):
        x = jnp.asarray(random_offsets(rng, 64, dim, h))
        if name == "muller":
            ref = jax.vmap(jax.grad(lambda y: spiky_scalar(y, h, dim)))(x)
        else:
            ref = jax.vmap(jax.grad(lambda y: k.w(jnp.sum(y * y))))(x)
        got = k.grad_w(x)
        ref, got = np.asarray(ref), np.asarray(got)
    scale = np.abs(ref).max()
    # grad_w guards r = 0 with eps = 1e-6 h; away from 0 this is a ~(eps/r)^2 relative change
    np.testing.assert_allclose(got, ref, rtol=1e-8, atol=1e-9 * scale)


@pytest.mark.parametrize("case", CASES, ids=case_id)
def test_dwdr_is_radial_derivative_and_nonpositive(case):
    name, dim, h = case
    k = Kernel(name, dim, h)
    with jax.enable_x64(True):
        r = jnp.linspace(0.01 * h, 0.99 * h, 97)
        if name == "muller":
            c = 10.0 / (math.pi * h**5) if dim == 2 else 15.0 / (math.pi * h**6)
            f = lambda s: c * (h - s) ** 3  # noqa: E731
        else:
            f = lambda s: k.w(s * s)  # noqa: E731
        ref = np.asarray(jax.vmap(jax.grad(f))(r))
        got = np.asarray(k.dwdr(r))
        wide = np.asarray(k.dwdr(jnp.linspace(0.0, 2.0 * h, 201)))
    np.testing.assert_allclose(got, ref, rtol=1e-10, atol=1e-12 * np.abs(ref).max())
    assert np.all(wide <= 0.0)


@pytest.mark.parametrize("case", CASES_BOTH_H, ids=case_id)
def test_grad_w_first_moment(case):
    """∫ x·∇W dV = -dim for a normalised kernel (integration by parts): checks that the
    gradient kernel is itself normalised."""
    name, dim, h = case
    k = Kernel(name, dim, h)
    with jax.enable_x64(True):
        def radial(r):
            e = np.zeros((r.size, dim))
            e[:, 0] = r
            g = np.asarray(k.grad_w(jnp.asarray(e)))
            return g[:, 0] * r  # x·∇W for x = r e_0

        total = radial_integral(radial, h, dim)
    assert total == pytest.approx(-float(dim), rel=1e-6)


@pytest.mark.parametrize("name", FAMILIES)
@pytest.mark.parametrize("dim", DIMS)
def test_grad_w_antisymmetric(name, dim):
    k = Kernel(name, dim, 0.01)
    rng = np.random.default_rng(7)
    x = jnp.asarray(random_offsets(rng, 200, dim, 0.01, rmin=0.0, rmax=1.2), jnp.float32)
    np.testing.assert_array_equal(np.asarray(k.grad_w(-x)), -np.asarray(k.grad_w(x)))
    # also on pairs built from positions: grad_i W(x_i - x_j) = -grad_j W(x_j - x_i)
    xi = jnp.asarray(rng.uniform(-0.01, 0.01, (50, dim)), jnp.float32)
    xj = jnp.asarray(rng.uniform(-0.01, 0.01, (50, dim)), jnp.float32)
    np.testing.assert_array_equal(np.asarray(k.grad_w(xi - xj)), -np.asarray(k.grad_w(xj - xi)))


@pytest.mark.parametrize("name", FAMILIES)
@pytest.mark.parametrize("dim", DIMS)
def test_grad_w_finite_at_zero(name, dim):
    h = 2.5e-3
    k = Kernel(name, dim, h)
    z = jnp.zeros((dim,), jnp.float32)  # float32: where the eps guard matters
    g = np.asarray(k.grad_w(z))
    # and its derivative (a simulation differentiates through coincident particles)
    jac = np.asarray(jax.jit(jax.jacobian(k.grad_w))(z))
    vjp = np.asarray(jax.jit(jax.grad(lambda y: jnp.sum(k.grad_w(y))))(z))
    assert np.all(np.isfinite(g))
    np.testing.assert_array_equal(g, np.zeros(dim))
    assert np.all(np.isfinite(jac))
    assert np.all(np.isfinite(vjp))


# ---- compact support --------------------------------------------------------------------

@functools.partial(jax.jit, static_argnums=0)
def _support_values(k, r, axis_vecs, diag_vecs):
    return (k.w(r * r), k.dwdr(r), k.lap_visc(r), k.grad_w(axis_vecs),
            k.w(jnp.sum(axis_vecs**2, -1)), k.grad_w(diag_vecs), k.w(jnp.sum(diag_vecs**2, -1)),
            k.dwdr(jnp.asarray(0.5 * k.h, r.dtype)))


@pytest.mark.parametrize("case", CASES, ids=case_id)
@pytest.mark.parametrize("x64", [False, True])
def test_kernels_vanish_at_and_beyond_support(case, x64):
    name, dim, h = case
    k = Kernel(name, dim, h)
    r = np.array([1.0, 1.0 + 1e-6, 1.01, 1.5, 2.0, 10.0, 1e3]) * h
    dirs = (np.eye(dim)[:, None, :] * r[None, :, None]).reshape(-1, dim)
    diag = (np.ones(dim) / np.sqrt(dim))[None, :] * r[:, None]
    with jax.enable_x64(x64):
        out = _support_values(k, jnp.asarray(r), jnp.asarray(np.concatenate([dirs, -dirs])),
                              jnp.asarray(np.concatenate([diag, -diag])))
        w, dwdr, lap, g_axis, w_axis, g_diag, w_diag, g_mid = map(np.asarray, out)
    # at r = h exactly, h² - r² may come out as a rounding residual (e.g. XLA fusing it into an
    # FMA), leaving ~ulp³-sized values: negligible, not necessarily 0. Beyond h: exactly 0.
    at_h = np.isclose(r, h, rtol=1e-12, atol=0)
    at_h_axis = np.tile(at_h, 2 * dim)
    peak_w, peak_g = k.w0(), abs(float(g_mid))
    for v, mask, peak in ((w, at_h, peak_w), (w_axis, at_h_axis, peak_w), (dwdr, at_h, peak_g),
                          (g_axis, at_h_axis, peak_g), (lap, at_h, None)):
        np.testing.assert_array_equal(v[~mask], 0.0)
        if peak is None:
            np.testing.assert_array_equal(v[mask], 0.0)  # linear in (h - r): exactly 0 at h
        else:
            assert np.all(np.abs(v[mask]) <= 1e-12 * peak)
    # |diag| may round one ulp below h: the values are then negligible, not exactly 0
    assert np.all(np.abs(g_diag) <= 1e-9 * peak_g)
    assert np.all(w_diag <= 1e-9 * peak_w)


@pytest.mark.parametrize("case", CASES, ids=case_id)
def test_kernels_continuous_at_support(case):
    """Just inside r = h the values tend to 0 (no jump at the support boundary)."""
    name, dim, h = case
    k = Kernel(name, dim, h)
    with jax.enable_x64(True):
        r = jnp.asarray([(1.0 - 1e-4) * h])
        assert 0.0 < float(k.w(r * r)[0]) < 1e-6 * k.w0()
        assert 0.0 < float(k.lap_visc(r)[0]) < 1e-3 * float(k.lap_visc(jnp.zeros(1))[0])
        g = np.abs(np.asarray(k.dwdr(r)))
        g_mid = np.abs(np.asarray(k.dwdr(jnp.asarray([0.5 * h]))))
        assert 0.0 < g[0] < 1e-3 * g_mid[0]


# ---- viscosity Laplacian ----------------------------------------------------------------

@pytest.mark.parametrize("case", CASES_BOTH_H, ids=case_id)
def test_viscosity_laplacian_second_moment(case):
    """∫ r² ∇²W dV = 2·dim (makes the Laplacian exact for quadratic fields)."""
    name, dim, h = case
    k = Kernel(name, dim, h)
    with jax.enable_x64(True):
        total = radial_integral(lambda r: r * r * np.asarray(k.lap_visc(jnp.asarray(r))), h, dim)
    assert total == pytest.approx(2.0 * dim, rel=1e-9)


@pytest.mark.parametrize("name", FAMILIES)
def test_viscosity_laplacian_is_laplacian_of_muller_viscosity_kernel_3d(name):  # same for both
    """In 3D, lap_visc is ∇² of Müller's viscosity kernel
    W = 15/(2π h³) (-r³/(2h³) + r²/h² + h/(2r) - 1), by jax.hessian."""
    h = 0.3
    k = Kernel(name, 3, h)

    def w_visc(x):
        r = jnp.sqrt(jnp.sum(x * x))
        return 15.0 / (2 * math.pi * h**3) * (-(r**3) / (2 * h**3) + r * r / h**2 + h / (2 * r) - 1.0)

    rng = np.random.default_rng(3)
    with jax.enable_x64(True):
        x = jnp.asarray(random_offsets(rng, 32, 3, h, rmin=0.1, rmax=0.95))
        lap = np.asarray(jax.jit(jax.vmap(lambda y: jnp.trace(jax.hessian(w_visc)(y))))(x))
        got = np.asarray(k.lap_visc(jnp.linalg.norm(x, axis=-1)))
    np.testing.assert_allclose(got, lap, rtol=1e-8)


@pytest.mark.parametrize("case", CASES, ids=case_id)
def test_viscosity_laplacian_nonnegative_and_linear(case):
    name, dim, h = case
    k = Kernel(name, dim, h)
    with jax.enable_x64(True):
        r = np.linspace(0.0, h, 11)
        v = np.asarray(k.lap_visc(jnp.asarray(r)))
    assert np.all(v >= 0)
    assert v[0] > 0
    np.testing.assert_allclose(np.diff(v, 2), 0.0, atol=1e-9 * v[0])  # linear in (h - r)


# ---- lattice volume ---------------------------------------------------------------------

def lattice_points(dim, spacing, n):
    ax = np.arange(-n, n + 1) * spacing
    grids = np.meshgrid(*([ax] * dim), indexing="ij")
    return np.stack([g.ravel() for g in grids], axis=-1)


@pytest.mark.parametrize("name", FAMILIES)
@pytest.mark.parametrize("dim", DIMS)
@pytest.mark.parametrize("ratio", [2.0, 1.5, 2.37])
def test_lattice_volume_gives_rest_density_on_cubic_lattice(name, dim, ratio):
    """An interior particle of a cubic lattice, with m = ρ0·V, has density exactly ρ0."""
    spacing = 1e-3
    h = ratio * spacing
    k = Kernel(name, dim, h)
    V = lattice_volume(k, spacing)
    rho0 = 1000.0
    pts = lattice_points(dim, spacing, int(math.ceil(ratio)) + 3)  # a block, centre at origin
    centre = np.zeros(dim)
    r = np.linalg.norm(pts - centre, axis=-1)
    w = poly6_ref(r, h, dim) if name == "muller" else wendland_ref(r, h, dim)
    rho = float(np.sum(rho0 * V * w))
    assert rho == pytest.approx(rho0, rel=2e-6)
    # and V is of the order of the naive spacing^dim (Wendland at h = 1.5 d_p is ~20% off)
    assert V == pytest.approx(spacing**dim, rel=0.25)


def test_lattice_volume_an_off_centre_interior_particle():
    """Any interior particle (not only the origin) of a finite lattice block sees ρ0."""
    spacing, h = 0.01, 0.02
    k = Kernel("muller", 3, h)
    V = lattice_volume(k, spacing)
    pts = lattice_points(3, spacing, 5)
    i = int(np.argmin(np.linalg.norm(pts - np.array([0.01, -0.02, 0.01]), axis=-1)))
    r = np.linalg.norm(pts - pts[i], axis=-1)
    assert float(np.sum(V * poly6_ref(r, h, 3))) == pytest.approx(1.0, rel=2e-6)


@pytest.mark.parametrize("name", FAMILIES)
@pytest.mark.parametrize("dim", DIMS)
def test_lattice_corrected_operators_exact_on_lattice(name, dim):
    """The lattice-corrected kernel reproduces, at an interior lattice particle, the gradient
    of a linear field (Σ_j V (f_j - f_i) ∇_i W_ij = ∇f, i.e. Σ_j V r_ij ⊗ ∇W(r_ij) = -I) and
    the Laplacian of a quadratic one (Σ_j V (f_j - f_i) ∇²W_ij = ∇²f), with W itself unchanged."""
    spacing, h = 1e-3, 2e-3
    base = Kernel(name, dim, h)
    k = lattice_corrected(base, spacing)
    V = lattice_volume(base, spacing)
    pts = lattice_points(dim, spacing, 4)  # x_j, with x_i = 0 (and an off-centre x_i below)
    for xi in (np.zeros(dim), pts[len(pts) // 2 + 1]):
        rij = xi - pts
        with jax.enable_x64(True):
            g = np.asarray(k.grad_w(jnp.asarray(rij)))
            lap = np.asarray(k.lap_visc(jnp.asarray(np.linalg.norm(rij, axis=-1))))
            w = np.asarray(k.w(jnp.asarray(np.sum(rij**2, -1))))
            w_base = np.asarray(base.w(jnp.asarray(np.sum(rij**2, -1))))
        M = np.einsum("j,ja,jb->ab", V * np.ones(len(pts)), rij, g)
        np.testing.assert_allclose(M, -np.eye(dim), atol=1e-6)
        a = np.arange(1, dim + 1, dtype=float)  # f = a·x: exact gradient a
        grad_f = np.sum(V * ((pts - xi) @ a)[:, None] * g, 0)
        np.testing.assert_allclose(grad_f, a, rtol=1e-6)
        f = lambda x: np.sum(x**2, -1) + 3.0 * x[..., 0]  # noqa: E731  ∇²f = 2·dim
        assert np.sum(V * (f(pts) - f(xi)) * lap) == pytest.approx(2.0 * dim, rel=1e-6)
        np.testing.assert_array_equal(w, w_base)
    # idempotent: correcting a corrected kernel gives the same kernel
    assert lattice_corrected(k, spacing) == k


# ---- validation -------------------------------------------------------------------------

@pytest.mark.parametrize("args", [
    ("cubic", 3, 1.0), ("Muller", 3, 1.0), ("", 2, 1.0), ("poly6", 2, 1.0),
])
def test_unknown_kernel_name_raises(args):
    with pytest.raises(ValueError, match=re.escape(repr(args[0]))):
        Kernel(*args)


@pytest.mark.parametrize("dim", [0, 1, 4, -3])
def test_bad_dimension_raises(dim):
    with pytest.raises(ValueError, match=str(dim)):
        Kernel("muller", dim, 1.0)


@pytest.mark.parametrize("h", [0.0, -1.0, -1e-9, float("nan"), float("inf"), -float("inf")])
@pytest.mark.parametrize("name", FAMILIES)
def test_non_positive_or_non_finite_h_raises(name, h):
    with pytest.raises(ValueError, match="support radius"):
        Kernel(name, 3, h)


def test_kernel_is_hashable_static_config():
    a, b = Kernel("wendland", 2, 0.5), Kernel("wendland", 2, 0.5)
    assert a == b and hash(a) == hash(b)
    assert a != Kernel("wendland", 3, 0.5)
    # usable as a static argument of jit
    f = jax.jit(lambda k, x: k.w(x), static_argnums=0)
    w_a = float(f(a, jnp.asarray(0.0)))
    assert w_a == pytest.approx(float(wendland_ref(np.array(0.0), 0.5, 2)), rel=1e-6)
