"""``jaxpaint fit FIT_DIR``: read ``fit.toml``, fit, write ``results/`` (docs/design.md CLI contract).

``fit.toml``::

    [scene]                 # a preset and its options
    preset = "watercolor_stroke"
    dim = 3
    steps = 60
    spacing = 2e-3          # optional: metres
    dt = 1e-3               # optional: seconds
    from_target = true      # strokes: length, width, angle, bend and dry-brush load from the target
    viscosity = "implicit"  # optional: "implicit" (default; no Δt bound) | "explicit"
    options = {}            # optional: further preset keywords

    [target]                # jaxpaint.inverse.targets.load_target keys
    image = "target.png"
    kind = "photo"          # "photo" | "density"
    pixels = 48             # optional: width of the fitting grid (default 48)

    [fit]
    params = ["solvent.capillary_radius"]
    iterations = 30         # the budget: at most this many steps
    tolerance = { loss = 1e-4, step = 1e-4, gradient = 0.0 }  # optional: when the fit has converged
    lr = 0.1                # optional
    starts = 1              # optional: multi-start
    layer = "total"         # optional: "total" | "deposited" | "dried" (after evaporation) | "film"
    # drying = { settling_velocity = 1e-7 }  # with layer = "dried" or "film": jaxpaint.film.drying.Drying fields
    # film_seconds = 600    # with layer = "film": the film phase after the SPH run, wet to dry (s)
    # film_tries = 4000     # with layer = "film": the film's tries (accepted + rejected steps; default
    #                       # 4000 after an SPH run, 400 for a scene that starts in the film phase); a trial
    #                       # step whose film has not reached film_seconds by then is rejected (NaN); a
    #                       # fit that starts or ends there raises FilmTriesError naming the tries used,
    #                       # the time reached and this option (`jaxpaint fit` exits 3)
    loss = { l2 = 1.0 }     # optional: l2, sinkhorn, mass, spectrum, edge weights (see below)
    method = "adam"         # optional: "adam" | "lm" (Levenberg–Marquardt; sum-of-squares losses)
    jacobian = "ad"         # optional, lm: "ad" (forward mode) | "fd" (central differences, for rough images)
    fd_step = 0.1           # optional, jacobian = "fd": the step in the fit coordinates u
    [fit.init]              # optional start values (default: the preset's)
    "solvent.capillary_radius" = 5e-6
    [fit.bounds]            # optional [lower, upper] (default: start / 100 .. start * 100)
    "solvent.capillary_radius" = [1e-8, 1e-3]

A loss of statistics only (``loss = { spectrum = 1.0, edge = 1.0 }``, for targets such as the
tiling washes that share texture, not shape, with the simulation) needs a 3D scene: the simulated
image covers the scene's square (``scene.view.extent``) at ``pixels`` columns, the whole
target (``crop = "none"``, with its ``pixel_size``) is resampled to the same pixel size and its
statistics are averaged over tiles of the simulated image's size. ``preset`` may also name a
fitting scene of :mod:`jaxpaint.scenes.fitting` (``mottled_wash``,
``recovery_band``).

Scenes that start in the film phase (a brush deposit on the paper, no SPH run;
:mod:`jaxpaint.inverse.film_fit`, docs/model.md §12.3): ``preset = "film_stroke"`` (the
target's footprint, or ``deposit = "band"``; pixel losses) and ``preset = "film_wash"`` (a
wet-in-wet wash of its own, compared by statistics only). Their ``[fit] params`` are
``paint.NAME`` film parameters and ``deposit.NAME``: the deposit's geometry refined with the
paint (footprint: ``thickness``, ``level`` of its contour; band: ``thickness``, ``length``,
``width``, ``load``, ``streaks``; a wash: ``thickness`` of its water, ``blob_thickness`` of its
discs, ``background`` share of the pigment in the water, the same for every member)::

    [scene]
    preset = "film_stroke"
    [fit]
    params = ["paint.viscosity", "paint.capillary_radius", "deposit.thickness", "deposit.level"]

With several scans (``[target] images = ["stroke01.png", "stroke02.png"]``, a joint fit:
:mod:`jaxpaint.inverse.joint_fit`) the paint is shared and each scan refines its own geometry:
params.json, the console and the verdicts carry ``deposit.thickness@stroke01``,
``deposit.thickness@stroke02``, … (LABEL: the file name without its suffix; [fit.init] and
[fit.bounds] of ``deposit.NAME`` apply to every scan). The scan's observation is each scan's own
too: ``[target] blur`` (m) is one number for every scan or a table naming each scan of the fit,
fitted and held out (``blur = { "stroke01.png" = 1e-4, "stroke02.png" = 2e-4 }``; ``noise`` the
same), and a fitted ``observation.blur`` is ``observation.blur@stroke01``, … (each within its
own scan's range, in pixels of its grid). Held-out scans (``[fit] held_out``) then
also have their own geometry refined with the paint fixed at the fitted and at the start
values (``held_out_iterations``, default ``iterations``).

:func:`read_fit_toml` checks every key and value before anything is read or built: an unknown
key or name is reported with the closest valid one, the fitted ``params`` against the parameter
table (docs/model.md §8.1) and the scene's materials (known from the scene registry without
building it) before ``[fit.init]`` and ``[fit.bounds]`` are checked against ``params``.

A fit stops at the first ``tolerance`` criterion met (:class:`~jaxpaint.inverse.fit.Tolerance`;
each optional, 0 switches one off): ``loss``, the relative loss change of the last step
|L_k − L_{k−1}|/|L_{k−1}| (default 1e-4); ``step``, the last step's length max_i |Δu_i| in the
fit coordinates u (the bounded log-space coordinates; default 1e-4); ``gradient``, the norm
|∂L/∂u| (default 0, off). A fit that spends ``iterations`` first is not converged: params.json
says ``"converged": false`` with the ``stop_reason``, the console says so, and a
:class:`~jaxpaint.inverse.fit.NotConvergedWarning` is issued.

Every fit runs implicit viscosity (backward Euler, docs/model.md Eq. 4; no Δt bound) unless
``[scene] viscosity = "explicit"``, whose search range is then cut at the explicit limit
μ ≤ 0.125 ρ0 h²/Δt (§6) with a :class:`~jaxpaint.inverse.fit.StabilityLimitWarning`
(:class:`~jaxpaint.inverse.fit.FitProblem`): a fit never visits a value that blows up.

Results: ``params.json`` (per parameter its value, std, start, search ``bounds`` and ``bound``:
null, or the search bound or stability limit the value ends on, e.g. "at the upper search bound
5 Pa s", and its ``verdict`` with the ``reason`` (:mod:`~jaxpaint.inverse.identifiability`); a
"not determined" parameter has ``std: null``, the Laplace std it would have had kept as
``laplace_std_unreliable``, and the console says "not determined" in place of "± std";
correlation, final loss, ``converged`` and ``stop_reason``, wall time),
``history.jsonl`` and ``checkpoint.npz`` (resumable), ``compare.png`` and ``loss.png`` (the
loss per iteration and, marked, the final loss at the returned parameters). A value on a bound is also an
:class:`~jaxpaint.inverse.fit.AtBoundWarning` on the console.
"""

