"""The 3D watercolour drop's own density image, fitted from starts 2× off (issue 15's must-show).

``python -m jaxpaint.bench.drop [--steps 300] [--iterations 20] [--noise 0.05] [--json FILE]``
(``--sensitivity``, ``--smoothing``: what the image determines, below)
builds the ``watercolor_drop`` preset in 3D as ``jaxpaint fit`` builds a scene (the solvent's
ω_D, μ, r_c fitted, implicit viscosity, fixed-count PCISPH; :func:`jaxpaint.inverse.fitdir.fit_scene`),
renders its pigment density image at the preset's values through the fit's own observation
(``layer = "total"``, the bare splat of :func:`jaxpaint.render.density_image`, 48 × 48 pixels over
the scene's view, 0.58 mm), adds Gaussian noise of ``--noise`` × its maximum (seeded), and fits
the three solvent parameters from ω_D ×2, μ ×½, r_c ×2 with the fit's default method (Adam,
lr 0.1, default tolerance), then reports the recovered values over the truth, the Laplace stds,
the verdicts (:mod:`jaxpaint.inverse.identifiability`) and the wall time. The SPH observation
has no blur model (only film fits have ``observation.blur``), so the target is not blurred.

What this image can determine (``--sensitivity``, docs/bench/drop_sensitivity.json; docs/model.md
§7): after 300 steps (0.27 s) the pigment is in the binder drop, which the solvent film carries.
ω_D moves pigment between particles only, never the particles, and changes the image smoothly by
1.35 % per unit ln ω_D (central differences at ±0.01 to ±0.69 and the forward-mode slope agree):
a faint trend. μ and r_c move the particles, and the motion is chaotic: the image changes by
18–24 % of itself for every step from ±0.01 to ±0.69 in ln μ or ln r_c, and the forward-mode
slope is 5–7 × 10⁴× the finite-difference one at ±0.3 — a floor with no trend above it. (How
much liquid the paper holds after 300 steps does not change with r_c, by 1e-7 of itself for
±0.3 in ln r_c: the paper under the film is full, as H²/2K ≈ 11 ms says, and r_c acts on the
image only through the motion.) The verdicts should say so: μ and r_c "not determined" (the
floor rule), ω_D at best "weakly determined".

Whether a smoother observation helps (``--smoothing [--members 4]``, docs/bench/drop_smoothing.json;
issue 15 item 3): no. The image after 300 steps and its mean over the last 30, each blurred by a
Gaussian of σ = 0, 1, 2, 4, 8 particle spacings (:func:`smoothed`) or summed into 24 × 24 or 12 × 12
pixels, from the preset's start and 3 with the fluid displaced by up to 0.01 d_p: the image of a
jittered start differs from the preset's by as much as μ or r_c change it, at every smoothing
(20.9–23.4 % bare, 2.7–4.1 % at 4 d_p, 0.9–1.2 % at 8 d_p), and the change between p e^{±δ} does
not grow with δ from 0.03 to 0.69 (μ at 4 d_p: 1.2, 2.7, 5.1, 4.5 %; the mean of the 4 starts 0.47,
1.19, 1.46, 1.49 %), so s_FD falls as 1/δ; the forward-mode slopes are 8 × 10³ to 2.5 × 10⁶ %
per unit ln. The drop's radius of gyration (7.1–7.3 mm over the 4 starts) moves by less than 3 %
per unit ln μ or ln r_c at ±0.69. A blur also hides ω_D: 1.45 % per unit ln bare, 0.12 % at 4 d_p, 0.04 % at 8 d_p
(a trend at each, the forward-mode slope within 20 %).

Earlier, the chaos has not set in (``--smoothing --steps 100 --average 10``,
docs/bench/drop_smoothing_100.json, 0.09 s): from the preset's start μ and r_c are trends in the
bare image, s_FD 33.6, 28.6, 19.9, 14.8 % per unit ln μ at δ = 0.03, 0.1, 0.3, 0.69 (the response
saturates; the forward-mode slope 30.9 %) and 24.3, 22.2, 16.7, 10.7 % in ln r_c (21.5 %); at
200 steps they are a floor again (``smoothing(200, 20, 2, steps_ln=(0.03, 0.3))``, not recorded:
282 and 35 % per unit ln μ, the slope 9.9 × 10³ %). But a start jittered by 0.01 d_p gives an image
24.8–25.4 % away from the preset's at the same parameters (2.1–2.5 % at 4 d_p), more than ±0.69
in ln μ changes it: the preset's lattice is exactly mirror-symmetric in x and y (and in x ↔ y),
μ and r_c keep that symmetry and a jitter breaks it. So the drop's own image fixes μ and r_c at
100 steps only for a target that starts from the same lattice (a synthetic one), not one whose
start is not known to 0.01 d_p.
"""

