"""``jaxpaint bench fit``: the cost of a gradient through a rollout (issue 5 benchmark).

- **Wall time** of one loss gradient (``jax.value_and_grad`` of the fit's image loss through the
  whole rollout, per-step checkpointing as :class:`jaxpaint.inverse.fit.FitProblem` uses) against
  one forward rollout with the same image and loss (compiled, median of ``repeats`` runs after a
  warm-up). Goal: ≤ 4×.
- **Peak memory versus steps**: XLA's compiled memory analysis (temporary buffers of the compiled
  program, bytes; deterministic, no sampling) of the gradient for a range of step counts, with
  per-step checkpointing (``"step"``: the carried state is saved once per step), √n chunk
  checkpointing (``"chunk"``) and none (every step's intermediates kept), and of the forward.
  Goal: far below linear growth.

Scenes: the 2D recovery band (:func:`jaxpaint.scenes.fitting.recovery_scene`, 52 particles)
and, unless ``--quick``, the 3D wash (:func:`jaxpaint.scenes.fitting.wash_scene`, 1060).
"""

from __future__ import annotations

import json
import time

import jax
import jax.numpy as jnp
import numpy as np


def _problem(scene, steps: int, checkpoint: str | None, image_shape, layer: str):
    from ..inverse.fit import FitProblem, ParamSpace, observe_state
    from ..step import rollout
    from ..render import image_extent

    keys = ("paint.diffusivity_weight", "paint.viscosity", "paint.capillary_radius")
    space = ParamSpace.create(keys, around={k: float(scene.params.get(k)) for k in keys})
    ext = image_extent(scene.state, margin=2 * scene.cfg.spacing)
    rows = image_shape[0] * (2 if layer == "layers" else 1)
    p = FitProblem(scene=scene, space=space, steps=steps, target=np.ones((rows, image_shape[1])), extent=ext,
                   layer=layer, size_lists=False)

    def observe(u, p=p):
        state, _ = rollout(p.scene.cfg, p.params_at(u), p.scene.state, p.steps, checkpoint=checkpoint, throw=False)
        return observe_state(state, p.extent, p.shape, p.radius, p.layer)

    def loss(u):
        from ..inverse.losses import image_loss

        return image_loss(observe(u), p.target, p.pixel_size, p.loss_weights, p.levels)

    return p, loss


def _median_time(fn, u, repeats: int) -> float:
    jax.block_until_ready(fn(u))  # compile + warm
    ts = []
    for _ in range(repeats):
        t = time.perf_counter()
        jax.block_until_ready(fn(u))
        ts.append(time.perf_counter() - t)
    return float(np.median(ts))


def _temp_bytes(fn, u) -> int:
    ma = jax.jit(fn).lower(u).compile().memory_analysis()
    return int(getattr(ma, "temp_size_in_bytes", -1)) if ma is not None else -1


def measure(name: str, scene, steps: int, image_shape, layer: str, mem_steps, repeats: int = 5) -> dict:
    from ..inverse.fit import sized_for

    scene = sized_for(scene, max(mem_steps + (steps,)))
    u = jnp.zeros(3)
    _, loss = _problem(scene, steps, "step", image_shape, layer)
    fwd = _median_time(jax.jit(loss), u, repeats)
    grad = _median_time(jax.jit(jax.value_and_grad(loss)), u, repeats)
    rec = {"scene": name, "particles": int(scene.state.fluid.x.shape[0]), "steps": steps,
           "forward_s": fwd, "gradient_s": grad, "ratio": grad / fwd, "memory": []}
    for n in mem_steps:
        row = {"steps": n}
        _, lf = _problem(scene, n, None, image_shape, layer)
        row["forward_temp_bytes"] = _temp_bytes(lf, u)
        for ck in ("step", "chunk", None):
            _, l = _problem(scene, n, ck, image_shape, layer)
            row[f"grad_{ck or 'none'}_temp_bytes"] = _temp_bytes(jax.value_and_grad(l), u)
        rec["memory"].append(row)
    return rec


def main(args) -> int:
    from ..inverse.fit import differentiable
    from ..scenes.fitting import recovery_scene, wash_scene

    quick = bool(getattr(args, "quick", False))
    steps = int(getattr(args, "steps", 0) or 100)
    if steps == 20:  # the bench parser's default is for the speed bench
        steps = 100
    cases = [("recovery_band_2d", lambda: differentiable(recovery_scene()), (1, 64), "layers",
              (25, 100, 400))]
    if not quick:
        cases.append(("wash_3d", lambda: differentiable(wash_scene()), (32, 32), "total", (10, 40, 160)))
    with jax.enable_x64(False):
        records = []
        for name, make, shape, layer, mem in cases:
            rec = measure(name, make(), steps if name.endswith("2d") else 40, shape, layer, mem)
            records.append(rec)
            print(f"{name}: {rec['particles']} particles, {rec['steps']} steps: forward {rec['forward_s'] * 1e3:.1f} ms, "
                  f"gradient {rec['gradient_s'] * 1e3:.1f} ms, ratio {rec['ratio']:.2f}")
            print("  steps  forward  grad(ckpt step)  grad(ckpt chunk)  grad(no ckpt)   [temp MiB]")
            for r in rec["memory"]:
                mib = lambda b: b / 2**20
                print(f"  {r['steps']:5d}  {mib(r['forward_temp_bytes']):7.2f}  {mib(r['grad_step_temp_bytes']):15.2f}  "
                      f"{mib(r['grad_chunk_temp_bytes']):16.2f}  {mib(r['grad_none_temp_bytes']):13.2f}")
    if getattr(args, "json", None):
        from pathlib import Path

        Path(args.json).write_text(json.dumps(records, indent=1))
    return 0


__all__ = ["measure", "main"]