from __future__ import annotations

import difflib
import math
import time
import tomllib
from pathlib import Path

import numpy as np

SCENE_KEYS = {"preset", "dim", "steps", "spacing", "dt", "from_target", "options", "viscosity"}
FILM_SCENE_KEYS = {"preset", "from_target", "options", "deposit", "members"}  # a scene that starts in the film phase
VISCOSITY_SOLVERS = ("implicit", "explicit")  # [scene] viscosity; a fit's default is the first
TARGET_EXTRA = {"pixels", "images"}  # images: a joint film fit (joint_fit.py)
OBSERVATION_KEYS = ("blur", "noise")  # [target]: how the scan recorded the image (observation.py; film fits)
FIT_KEYS = {"params", "iterations", "lr", "starts", "layer", "loss", "init", "bounds", "clip", "method", "drying",
            "tolerance", "film_seconds", "film_tries", "held_out", "held_out_own", "held_out_iterations",
            "jacobian", "fd_step"}
STAT_LOSSES = {"spectrum", "edge"}
TOP_KEYS = {"scene", "target", "fit"}


def _check_keys(table: dict, allowed, where: str):
    """An unknown key of ``table`` (``where``: its place in fit.toml) is named, with the closest known one."""
    unknown = sorted(set(table) - set(allowed))
    if unknown:
        hint = difflib.get_close_matches(unknown[0], sorted(allowed), n=1, cutoff=0.5)
        raise ValueError(f"fit.toml {where}: unknown key(s) {', '.join(map(repr, unknown))}"
                         + (f" (did you mean {hint[0]!r}?)" if hint else "") + f"; known: {', '.join(sorted(allowed))}")


def _table(cfg: dict, key: str, where: str) -> dict:
    value = cfg.get(key, {})
    if not isinstance(value, dict):
        raise ValueError(f"fit.toml {where}: {key} must be a table, got {value!r}")
    return value


def _number(value, what: str, *, integer: bool = False, minimum: float | None = 0.0, strict: bool = True):
    """``value`` if it is a finite number (an integer when ``integer``) above ``minimum``
    (at least it when not ``strict``); else a ValueError naming ``what``."""
    kind = "an integer" if integer else "a number"
    ok = isinstance(value, int) if integer else isinstance(value, (int, float))
    ok = ok and not isinstance(value, bool) and math.isfinite(value)
    if ok and minimum is not None:
        ok = value > minimum if strict else value >= minimum
    if not ok:
        bound = "" if minimum is None else f" {'>' if strict else '>='} {minimum:g}"
        raise ValueError(f"fit.toml {what} must be {kind}{bound}, got {value!r}")
    return value


def scene_materials(name) -> tuple[str, ...]:
    """The material names of ``[scene] preset`` (a scene of :mod:`jaxpaint.scenes`' registry, or
    a TOML scene file; ``film_stroke``: its one film, "paint"), without building it; an unknown
    name is named with the closest preset."""
    from ..scenes import preset_materials, preset_names
    from .film_fit import FILM_SCENES

    if not isinstance(name, str):
        raise ValueError(f"fit.toml [scene] preset must be a scene name, got {name!r}")
    if name in FILM_SCENES:
        return ("paint",)
    try:
        return preset_materials(name)
    except ValueError as e:
        hint = difflib.get_close_matches(name, preset_names(), n=1)
        raise ValueError(f"fit.toml [scene] preset: {e}" + (f" (did you mean {hint[0]!r}?)" if hint else "")) from None


def _check_scene(sc: dict) -> tuple[str, ...]:
    """[scene]: every key and value; returns the preset's material names."""
    from .film_fit import DEPOSITS, FILM_OPTIONS, FILM_SCENES, WASH_OPTIONS

    if "preset" not in sc:
        raise ValueError("fit.toml [scene]: 'preset' is required")
    materials = scene_materials(sc["preset"])
    if sc["preset"] == "film_wash":  # a wet-in-wet wash dried by the film phase (film_fit.wash_problem)
        takes = FILM_SCENE_KEYS - {"from_target", "deposit"}  # members: washes of several seeds (Eq. 44a)
        other = sorted(set(sc) - takes)
        if other:
            raise ValueError(f"fit.toml [scene]: film_wash starts in the film phase from a wash of its own (no SPH "
                             f"run, nothing taken from the target): {', '.join(map(repr, other))} not used; it takes "
                             f"{', '.join(sorted(takes))}")
        _check_keys(_table(sc, "options", "[scene]"), set(WASH_OPTIONS), "[scene] options (film_wash)")
        for k, v in sc.get("options", {}).items():
            _number(v, f"[scene] options {k}", minimum=None)
        _number(sc.get("members", 1), "[scene] members", integer=True)
        return materials
    if "members" in sc:
        raise ValueError(f"fit.toml [scene] members: an ensemble of deposits is for film_wash (compared by "
                         f"statistics); {sc['preset']} is compared pixel by pixel with one deposit")
    if sc["preset"] in FILM_SCENES:  # a brush deposit dried by the film phase: no SPH settings
        sph = sorted(set(sc) - FILM_SCENE_KEYS)
        if sph:
            raise ValueError(f"fit.toml [scene]: {sc['preset']} starts in the film phase (no SPH run): "
                             f"{', '.join(map(repr, sph))} not used; it takes {', '.join(sorted(FILM_SCENE_KEYS))}")
        if not isinstance(sc.get("from_target", True), bool):
            raise ValueError(f"fit.toml [scene] from_target must be true or false, got {sc['from_target']!r}")
        if sc.get("deposit", DEPOSITS[0]) not in DEPOSITS:
            raise ValueError(f"fit.toml [scene] deposit must be one of {', '.join(DEPOSITS)}, got {sc['deposit']!r}")
        _check_keys(_table(sc, "options", "[scene]"), set(FILM_OPTIONS), f"[scene] options ({sc['preset']})")
        for k, v in sc.get("options", {}).items():
            _number(v, f"[scene] options {k}", minimum=None)
        return materials
    if "deposit" in sc:
        raise ValueError(f"fit.toml [scene] deposit: only a scene that starts in the film phase "
                         f"({', '.join(FILM_SCENES)}) takes a deposit; {sc['preset']} starts with particles")
    if sc.get("dim", 3) not in (2, 3) or isinstance(sc.get("dim"), bool):
        raise ValueError(f"fit.toml [scene] dim must be 2 or 3, got {sc['dim']!r}")
    _number(sc.get("steps", 60), "[scene] steps", integer=True)
    for key in ("spacing", "dt"):
        if key in sc:
            _number(sc[key], f"[scene] {key}")
    if sc.get("viscosity", VISCOSITY_SOLVERS[0]) not in VISCOSITY_SOLVERS:
        raise ValueError(f"fit.toml [scene] viscosity must be one of {', '.join(VISCOSITY_SOLVERS)}, "
                         f"got {sc['viscosity']!r}")
    if not isinstance(sc.get("from_target", False), bool):
        raise ValueError(f"fit.toml [scene] from_target must be true or false, got {sc['from_target']!r}")
    _table(sc, "options", "[scene]")  # the builder's keywords: it names an unknown one before building
    return materials