from __future__ import annotations

import argparse
import json
import time
import warnings

import jax.numpy as jnp
import numpy as np

KEYS = ("solvent.diffusivity_weight", "solvent.viscosity", "solvent.capillary_radius")
START = {"solvent.diffusivity_weight": 2.0, "solvent.viscosity": 0.5, "solvent.capillary_radius": 2.0}  # × truth
PIXELS = 48


def drop_problem(steps: int = 300, noise: float = 0.05, seed: int = 0, pixels: int = PIXELS, keys=KEYS):
    """(problem, truth, start): the 3D watercolour drop as ``jaxpaint fit`` builds it (all three
    solvent parameters' stages compiled), ``keys`` fitted (the others at the preset's values), its
    target the fit's own image at the preset's values plus ``noise`` × its maximum (Gaussian, ``seed``)."""
    from ..inverse.fit import FitProblem, ParamSpace
    from ..inverse.fitdir import fit_scene
    from ..inverse.synthetic import blur_and_noise

    scene = fit_scene({"preset": "watercolor_drop"}, 3, {"params": list(KEYS)}, {})
    keys = tuple(keys)
    truth = {k: float(scene.params.get(k)) for k in keys}
    start = {k: truth[k] * START[k] for k in keys}
    space = ParamSpace.create(keys, around=start)  # [start/100, start·100], as a fit.toml without bounds
    problem = FitProblem(scene=scene, space=space, steps=steps, target=np.zeros((pixels, pixels)),
                         extent=tuple(map(float, scene.view.extent)), layer="total")
    u_true = jnp.asarray(problem.space.coords([truth[k] for k in keys]), jnp.float32)
    clean = np.asarray(problem.jitted("observe")(u_true), np.float64)
    problem.target = blur_and_noise(clean, noise=noise, seed=seed)
    return problem, truth, start


def recovery(steps: int = 300, iterations: int = 20, noise: float = 0.05, seed: int = 0, lr: float = 0.1,
             method: str = "adam", jacobian: str = "ad", keys=KEYS) -> dict:
    """The fit of the module docstring (of ``keys``; the others held at the preset's values);
    returns its record."""
    from ..inverse.fit import run_fit
    from ..inverse.identifiability import verdicts

    t0 = time.perf_counter()
    keys = tuple(keys)
    problem, truth, start = drop_problem(steps, noise, seed, keys=keys)
    built = time.perf_counter() - t0
    u_true = jnp.asarray(problem.space.coords([truth[k] for k in keys]), jnp.float32)
    loss_truth = float(problem.jitted("loss")(u_true))
    t1 = time.perf_counter()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        res = run_fit(problem, start, iterations, lr=lr, method=method, jacobian=jacobian)
        fitted = time.perf_counter() - t1
        found = verdicts(problem, jnp.asarray(res.u, jnp.float32), res.std, res.bound, correlation=res.correlation)
    wall = time.perf_counter() - t1
    return {"steps": steps, "pixels": PIXELS, "noise": noise, "seed": seed, "method": method, "jacobian": jacobian,
            "lr": lr, "iterations": res.iterations, "converged": res.converged, "stop_reason": res.stop_reason,
            "keys": list(keys), "truth": truth, "start_over_truth": {k: START[k] for k in keys}, "loss": res.loss, "loss_at_truth": loss_truth,
            "losses": [h["loss"] for h in res.history],
            "recovered_over_truth": {k: res.values[k] / truth[k] for k in keys},
            "std_over_truth": {k: res.std[k] / truth[k] for k in keys},
            "verdicts": {k: v.as_dict() for k, v in found.items()},
            "build_s": built, "fit_s": fitted, "fit_std_verdicts_s": wall}


