"""Batches: many parameter sets or many targets at once, sharded over the local devices (issue 7).

A batch shares one scene — one particle count, one neighbour capacity, one compiled program —
and differs in its physical parameters (:func:`stack_params`, :func:`params_grid`) and, for
fits, in its target images. The per-element work is ``jax.vmap``-ed; with a ``mesh`` it is
split along the batch axis over the devices by ``jax.shard_map`` (each device runs its slice of
the vmapped batch; nothing is communicated but the inputs and the results).

- :func:`batch_rollout` / :func:`batch_images`: forward runs of a batch of parameter sets.
- :func:`batch_fit`: independent fits (one per target, each with its own parameters and its own
  Adam state) stepped together, with the per-element rejection of non-finite steps of
  :func:`jaxpaint.inverse.fit.run_fit`; element ``i`` follows the same path as ``run_fit`` on
  target ``i`` alone (tests/test_shard.py checks this and the sharded-vs-serial agreement).
- :func:`local_mesh`: a 1-D mesh named ``"batch"`` over ``jax.devices()``. Multi-host: call
  ``jax.distributed.initialize()`` on every host first; ``jax.devices()`` then lists all
  hosts' devices and the same code shards over all of them.

Failures are data inside the compiled batch (each element's ``Health`` and neighbour overflow
flag) and are raised at the boundary by :func:`check_batch`, naming the batch element.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, replace
from itertools import product
from typing import Callable, Mapping, Sequence

import jax
import jax.numpy as jnp
import numpy as np
import optax
from jax.sharding import Mesh, PartitionSpec
from jaxtyping import Array, Float

from .driver import SimulationError, check_health
from .params import Materials
from .render import density_image
from .scene import Scene, reallocate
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


def _overflowed(states) -> bool:
    return bool(np.any(np.asarray(states.fluid_nbrs.overflow)) or np.any(np.asarray(states.boundary_nbrs.overflow)))


def _run_batch(scene: Scene, one: Callable, params: Materials, mesh: Mesh | None, check: bool, retries: int = 3):
    """Run ``one(scene)(state, p) -> (out, final_state)`` over the batch; on a neighbour overflow in
    any element, grow the shared capacity to the largest count seen (``reallocate``) and re-run."""
    batch_size(params)
    for _ in range(retries + 1):
        out, states = sharded(one(scene), mesh)(scene.state, params)
        if not _overflowed(states):
            break
        needed = jax.tree.map(lambda a: jnp.max(a, axis=0), states)  # only the counts are read
        scene = reallocate(scene, scene.state, needed)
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
            final = rollout(sc.cfg, p, state, steps)[0]
            return final, final
        return run

    return _run_batch(scene, one, params, mesh, check)[0]


def batch_images(scene: Scene, params: Materials, steps: int, extent: Sequence[float], shape: Sequence[int],
                 radius: float | None = None, *, mesh: Mesh | None = None,
                 check: bool = True) -> Float[Array, "b h w p"]:
    """Top-view pigment density (kg/m², MODEL.md §9) after ``steps`` steps, per parameter set.

    ``extent`` = (x0, x1, y0, y1) in metres, ``shape`` = (H, W) pixels, ``radius`` the splat
    radius in metres (default the smoothing length 2 d_p).
    """
    r = 2.0 * scene.cfg.spacing if radius is None else float(radius)
    extent, shape = tuple(map(float, extent)), tuple(map(int, shape))

    def one(sc):
        def run(state, p):
            final = rollout(sc.cfg, p, state, steps)[0]
            return density_image(final, extent, shape, r), final
        return run

    return _run_batch(scene, one, params, mesh, check)[0]


# ---- batch fits ------------------------------------------------------------------------------

def _observe(problem, u, target):
    """(compared image [H, W], final state) at coordinates ``u``: FitProblem.compared with a
    traced target, keeping the final state so that its neighbour counts can be checked."""
    from .inverse.fit import observe_state

    state, _ = rollout(problem.scene.cfg, problem.params_at(u), problem.scene.state, problem.steps,
                       checkpoint="step")
    sim = observe_state(state, problem.extent, problem.shape, problem.radius, problem.layer, problem.drying)
    if problem.normalise:  # compare shapes: scale to the target's total
        sim = sim * (jnp.sum(target) / (jnp.sum(sim) + 1e-30))
    return sim, state


def _counts(state):
    f, b = state.fluid_nbrs, state.boundary_nbrs
    return jnp.stack([f.max_count, f.max_row, b.max_count, b.max_row, (f.overflow | b.overflow).astype(jnp.int32)])


def element_loss(problem, u: Float[Array, " p"], target: Float[Array, "h w"]):
    """(``problem``'s loss at coordinates ``u`` against ``target``, neighbour counts [5]).

    The same chain as :meth:`jaxpaint.inverse.fit.FitProblem.loss` with the target an argument
    (so it can be batched); the counts (fluid and boundary max count and row, overflow flag)
    let the caller grow the shared capacity when a parameter set needs more neighbours.
    """
    from .inverse.losses import image_loss

    sim, state = _observe(problem, u, target)
    loss = image_loss(sim, target, problem.pixel_size, problem.loss_weights, problem.levels)
    return loss, _counts(state)


def _grown(problem, counts) -> object:
    """``problem`` with its scene's neighbour capacities grown to the largest ``counts`` [B, 5]."""
    from .state import State

    c = np.asarray(counts).max(axis=0)
    st = problem.scene.state
    needed = State(fluid=st.fluid, boundary=st.boundary, x_ref=st.x_ref, time=st.time, step=st.step,
                   health=st.health, pigment_internal=st.pigment_internal,
                   fluid_nbrs=replace_counts(st.fluid_nbrs, c[0], c[1]),
                   boundary_nbrs=replace_counts(st.boundary_nbrs, c[2], c[3]))
    return replace(problem, scene=reallocate(problem.scene, st, needed))


def replace_counts(nbrs, max_count, max_row):
    """A neighbour list reporting the given counts (for :func:`jaxpaint.scene.reallocate`)."""
    return type(nbrs)(idx=nbrs.idx, max_count=jnp.int32(int(max_count)), max_row=jnp.int32(int(max_row)),
                      overflow=jnp.bool_(True))


@dataclass
class BatchFitResult:
    """Per element: fitted values, standard deviations, final loss, history."""

    values: list[dict[str, float]]
    std: list[dict[str, float]]
    correlation: list[np.ndarray]
    loss: list[float]
    history: list[list[dict]]
    u: np.ndarray
    wall_time_s: float


def batch_fit(problem, targets: Float[Array, "b h w"], init: Mapping[str, float] | Sequence[Mapping[str, float]],
              iterations: int, *, lr: float = 0.1, clip: float = 1.0, mesh: Mesh | None = None,
              uncertainty: bool = True, progress: bool = False) -> BatchFitResult:
    """Fit ``problem.space.keys`` to each of ``targets`` independently, all elements per step.

    Each element has its own coordinates and optimiser state (Adam with global-norm clipping, as
    ``run_fit``); a non-finite loss or gradient rejects that element's step and halves its
    learning rate, never touching the others. The loss and gradient evaluations — the whole
    cost — are sharded over ``mesh``. ``init`` is one start for all or one per target.
    """
    from .inverse.fit import _optimizer, gauss_newton_std

    if problem.layer not in ("total", "deposited", "dried"):
        raise ValueError(f"batch fits support layer 'total', 'deposited' or 'dried', not {problem.layer!r}")
    other = sorted(k for k, v in problem.loss_weights.items() if v and k not in ("l2", "sinkhorn", "mass"))
    if other:
        raise ValueError(f"batch fits support the image losses l2, sinkhorn and mass, not {other}")
    targets = np.asarray(targets)
    if targets.ndim != 3 or targets.shape[1:] != problem.shape:
        raise ValueError(f"targets must be [B, {problem.shape[0]}, {problem.shape[1]}] like the problem's "
                         f"target, got {targets.shape}")
    if not np.all(np.isfinite(targets)):
        raise ValueError("targets contain NaN or Inf")
    b = targets.shape[0]
    inits = [dict(init)] * b if isinstance(init, Mapping) else [dict(s) for s in init]
    if len(inits) != b:
        raise ValueError(f"{len(inits)} start values for {b} targets")
    keys = problem.space.keys
    for s in inits:
        missing = [k for k in keys if k not in s]
        if missing:
            raise ValueError(f"no start value for {missing}")
    u = jnp.asarray(np.stack([problem.space.coords([s[k] for k in keys]) for s in inits]))
    tg = jnp.asarray(targets, dtype=u.dtype)
    opt = _optimizer(lr, clip)
    state = jax.vmap(opt.init)(u)

    compiled = {}

    def make_value_and_grad(prob):  # one compiled batch per capacity
        if id(prob) not in compiled:
            vg = jax.value_and_grad(element_loss, argnums=1, has_aux=True)
            compiled.clear()
            compiled[id(prob)] = (prob, sharded(lambda _, ut: vg(prob, ut[0], ut[1]), mesh))
        return compiled[id(prob)][1]

    def evaluate(prob, u):
        """Loss, gradient and the problem, re-run with grown capacities on a neighbour overflow."""
        for _ in range(4):
            (loss, counts), g = make_value_and_grad(prob)(None, (u, tg))
            if not np.any(np.asarray(counts)[:, 4]):
                return loss, g, prob
            prob = _grown(prob, counts)
        raise RuntimeError("neighbour lists still overflow after growing the capacity 4 times")

    @jax.jit
    def apply(g, ok, state, u):
        upd, new = jax.vmap(opt.update)(g, state, u)
        keep = lambda a, b_: jnp.where(ok.reshape(ok.shape + (1,) * (a.ndim - 1)), a, b_)
        new = jax.tree.map(keep, new, state)
        hp = new[1].hyperparams
        hp["learning_rate"] = jnp.where(ok, hp["learning_rate"], state[1].hyperparams["learning_rate"] * 0.5)
        return jnp.where(ok[:, None], optax.apply_updates(u, upd), u), new

    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=iterations, unit="it", desc=f"batch fit ({b})", dynamic_ncols=True)
    history: list[list[dict]] = [[] for _ in range(b)]
    t0 = time.perf_counter()
    for it in range(iterations):
        t = time.perf_counter()
        loss, g, problem = evaluate(problem, u)
        ok = jnp.isfinite(loss) & jnp.all(jnp.isfinite(g), axis=1)
        lrs = np.asarray(state[1].hyperparams["learning_rate"])
        vals = np.asarray(jax.vmap(problem.space.values)(u))
        u_next, state = apply(jnp.where(ok[:, None], g, 0.0), ok, state, u)
        loss_np, g_np, ok_np = np.asarray(loss), np.asarray(g), np.asarray(ok)
        wall = time.perf_counter() - t
        for i in range(b):
            history[i].append({"iteration": it, "loss": float(loss_np[i]) if ok_np[i] else None,
                               "params": dict(zip(keys, map(float, vals[i]))),
                               "grad_norm": float(np.linalg.norm(g_np[i])) if ok_np[i] else None,
                               "lr": float(lrs[i]), "rejected": not bool(ok_np[i]), "wall_s": wall})
        u = u_next
        if bar is not None:
            bar.update(1)
            bar.set_postfix(loss=f"{float(np.nanmean(np.where(ok_np, loss_np, np.nan))):.4g}", refresh=False)
    if bar is not None:
        bar.close()
    final, _, problem = evaluate(problem, u)
    values = [dict(zip(keys, map(float, v))) for v in np.asarray(jax.vmap(problem.space.values)(u))]
    std = [{k: float("nan") for k in keys} for _ in range(b)]
    corr = [np.full((len(keys),) * 2, np.nan) for _ in range(b)]
    if uncertainty:
        for i in range(b):
            std[i], corr[i] = gauss_newton_std(replace(problem, target=targets[i]), u[i])
    return BatchFitResult(values=values, std=std, correlation=corr, loss=[float(x) for x in np.asarray(final)], history=history,
                          u=np.asarray(u), wall_time_s=time.perf_counter() - t0)