def _check_target(tg: dict, fit_dir: Path):
    """[target]: the keys of :func:`jaxpaint.inverse.targets.load_target` (which checks their
    values) and ``pixels``; the image file must exist."""
    from .targets import TARGET_KEYS

    _check_keys(tg, set(TARGET_KEYS) | TARGET_EXTRA | set(OBSERVATION_KEYS), "[target]")
    for k in OBSERVATION_KEYS:
        if k in tg and not isinstance(tg[k], dict):  # (a table, one value per scan: _check_scan_observation)
            _number(tg[k], f"[target] {k}", strict=False)
    if "images" in tg:  # a joint fit: checked by joint_fit.check_joint
        return
    if "image" not in tg:
        raise ValueError("fit.toml [target]: 'image' is required (a photo, or a .npy/.npz density)")
    if not isinstance(tg["image"], str):
        raise ValueError(f"fit.toml [target] image must be a file name, got {tg['image']!r}")
    image = Path(tg["image"]) if Path(tg["image"]).is_absolute() else Path(fit_dir) / tg["image"]
    if not image.exists():
        raise FileNotFoundError(f"fit.toml [target] image: no file {image}")
    if "pixels" in tg:
        _number(tg["pixels"], "[target] pixels", integer=True)


def _check_params(names, materials: tuple[str, ...], latent: tuple[str, ...] = (),
                  observation: bool = False) -> list[str]:
    """[fit] params: distinct ``MATERIAL.PARAM`` names of the parameter table
    (:data:`jaxpaint.params.PARAMS`) and the scene's ``materials``, or ``deposit.NAME`` of the
    deposit's ``latent`` geometry (a film_stroke), or (a film fit: ``observation``)
    ``observation.blur`` / ``observation.noise``; a misspelt one is named with the closest valid
    name."""
    from ..params import PARAMS

    if not isinstance(names, list) or not names:
        raise ValueError("fit.toml [fit]: 'params' must list at least one MATERIAL.PARAM")
    valid = ([f"{m}.{p}" for m in materials for p in PARAMS] + [f"deposit.{n}" for n in latent]
             + [f"observation.{n}" for n in (OBSERVATION_KEYS if observation else ())])
    for key in names:
        if key in valid:
            continue
        hint = difflib.get_close_matches(str(key), valid, n=1, cutoff=0.5)
        mat, _, par = str(key).partition(".")
        why = (f"unknown parameter {par!r}" if mat in materials else
               f"the scene has no material {mat!r} (it has {', '.join(materials)})")
        raise ValueError(f"fit.toml [fit] params: {key!r} is not a parameter of this scene ({why})"
                         + (f"; did you mean {hint[0]!r}?" if hint else f"; parameters: {', '.join(PARAMS)}"))
    twice = sorted({k for k in names if names.count(k) > 1})
    if twice:
        raise ValueError(f"fit.toml [fit] params: {', '.join(twice)} listed twice")
    return names


def _check_fit(fit: dict, materials: tuple[str, ...], latent: tuple[str, ...] = (), observation: bool = False):
    """[fit]: every key and value; ``params`` first, so that a misspelling there is named as such
    and not as an unknown [fit.init] or [fit.bounds] entry."""
    from ..film.drying import Drying
    from .fit import JACOBIANS, LAYERS
    from .losses import LOSSES

    params = _check_params(fit.get("params"), materials, latent, observation)
    _number(fit.get("iterations", 30), "[fit] iterations", integer=True)
    _number(fit.get("starts", 1), "[fit] starts", integer=True)
    for key in ("lr", "clip"):
        if key in fit:
            _number(fit[key], f"[fit] {key}")
    _check_tolerance(fit)
    loss = fit.get("loss", {"l2": 1.0})
    if not isinstance(loss, dict) or not loss:
        raise ValueError(f"fit.toml [fit]: loss must be a table of weights, e.g. {{ l2 = 1.0 }}, got {loss!r}")
    for name, wgt in loss.items():
        if name not in LOSSES:
            raise ValueError(f"fit.toml [fit] loss: unknown term {name!r}; known: {', '.join(LOSSES)}")
        _number(wgt, f"[fit] loss: weight of {name!r}", strict=False)
    if fit.get("method", "adam") not in ("adam", "lm"):
        raise ValueError(f"fit.toml [fit]: method must be 'adam' or 'lm', got {fit.get('method')!r}")
    if fit.get("jacobian", "ad") not in JACOBIANS:
        raise ValueError(f"fit.toml [fit]: jacobian must be one of {', '.join(map(repr, JACOBIANS))}, "
                         f"got {fit['jacobian']!r}")
    if fit.get("jacobian", "ad") == "fd" and fit.get("method", "adam") != "lm":
        raise ValueError('fit.toml [fit]: jacobian = "fd" needs method = "lm" (Adam takes the reverse-mode gradient)')
    if "fd_step" in fit:
        if fit.get("jacobian") != "fd":
            raise ValueError('fit.toml [fit]: fd_step needs jacobian = "fd"')
        _number(fit["fd_step"], "[fit] fd_step")
    if fit.get("layer", "total") not in LAYERS:
        raise ValueError(f"fit.toml [fit]: layer must be one of {', '.join(LAYERS)}, got {fit.get('layer')!r}")
    for key in ("film_seconds", "film_tries"):
        if key in fit:
            if fit.get("layer") != "film":
                raise ValueError(f'fit.toml [fit]: {key} needs layer = "film"')
            _number(fit[key], f"[fit] {key}", integer=key == "film_tries")
    if "drying" in fit:
        if fit.get("layer") not in ("dried", "film"):
            raise ValueError('fit.toml [fit]: drying settings need layer = "dried" or "film"')
        drying = _table(fit, "drying", "[fit]")
        fields = Drying.__dataclass_fields__
        _check_keys(drying, set(fields), "[fit] drying")
        for k, v in drying.items():
            _number(v, f"[fit] drying {k}", integer=isinstance(fields[k].default, int), strict=False)
    for where in ("init", "bounds"):
        for name in _table(fit, where, "[fit]"):
            if name not in params:
                raise ValueError(f"fit.toml [fit.{where}] {name}: not among the fitted params {params}")
    for name, v in _table(fit, "init", "[fit]").items():
        _number(v, f"[fit.init] {name}: start value")
    for name, pair in _table(fit, "bounds", "[fit]").items():
        lo, hi = pair if isinstance(pair, list) and len(pair) == 2 else (None, None)
        if not (all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in (lo, hi))
                and 0 < lo < hi < math.inf):
            raise ValueError(f"fit.toml [fit.bounds] {name}: need [lower, upper] with 0 < lower < upper, got {pair!r}")


