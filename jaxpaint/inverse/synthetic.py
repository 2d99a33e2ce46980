"""The parameter-recovery problem on the synthetic recovery band (issue 5): its target is the
scene's own image at known values, optionally blurred and noisy.

The scene itself, and why it is well conditioned where the ``watercolor_stroke`` preset is not,
is :func:`jaxpaint.scenes.fitting.recovery_scene` (registered as ``recovery_band``; the mottled
wash for fits on statistics is :func:`jaxpaint.scenes.fitting.wash_scene`, ``mottled_wash``).
"""

from __future__ import annotations

import jax
import numpy as np

from ..scenes.fitting import TRUTH, recovery_scene


def blur_and_noise(target: np.ndarray, noise: float = 0.0, blur: bool = False, seed: int = 0,
                   rows: int = 1) -> np.ndarray:
    """A degraded copy of ``target``: each row blurred by [¼, ½, ¼] (``blur``), then Gaussian
    noise of standard deviation ``noise`` × max(target) added to every pixel (seeded).

    ``rows`` > 1 treats a one-row (2D-scene) target as the profile of a band photographed over
    ``rows`` pixel rows: noise is drawn for each of the rows × W pixels and the rows averaged, as
    :func:`jaxpaint.inverse.fitdir.build_problem` averages a photo over y for a 2D scene (the
    profile's noise is then ``noise``/√rows).
    """
    t = np.asarray(target, np.float64)
    if blur:
        k = np.array([0.25, 0.5, 0.25])
        t = np.apply_along_axis(lambda r: np.convolve(r, k, mode="same"), 1, t)
    if noise:
        rng = np.random.default_rng(seed)
        scale = noise * float(np.max(np.asarray(target)))
        t = t + scale * rng.standard_normal((rows,) + t.shape).mean(axis=0)
    return t


def recovery_problem(keys=tuple(TRUTH), steps: int = 100, pixels: int = 64, noise: float = 0.0, blur: bool = False,
                     seed: int = 0, rows: int = 1, start: dict[str, float] | None = None, layer: str = "layers",
                     scene=None):
    """A :class:`~jaxpaint.inverse.fit.FitProblem` on :func:`recovery_scene` whose target is the
    scene's own image at :data:`TRUTH` (rendered by the problem's observation, so with the same
    neighbour capacities), optionally blurred and noisy (:func:`blur_and_noise`). Bounds are
    [start/100, start·100] around ``start`` (default :data:`TRUTH`). ``scene``: a differentiable
    recovery scene already :func:`~jaxpaint.driver.sized_for` ``steps`` (built when None).
    Returns (problem, truth)."""
    from ..render import image_extent
    from .fit import FitProblem, ParamSpace, differentiable

    from ..driver import sized_for

    keys = tuple(keys)
    scene = sized_for(differentiable(recovery_scene()), steps) if scene is None else scene
    ext = image_extent(scene.state, margin=4 * scene.cfg.spacing)
    truth = {k: float(scene.params.get(k)) for k in keys}
    space = ParamSpace.create(keys, around=dict(truth, **(start or {})))
    rows = 2 if layer == "layers" else 1
    problem = FitProblem(scene=scene, space=space, steps=steps, target=np.zeros((rows, pixels)), extent=ext,
                         layer=layer, size_lists=False)
    # (problem.space: the range as FitProblem cut it at a stability limit, not the space given)
    clean = np.asarray(problem.jitted("observe")(jax.numpy.asarray(problem.space.coords([truth[k] for k in keys]))))
    problem.target = blur_and_noise(clean, noise, blur, seed, rows)
    return problem, truth


__all__ = ["recovery_problem", "blur_and_noise"]
