"""Pair sums over a neighbour list, stored by component (jaxpaint.sph.operators): each equals the
same sum written out pair by pair in numpy (float64)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxpaint.sph.kernels import Kernel
from jaxpaint.sph.operators import (Box, component_sum, difference_sum, dot_sum, gather, gather_components,
                                    gradient_sum, make_pairs)

N, M, K = 7, 9, 5


@pytest.fixture(scope="module")
def lists():
    rng = np.random.default_rng(3)
    idx = rng.integers(0, M + 1, (N, K))  # M is the padding index
    return rng, idx


def test_padding_reads_zero_and_sources_read_their_values(lists):
    rng, idx = lists
    field = rng.normal(size=(M, 3)).astype(np.float32)
    got = np.asarray(gather(jnp.asarray(field), jnp.asarray(idx)))
    want = np.where((idx < M)[..., None], field[np.minimum(idx, M - 1)], 0.0)
    np.testing.assert_array_equal(got, want)
    comps = gather_components(jnp.asarray(field), jnp.asarray(idx))
    for d in range(3):
        np.testing.assert_array_equal(np.asarray(comps[d]), want[..., d])


def test_component_and_dot_sums_are_the_pairwise_sums(lists):
    rng, _ = lists
    with jax.enable_x64(True):
        c = rng.normal(size=(N, K))
        vec = rng.normal(size=(N, K, 3))
        other = rng.normal(size=(N, K, 3))
        got = np.asarray(component_sum(jnp.asarray(c), tuple(jnp.asarray(vec[..., d]) for d in range(3))))
        np.testing.assert_allclose(got, [[sum(c[i, k] * vec[i, k, d] for k in range(K)) for d in range(3)]
                                         for i in range(N)], rtol=1e-13)
        got = np.asarray(dot_sum(tuple(jnp.asarray(vec[..., d]) for d in range(3)),
                                 tuple(jnp.asarray(other[..., d]) for d in range(3))))
        np.testing.assert_allclose(got, [sum(vec[i, k] @ other[i, k] for k in range(K)) for i in range(N)], rtol=1e-13)


@pytest.mark.parametrize("trailing", [(), (3,), (2, 3), (0,)])
@pytest.mark.parametrize("per_component", [False, True])
def test_difference_sum_is_sum_of_c_times_fj_minus_fi(lists, trailing, per_component):
    rng, idx = lists
    with jax.enable_x64(True):
        field = rng.normal(size=(N,) + trailing)
        own_idx = np.where(idx < M, idx % N, N)  # sources are the targets themselves (n = N)
        coeff = rng.normal(size=(N, K) + (trailing if per_component else ()))
        coeff *= (own_idx < N).reshape((N, K) + (1,) * (coeff.ndim - 2))  # callers' coefficients vanish on padding
        got = np.asarray(difference_sum(jnp.asarray(coeff), jnp.asarray(own_idx), jnp.asarray(field)))
        want = np.zeros((N,) + trailing)
        for i, row in enumerate(own_idx):
            for k, j in enumerate(row):
                if j < N:
                    want[i] += coeff[i, k] * (field[j] - field[i])
        assert got.shape == want.shape
        np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-14)


def test_wall_difference_sum_takes_f_i_from_the_targets(lists):
    rng, idx = lists
    with jax.enable_x64(True):
        v_wall, v = rng.normal(size=(M, 3)), rng.normal(size=(N, 3))
        coeff = rng.normal(size=(N, K)) * (idx < M)  # callers' coefficients vanish on padding
        got = np.asarray(difference_sum(jnp.asarray(coeff), jnp.asarray(idx), jnp.asarray(v_wall), target=jnp.asarray(v)))
        want = np.zeros((N, 3))
        for i in range(N):
            for k, j in enumerate(idx[i]):
                if j < M:
                    want[i] += coeff[i, k] * (v_wall[j] - v[i])
        np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-14)


def test_minimum_image_by_axis_wraps_only_periodic_axes():
    box = Box(length=(0.5, 0.0))
    d = np.array([0.3, -0.26, 0.1, 0.9])
    np.testing.assert_allclose(np.asarray(box.minimum_image_axis(0, jnp.asarray(d))), [-0.2, 0.24, 0.1, -0.1], atol=1e-7)
    np.testing.assert_array_equal(np.asarray(box.minimum_image_axis(1, jnp.asarray(d))), d.astype(np.float32))


def test_pairs_hold_the_kernel_gradient_of_each_separation_and_sum_it():
    rng = np.random.default_rng(0)
    with jax.enable_x64(True):
        kern = Kernel("wendland", 3, 0.1)
        x = rng.uniform(0.0, 0.2, (N, 3))
        src = rng.uniform(0.0, 0.2, (M, 3))
        idx = np.stack([np.argsort(np.sum((src - xi) ** 2, -1))[:K] for xi in x])
        idx[:, -1] = M  # one padding slot per row
        pairs = make_pairs(kern, Box(length=(0.0, 0.0, 0.0)), jnp.asarray(x), jnp.asarray(src), jnp.asarray(idx))
        weight = rng.uniform(0.5, 2.0, M)
        got = np.asarray(gradient_sum(pairs, jnp.asarray(weight)))
        want = np.zeros((N, 3))
        for i in range(N):
            for j in idx[i]:
                if j < M and np.sum((x[i] - src[j]) ** 2) < kern.h ** 2:
                    want[i] += weight[j] * np.asarray(kern.grad_w(jnp.asarray(x[i] - src[j])))
        np.testing.assert_allclose(got, want, rtol=1e-10, atol=1e-12)
        np.testing.assert_allclose(np.asarray(pairs.rij), np.where((idx < M)[..., None], x[:, None] - src[np.minimum(idx, M - 1)],
                                                                   x[:, None]), atol=1e-15)
        assert np.asarray(pairs.grad_w).shape == (N, K, 3)