def _check_tolerance(fit: dict):
    """[fit] tolerance: a table of ``loss``, ``step``, ``gradient``, each a finite number ≥ 0."""
    from .fit import TOLERANCE_KEYS

    if "tolerance" not in fit:
        return
    tol = _table(fit, "tolerance", "[fit]")
    _check_keys(tol, set(TOLERANCE_KEYS), "[fit] tolerance")
    for k, v in tol.items():
        _number(v, f"[fit] tolerance {k}", strict=False)


def read_fit_toml(fit_dir: Path) -> dict:
    """Parse and validate ``fit_dir/fit.toml`` before anything is built: every unknown key or
    bad value is named (a misspelt name with the closest valid one), the fitted parameters are
    checked against the parameter table and the scene's materials."""
    path = Path(fit_dir) / "fit.toml"
    if not path.exists():
        raise FileNotFoundError(f"no fit.toml in {fit_dir}")
    try:
        cfg = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as e:
        raise ValueError(f"{path}: not valid TOML: {e}") from None
    _check_keys(cfg, TOP_KEYS, "(top level)")
    for t in sorted(TOP_KEYS):
        if not isinstance(cfg.get(t), dict):
            raise ValueError(f"fit.toml: missing [{t}] table")
    _check_keys(cfg["scene"], SCENE_KEYS | FILM_SCENE_KEYS, "[scene]")
    _check_keys(cfg["fit"], FIT_KEYS, "[fit]")
    materials = _check_scene(cfg["scene"])
    from .joint_fit import check_joint

    check_joint(cfg, Path(fit_dir), _film_start(cfg["scene"]))  # [target] images, [fit] held_out
    _check_target(cfg["target"], Path(fit_dir))
    if _film_start(cfg["scene"]):
        cfg["fit"].setdefault("layer", "film")
    _check_fit(cfg["fit"], materials, _latent(cfg["scene"]), observation=_film_start(cfg["scene"]))
    _check_film_start(cfg)
    if _statistics_only(cfg["fit"]) and cfg["scene"].get("dim", 3) != 3:
        raise ValueError("fit.toml: a fit on statistics (spectrum/edge) needs a 3D scene (an image)")
    return cfg


def _latent(sc: dict) -> tuple[str, ...]:
    """The deposit's latent geometry a film_stroke or a film_wash may fit (``deposit.NAME``; issue
    15 item 4)."""
    from .film_fit import DEPOSITS, LATENT

    if sc.get("preset") == "film_wash":
        return LATENT["wash"]
    return LATENT[sc.get("deposit", DEPOSITS[0])] if sc.get("preset") == "film_stroke" else ()


def _film_start(sc: dict) -> bool:
    """Whether [scene] starts in the film phase (a brush deposit, no SPH run)."""
    from .film_fit import FILM_SCENES

    return sc.get("preset") in FILM_SCENES


def _check_film_start(cfg: dict):
    """A scene that starts in the film phase compares the dried film (layer "film", the default)
    and fits its paint's film parameters (:data:`~jaxpaint.inverse.film_fit.FILM_KEYS`)."""
    from .film_fit import FILM_KEYS

    sc, ft = cfg["scene"], cfg["fit"]
    if not _film_start(sc):
        given = sorted(set(OBSERVATION_KEYS) & set(cfg["target"]))
        if given:
            raise ValueError(f"fit.toml [target] {', '.join(given)}: the scan's observation model is for the scenes "
                             f"that start in the film phase (film_stroke, film_wash), not {sc['preset']}")
        return
    name = sc["preset"]
    if ft.get("layer", "film") != "film":
        raise ValueError(f'fit.toml [fit]: {name} compares the dried film: layer = "film" (the default), '
                         f"got {ft['layer']!r}")
    if "drying" in ft:
        raise ValueError(f"fit.toml [fit]: {name} has no separate drying stage: give the film's evaporation_rate, "
                         "settling_velocity, ... in [scene] options")
    if name == "film_wash":
        if "loss" in ft and not _statistics_only(ft):  # (the default: spectrum and edge, weight 1 each)
            raise ValueError("fit.toml [fit]: film_wash compares statistics (a scanned wash has no pixel that "
                             "corresponds to a simulated one): loss = { spectrum = ..., edge = ... } only")
        if "images" in cfg["target"]:  # (held_out: other washes of the paint, predicted on their statistics)
            raise ValueError("fit.toml: film_wash fits the statistics of one scan: images is for film_stroke")
    elif _statistics_only(ft):
        raise ValueError(f"fit.toml [fit]: {name} compares images pixel by pixel: give a loss with l2")
    noisy = "noise" in cfg["target"] or "observation.noise" in ft["params"]
    if noisy and name != "film_wash":
        raise ValueError(f"fit.toml: a scan's noise ([target] noise, observation.noise) enters the statistics of a "
                         f"film_wash; {name} compares pixels (the noise is what the residual is): give blur only")
    _check_scan_observation(cfg)
    for k in ft["params"]:
        if k.startswith(("deposit.", "observation.")):
            continue
        if k.split(".")[1] not in FILM_KEYS:
            raise ValueError(f"fit.toml [fit] params: {k!r} is not a film parameter; {name} fits paint.NAME with "
                             f"NAME one of {', '.join(FILM_KEYS)}")


def scans(cfg: dict) -> list[str]:
    """Every scan a fit.toml names: ``[target] image`` or ``images``, then ``[fit] held_out``."""
    tg, ft = cfg["target"], cfg["fit"]
    return list(tg["images"] if "images" in tg else [tg.get("image")]) + list(ft.get("held_out", []))