# ---- batch fits of several fit directories ---------------------------------------------------

def _same(a, b) -> bool:
    return np.shape(a) == np.shape(b) and np.allclose(np.asarray(a), np.asarray(b), rtol=1e-6, atol=0.0)


def _check_compatible(dirs, problems, cfgs):
    """Batch elements must share one compiled program: scene, grid, fitted keys and settings."""
    ref, rcfg = problems[0], cfgs[0]
    for d, p, c in zip(dirs[1:], problems[1:], cfgs[1:]):
        checks = [
            ("particle count", (p.scene.n_fluid, p.scene.n_boundary) == (ref.scene.n_fluid, ref.scene.n_boundary)),
            ("initial particle positions", _same(p.scene.state.fluid.x, ref.scene.state.fluid.x)),
            ("scene settings", p.scene.cfg == ref.scene.cfg),
            ("material parameters", jax.tree.all(jax.tree.map(_same, p.scene.params, ref.scene.params))),
            ("fitted parameters and bounds", p.space == ref.space),
            ("steps", p.steps == ref.steps),
            ("target grid shape", p.shape == ref.shape),
            ("target extent", _same(p.extent, ref.extent)),
            ("loss", (p.loss_weights, p.levels, p.layer, p.normalise) ==
             (ref.loss_weights, ref.levels, ref.layer, ref.normalise)),
            ("[fit] drying", repr(p.drying) == repr(ref.drying)),
            ("[fit] iterations, lr, clip, method",
             all(c["fit"].get(k) == rcfg["fit"].get(k) for k in ("iterations", "lr", "clip", "method"))),
        ]
        for what, ok in checks:
            if not ok:
                raise ValueError(f"{d}: its {what} differ from {dirs[0]}'s; a sharded batch fit needs one shared "
                                 "scene and grid (e.g. from_target = false, equal target sizes). Fit these "
                                 "directories one after another instead (without --shard)")


