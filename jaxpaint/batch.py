"""Batches: many parameter sets at once, sharded over the local devices (issue 7).

A batch shares one scene — one particle count, one neighbour capacity, one compiled program —
and differs in its physical parameters (:func:`stack_params`, :func:`params_grid`). The
per-element work is ``jax.vmap``-ed; with a ``mesh`` it is split along the batch axis over the
devices by ``jax.shard_map`` (:func:`sharded`: each device runs its slice of the vmapped batch;
nothing is communicated but the inputs and the results).

- :func:`batch_rollout` / :func:`batch_images`: forward runs of a batch of parameter sets.
- Batch *fits* (one per target, stepped together) are :func:`jaxpaint.inverse.batch.batch_fit`,
  built on :func:`sharded` and :func:`local_mesh`.
- :func:`local_mesh`: a 1-D mesh named ``"batch"`` over ``jax.devices()``. Multi-host: call
  ``jax.distributed.initialize()`` on every host first; ``jax.devices()`` then lists all
  hosts' devices and the same code shards over all of them.

Failures are data inside the compiled batch (each element's ``Health`` and neighbour overflow
flag) and are raised at the boundary by :func:`check_batch`, naming the batch element.
"""

from __future__ import annotations

import math
from itertools import product
from typing import Callable, Mapping, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, PartitionSpec
from jaxtyping import Array, Float

from .driver import SimulationError, check_health, until_fits
from .params import Materials
from .render import density_image
from .scene import Scene
from .step import rollout

BATCH_AXIS = "batch"


# ---- building batches -----------------------------------------------------------------------

def stack_params(params: Sequence[Materials]) -> Materials:
    """One :class:`Materials` whose array leaves have a leading batch axis of ``len(params)``."""
    if not params:
        raise ValueError("stack_params needs at least one parameter set")
    names = {p.names for p in params}
    if len(names) != 1:
        raise ValueError(f"parameter sets name different materials: {sorted(names)}")
    return jax.tree.map(lambda *a: jnp.stack(a), *params)


def params_grid(base: Materials, values: Mapping[str, Sequence[float]]) -> tuple[Materials, tuple[int, ...]]:
    """The Cartesian product of ``values`` (``{"MATERIAL.PARAM": [v0, v1, ...]}``) over ``base``.

    Returns the stacked parameter sets (batch ``prod(len)``, the last key varying fastest) and
    the grid shape, so ``images.reshape(shape + images.shape[1:])`` is the grid.
    """
    if not values:
        raise ValueError("params_grid needs at least one MATERIAL.PARAM with values")
    keys = list(values)
    for k in keys:
        base.get(k)  # unknown material or parameter → ValueError naming it
        if len(values[k]) == 0:
            raise ValueError(f"{k}: no values to sweep")
    sets = []
    for combo in product(*(values[k] for k in keys)):
        p = base
        for k, v in zip(keys, combo):
            p = p.set(k, float(v))
        sets.append(p)
    return stack_params(sets), tuple(len(values[k]) for k in keys)


def batch_size(params: Materials) -> int:
    """The leading batch size of stacked parameters."""
    sizes = {a.shape[0] for a in jax.tree.leaves(params) if a.ndim >= 1}
    leaves = jax.tree.leaves(params)
    if not leaves or any(a.ndim < 2 for a in leaves):
        raise ValueError("params is not a stacked batch (use stack_params or params_grid)")
    if len(sizes) != 1:
        raise ValueError(f"stacked parameters disagree on the batch size: {sorted(sizes)}")
    return sizes.pop()


# ---- devices -------------------------------------------------------------------------------

def local_mesh(devices: Sequence | None = None) -> Mesh:
    """A 1-D device mesh with axis ``"batch"`` (default: every device ``jax.devices()`` lists)."""
    devs = list(jax.devices() if devices is None else devices)
    if not devs:
        raise ValueError("no devices for the mesh")
    return Mesh(np.array(devs), (BATCH_AXIS,))


def _pad(tree, n_to: int):
    """Pad the leading axis of every leaf to ``n_to`` by repeating the last element."""
    def pad(a):
        extra = n_to - a.shape[0]
        return a if extra == 0 else jnp.concatenate([a, jnp.repeat(a[-1:], extra, axis=0)])
    return jax.tree.map(pad, tree)