def _check_scan_observation(cfg: dict):
    """[target] ``blur``/``noise`` given per scan: a table ``{ "a.png" = 1e-4, ... }`` naming every
    scan of the fit (:func:`scans`: the fitted ones and the held-out ones) once, each a number ≥ 0
    (one number: the same for every scan)."""
    tg, files = cfg["target"], scans(cfg)
    for k in OBSERVATION_KEYS:
        table = tg.get(k)
        if not isinstance(table, dict):
            continue
        if len(files) < 2:
            raise ValueError(f"fit.toml [target] {k}: a table gives each scan its own {k}; this fit has one scan "
                             f"({files[0]}): give a number")
        unknown = sorted(set(table) - set(files))
        if unknown:
            hint = difflib.get_close_matches(unknown[0], files, n=1, cutoff=0.5)
            raise ValueError(f"fit.toml [target] {k}: {unknown[0]!r} is not a scan of this fit"
                             + (f" (did you mean {hint[0]!r}?)" if hint else "") + f"; its scans: {', '.join(files)}")
        missing = [f for f in files if f not in table]
        if missing:
            raise ValueError(f"fit.toml [target] {k}: no value for {', '.join(missing)}; a table names every scan "
                             f"of the fit ({', '.join(files)}), or give one number for all")
        for f, v in table.items():
            _number(v, f"[target] {k} of {f}", strict=False)


def scan_cfg(cfg: dict, image: str) -> dict:
    """``cfg`` as one scan ``image`` sees it: a per-scan [target] ``blur``/``noise`` table replaced
    by that scan's value (a number stays as it is)."""
    tg = dict(cfg["target"])
    for k in OBSERVATION_KEYS:
        if isinstance(tg.get(k), dict):
            tg[k] = tg[k][image]
    return {**cfg, "target": tg}


def _scan_members(fit_dir: Path, cfg: dict, files, one) -> dict:
    """:func:`~jaxpaint.inverse.joint_fit.build_members` of ``files``, each built by
    ``one(cfg, target)`` with its own [target] blur and noise (:func:`scan_cfg`)."""
    from .joint_fit import build_members

    out = {}
    for f in files:
        c = scan_cfg(cfg, f)
        out.update(build_members(fit_dir, c, [f], lambda t, c=c: one(c, t)))
    return out


def _statistics_only(ft: dict) -> bool:
    """Whether [fit] loss has only the statistics terms (spectrum, edge) with nonzero weight."""
    return {k for k, v in ft.get("loss", {"l2": 1.0}).items() if v} <= STAT_LOSSES


def build_problem(fit_dir: Path, cfg: dict):
    """The :class:`FitProblem` and start values that ``fit.toml`` describes."""
    from .fit import FitProblem
    from .targets import load_target

    sc, tg, ft = cfg["scene"], dict(cfg["target"]), cfg["fit"]
    pixels = int(tg.pop("pixels", 48))
    for k in OBSERVATION_KEYS:  # the scan's observation: the film fits' (_observation)
        tg.pop(k, None)
    kw = dict(sc.get("options", {}))
    dim = int(sc.get("dim", 3))
    weights = {k: float(v) for k, v in ft.get("loss", {"l2": 1.0}).items()}
    if _film_start(sc):
        from .joint_fit import joint_problem

        if "images" in tg:  # several scans of one paint: one joint problem (joint_fit.py)
            return joint_problem(_scan_members(fit_dir, cfg, tg["images"], _film_stroke))
        target = load_target(tg, base_dir=fit_dir).centred()
        own = scan_cfg(cfg, cfg["target"]["image"])  # (its own value where blur or noise is given per scan)
        return _film_wash(own, target) if sc["preset"] == "film_wash" else _film_stroke(own, target)
    target = load_target(tg, base_dir=fit_dir).centred()
    if _statistics_only(ft):
        return _statistics_problem(sc, ft, target, pixels, kw, dim, weights)
    if sc.get("from_target"):
        _stroke_options(kw, target, dim)
    scene = fit_scene(sc, dim, ft, kw)
    # the fitting grid: the target's extent at ``pixels`` columns (square pixels)
    x0, x1, y0, y1 = target.extent
    w = min(pixels, target.density.shape[1])
    h = max(1, int(round(w * (y1 - y0) / (x1 - x0))))
    if dim == 2:  # a 2D scene sees one row: the target's profile along x, averaged over y
        # (resampled along x only: h rows stretched from a one-row target would blend with the
        # zero outside it at top and bottom and lose a quarter of its mass)
        row = target.resampled(target.extent, (target.density.shape[0], w)).density.mean(axis=0, keepdims=True)
        image, extent = row, (x0, x1, -0.5, 0.5)
    else:
        image, extent = target.resampled(target.extent, (h, w)).density, target.extent
    start, space = _start_and_space(scene, ft)
    problem = FitProblem(scene=scene, space=space, steps=int(sc.get("steps", 60)), target=np.asarray(image),
                         extent=tuple(extent), loss_weights=dict(ft.get("loss", {"l2": 1.0})),
                         layer=ft.get("layer", "total"), normalise=target.kind != "density",
                         drying=_drying(scene, ft), **_film(ft))
    return problem, start, target


def _film_stroke(cfg: dict, target):
    """(problem, start, target) of a stroke that starts in the film phase, fitted to ``target``."""
    from .film_fit import stroke_problem

    sc, ft = cfg["scene"], cfg["fit"]
    weights = {k: float(v) for k, v in ft.get("loss", {"l2": 1.0}).items()}
    problem, start = stroke_problem(target, ft["params"], dict(sc.get("options", {})),
                                    pixels=int(cfg["target"].get("pixels", 48)),
                                    from_target=sc.get("from_target", True), deposit=sc.get("deposit", "footprint"),
                                    init=ft.get("init"), bounds=ft.get("bounds"), loss_weights=weights,
                                    observation=_observation(cfg), **_film(ft))
    return problem, start, target


def _observation(cfg: dict) -> dict:
    """[target] blur (m) and noise (share of the mean density): the scan's fixed observation."""
    return {k: float(cfg["target"][k]) for k in OBSERVATION_KEYS if k in cfg["target"]}


def _film_wash(cfg: dict, target):
    """(problem, start, target) of a wash that starts in the film phase, fitted on statistics."""
    from .film_fit import wash_problem

    sc, ft = cfg["scene"], cfg["fit"]
    weights = {k: float(v) for k, v in ft.get("loss", {"spectrum": 1.0, "edge": 1.0}).items()}
    problem, start = wash_problem(target, ft["params"], dict(sc.get("options", {})),
                                  pixels=int(cfg["target"].get("pixels", 48)), init=ft.get("init"),
                                  bounds=ft.get("bounds"), loss_weights=weights, members=int(sc.get("members", 1)),
                                  observation=_observation(cfg), **{"film_seconds": 900.0, **_film(ft)})
    return problem, start, target


