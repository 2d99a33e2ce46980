"""Fitting paint parameters to a target image by gradients through the simulation (issue 5).

The chain (DESIGN.md "data flows one way"): bounded log-space vector ``u`` → parameter values
→ ``rollout`` (fixed-count PCISPH, checkpointed per step) → :func:`jaxpaint.render.density_image`
→ :func:`jaxpaint.inverse.losses.image_loss` against the target → gradient → optax update.

- **Parameters in log space within bounds**: value = exp(log lo + (log hi − log lo) σ(u)), so
  every u is valid and the gradient never vanishes at a bound.
- **Optimiser**: Adam with global-norm gradient clipping (optax). A non-finite loss or gradient
  is never applied: the step is rejected, ``u`` kept, the learning rate halved.
- **Multi-start**: several starting points run a few probe iterations; the best continues.
- **Resumable**: ``history.jsonl`` gets one flushed line per iteration and ``checkpoint.npz`` the
  optimiser state (written atomically), so a stopped fit continues exactly where it stopped
  and ends where an uninterrupted one ends.
- **Uncertainty**: Gauss–Newton / Laplace at the optimum: J = ∂r/∂u by forward mode, residual
  variance s² = |r|²/(n − p), Cov_u = s² (JᵀJ)⁻¹, mapped to the parameter values.
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np
import optax

from ..params import PARAMS, split_key
from ..render import density_image, density_layers
from ..scene import Scene
from ..step import rollout
from .losses import image_loss


@dataclass(frozen=True)
class ParamSpace:
    """Bounded log-space coordinates for the fitted ``keys`` (``MATERIAL.PARAM``)."""

    keys: tuple[str, ...]
    lower: tuple[float, ...]
    upper: tuple[float, ...]

    @classmethod
    def create(cls, keys: Sequence[str], bounds: dict[str, tuple[float, float]] | None = None,
               around: dict[str, float] | None = None) -> "ParamSpace":
        """Bounds default to [value/100, value·100] around the start values ``around``."""
        bounds = dict(bounds or {})
        around = dict(around or {})
        if not keys:
            raise ValueError("a fit needs at least one parameter")
        lo, hi = [], []
        for k in keys:
            split_key(k)
            if k in bounds:
                a, b = bounds[k]
            else:
                v = around.get(k)
                if v is None or not v > 0:
                    raise ValueError(f"{k}: give bounds or a positive start value (fitted in log space)")
                a, b = v / 100.0, v * 100.0
            if not (a > 0 and b > a and math.isfinite(b)):
                raise ValueError(f"bounds of {k} must satisfy 0 < lower < upper < inf, got [{a}, {b}]")
            lo.append(float(a))
            hi.append(float(b))
        return cls(tuple(keys), tuple(lo), tuple(hi))

    def values(self, u):
        """Parameter values (SI) from coordinates ``u`` [p]."""
        llo = jnp.log(jnp.asarray(self.lower))
        lhi = jnp.log(jnp.asarray(self.upper))
        return jnp.exp(llo + (lhi - llo) * jax.nn.sigmoid(u))

    def coords(self, values) -> np.ndarray:
        """Inverse of :meth:`values` (values are clipped just inside the bounds)."""
        v = np.asarray(values, np.float64)
        llo, lhi = np.log(self.lower), np.log(self.upper)
        s = (np.log(np.clip(v, np.asarray(self.lower) * (1 + 1e-9), np.asarray(self.upper) * (1 - 1e-9))) - llo) / (lhi - llo)
        return np.log(s / (1 - s))

    def dlogv_du(self, u):
        s = jax.nn.sigmoid(u)
        return (jnp.log(jnp.asarray(self.upper)) - jnp.log(jnp.asarray(self.lower))) * s * (1 - s)


@dataclass
class FitProblem:
    """A scene to run, the parameters to fit, and the target to match (density kg/m², [H, W])."""

    scene: Scene
    space: ParamSpace
    steps: int
    target: np.ndarray
    extent: tuple[float, float, float, float]
    loss_weights: dict[str, float] = field(default_factory=lambda: {"l2": 1.0})
    radius: float | None = None
    levels: int = 3
    layer: str = "total"  # "total" (deposited + wet, what a photo sees) or "deposited" (paper only)
    normalise: bool = False  # compare shapes only: scale the simulation to the target's total

    def __post_init__(self):
        t = np.asarray(self.target)
        if t.ndim != 2 or not np.all(np.isfinite(t)):
            raise ValueError(f"target must be a finite [H, W] density image, got shape {t.shape}")
        if self.steps < 1:
            raise ValueError(f"steps must be >= 1, got {self.steps}")
        for k in self.space.keys:
            self.scene.params.get(k)  # unknown material or parameter → ValueError
        if self.layer not in ("total", "deposited"):
            raise ValueError(f"layer must be 'total' or 'deposited', got {self.layer!r}")
        if self.radius is None:
            self.radius = 2.0 * self.scene.cfg.spacing  # splat radius r_g = h (MODEL.md §8)

    @property
    def shape(self) -> tuple[int, int]:
        return tuple(np.asarray(self.target).shape)

    @property
    def pixel_size(self) -> float:
        x0, x1, _, _ = self.extent
        return (x1 - x0) / self.shape[1]

    def params_at(self, u):
        p = self.scene.params
        for k, v in zip(self.space.keys, self.space.values(u)):
            p = p.set(k, v)
        return p

    def observe(self, u):
        """Simulated density image [H, W] (summed over pigments) at coordinates ``u``."""
        state, _ = rollout(self.scene.cfg, self.params_at(u), self.scene.state, self.steps, checkpoint="step")
        if self.layer == "deposited":
            return jnp.sum(density_layers(state, self.extent, self.shape, self.radius)[0], axis=-1)
        return jnp.sum(density_image(state, self.extent, self.shape, self.radius), axis=-1)

    def loss(self, u):
        return image_loss(self.compared(u), jnp.asarray(self.target), self.pixel_size, self.loss_weights, self.levels)

    def compared(self, u):
        """The simulated image as compared with the target (scaled when ``normalise``)."""
        sim = self.observe(u)
        if self.normalise:  # a photo's optical density is proportional to pigment, not equal
            sim = sim * (float(np.sum(self.target)) / (jnp.sum(sim) + 1e-30))
        return sim


def differentiable(scene: Scene, pci_iterations: int = 4) -> Scene:
    """The scene with fixed-count PCISPH (``lax.scan``-able for reverse mode)."""
    return replace(scene, cfg=replace(scene.cfg, pci_fixed=True, pci_iterations=pci_iterations))


@dataclass
class FitResult:
    values: dict[str, float]
    std: dict[str, float]
    correlation: np.ndarray
    loss: float
    iterations: int
    history: list[dict]
    u: np.ndarray


def _optimizer(lr: float, clip: float):
    return optax.chain(optax.clip_by_global_norm(clip), optax.inject_hyperparams(optax.adam)(learning_rate=lr))


def _save_checkpoint(path: Path, it: int, u, opt_state, lr: float):
    leaves = jax.tree.leaves(opt_state)
    tmp = path.with_name(path.stem + ".tmp.npz")
    np.savez(tmp, iteration=it, u=np.asarray(u), lr=lr, **{f"s{i}": np.asarray(x) for i, x in enumerate(leaves)})
    tmp.replace(path)


def _load_checkpoint(path: Path, opt_state):
    data = np.load(path)
    leaves, treedef = jax.tree.flatten(opt_state)
    restored = [jnp.asarray(data[f"s{i}"], dtype=jnp.asarray(x).dtype) for i, x in enumerate(leaves)]
    return int(data["iteration"]), np.asarray(data["u"]), float(data["lr"]), jax.tree.unflatten(treedef, restored)


def run_fit(problem: FitProblem, init: dict[str, float], iterations: int, *, lr: float = 0.1, clip: float = 1.0,
            out_dir: str | Path | None = None, resume: bool = False, starts: int = 1, probe_iterations: int = 3,
            start_spread: float = 2.0, progress: bool = False, uncertainty: bool = True,
            stop_after: int | None = None) -> FitResult:
    """Fit ``problem.space.keys`` starting from ``init`` (values); see the module docstring.

    ``starts > 1`` also tries the start scaled by ``start_spread^±1`` (alternating over the
    parameters) for ``probe_iterations`` each and continues the best. ``stop_after`` ends the
    run after that many iterations of this call (to test resuming).
    """
    space = problem.space
    missing = [k for k in space.keys if k not in init]
    if missing:
        raise ValueError(f"no start value for {missing}")
    value_and_grad = jax.jit(jax.value_and_grad(problem.loss))
    out = Path(out_dir) if out_dir else None
    hist_path = out / "history.jsonl" if out else None
    ckpt = out / "checkpoint.npz" if out else None
    if out:
        out.mkdir(parents=True, exist_ok=True)
    opt = _optimizer(lr, clip)
    u0 = space.coords([init[k] for k in space.keys])
    history: list[dict] = []
    start_it = 0
    state = opt.init(jnp.asarray(u0))
    if resume and ckpt is not None and ckpt.exists():
        start_it, u_np, lr_now, state = _load_checkpoint(ckpt, state)
        u = jnp.asarray(u_np)
        history = [json.loads(line) for line in hist_path.read_text().splitlines() if line.strip()][:start_it]
    else:
        if hist_path is not None:
            hist_path.write_text("")
        u = jnp.asarray(u0)
        if starts > 1:
            u = _multi_start(value_and_grad, opt, space, u0, starts, probe_iterations, start_spread)
            state = opt.init(u)
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=iterations, initial=start_it, unit="it", desc="fit", dynamic_ncols=True)
    t0 = time.perf_counter()
    it = start_it
    done_here = 0
    while it < iterations:
        if stop_after is not None and done_here >= stop_after:
            break
        t = time.perf_counter()
        loss, g = value_and_grad(u)
        loss_f = float(loss)
        ok = math.isfinite(loss_f) and bool(jnp.all(jnp.isfinite(g)))
        cur_lr = float(state[1].hyperparams["learning_rate"])
        if ok:
            updates, state = opt.update(g, state, u)
            u_next = optax.apply_updates(u, updates)
        else:  # never propagate a NaN: reject, keep u, halve the learning rate
            state[1].hyperparams["learning_rate"] = jnp.asarray(cur_lr * 0.5, dtype=jnp.asarray(cur_lr).dtype)
            u_next = u
        vals = np.asarray(space.values(u))
        rec = {"iteration": it, "loss": loss_f if ok else None, "params": dict(zip(space.keys, map(float, vals))),
               "grad_norm": float(jnp.linalg.norm(g)) if ok else None, "lr": cur_lr, "rejected": not ok,
               "wall_s": time.perf_counter() - t}
        history.append(rec)
        u = u_next
        it += 1
        done_here += 1
        if hist_path is not None:
            with hist_path.open("a") as fh:
                fh.write(json.dumps(rec) + "\n")
                fh.flush()
            _save_checkpoint(ckpt, it, u, state, cur_lr)
        if bar is not None:
            bar.update(1)
            bar.set_postfix(loss=f"{loss_f:.4g}", refresh=False)
    if bar is not None:
        bar.close()
    final_loss = float(problem.loss(u))
    values = dict(zip(space.keys, map(float, np.asarray(space.values(u)))))
    std = {k: float("nan") for k in space.keys}
    corr = np.full((len(space.keys),) * 2, np.nan)
    if uncertainty and it >= iterations:
        std, corr = gauss_newton_std(problem, u)
    return FitResult(values=values, std=std, correlation=corr, loss=final_loss, iterations=it, history=history,
                     u=np.asarray(u))


def _multi_start(value_and_grad, opt, space, u0, starts, probe_iterations, spread):
    p = len(space.keys)
    cands = [np.asarray(u0)]
    for s in range(1, starts):
        sign = np.array([1 if (s + i) % 2 else -1 for i in range(p)])
        factor = spread ** (sign * ((s + 1) // 2))
        vals = np.asarray(space.values(jnp.asarray(u0))) * factor
        cands.append(space.coords(vals))
    best, best_loss = None, math.inf
    for c in cands:
        u = jnp.asarray(c)
        st = opt.init(u)
        loss = math.inf
        for _ in range(probe_iterations):
            loss_v, g = value_and_grad(u)
            loss = float(loss_v)
            if not (math.isfinite(loss) and bool(jnp.all(jnp.isfinite(g)))):
                loss = math.inf
                break
            upd, st = opt.update(g, st, u)
            u = optax.apply_updates(u, upd)
        if loss < best_loss:
            best, best_loss = u, loss
    return best if best is not None else jnp.asarray(u0)


def gauss_newton_std(problem: FitProblem, u) -> tuple[dict[str, float], np.ndarray]:
    """Laplace / Gauss–Newton standard deviations of the fitted values and their correlation.

    Residuals r = S(u) − T per pixel; J = ∂r/∂u (forward mode, one pass per parameter);
    s² = |r|²/(n − p); Cov_u = s² (JᵀJ)⁻¹; std(v_k) = v_k · (dlog v/du)_k · √Cov_u[kk].
    """
    target = jnp.asarray(problem.target)

    def residual(uu):
        return (problem.compared(uu) - target).ravel()

    r = residual(u)
    J = jax.jacfwd(residual)(u)
    n, p = J.shape
    s2 = float(jnp.sum(r * r)) / max(n - p, 1)
    JtJ = np.asarray(J.T @ J, np.float64)
    cov = s2 * np.linalg.pinv(JtJ)
    vals = np.asarray(problem.space.values(u), np.float64)
    scale = vals * np.asarray(problem.space.dlogv_du(u), np.float64)
    cov_v = cov * np.outer(scale, scale)
    std = np.sqrt(np.maximum(np.diag(cov_v), 0.0))
    d = np.where(std > 0, std, 1.0)
    corr = cov_v / np.outer(d, d)
    return dict(zip(problem.space.keys, map(float, std))), corr


__all__ = ["ParamSpace", "FitProblem", "FitResult", "run_fit", "gauss_newton_std", "differentiable", "PARAMS"]
