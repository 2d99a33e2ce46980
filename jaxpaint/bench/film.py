"""Benchmark of the film phase (issue 14): a brush stroke on absorbent paper from wet to dry.

``jaxpaint bench film [--quick] [--json FILE]`` (or ``python -m jaxpaint.bench.film``) measures, on a 30 × 2 mm stroke
0.1 mm thick on a 40 × 30 mm grid at 0.25 mm (160 × 120 cells), 10 simulated minutes:

- the forward run's wall time (compiled; compile time apart) and one reverse-mode gradient of a
  dried-image loss in (ln μ, ln r_c, ln ω_D);
- the sensitivity of the dried image to each of ln ω_D, ln μ, ln r_c: ‖I(p e^{+0.3}) −
  I(p e^{−0.3})‖ / (0.6 ‖I(p)‖), the relative image change per unit log-parameter, by central
  differences at a scale that round-off and step-size switching do not dominate;
- the liquid and pigment budgets over the run;
- with ``--recover``: a fit of (ω_D, μ, r_c) from starts 2× off (ω_D ×2, μ ×½, r_c ×2) to the
  dried image at the true paint with ``--noise`` (share of its maximum, Gaussian, seeded) and,
  with ``--blur``, a [¼, ½, ¼] blur the fit does not model: Levenberg–Marquardt through the film
  phase (:class:`jaxpaint.inverse.film_fit.FilmFitProblem`), the recovered values over the truth,
  their Laplace stds and verdicts, its wall time.

The stroke starts in the film phase from a brush deposit of physical thickness
(:data:`DEPOSIT`: a band with edges softened over 0.5 mm and dry-brush streaks in its pigment
load, ×(1 ± 0.9) at a 1.5 mm bristle spacing), on the cold-pressed paper of
:data:`jaxpaint.film.deposit.PAPER` (0.1 mm, porosity 0.5, filters 30 %, pins the edge); its
paint (:data:`STROKE`) is the watercolour of :data:`~jaxpaint.film.deposit.WATERCOLOUR_FILM`
with a pigment dispersion ω_D = 3e-8 m²/s and settling at v_s = 2e-7 m/s. The design is the one at which the dried image
changes by at least 10 % per unit ln of each of ω_D, μ, r_c (issue 14; docs/model.md §12.2 has
the sweep): a narrow stroke (its edges and halo are much of its image), streaks of high
contrast (what dispersion blurs), a paper that drinks half the film in seconds and pins its
edge, and a dispersion fast enough to blur the streaks in the ~100 s the pigment stays
suspended (at ω_D = 1e-8 and v_s = 5e-7 the image changes 8.9 % per unit ln ω_D).
"""

from __future__ import annotations

import argparse
import json
import time

import jax
import jax.numpy as jnp
import numpy as np

from ..film import phase
from ..film.deposit import PAPER, WATERCOLOUR_FILM, brush_stroke

STROKE = {**WATERCOLOUR_FILM, "diffusivity": 3e-8, "settling_velocity": 2e-7}  # the synthetic stroke's paint
DEPOSIT = dict(length=30e-3, width=2e-3, thickness=1e-4, concentration=50.0, edge=0.5e-3, streaks=0.9,
               streak_period=1.5e-3)  # its brush deposit (brush_stroke's keywords)
FITTED = ("diffusivity", "viscosity", "capillary_radius")


def stroke_deposit(grid: phase.FilmGrid, dtype=jnp.float32, **changes) -> phase.FilmState:
    """The synthetic stroke's brush deposit, centred on ``grid``: :data:`DEPOSIT` with
    ``changes`` (:func:`jaxpaint.film.deposit.brush_stroke`'s keywords: length, width and
    thickness in m, concentration in kg/m³, edge softening in m, streaks' amplitude and spacing)."""
    return brush_stroke(grid, dtype=dtype, **{**DEPOSIT, **changes})


def stroke_grid(quick: bool = False, **paper) -> phase.FilmGrid:
    """40 × 30 mm at 0.25 mm (``quick``: 0.5 mm) on the paper of
    :data:`jaxpaint.film.deposit.PAPER` with ``paper``'s changes (FilmGrid fields)."""
    shape = (60, 80) if quick else (120, 160)
    dx = 0.5e-3 if quick else 0.25e-3
    return phase.FilmGrid(extent=(0.0, shape[1] * dx, 0.0, shape[0] * dx), shape=shape, **{**PAPER, **paper})