def _stroke_options(kw: dict, target, dim: int) -> dict:
    """``from_target``: the stroke preset's geometry from the target
    (:func:`jaxpaint.inverse.targets.stroke_geometry`), for the keywords [scene] ``options``
    does not set: length, width and (3D) angle from the moments; in 3D also the signed bend and
    the dry-brush load where the target shows them clearly (else the preset's defaults: bend
    0.25, full load). With the estimated bend the width is the moments width less the bend's
    spread; the angle points from the stroke's start (the end with the paint) to its end. An
    ``angle`` given in ``options`` keeps the preset's bend and load (they are measured in the
    estimated frame) unless ``options`` gives them too."""
    from .targets import stroke_geometry

    geo = stroke_geometry(target.density, extent=target.extent)
    own_frame = dim == 3 and "angle" not in kw  # bend and load are measured in the estimated frame
    use_bend = own_frame and geo.bend is not None and "bend" not in kw
    kw.setdefault("length", float(geo.length))
    kw.setdefault("width", float(geo.width if use_bend else geo.moments_width))
    if own_frame:
        kw["angle"] = float(geo.angle)
        if use_bend:
            kw["bend"] = float(geo.bend)
        if geo.load is not None:
            kw.setdefault("load", float(geo.load))
    return kw


def _film(ft: dict) -> dict:
    """[fit] ``film_seconds`` and ``film_tries`` for layer "film" (FitProblem's fields)."""
    out = {"film_seconds": float(ft["film_seconds"])} if "film_seconds" in ft else {}
    if "film_tries" in ft:
        out["film_tries"] = int(ft["film_tries"])
    return out


def _drying(scene, ft: dict):
    """[fit] ``drying`` (Drying fields) for layer "dried": the scene's settings with these changed."""
    table = ft.get("drying")
    if table is None:
        return None
    from ..scene import DryingSpec

    try:
        return (scene.drying or DryingSpec()).resolve(scene.materials, params=scene.params, **table)
    except TypeError as e:  # a wrong type for a field
        raise ValueError(f"fit.toml [fit] drying: {e}") from None


def fit_scene(sc: dict, dim: int, ft: dict, kw: dict):
    """The preset of [scene] with [scene] ``viscosity`` (default implicit: no Δt bound, so no
    fitted viscosity can blow the rollout up), differentiable (fixed-count PCISPH)."""
    from ..scenes import make_scene
    from .fit import differentiable, with_viscosity

    name = sc["preset"]
    try:
        scene = make_scene(name, dim=dim, spacing=sc.get("spacing"), dt=sc.get("dt"), fitted=ft["params"], **kw)
    except TypeError as e:  # an unknown [scene] options keyword, named by the builder before it builds
        if "unexpected keyword" not in str(e):
            raise
        raise ValueError(f"fit.toml [scene] options: {name} {str(e).split(' ', 1)[-1]}") from None
    return differentiable(with_viscosity(scene, sc.get("viscosity", VISCOSITY_SOLVERS[0])))


def _start_and_space(scene, ft: dict):
    from .fit import ParamSpace

    start = {k: float(ft.get("init", {}).get(k, float(scene.params.get(k)))) for k in ft["params"]}
    for k, v in start.items():
        if not v > 0:
            raise ValueError(f"{k}: the preset's value is {v}; give a positive start in [fit.init] "
                             "(parameters are fitted in log space)")
    bounds = {k: tuple(v) for k, v in ft.get("bounds", {}).items()}
    return start, ParamSpace.create(ft["params"], bounds=bounds, around=start)


def _statistics_problem(sc: dict, ft: dict, target, pixels: int, kw: dict, dim: int, weights: dict):
    """A fit on statistics (``loss`` terms ``spectrum``/``edge`` only): the simulated image covers
    the scene's painted square (``scene.view.extent``, else the fluid's extent) at ``pixels``
    columns; the whole target is resampled to the same pixel size and compared through its
    tile-averaged statistics (:mod:`jaxpaint.inverse.losses`), not pixel by pixel."""
    from ..render import image_extent
    from .fit import FitProblem

    scene = fit_scene(sc, dim, ft, kw)
    ext = scene.view.extent or image_extent(scene.state, margin=0.0)
    x0, x1, y0, y1 = map(float, ext)
    w = int(pixels)
    px = (x1 - x0) / w
    h = max(2, int(round((y1 - y0) / px)))
    big = target.at_pixel_size(px).density
    start, space = _start_and_space(scene, ft)
    problem = FitProblem(scene=scene, space=space, steps=int(sc.get("steps", 40)), target=np.asarray(big),
                         extent=(x0, x0 + w * px, y0, y0 + h * px), loss_weights=weights,
                         layer=ft.get("layer", "total"), image_shape=(h, w), drying=_drying(scene, ft), **_film(ft))
    return problem, start, target


def run_fit_dir(fit_dir, out: str | None = None, resume: bool = False, progress: bool = True) -> dict:
    """Run the fit of ``fit_dir`` and write its results; returns the params.json content."""
    from .fit import Tolerance, run_fit

    fit_dir = Path(fit_dir)
    cfg = read_fit_toml(fit_dir)
    out_dir = Path(out) if out else fit_dir / "results"
    t0 = time.perf_counter()
    problem, start, target = build_problem(fit_dir, cfg)
    ft = cfg["fit"]
    built = {}
    if "held_out" in ft:  # built (no compilation) before the fit: a bad held-out scan is named first
        one = _film_wash if cfg["scene"]["preset"] == "film_wash" else _film_stroke  # (a wash: its statistics)
        built = _scan_members(fit_dir, cfg, ft["held_out"], one)  # each with its own blur and noise
    res = run_fit(problem, start, int(ft.get("iterations", 30)), lr=float(ft.get("lr", 0.1)),
                  clip=float(ft.get("clip", 1.0)), out_dir=out_dir, resume=resume, starts=int(ft.get("starts", 1)),
                  progress=progress, method=ft.get("method", "adam"), tolerance=Tolerance.create(ft.get("tolerance")),
                  jacobian=ft.get("jacobian", "ad"), fd_step=float(ft.get("fd_step", 0.1)))
    extra = {}
    if "held_out" in ft:  # scans not fitted, predicted from their own footprints (joint_fit.py)
        from .joint_fit import held_out_lines, held_out_losses

        held = {f: p for f, (p, _, _) in built.items()}
        starts = {f: s for f, (_, s, _) in built.items()}  # each held-out scan's own start geometry
        how = {"method": ft.get("method", "adam"), "tolerance": Tolerance.create(ft.get("tolerance")),
               "lr": float(ft.get("lr", 0.1)), "clip": float(ft.get("clip", 1.0)),
               "jacobian": ft.get("jacobian", "ad"), "fd_step": float(ft.get("fd_step", 0.1))}
        held_iterations = int(ft.get("held_out_iterations", ft.get("iterations", 30)))
        # with deposit.NAME or observation.NAME fitted: each held-out scan's own geometry and scan
        # refined under the fitted and the start paint
        extra["held_out"] = held_out_losses(problem, held, res.u, start, starts=starts, iterations=held_iterations,
                                            **how)
        if ft.get("held_out_own"):  # each held-out scan fitted on its own, for scale
            from .joint_fit import held_out_own_fits

            own = held_out_own_fits(held, start, held_iterations, starts=starts, **how)
            for f, v in own.items():
                extra["held_out"][f].update(v)
        print("\n".join(held_out_lines(extra["held_out"])), flush=True)
    if hasattr(problem, "member_losses"):  # a joint fit: each scan's own loss at the joint optimum
        extra["member_losses"] = problem.member_losses(res.u)
    return write_results(problem, res, start, target, out_dir, time.perf_counter() - t0, extra)