def _scaled(values: np.ndarray, k: int, d: float) -> tuple[np.ndarray, np.ndarray]:
    """``values`` with entry ``k`` scaled by e^{+d} and by e^{−d}: the ±δ pair of a central difference in ln p."""
    hi, lo = values.copy(), values.copy()
    hi[k] *= np.exp(d)
    lo[k] *= np.exp(-d)
    return hi, lo


def sensitivity(steps: int = 300, steps_ln=(0.01, 0.1, 0.3, 0.69), layers=("total", "dried"),
                film_seconds: float = 600.0, film_tries: int = 4000) -> dict:
    """At the preset's values: per parameter and layer the relative image change |ΔS|/|S| between
    p e^{+δ} and p e^{−δ} for each δ of ``steps_ln`` (a trend grows with δ, a floor does not),
    s_FD = |ΔS|/(2δ|S|), and the forward-mode slope s_AD = |∂S/∂ln p|/|S|, all from one rollout
    per parameter value (the layers rendered from the same end state). Layer ``"film"``: the SPH
    end state carried ``film_seconds`` on to dry by the film phase (``FitProblem(layer="film")``)
    in ``film_tries`` tries (the drop's film took 2,573 for 600 s, 1,302 accepted; 1,500 reached
    336 s, and the fit's default 400 gives a NaN image here; a fit that starts there raises
    FilmTriesError)."""
    import jax

    from ..inverse.fit import observe_state
    from ..step import rollout

    problem, truth, _ = drop_problem(steps, noise=0.0)
    ext, shape, r, drying = problem.extent, problem.shape, problem.radius, problem.drying
    if drying is None and ("dried" in layers or "film" in layers):
        from ..film.drying import Drying
        from ..render import drying_for

        drying = drying_for(problem.scene, params=problem.scene.params) or (Drying(), None)
    problem.drying, problem.film_seconds, problem.film_tries = drying, float(film_seconds), int(film_tries)

    def images(u):
        params = problem.params_at(u)
        st, _ = rollout(problem.scene.cfg, params, problem.scene.state, steps, checkpoint="step", throw=False)
        return {L: problem.film_image(st, params) if L == "film" else observe_state(st, ext, shape, r, L, drying)
                for L in layers}

    f = jax.jit(images)
    space = problem.space
    v0 = np.array([truth[k] for k in KEYS])
    u0 = jnp.asarray(space.coords(v0), jnp.float32)
    t0 = time.perf_counter()
    base = {L: np.asarray(x, np.float64) for L, x in f(u0).items()}
    first = time.perf_counter() - t0
    t0 = time.perf_counter()
    base = {L: np.asarray(x, np.float64) for L, x in f(u0).items()}
    forward = time.perf_counter() - t0
    out = {"steps": steps, "forward_s": forward, "first_forward_s": first, "truth": truth, "change": {}, "s_fd": {},
           "s_ad": {}}
    dlog = np.asarray(space.dlogv_du(u0), np.float64)
    jvp = jax.jit(lambda uu, d: jax.jvp(f, (uu,), (d,))[1])
    for k, key in enumerate(KEYS):
        out["change"][key], out["s_fd"][key] = {L: {} for L in layers}, {L: {} for L in layers}
        for d in steps_ln:
            hi, lo = _scaled(v0, k, d)
            ih, il = f(jnp.asarray(space.coords(hi), jnp.float32)), f(jnp.asarray(space.coords(lo), jnp.float32))
            for L in layers:
                c = float(np.linalg.norm(np.asarray(ih[L], np.float64) - np.asarray(il[L], np.float64))
                          / np.linalg.norm(base[L]))
                out["change"][key][L][str(d)] = c
                out["s_fd"][key][L][str(d)] = c / (2 * d)
        e = np.zeros(len(KEYS), np.float32)
        e[k] = 1.0
        tan = jvp(u0, jnp.asarray(e))
        out["s_ad"][key] = {L: float(np.linalg.norm(np.asarray(tan[L], np.float64)) / dlog[k] / np.linalg.norm(base[L]))
                            for L in layers}
    return out