def measure(quick: bool = False, t_end: float = 600.0, max_steps: int = 400, dtype=jnp.float32,
            paint: dict | None = None, paper: dict | None = None, gradient: bool = True) -> dict:
    grid = stroke_grid(quick, **(paper or {}))
    state = stroke_deposit(grid, dtype=dtype)
    base = {k: jnp.asarray(v, dtype) for k, v in {**STROKE, **(paint or {})}.items()}

    def image(logs):
        p = dict(base)
        for k, lv in zip(FITTED, logs):
            p[k] = jnp.exp(lv)
        st, stats = phase.run(state, t_end, phase.FilmPaint(**p), grid, max_steps=max_steps)
        return phase.dried(st, grid)[..., 0], st, stats

    logs0 = jnp.log(jnp.asarray([float(base[k]) for k in FITTED], dtype))
    fwd = jax.jit(image)
    t0 = time.perf_counter()
    img, st, stats = jax.block_until_ready(fwd(logs0))
    first = time.perf_counter() - t0
    t0 = time.perf_counter()
    img, st, stats = jax.block_until_ready(fwd(logs0))
    forward = time.perf_counter() - t0
    b0, b1 = phase.budgets(state, grid), phase.budgets(st, grid)

    target = jnp.asarray(np.asarray(img) * 1.1)

    def loss(logs):
        return jnp.sum((image(logs)[0] - target) ** 2)

    g, grad_first, grad_time = np.full(3, np.nan), np.nan, np.nan
    if gradient:
        grad = jax.jit(jax.grad(loss))
        t0 = time.perf_counter()
        g = jax.block_until_ready(grad(logs0))
        grad_first = time.perf_counter() - t0
        t0 = time.perf_counter()
        g = jax.block_until_ready(grad(logs0))
        grad_time = time.perf_counter() - t0

    norm = float(jnp.linalg.norm(img))
    sens = {}
    for i, k in enumerate(FITTED):
        du = jnp.zeros(3, dtype).at[i].set(0.3)
        plus, minus = fwd(logs0 + du)[0], fwd(logs0 - du)[0]
        sens[k] = float(jnp.linalg.norm(plus - minus)) / (0.6 * norm)
    return {
        "grid": list(grid.shape), "cell_m": grid.dx, "t_end_s": t_end, "dtype": str(np.dtype(dtype)),
        "accepted": int(stats.accepted), "rejected": int(stats.rejected), "finished": bool(stats.finished),
        "forward_s": forward, "forward_first_s": first, "gradient_s": grad_time, "gradient_first_s": grad_first,
        "gradient": np.asarray(g).tolist(), "sensitivity": sens,
        "liquid_drift": float((b1["liquid_total"] - b0["liquid_total"]) / b0["liquid_total"]),
        "pigment_drift": float((b1["pigment_total"][0] - b0["pigment_total"][0]) / b0["pigment_total"][0]),
        "evaporated_share": float(b1["evaporated"] / b0["liquid_total"]),
        "pore_share": float(b1["pore_liquid"] / b0["liquid_total"]),
        "film_left_share": float(b1["film_liquid"] / b0["liquid_total"]),
    }