def run_batch_fit_dirs(fit_dirs: Sequence, *, mesh: Mesh | None = None, progress: bool = True) -> list[dict]:
    """``jaxpaint fit DIR1 DIR2 ... --shard``: fit every directory's target at once, sharded.

    The directories must describe the same scene, fitting grid, parameters and settings (checked;
    the error names the first difference); targets and start values may differ. Each directory
    gets its ``results/`` as a lone ``jaxpaint fit`` writes them (``history.jsonl``,
    ``params.json``, ``compare.png``, ``loss.png``). Returns each directory's params.json content.
    """
    import json
    from pathlib import Path

    from .inverse.fit import FitResult
    from .inverse.fitdir import build_problem, read_fit_toml, write_results

    dirs = [Path(d) for d in fit_dirs]
    if len(dirs) < 1:
        raise ValueError("no fit directories")
    t0 = time.perf_counter()
    cfgs = [read_fit_toml(d) for d in dirs]
    built = [build_problem(d, c) for d, c in zip(dirs, cfgs)]
    problems = [b[0] for b in built]
    _check_compatible(dirs, problems, cfgs)
    ft = cfgs[0]["fit"]
    if ft.get("method", "adam") != "adam":
        raise ValueError(f"{dirs[0]}: a sharded batch fit runs Adam; method = {ft['method']!r} fits one directory "
                         "at a time (without --shard)")
    targets = np.stack([np.asarray(p.target) for p in problems])
    res = batch_fit(problems[0], targets, [b[1] for b in built], int(ft.get("iterations", 30)),
                    lr=float(ft.get("lr", 0.1)), clip=float(ft.get("clip", 1.0)),
                    mesh=local_mesh() if mesh is None else mesh, progress=progress)
    wall = time.perf_counter() - t0
    outs = []
    for i, (d, (prob, start, target)) in enumerate(zip(dirs, built)):
        out_dir = d / "results"
        out_dir.mkdir(parents=True, exist_ok=True)
        with (out_dir / "history.jsonl").open("w") as fh:
            fh.writelines(json.dumps(h) + "\n" for h in res.history[i])
        one = FitResult(values=res.values[i], std=res.std[i], correlation=res.correlation[i], loss=res.loss[i],
                        iterations=len(res.history[i]), history=res.history[i], u=res.u[i])
        out = write_results(prob, one, start, target, out_dir, wall)
        out["batch"] = {"size": len(dirs), "devices": int((local_mesh() if mesh is None else mesh).devices.size)}
        from .io import write_json

        write_json(out_dir / "params.json", out)
        outs.append(out)
    return outs