def write_results(problem, res, start: dict, target, out_dir: Path, wall: float, extra: dict | None = None) -> dict:
    """``out_dir/params.json``, ``compare.png`` and ``loss.png`` of a finished fit ``res``; each
    parameter's entry names the search bound or stability limit its value ends on (``bound``,
    :func:`~jaxpaint.inverse.fit.bound_notes`; warned when ``res`` does not carry it yet) and
    says whether this image determines it (``verdict``, ``reason``, ``sensitivity_fd``,
    ``sensitivity_ad``: :mod:`jaxpaint.inverse.identifiability`); compare.png carries each
    parameter's :func:`param_line` (as the console).
    A "not determined" parameter is written with ``std`` null (the image does not fix it, so no
    value ± std is reported) and its Laplace std as ``laplace_std_unreliable``; where the fit did
    not converge, every other verdict's reason says so (a "determined" μ of the 3D drop's
    100-step fit, stopped by its budget, had a std of 3 % against a 44 % error:
    docs/bench/drop_recover_100.json)."""
    from ..io import write_json
    from .fit import report_bounds
    from .identifiability import NOT_DETERMINED, verdicts

    keys = problem.space.keys
    space = problem.space
    notes = res.bound or report_bounds(problem, res.values)
    out = {k: {"value": res.values[k], "std": res.std[k], "start": start[k],
               "bounds": [space.lower[i], space.upper[i]], "bound": notes.get(k)} for i, k in enumerate(keys)}
    # what this image determines (issue 15): each parameter's verdict and why, beside its value
    found = verdicts(problem, res.u, res.std, notes, correlation=res.correlation)
    from .joint_fit import JointFilmProblem, scan_verdicts

    if isinstance(problem, JointFilmProblem):  # a joint fit: a scan's own geometry is judged on its own image
        found = scan_verdicts(problem, found, res.u, correlation=res.correlation)
    for k, v in found.items():
        d = v.as_dict()
        out[k].update({"verdict": v.verdict, "reason": v.reason, "sensitivity_fd": d["sensitivity_fd"],
                       "sensitivity_ad": d["sensitivity_ad"], "sensitivity_fd_fine": d["sensitivity_fd_fine"]})
        if v.verdict == NOT_DETERMINED:  # no value ± std: the image does not fix it (issue 15 item 1)
            out[k]["laplace_std_unreliable"], out[k]["std"] = out[k]["std"], None
        elif not res.converged:  # the verdict judges the image where the fit stopped, not the optimum
            out[k]["reason"] += (f"; but the fit did not converge ({res.stop_reason}): the value is where it "
                                 f"stopped, not the optimum, and its std is the curvature there")
    limits = {k: [{"value": lim.value, "name": lim.name, "side": lim.side, "dt_s": lim.dt} for lim in lims]
              for k, lims in problem.stability.items()}
    if limits:
        out["stability_limits"] = limits
    if hasattr(problem, "scene"):
        out["viscosity_solver"] = problem.scene.cfg.features.viscosity
    else:  # a film fit (no SPH phase): how its deposit, paper and fixed paint were set
        out["film"] = problem.about
    out["loss"] = res.loss
    out["iterations"] = res.iterations
    # whether a [fit] tolerance criterion was met before the budget ran out (and which), or why not
    out["converged"] = bool(res.converged)
    out["stop_reason"] = res.stop_reason
    out["correlation"] = {"params": list(keys), "matrix": np.asarray(res.correlation).tolist()}
    out["wall_time_s"] = wall
    out["target"] = {"source": str(target.source), "kind": target.kind, "extent_m": list(target.extent)}
    out.update(extra or {})  # e.g. "held_out": the losses of scans not fitted
    Path(out_dir).mkdir(parents=True, exist_ok=True)
    write_json(Path(out_dir) / "params.json", out)
    # compare.png's caption: the console's lines (param_line): value ± std and verdict, a "not
    # determined" one without a std
    _figures(problem, res, Path(out_dir), caption="\n".join(param_line(k, out[k]) for k in found))
    return out


def param_line(key: str, entry: dict) -> str:
    """The console line of one params.json parameter ``entry``: ``key = value ± std: verdict
    (reason)``; a "not determined" one (std null) says so in place of a ± std, with the
    Laplace std it would have had named unreliable."""
    def shown(std):
        return "∞" if std is None or not math.isfinite(std) else f"{std:.2g}"

    verdict = f": {entry['verdict']} ({entry['reason']})" if "verdict" in entry else ""
    if entry.get("std") is None and "laplace_std_unreliable" in entry:
        return (f"{key} = {entry['value']:.4g}{verdict}; its Laplace std ({shown(entry['laplace_std_unreliable'])}) "
                f"measures nothing the image fixes")
    return f"{key} = {entry['value']:.4g} ± {shown(entry.get('std'))}{verdict}"


def _caption(fig, caption: str | None):
    """Write the verdicts under a figure's panels."""
    if caption:
        lines = caption.count("\n") + 1
        fig.subplots_adjust(bottom=min(0.45, 0.12 + 0.05 * lines))
        fig.text(0.01, 0.01, caption, fontsize=7, va="bottom", family="monospace")