def sharded(fn: Callable, mesh: Mesh | None) -> Callable:
    """``fn(shared, batched) -> batched`` vmapped over ``batched``'s leading axis.

    With a ``mesh`` the batch is padded to a multiple of the device count and split over it by
    ``jax.shard_map`` (``shared`` replicated); the padding is dropped from the result.
    """
    per_device = jax.vmap(fn, in_axes=(None, 0))
    if mesh is None:
        return jax.jit(per_device)
    n_dev = mesh.devices.size
    mapped = jax.jit(jax.shard_map(per_device, mesh=mesh, in_specs=(PartitionSpec(), PartitionSpec(BATCH_AXIS)),
                                   out_specs=PartitionSpec(BATCH_AXIS), check_vma=False))

    def call(shared, batched):
        b = jax.tree.leaves(batched)[0].shape[0]
        padded = _pad(batched, int(math.ceil(b / n_dev)) * n_dev)
        out = mapped(shared, padded)
        return jax.tree.map(lambda a: a[:b], out)

    return call


# ---- forward batches -----------------------------------------------------------------------

def check_batch(scene: Scene, states) -> None:
    """Raise at the boundary if any batch element broke a limit or overflowed its neighbour list.

    The error names the element; a neighbour overflow asks for a larger shared capacity
    (``jaxpaint.scene.reallocate`` on the scene), since one capacity serves the whole batch.
    """
    b = int(np.asarray(states.step).shape[0])
    for i in range(b):
        s = jax.tree.map(lambda a: a[i], states)
        if bool(s.fluid_nbrs.overflow) or bool(s.boundary_nbrs.overflow):
            raise RuntimeError(f"batch element {i}: neighbour list overflowed by step {int(s.step)} (up to "
                               f"{int(s.fluid_nbrs.max_count)} fluid and {int(s.boundary_nbrs.max_count)} boundary "
                               "neighbours); one capacity serves the whole batch: re-allocate the scene with a "
                               "larger one (jaxpaint.scene.reallocate) and run again")
        try:
            check_health(scene, s)
        except SimulationError as e:
            raise SimulationError(e.step, f"{e.quantity} (batch element {i})", e.count, e.dt, e.suggested_dt) from None


def _run_batch(scene: Scene, one: Callable, params: Materials, mesh: Mesh | None, check: bool, retries: int = 3):
    """Run ``one(scene)(state, p) -> (out, final_state)`` over the batch; on a neighbour overflow in
    any element, grow the shared capacity to the largest count seen and re-run (the driver's one
    grow-and-re-run rule, :func:`jaxpaint.driver.until_fits`)."""
    batch_size(params)
    scene, out, states, _ = until_fits(scene, lambda sc: sharded(one(sc), mesh)(sc.state, params),
                                       max_reallocations=retries)
    if check:
        check_batch(scene, states)
    return out, states


def batch_rollout(scene: Scene, params: Materials, steps: int, *, mesh: Mesh | None = None,
                  check: bool = True):
    """Final states of ``steps`` steps for each stacked parameter set (leading batch axis).

    Args:
        scene: the shared scene (its state and neighbour capacity serve every element; grown
            and re-run if any element overflows it).
        params: stacked :class:`Materials` (``stack_params`` / ``params_grid``).
        steps: number of steps of ``scene.cfg.dt`` seconds.
        mesh: shard over this device mesh (``local_mesh()``), or run on one device if None.
        check: raise :class:`SimulationError` naming the element if one failed.
    """
    def one(sc):
        def run(state, p):
            final = rollout(sc.cfg, p, state, steps, throw=False)[0]
            return final, final
        return run

    return _run_batch(scene, one, params, mesh, check)[0]


def batch_images(scene: Scene, params: Materials, steps: int, extent: Sequence[float], shape: Sequence[int],
                 radius: float | None = None, *, mesh: Mesh | None = None,
                 check: bool = True) -> Float[Array, "b h w p"]:
    """Top-view pigment density (kg/m², docs/model.md §9) after ``steps`` steps, per parameter set.

    ``extent`` = (x0, x1, y0, y1) in metres, ``shape`` = (H, W) pixels, ``radius`` the splat
    radius in metres (default the smoothing length 2 d_p).
    """
    r = 2.0 * scene.cfg.spacing if radius is None else float(radius)
    extent, shape = tuple(map(float, extent)), tuple(map(int, shape))

    def one(sc):
        def run(state, p):
            final = rollout(sc.cfg, p, state, steps, throw=False)[0]
            return density_image(final, extent, shape, r), final
        return run

    return _run_batch(scene, one, params, mesh, check)[0]