SIGMAS = (0, 1, 2, 4, 8)  # --smoothing: Gaussian blurs, σ in particle spacings d_p
BINS = (24, 12)  # --smoothing: the image summed into fewer pixels (n × n)


def smoothed(image, spacing: float, pixel: float) -> dict:
    """The smoothings of one [H, W] image that ``--smoothing`` compares: ``blur{s}dp`` a Gaussian
    of σ = s·d_p (m, the point-spread function of Eq. 44c on the host, edges reflected; ``blur0dp``
    the image itself), and ``px{n}`` the image summed into n × n pixels (the total kept)."""
    from scipy.ndimage import gaussian_filter

    image = np.asarray(image, np.float64)
    out = {f"blur{s}dp": gaussian_filter(image, s * spacing / pixel, mode="reflect") if s else image for s in SIGMAS}
    for n in BINS:
        b = image.shape[0] // n
        out[f"px{n}"] = image[:n * b, :n * b].reshape(n, b, n, b).sum(axis=(1, 3))
    return out


def gyration_radius(image, extent) -> float:
    """R_g (m) of a density image over ``extent``: √(Σ I |x − x̄|² / Σ I), the drop's spread."""
    from ..render import pixel_centres

    image = np.asarray(image, np.float64)
    xx, yy = np.meshgrid(*pixel_centres(extent, image.shape))
    t = image.sum()
    cx, cy = (image * xx).sum() / t, (image * yy).sum() / t
    return float(np.sqrt((image * ((xx - cx) ** 2 + (yy - cy) ** 2)).sum() / t))