def _figures(problem, res, out_dir: Path, caption: str | None = None):
    import jax.numpy as jnp
    from ..figures import subplots

    from .joint_fit import JointFilmProblem, compare_figure

    if isinstance(problem, JointFilmProblem):  # a joint fit: one row per scan (FilmFitProblem has members too)
        compare_figure(problem, res.u, out_dir / "compare.png", caption)
        return _loss_figure(res, out_dir)
    seen = None
    if hasattr(problem, "observed"):  # a film fit: its image(s) and the scan's noise, run once for both
        from .film_fit import recorded

        clean, noise = problem.observed(jnp.asarray(res.u))
        seen = (clean, float(noise))
        sim = np.asarray(recorded(*seen))  # as problem.compared
    else:
        sim = np.asarray(problem.compared(jnp.asarray(res.u)))
    tgt = np.asarray(problem.target)
    if tgt.shape != sim.shape:
        return _figures_statistics(problem, res, out_dir, sim, tgt, caption, seen)
    ext = [v * 1e3 for v in problem.extent]
    two_d = sim.shape[0] == 1
    fig, axs = subplots(1, 3, figsize=(12, 3.6))
    vmax = max(float(tgt.max()), float(sim.max()), 1e-30)
    for ax, img, title in zip(axs, [tgt, sim, sim - tgt], ["target", "fit", "fit − target"]):
        if two_d:
            xs = np.linspace(ext[0], ext[1], img.shape[1])
            ax.plot(xs, img[0])
            ax.set_xlabel("x (mm)")
        else:
            lim = vmax if title != "fit − target" else float(np.abs(img).max()) or 1.0
            cmap = "magma_r" if title != "fit − target" else "RdBu_r"
            im = ax.imshow(img, extent=ext, cmap=cmap, vmin=0 if title != "fit − target" else -lim, vmax=lim)
            fig.colorbar(im, ax=ax, shrink=0.8)
            ax.set_xlabel("x (mm)")
            ax.set_ylabel("y (mm)")
        ax.set_title(title)
    fig.tight_layout()
    _caption(fig, caption)
    fig.savefig(out_dir / "compare.png", dpi=110)
    _loss_figure(res, out_dir)


def _loss_figure(res, out_dir: Path):
    """loss.png: the accepted iterations' loss (each at the parameters before its step) on a
    log axis, and the final loss — at the returned parameters, after the last step — marked at
    iteration ``res.iterations``; the title says whether the fit converged. Returns the figure."""
    from ..figures import subplots

    hist = [h for h in res.history if h.get("loss") is not None]
    fig, ax = subplots(figsize=(5, 3.4))
    ax.semilogy([h["iteration"] for h in hist], [h["loss"] for h in hist], "o-", ms=3, label="iteration")
    if res.loss is not None and math.isfinite(res.loss) and res.loss > 0:
        if hist and hist[-1]["iteration"] == res.iterations - 1:  # the last step, to the final point
            ax.semilogy([hist[-1]["iteration"], res.iterations], [hist[-1]["loss"], res.loss], ":", color="C0")
        ax.semilogy([res.iterations], [res.loss], "*", ms=12, color="C3", label=f"final {res.loss:.4g}")
        ax.annotate(f"{res.loss:.4g}", (res.iterations, res.loss), textcoords="offset points", xytext=(4, 6),
                    fontsize=8, color="C3")
    ax.set_title("converged (" + res.stop_reason.split(":")[0] + ")" if res.converged else
                 "NOT converged: " + res.stop_reason.split(":")[0], fontsize=9)
    ax.legend(fontsize=8)
    ax.set_xlabel("iteration")
    ax.set_ylabel("loss")
    fig.tight_layout()
    fig.savefig(out_dir / "loss.png", dpi=110)
    return fig


def _figures_statistics(problem, res, out_dir: Path, sim: np.ndarray, tgt: np.ndarray, caption: str | None = None,
                        seen: tuple | None = None):
    """compare.png for a fit on statistics: a target tile, the fit, and the two statistics
    (``seen``: a film fit's images before the noise and the noise, as its loss compares them)."""
    from ..figures import subplots

    from .losses import (edge_bins, edge_profile, radial_spectrum, simulated_statistic, spectrum_bins,
                         target_statistic, tiles)

    px = problem.pixel_size
    shape = sim.shape[-2:]  # (an ensemble's images [K, H, W]: its mean statistics, the first shown)
    noise = 0.0
    if seen is not None:  # a film fit: the statistics as its loss compares them (Eq. 44)
        clean, noise = seen
        ps, es = (np.asarray(simulated_statistic(k, clean, px, noise)) for k in ("spectrum", "edge"))
    else:
        ps = np.asarray(radial_spectrum(sim, px, spectrum_bins(shape, px)))
        es = np.asarray(edge_profile(sim, px, edge_bins(px)))
    edges = spectrum_bins(shape, px)
    fc = np.sqrt(edges[:-1] * edges[1:])
    pt = np.asarray(target_statistic("spectrum", tgt, shape, px))
    e_edges = edge_bins(px)
    ec = 0.5 * (e_edges[:-1] + e_edges[1:]) * 1e3
    et = np.asarray(target_statistic("edge", tgt, shape, px))
    members = sim.shape[0] if sim.ndim == 3 else 1
    sim = sim[0] if sim.ndim == 3 else sim
    fig, axs = subplots(1, 4, figsize=(16, 3.8))
    ext = [v * 1e3 for v in problem.extent]
    tile = tiles(tgt, shape)[0]
    fit_title = "fit" + (f" (1 of {members} washes)" if members > 1 else "") + (f", noise {noise:.3g}" if noise else "")
    for ax, img, title in zip(axs[:2], [tile, sim], ["target (one tile)", fit_title]):
        im = ax.imshow(img / img.mean(), extent=ext, cmap="magma_r", origin="lower")
        fig.colorbar(im, ax=ax, shrink=0.8, label="density / mean")
        ax.set_title(title)
        ax.set_xlabel("x (mm)")
    axs[2].loglog(fc, pt, "o-", label="target (tile mean)")
    axs[2].loglog(fc, ps, "s-", label="fit" + (f" (mean of {members})" if members > 1 else ""))
    axs[2].set_xlabel("frequency (cycles/m)")
    axs[2].set_title("radial power spectrum of d/mean − 1")
    axs[2].legend()
    axs[3].plot(ec, et, "o-", label="target")
    axs[3].plot(ec, es, "s-", label="fit")
    axs[3].set_xlabel("signed distance to the median contour (mm, dark side +)")
    axs[3].set_title("edge profile (d/mean)")
    axs[3].legend()
    fig.tight_layout()
    _caption(fig, caption)
    fig.savefig(out_dir / "compare.png", dpi=100)
    _loss_figure(res, out_dir)