def recovery(quick: bool = False, noise: float = 0.05, blur: bool = False, seed: int = 3, iterations: int = 15,
             t_end: float = 600.0, max_steps: int = 400, latent: tuple[str, ...] = (), jacobian: str = "ad",
             observe: bool = False) -> dict:
    """The fit from starts 2× off of the module docstring; returns its record. ``observe``: the
    scan's blur fitted with the paint (``observation.blur``, a Gaussian PSF, Eq. 44c, started at
    half a cell; the target's blur is [¼, ½, ¼] along rows, σ ≈ 0.71 cells in x only). ``latent``:
    the deposit's geometry (:data:`DEPOSIT` keys, e.g. "thickness", "width") fitted with the
    paint (issue 15 item 4), each started 1.5× off (×1.5 for the thickness, ÷1.5 for the rest);
    ``jacobian``: Levenberg–Marquardt's ("fd": central differences at ±0.1 in u)."""
    import warnings

    from ..inverse.film_fit import LATENT_RANGE, FilmFitProblem, film_space
    from ..inverse.fit import ParamSpace, run_fit
    from ..inverse.identifiability import verdicts
    from ..inverse.synthetic import blur_and_noise

    grid = stroke_grid(quick)
    truth = {"paint.diffusivity_weight": STROKE["diffusivity"], "paint.viscosity": STROKE["viscosity"],
             "paint.capillary_radius": STROKE["capillary_radius"]}
    start = {k: v * (0.5 if k == "paint.viscosity" else 2.0) for k, v in truth.items()}
    for name in latent:
        truth[f"deposit.{name}"] = DEPOSIT[name]
        start[f"deposit.{name}"] = DEPOSIT[name] * (1.5 if name == "thickness" else 1 / 1.5)
    paint = phase.FilmPaint(**{k: jnp.asarray(v, jnp.float32) for k, v in STROKE.items()})
    paint_space = film_space({k: v for k, v in truth.items() if k.startswith("paint.")})
    ranges = {}
    for name in latent:  # the deposit's geometry within the search ranges a film_stroke fit uses
        kind, span = LATENT_RANGE[name] if name in LATENT_RANGE else ("factor", 10.0)
        ranges[f"deposit.{name}"] = (DEPOSIT[name] / span, DEPOSIT[name] * span) if kind == "factor" else span
    if observe:
        from ..inverse.observation import observation_bounds, observation_start

        ranges["observation.blur"] = observation_bounds("blur", grid.dx)
        start["observation.blur"] = observation_start("blur", grid.dx)
    keys = tuple(truth) + (("observation.blur",) if observe else ())
    space = ParamSpace.create(keys, bounds={**dict(zip(paint_space.keys, zip(paint_space.lower,
                                                                              paint_space.upper))), **ranges})
    geometry = {"geometry": (lambda **kw: stroke_deposit(grid, **kw)), "geometry_keys": tuple(latent)}
    clean_problem = FilmFitProblem(stroke_deposit(grid), grid, paint, space, np.zeros(grid.shape),
                                   film_seconds=t_end, film_tries=max_steps, **geometry)
    deposit = stroke_deposit(grid, **{k.split(".")[1]: v for k, v in start.items() if k.startswith("deposit.")})
    u_true = jnp.asarray(space.coords([truth.get(k, 1e-9 * grid.dx) for k in space.keys]), jnp.float32)
    clean = np.asarray(clean_problem.jitted("observe")(u_true), np.float64)
    target = blur_and_noise(clean, noise=noise, blur=blur, seed=seed)
    problem = FilmFitProblem(deposit, grid, paint, space, target, film_seconds=t_end, film_tries=max_steps, **geometry)
    t0 = time.perf_counter()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        res = run_fit(problem, start, iterations, method="lm", tolerance={"loss": 1e-6, "step": 1e-3},
                      jacobian=jacobian)
        found = verdicts(problem, jnp.asarray(res.u, jnp.float32), res.std, res.bound)
    wall = time.perf_counter() - t0
    return {"jacobian": jacobian, "noise": noise, "blur": blur, "seed": seed, "iterations": res.iterations, "converged": res.converged,
            "stop_reason": res.stop_reason, "loss": res.loss, "wall_s": wall, "latent": list(latent),
            "observation": {k: res.values[k] for k in space.keys if k.startswith("observation.")},
            "recovered_over_truth": {k: res.values[k] / truth[k] for k in truth},
            "std_over_truth": {k: res.std[k] / truth[k] for k in truth},
            "verdicts": {k: v.as_dict() for k, v in found.items()}}


