"""Batch fits: one independent fit per target, all stepped together and sharded (issue 7).

A batch fit shares one :class:`~jaxpaint.inverse.fit.FitProblem` — its scene, fitted parameters,
steps, grid and loss — and differs per element in the target image, the start values and the
optimiser state. Each element's loss is :meth:`FitProblem.loss_and_state` with its target as an
argument, its step :func:`jaxpaint.inverse.fit.adam_step` (Adam, a non-finite step rejected and
its learning rate halved, never touching the other elements), so element ``i`` follows the path
of :func:`jaxpaint.inverse.fit.run_fit` on target ``i`` alone (tests/test_shard.py checks this
and the sharded-vs-serial agreement). The loss and gradient evaluations — the whole cost — are
``jax.vmap``-ed and split over a device mesh by :func:`jaxpaint.batch.sharded`.

- :func:`batch_fit`: the fits of a stack of targets.
- :func:`run_batch_fit_dirs`: ``jaxpaint fit DIR1 DIR2 ... --shard``.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Mapping, Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh
from jaxtyping import Array, Float

from ..batch import local_mesh, sharded
from ..driver import until_fits
from ..io import write_json
from ..scene import reallocate
from .fit import FitProblem, FitResult, Tolerance, adam, adam_step, finish, gauss_newton_std, iteration_record
from .fitdir import build_problem, read_fit_toml, write_results

# ---- one element ------------------------------------------------------------------------------

def neighbour_counts(state) -> Array:
    """[fluid max count, fluid max row, boundary max count, boundary max row, overflow flag,
    boundary max targets (0 for a list of every target)] of a final state's neighbour lists
    (int32 [6]), for growing the shared capacity."""
    f, b = state.fluid_nbrs, state.boundary_nbrs
    targets = jnp.int32(0) if b.max_targets is None else b.max_targets
    return jnp.stack([f.max_count, f.max_row, b.max_count, b.max_row, (f.overflow | b.overflow).astype(jnp.int32),
                      targets])


def element_loss(problem: FitProblem, u: Float[Array, " p"], target: Float[Array, "h w"]):
    """(``problem``'s loss at coordinates ``u`` against ``target``, :func:`neighbour_counts` [6])."""
    loss, state = problem.loss_and_state(u, target)
    return loss, neighbour_counts(state)


def grown(problem: FitProblem, counts) -> FitProblem:
    """``problem`` with its scene's neighbour capacities grown to the largest ``counts`` [B, 6]
    (:func:`jaxpaint.scene.reallocate` from the initial state, which reports these counts)."""
    c = np.asarray(counts).max(axis=0)
    st = problem.scene.state
    needed = eqx.tree_at(lambda s: (s.fluid_nbrs.max_count, s.fluid_nbrs.max_row,
                                    s.boundary_nbrs.max_count, s.boundary_nbrs.max_row),
                         st, tuple(jnp.int32(int(v)) for v in c[:4]))
    if st.boundary_nbrs.max_targets is not None:
        needed = eqx.tree_at(lambda s: s.boundary_nbrs.max_targets, needed, jnp.int32(int(c[5])))
    return replace(problem, scene=reallocate(problem.scene, st, needed))


# ---- a batch of targets -----------------------------------------------------------------------

@dataclass
class BatchFitResult:
    """Per element: fitted values, standard deviations, correlation, final loss, history (the
    records of :func:`jaxpaint.inverse.fit.iteration_record`), final coordinates u [B, p]."""

    values: list[dict[str, float]]
    std: list[dict[str, float]]
    correlation: list[np.ndarray]
    loss: list[float]
    history: list[list[dict]]
    u: np.ndarray
    wall_time_s: float
    # per element: whether its tolerance was met before the budget ran out, and which criterion
    # or why not (:attr:`jaxpaint.inverse.fit.FitResult.stop_reason`)
    converged: list[bool] = field(default_factory=list)
    stop_reason: list[str] = field(default_factory=list)


BATCH_LAYERS = ("total", "deposited", "dried")  # the images a batch fit compares (FitProblem.layer)


def check_batch_layer(problem, where: str = "") -> None:
    """A batch fit compares the SPH rollout's image of :data:`BATCH_LAYERS`; a film phase (a
    ``FitProblem(layer="film")``, or a scene that starts in it: a film fit) is a ValueError
    (``where`` prefixed): the batch does not run the film, nor name one that runs out of its
    tries, as a lone fit does (:func:`~jaxpaint.inverse.fit.check_film_tries`)."""
    layer = getattr(problem, "layer", None)
    if layer in BATCH_LAYERS and hasattr(problem, "scene"):
        return
    if not hasattr(problem, "scene"):
        what = "a scene that starts in the film phase (a film fit, no SPH run)"
    else:
        what = f"layer {layer!r}" + (" (the film phase after the SPH run)" if layer == "film" else "")
    raise ValueError(f"{where}batch fits support layer {', '.join(map(repr, BATCH_LAYERS))} of an SPH run, not {what}: "
                     "fit these directories one after another instead (without --shard), where a film that runs out "
                     "of its tries is named (FilmTriesError)")


def _check_batch_problem(problem: FitProblem, targets: np.ndarray, init) -> list[dict]:
    """The per-element start values; a batch fit supports pixel losses on the full or deposited
    or dried image (:func:`check_batch_layer`), with finite targets on the problem's grid."""
    check_batch_layer(problem)
    other = sorted(k for k, v in problem.loss_weights.items() if v and k not in ("l2", "sinkhorn", "mass"))
    if other:
        raise ValueError(f"batch fits support the image losses l2, sinkhorn and mass, not {other}")
    if targets.ndim != 3 or targets.shape[1:] != problem.shape:
        raise ValueError(f"targets must be [B, {problem.shape[0]}, {problem.shape[1]}] like the problem's "
                         f"target, got {targets.shape}")
    if not np.all(np.isfinite(targets)):
        raise ValueError("targets contain NaN or Inf")
    b = targets.shape[0]
    inits = [dict(init)] * b if isinstance(init, Mapping) else [dict(s) for s in init]
    if len(inits) != b:
        raise ValueError(f"{len(inits)} start values for {b} targets")
    for s in inits:
        missing = [k for k in problem.space.keys if k not in s]
        if missing:
            raise ValueError(f"no start value for {missing}")
    return inits


def _loss_and_grad(mesh: Mesh | None):
    """``evaluate(problem, u [B, p], targets [B, H, W]) -> (loss [B], grad [B, p], problem)``:
    the sharded value and gradient of :func:`element_loss`, re-run with grown capacities when
    an element's neighbour lists overflowed (compiled once per capacity)."""
    compiled = {}
    vg = jax.value_and_grad(element_loss, argnums=1, has_aux=True)

    def value_and_grad(prob):
        if id(prob) not in compiled:
            compiled.clear()
            compiled[id(prob)] = (prob, sharded(lambda _, ut: vg(prob, ut[0], ut[1]), mesh))
        return compiled[id(prob)][1]

    def evaluate(prob, u, targets):
        def attempt(p):
            (loss, counts), g = value_and_grad(p)(None, (u, targets))
            return (loss, g), counts

        prob, (loss, g), _, _ = until_fits(prob, attempt, fits=lambda p, counts: not np.any(np.asarray(counts)[:, 4]),
                                           grow=grown, max_reallocations=3)
        return loss, g, prob

    return evaluate


def batch_fit(problem: FitProblem, targets: Float[Array, "b h w"],
              init: Mapping[str, float] | Sequence[Mapping[str, float]], iterations: int, *, lr: float = 0.1,
              clip: float = 1.0, mesh: Mesh | None = None, uncertainty: bool = True,
              progress: bool = False, tolerance: Tolerance | dict | None = None) -> BatchFitResult:
    """Fit ``problem.space.keys`` to each of ``targets`` independently, all elements per step.

    Each element has its own coordinates and optimiser state (:func:`jaxpaint.inverse.fit.adam`
    with ``lr`` and global-norm ``clip``) and steps by :func:`~jaxpaint.inverse.fit.adam_step`:
    a non-finite loss or gradient rejects that element's step and halves its learning rate. The
    loss and gradient evaluations are sharded over ``mesh`` (None: one device). ``init`` is one
    start (parameter values, SI) for all or one per target.

    ``iterations`` is the budget and ``tolerance`` (:class:`~jaxpaint.inverse.fit.Tolerance`)
    is tested per element as :func:`~jaxpaint.inverse.fit.run_fit` tests it: an element that
    meets it is frozen where it stands (its coordinates and optimiser state kept, no further
    records), the others step on; the loop ends when every element has converged or the budget
    is spent. (A frozen element's loss is still evaluated with the batch — the vmapped program
    has one shape — so converged elements save no time until all have.)
    """
    targets = np.asarray(targets)
    inits = _check_batch_problem(problem, targets, init)
    b, keys = targets.shape[0], problem.space.keys
    u = jnp.asarray(np.stack([problem.space.coords([s[k] for k in keys]) for s in inits]))
    tg = jnp.asarray(targets, dtype=u.dtype)
    opt = adam(lr, clip)
    state = jax.vmap(opt.init)(u)
    step = jax.jit(jax.vmap(lambda uu, g, ok, st, good: adam_step(opt, uu, g, ok, st, good)))
    u_good = u  # each element's last point whose loss was finite
    evaluate = _loss_and_grad(mesh)

    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=iterations, unit="it", desc=f"batch fit ({b})", dynamic_ncols=True)
    history: list[list[dict]] = [[] for _ in range(b)]
    tol = Tolerance.create(tolerance)
    stop: list[str | None] = [None] * b
    stopped_loss = np.full(b, np.nan)
    t0 = time.perf_counter()
    for it in range(iterations):
        t = time.perf_counter()
        loss, g, problem = evaluate(problem, u, tg)
        ok = jnp.isfinite(loss) & jnp.all(jnp.isfinite(g), axis=1)
        loss_np, g_np, ok_np = np.asarray(loss), np.asarray(g), np.asarray(ok)
        for i in range(b):  # the tolerance of each element still running, at its current point
            if stop[i] is None:
                good = bool(ok_np[i])
                stop[i] = tol.met(history[i], float(loss_np[i]) if good else None,
                                  float(np.linalg.norm(g_np[i])) if good else None)
                if stop[i] is not None:
                    stopped_loss[i] = loss_np[i]
        active = np.array([s is None for s in stop])
        if not active.any():
            break
        lrs = np.asarray(state[1].hyperparams["learning_rate"])
        vals = np.asarray(jax.vmap(problem.space.values)(u))
        u_good = jnp.where(ok[:, None], u, u_good)
        u_next, state_next = step(u, g, ok, state, u_good)
        act = jnp.asarray(active)
        u_next = jnp.where(act[:, None], u_next, u)  # a converged element stays where it stopped
        state = jax.tree.map(lambda a, c, act=act: jnp.where(act.reshape((-1,) + (1,) * (jnp.ndim(a) - 1)), a, c),
                             state_next, state)
        steps = np.max(np.abs(np.asarray(u_next) - np.asarray(u)), axis=1)
        wall = time.perf_counter() - t
        for i in np.flatnonzero(active):
            history[i].append(iteration_record(it, keys, vals[i], loss_np[i], np.linalg.norm(g_np[i]),
                                               bool(ok_np[i]), lrs[i], wall,
                                               step=float(steps[i]) if ok_np[i] else None))
        u = u_next
        if bar is not None:
            bar.update(1)
            bar.set_postfix(loss=f"{float(np.nanmean(np.where(ok_np, loss_np, np.nan))):.4g}", refresh=False)
    if bar is not None:
        bar.close()
    if all(s is not None for s in stop):
        final = stopped_loss
    else:
        final, _, problem = evaluate(problem, u, tg)
        final = np.where([s is None for s in stop], np.asarray(final), stopped_loss)
    converged, reasons = [], []
    for i in range(b):
        fl = float(final[i])
        c, r = finish(tol, history[i], len(history[i]), fl if np.isfinite(fl) else None, stop[i],
                      what=f"batch element {i}")
        converged.append(c)
        reasons.append(r)
    values = [dict(zip(keys, map(float, v))) for v in np.asarray(jax.vmap(problem.space.values)(u))]
    std = [{k: float("nan") for k in keys} for _ in range(b)]
    corr = [np.full((len(keys),) * 2, np.nan) for _ in range(b)]
    if uncertainty:
        for i in range(b):
            std[i], corr[i] = gauss_newton_std(replace(problem, target=targets[i]), u[i])
    return BatchFitResult(values=values, std=std, correlation=corr, loss=[float(x) for x in np.asarray(final)],
                          history=history, u=np.asarray(u), wall_time_s=time.perf_counter() - t0,
                          converged=converged, stop_reason=reasons)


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
            ("[fit] iterations, lr, clip, method, tolerance",
             all(c["fit"].get(k) == rcfg["fit"].get(k) for k in ("iterations", "lr", "clip", "method", "tolerance"))),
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
    dirs = [Path(d) for d in fit_dirs]
    if len(dirs) < 1:
        raise ValueError("no fit directories")
    t0 = time.perf_counter()
    cfgs = [read_fit_toml(d) for d in dirs]
    ft = cfgs[0]["fit"]
    if ft.get("method", "adam") != "adam":
        raise ValueError(f"{dirs[0]}: a sharded batch fit runs Adam; method = {ft['method']!r} fits one directory "
                         "at a time (without --shard)")
    built = []
    for d, c in zip(dirs, cfgs):  # (each checked as it is built: a film phase before the next build)
        built.append(build_problem(d, c))
        check_batch_layer(built[-1][0], f"{d}: ")
    problems = [b[0] for b in built]
    _check_compatible(dirs, problems, cfgs)
    mesh = local_mesh() if mesh is None else mesh
    targets = np.stack([np.asarray(p.target) for p in problems])
    res = batch_fit(problems[0], targets, [b[1] for b in built], int(ft.get("iterations", 30)),
                    lr=float(ft.get("lr", 0.1)), clip=float(ft.get("clip", 1.0)), mesh=mesh, progress=progress,
                    tolerance=Tolerance.create(ft.get("tolerance")))
    wall = time.perf_counter() - t0
    outs = []
    for i, (d, (prob, start, target)) in enumerate(zip(dirs, built)):
        out_dir = d / "results"
        out_dir.mkdir(parents=True, exist_ok=True)
        with (out_dir / "history.jsonl").open("w") as fh:
            fh.writelines(json.dumps(h) + "\n" for h in res.history[i])
        one = FitResult(values=res.values[i], std=res.std[i], correlation=res.correlation[i], loss=res.loss[i],
                        iterations=len(res.history[i]), history=res.history[i], u=res.u[i],
                        converged=res.converged[i], stop_reason=res.stop_reason[i])
        out = write_results(prob, one, start, target, out_dir, wall)
        out["batch"] = {"size": len(dirs), "devices": int(mesh.devices.size)}
        write_json(out_dir / "params.json", out)
        outs.append(out)
    return outs


__all__ = ["BATCH_LAYERS", "BatchFitResult", "batch_fit", "check_batch_layer", "element_loss", "grown",
           "neighbour_counts", "run_batch_fit_dirs"]