def smoothing(steps: int = 300, average: int = 30, members: int = 4, jitter: float = 0.01,
              steps_ln=(0.03, 0.1, 0.3, 0.69), keys=KEYS) -> dict:
    """Whether a smoother observation of the drop's image turns μ and r_c into a trend (issue 15
    item 3; the module docstring says what it measured: it does not). At the preset's values and at p e^{±δ} (each of ``keys``, each δ of ``steps_ln``) the
    ``layer = "total"`` image after ``steps`` steps and its mean over the last ``average`` steps,
    from ``members`` starts (the preset's, and ``members − 1`` with the fluid positions displaced by
    up to ``jitter`` d_p, uniform, seeds 1, 2, …), each smoothed by :func:`smoothed`. Records per
    smoothing: the floor (a jittered start's image against the preset's, at the same parameters,
    ‖ΔS‖/‖S‖), the change ‖S(p e^δ) − S(p e^{−δ})‖/‖S‖ and s_FD = change/(2δ) of one start and of
    the ensemble mean, the forward-mode slope |∂S/∂ln p|/|S| of the preset's start, and
    d ln R_g/d ln p (:func:`gyration_radius`) per start. A trend: s_FD nearly constant in δ and
    above the floor; a floor: a change that does not shrink with δ."""
    import dataclasses

    import jax

    from ..inverse.fit import observe_state
    from ..step import rollout, step

    if not 0 < average <= steps:
        raise ValueError(f"average must be in [1, steps], got {average}")
    t0 = time.perf_counter()
    problem, truth, _ = drop_problem(steps, noise=0.0)
    ext, shape, r, cfg, st0 = problem.extent, problem.shape, problem.radius, problem.scene.cfg, problem.scene.state
    spacing, pixel = float(cfg.spacing), (ext[1] - ext[0]) / shape[1]

    def images(u, x0):
        params = problem.params_at(u)
        st = dataclasses.replace(st0, fluid=dataclasses.replace(st0.fluid, x=x0))
        st, _ = rollout(cfg, params, st, steps - average, throw=False)

        def one(s, _):
            s = step(cfg, params, s)
            return s, observe_state(s, ext, shape, r, "total")

        st, seen = jax.lax.scan(one, st, None, length=average)
        return jnp.stack([seen[-1], jnp.mean(seen, axis=0)]), st.fluid_nbrs.overflow | st.boundary_nbrs.overflow

    f = jax.jit(images)
    x = np.asarray(st0.fluid.x)
    starts = [jnp.asarray(x)] + [jnp.asarray(x + np.random.default_rng(k).uniform(-jitter, jitter, x.shape) * spacing,
                                             x.dtype) for k in range(1, members)]
    space = problem.space
    v0 = np.array([truth[k] for k in KEYS])
    overflow = []
    kinds = ("final", f"mean{average}")

    def run(v):  # {kind: [per start: {smoothing: image}]}, R_g per kind and start
        u = jnp.asarray(space.coords(v), jnp.float32)
        out, rg = {t: [] for t in kinds}, {t: [] for t in kinds}
        for x0 in starts:
            im, ov = f(u, x0)
            overflow.append(bool(ov))
            for i, t in enumerate(kinds):
                out[t].append(smoothed(im[i], spacing, pixel))
                rg[t].append(gyration_radius(im[i], ext))
        return out, rg

    base, rg0 = run(v0)
    first = time.perf_counter() - t0
    names = list(base[kinds[0]][0])
    rec = {"steps": steps, "average": average, "members": members, "jitter_dp": jitter, "spacing_m": spacing,
           "pixel_m": pixel, "truth": truth, "smoothings": names, "kinds": list(kinds),
           "gyration_radius_m": rg0, "floor": {}, "change": {}, "s_fd": {}, "s_ad": {}, "dlnRg_dlnp": {}}
    norm = {t: {m: {e: np.linalg.norm(np.mean([b[m] for b in base[t][:e]], axis=0)) for e in (1, members)}
                for m in names} for t in kinds}
    for t in kinds:
        rec["floor"][t] = {m: [float(np.linalg.norm(b[m] - base[t][0][m]) / norm[t][m][1]) for b in base[t][1:]]
                           for m in names}
    dlog = np.asarray(space.dlogv_du(jnp.asarray(space.coords(v0), jnp.float32)), np.float64)
    jvp = jax.jit(lambda uu, d: jax.jvp(lambda q: images(q, starts[0])[0], (uu,), (d,))[1])
    for key in keys:
        k = KEYS.index(key)
        ch = {t: {m: {str(e): {} for e in (1, members)} for m in names} for t in kinds}
        sfd = {t: {m: {str(e): {} for e in (1, members)} for m in names} for t in kinds}
        rec["dlnRg_dlnp"][key] = {t: {} for t in kinds}
        for d in steps_ln:
            (ih, rh), (il, rl) = (run(v) for v in _scaled(v0, k, d))
            for t in kinds:
                for m in names:
                    for e in (1, members):
                        diff = np.mean([a[m] for a in ih[t][:e]], axis=0) - np.mean([a[m] for a in il[t][:e]], axis=0)
                        c = float(np.linalg.norm(diff) / norm[t][m][e])
                        ch[t][m][str(e)][str(d)], sfd[t][m][str(e)][str(d)] = c, c / (2 * d)
                rec["dlnRg_dlnp"][key][t][str(d)] = [float(np.log(a / b) / (2 * d)) for a, b in zip(rh[t], rl[t])]
        rec["change"][key], rec["s_fd"][key] = ch, sfd
        e = np.zeros(len(KEYS), np.float32)
        e[k] = 1.0
        tan = np.asarray(jvp(jnp.asarray(space.coords(v0), jnp.float32), jnp.asarray(e)), np.float64)
        rec["s_ad"][key] = {t: {m: float(np.linalg.norm(tm) / dlog[k] / norm[t][m][1])
                                for m, tm in smoothed(tan[i], spacing, pixel).items()} for i, t in enumerate(kinds)}
    rec["overflow"] = any(overflow)
    rec["first_evaluation_s"], rec["wall_s"] = first, time.perf_counter() - t0
    return rec


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m jaxpaint.bench.drop", description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=300)
    ap.add_argument("--iterations", type=int, default=20)
    ap.add_argument("--noise", type=float, default=0.05, help="share of the image's maximum")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--lr", type=float, default=0.1)
    ap.add_argument("--method", choices=("adam", "lm"), default="adam")
    ap.add_argument("--jacobian", choices=("ad", "fd"), default="ad")
    ap.add_argument("--keys", default=",".join(KEYS), help="the parameters fitted (comma-separated; the others "
                    "held at the preset's values)")
    ap.add_argument("--sensitivity", action="store_true",
                    help="instead of the fit: the image changes at the preset's values (total and dried layers)")
    ap.add_argument("--layers", default="total,dried", help="--sensitivity: the layers (total, dried, film)")
    ap.add_argument("--film-tries", type=int, default=4000, help="--sensitivity, layer film: the film's tries")
    ap.add_argument("--smoothing", action="store_true",
                    help="instead of the fit: the image changes of the three parameters under blurs, fewer pixels, "
                         "a time mean and an ensemble of jittered starts (issue 15 item 3)")
    ap.add_argument("--members", type=int, default=4, help="--smoothing: starts in the ensemble")
    ap.add_argument("--average", type=int, default=30, help="--smoothing: the time mean's last steps")
    ap.add_argument("--json", help="write the record to this file")
    a = ap.parse_args(argv)
    if a.smoothing:
        rec = smoothing(a.steps, a.average, members=a.members)
        E = str(rec["members"])
        for k in rec["change"]:
            for t in rec["kinds"]:
                for m in rec["smoothings"]:
                    fl = max(rec["floor"][t][m]) if rec["floor"][t][m] else float("nan")
                    print(f"{k} [{t} {m}] floor {fl:.3g}; s_FD " + ", ".join(
                        f"±{d}: {s:.3g}/{rec['s_fd'][k][t][m][E][d]:.3g}" for d, s in rec["s_fd"][k][t][m]["1"].items())
                        + f" (1/{E} starts); s_AD {rec['s_ad'][k][t][m]:.3g}")
        if a.json:
            with open(a.json, "w") as f:
                json.dump(rec, f, indent=1)
        return 0
    if a.sensitivity:
        rec = sensitivity(a.steps, layers=tuple(a.layers.split(",")), film_tries=a.film_tries)
        for k in KEYS:
            for L, ch in rec["change"][k].items():
                print(f"{k} [{L}]: |dS|/|S| " + ", ".join(f"±{d}: {c:.3g}" for d, c in ch.items())
                      + f"; s_AD {rec['s_ad'][k][L]:.3g}")
        if a.json:
            with open(a.json, "w") as f:
                json.dump(rec, f, indent=1)
        return 0
    rec = recovery(a.steps, a.iterations, a.noise, a.seed, a.lr, a.method, a.jacobian, keys=a.keys.split(","))
    for k in rec["keys"]:
        v = rec["verdicts"][k]
        print(f"{k}: {rec['recovered_over_truth'][k]:.3g} × truth, std {rec['std_over_truth'][k]:.2g} × truth, "
              f"{v['verdict']} ({v['reason']})")
    print(f"loss {rec['loss']:.4g} (at the truth {rec['loss_at_truth']:.4g}), {rec['iterations']} iterations, "
          f"{rec['stop_reason']}, {rec['fit_std_verdicts_s']:.0f} s")
    if a.json:
        with open(a.json, "w") as f:
            json.dump(rec, f, indent=1, default=float)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