def wash_recovery(noise: float = 0.05, blur: bool = False, seed: int = 3, iterations: int = 20,
                  t_end: float = 900.0, max_steps: int = 400, other_wash: bool = False, jacobian: str = "ad",
                  members: int = 1, observe: bool = False, target_seed: int = 0) -> dict:
    """A wash fitted on statistics (issue 15's synthetic wash): the fit is
    :func:`jaxpaint.inverse.film_fit.wash_problem`'s 48 mm square (48 × 48 cells of 1 mm, seed 0)
    from starts 2× off (ω_D ×2, μ ×½, r_c ×2) at the true paint :data:`STROKE`, comparing the
    spectrum and edge statistics of its dried image with the target's. The target is the same
    wash dried at the true paint with ``noise`` (share of its maximum) and, with ``blur``, a
    [¼, ½, ¼] blur along rows; with ``other_wash``, another wash of the same paint instead: a 96 mm
    square (96 × 96 cells, 28 discs: the same density of discs, another seed) whose statistics
    are averaged over its tiles, so that no pixel and no disc of the fit corresponds to one of the
    target; with ``target_seed`` > 0, the 48 mm wash of that seed (another wash of the same kind:
    its discs drawn as the fit's members' are). ``jacobian``: Levenberg–Marquardt's (:func:`jaxpaint.inverse.fit.run_fit`; "fd":
    central differences at ±0.1 in u). ``members``: the fit's ensemble of washes (seeds 0, 1, ...;
    Eq. 44a); ``observe``: the scan's blur and noise fitted with the paint (``observation.blur``,
    ``observation.noise``, Eqs. 44b–c; an isotropic Gaussian PSF and noise relative to the mean,
    where the target's blur is along rows and its noise relative to the maximum: the fit does not
    know the scan's true model). Returns the record (as :func:`recovery`'s, with the loss at the
    truth: the true paint with the observation fitted alone where ``observe``)."""
    import warnings

    from ..film.deposit import wash
    from ..inverse.film_fit import WASH_DEFAULTS, wash_problem
    from ..inverse.fit import run_fit
    from ..inverse.identifiability import verdicts
    from ..inverse.synthetic import blur_and_noise
    from ..inverse.targets import Target

    truth = {"paint.diffusivity_weight": STROKE["diffusivity"], "paint.viscosity": STROKE["viscosity"],
             "paint.capillary_radius": STROKE["capillary_radius"]}
    half, cells, blobs, tseed = (48e-3, 96, 28, 1) if other_wash else (24e-3, 48, WASH_DEFAULTS["blobs"], target_seed)
    big = phase.FilmGrid(extent=(-half, half, -half, half), shape=(cells, cells), **PAPER)
    deposit = {k: v for k, v in WASH_DEFAULTS.items() if k not in ("size", "seed", "blobs")}
    paint = phase.FilmPaint(**{k: jnp.asarray(v, jnp.float32) for k, v in STROKE.items()})
    state, stats = jax.jit(lambda s: phase.run(s, t_end, paint, big, max_steps=max_steps))(
        wash(big, blobs=blobs, seed=tseed, **deposit))
    clean = np.asarray(phase.dried_density(state, stats, big), np.float64)
    if not np.all(np.isfinite(clean)):
        raise RuntimeError("the target wash did not dry in its tries")
    target = Target(density=blur_and_noise(clean, noise=noise, blur=blur, seed=seed), extent=big.extent,
                    pixel_size=big.dx, kind="density", source="synthetic wash")
    fixed = {k: v for k, v in STROKE.items() if k not in ("diffusivity", "viscosity", "capillary_radius")}
    start = {k: v * (0.5 if k == "paint.viscosity" else 2.0) for k, v in truth.items()}
    seen = ("observation.noise", "observation.blur") if observe else ()
    problem, obs_start = wash_problem(target, tuple(truth) + seen, fixed, pixels=48, film_seconds=t_end,
                                      init=start, bounds={k: (v / 10, v * 10) for k, v in truth.items()},
                                      film_tries=max_steps, members=members)
    start = {**obs_start, **start}
    tol = {"loss": 1e-6, "step": 1e-3}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        if observe:  # the loss at the truth: the true paint, the scan's observation fitted alone
            alone, _ = wash_problem(target, seen, {**fixed, **{FILM[k]: v for k, v in truth.items()}}, pixels=48,
                                    film_seconds=t_end, film_tries=max_steps, members=members)
            at_truth = float(run_fit(alone, obs_start, 10, method="lm", tolerance=tol, jacobian="fd").loss)
        else:
            u_true = jnp.asarray(problem.space.coords([truth[k] for k in problem.space.keys]), jnp.float32)
            at_truth = float(problem.jitted("loss")(u_true))
        t0 = time.perf_counter()
        res = run_fit(problem, start, iterations, method="lm", tolerance=tol, jacobian=jacobian)
        found = verdicts(problem, jnp.asarray(res.u, jnp.float32), res.std, res.bound, correlation=res.correlation)
    wall = time.perf_counter() - t0
    what = (f"another wash of the same kind (48 mm, seed {target_seed})" if target_seed else "the same wash")
    return {"jacobian": jacobian, "target": "another wash (96 mm, 28 discs, seed 1)" if other_wash else what,
            "members": members, "observe": observe,
            "observation": {k: res.values[k] for k in seen}, "noise": noise, "blur": blur, "seed": seed, "iterations": res.iterations, "converged": res.converged,
            "stop_reason": res.stop_reason, "loss": res.loss, "loss_at_truth": at_truth, "wall_s": wall,
            "recovered_over_truth": {k: res.values[k] / truth[k] for k in truth},
            "std_over_truth": {k: res.std[k] / truth[k] for k in truth},
            "verdicts": {k: v.as_dict() for k, v in found.items()}}


FILM = {"paint.diffusivity_weight": "diffusivity", "paint.viscosity": "viscosity",
        "paint.capillary_radius": "capillary_radius"}  # a fitted key's FilmPaint field


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m jaxpaint.bench.film", description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="80 × 60 cells at 0.5 mm")
    ap.add_argument("--t-end", type=float, default=None, help="simulated seconds (default 600; --wash 900)")
    ap.add_argument("--max-steps", type=int, default=400)
    ap.add_argument("--json", help="write the record to this file")
    ap.add_argument("--recover", action="store_true", help="also fit (ω_D, μ, r_c) from starts 2× off")
    ap.add_argument("--noise", type=float, default=0.05, help="--recover: noise, share of the image's maximum")
    ap.add_argument("--blur", action="store_true", help="--recover: blur the target by [1/4, 1/2, 1/4]")
    ap.add_argument("--wash", action="store_true",
                    help="instead: fit a wash on statistics from starts 2x off (wash_recovery; --noise, --blur)")
    ap.add_argument("--latent", default="", help="--recover: deposit geometry fitted with the paint, "
                    "comma-separated DEPOSIT keys (e.g. thickness,width)")
    ap.add_argument("--jacobian", choices=("ad", "fd"), default="ad",
                    help="--wash, --recover: Levenberg-Marquardt's Jacobian (fd: central differences)")
    ap.add_argument("--other-wash", action="store_true",
                    help="--wash: the target is another wash of the same paint, not the same deposit")
    ap.add_argument("--target-seed", type=int, default=0,
                    help="--wash: the target is the 48 mm wash of this seed (0: the fit's own first member)")
    ap.add_argument("--members", type=int, default=1,
                    help="--wash: the fit's ensemble of washes of the same kind (seeds 0, 1, ...)")
    ap.add_argument("--observe", action="store_true",
                    help="--wash: fit the scan's blur and noise with the paint (observation.blur, .noise); "
                    "--recover: its blur")
    args = ap.parse_args(argv)
    # every argument checked before anything runs
    if not 0.0 <= args.noise < 1.0:
        ap.error(f"--noise is a share of the image's maximum in [0, 1), got {args.noise!r}")
    if args.t_end is not None and not args.t_end > 0:
        ap.error(f"--t-end must be > 0 s, got {args.t_end!r}")
    latent = tuple(k for k in args.latent.split(",") if k)
    unknown = [k for k in latent if k not in DEPOSIT or k in ("streak_period", "edge", "concentration")]
    if unknown:
        ap.error(f"--latent: {', '.join(unknown)} not among the deposit's fitted geometry "
                 f"(thickness, length, width, streaks)")
    if latent and not args.recover:
        ap.error("--latent is for --recover")
    if args.wash and (args.recover or args.quick):
        ap.error("--wash runs on its own 48 mm square: not with --recover or --quick")
    if not args.wash and (args.other_wash or args.members != 1):
        ap.error("--other-wash and --members are for --wash")
    if args.observe and not (args.wash or args.recover):
        ap.error("--observe is for --wash or --recover")
    if args.members < 1:
        ap.error(f"--members must be >= 1, got {args.members}")
    if not (args.wash or args.recover) and args.jacobian != "ad":
        ap.error("--jacobian is for --wash or --recover")
    if args.wash:
        rec = {"wash_recovery": wash_recovery(args.noise, args.blur, max_steps=args.max_steps,
                                              t_end=args.t_end or 900.0, other_wash=args.other_wash,
                                              jacobian=args.jacobian, members=args.members,
                                              observe=args.observe, target_seed=args.target_seed)}
    else:
        rec = measure(args.quick, args.t_end or 600.0, args.max_steps)
    if args.recover:
        rec["recovery"] = recovery(args.quick, args.noise, args.blur, t_end=args.t_end or 600.0,
                                   max_steps=args.max_steps, latent=latent, jacobian=args.jacobian,
                                   observe=args.observe)
    print(json.dumps(rec, indent=2))
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(rec, fh, indent=2)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
