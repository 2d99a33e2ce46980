"""Command line: ``jaxpaint simulate | bench`` (the contract in docs/design.md)."""

from __future__ import annotations

import argparse
import math
import platform
import sys
from pathlib import Path

from . import __version__


def _parse_set(items: list[str] | None) -> dict[str, float | str]:
    """``--set MATERIAL.PARAM=VALUE`` items as ``{key: value}`` (a malformed item: ValueError);
    ``MATERIAL.pigment=NAME`` keeps NAME, a library pigment (quotes stripped), as a string;
    ``paper.NAME=VALUE`` (the picture's paper: kind, colour, grain, seed, contrast) is parsed and
    checked by :func:`jaxpaint.colour.parse_paper_setting`."""
    from .colour import parse_paper_setting

    out = {}
    for item in items or []:
        if "=" not in item:
            raise ValueError(f"--set expects MATERIAL.PARAM=VALUE, got {item!r}")
        key, value = item.split("=", 1)
        if key.strip().startswith("paper."):
            try:
                out[key.strip()] = parse_paper_setting(key.strip()[len("paper."):], value)
            except ValueError as e:
                raise ValueError(f"--set {e}") from None
            continue
        if key.strip().endswith(".pigment"):
            out[key.strip()] = value.strip().strip("\"'")
            continue
        try:
            out[key.strip()] = float(value)
        except ValueError:
            raise ValueError(f"--set {key}: value {value!r} is not a number") from None
    return out


def _parse_dry_set(items: list[str] | None) -> dict[str, float]:
    """``--dry-set NAME=VALUE`` items as ``{name: value}`` (whole numbers for Drying's integer
    settings; a malformed item: ValueError)."""
    from .scene import DRYING_WHOLE_NUMBERS

    out = {}
    for item in items or []:
        key, sep, value = item.partition("=")
        if not sep:
            raise ValueError(f"--dry-set expects NAME=VALUE, got {item!r}")
        key = key.strip()
        whole = key in DRYING_WHOLE_NUMBERS
        try:
            out[key] = int(value) if whole else float(value)
        except ValueError:
            raise ValueError(f"--dry-set {key}: {value!r} is not a {'whole ' if whole else ''}number") from None
    return out


def _check_simulate(args):
    """Every `simulate` argument checked before anything is built: returns the scene's registry
    entry, the ``--set`` values and the ``--dry-set`` values (a bad one: ValueError naming it)."""
    from .colour import pigment_key
    from .params import Materials, split_key
    from .scenes.registry import check_build_args, get_preset, is_scene_file

    preset = get_preset(args.scene)  # an unknown name, or a scene file that does not read
    check_build_args(args.dim, args.spacing, args.dt)
    if is_scene_file(args.scene):
        if args.full:
            raise ValueError("--full applies to the presets; a scene file has the size it describes")
        if args.dim is not None and args.dim != preset.default_dim:
            raise ValueError(f"--dim {args.dim}: {args.scene} describes a {preset.default_dim}D scene")
    sets = _parse_set(args.set)
    for key, value in sets.items():
        if key.startswith("paper."):  # checked by _parse_set
            continue
        if isinstance(value, str):  # MATERIAL.pigment=NAME: a known material and a library pigment
            mat = key.rsplit(".", 1)[0]
            if mat not in preset.materials:
                raise ValueError(f"--set {key}: unknown material {mat!r}; {args.scene} has "
                                 f"{', '.join(preset.materials)}")
            try:
                pigment_key(value)
            except ValueError as e:
                raise ValueError(f"--set {key}: {e}") from None
            continue
        mat, param = split_key(key)
        if mat not in preset.materials:
            raise ValueError(f"--set {key}: unknown material {mat!r}; {args.scene} has {', '.join(preset.materials)}")
        Materials.create({mat: {param: value}})  # the value's range, named
    if args.relief is not None and not (math.isfinite(args.relief) and args.relief >= 0):
        raise ValueError(f"--relief must be a finite number >= 0, got {args.relief}")
    if args.steps is not None and args.steps < 1:
        raise ValueError(f"--steps must be >= 1, got {args.steps}")
    if args.time is not None and not (args.time > 0 and math.isfinite(args.time)):
        raise ValueError(f"--time must be a positive number of seconds, got {args.time}")
    if args.frames and args.frames < 2:
        raise ValueError("--frames must be at least 2 (the first frame is t = 0)")
    if args.chunk is not None and args.chunk < 1:
        raise ValueError(f"--chunk must be >= 1, got {args.chunk}")
    if args.resolution is not None and not (args.resolution > 0 and math.isfinite(args.resolution)):
        raise ValueError(f"--resolution must be a positive number of pixels per metre, got {args.resolution}")
    _check_film_tries(args)
    if getattr(args, "film_tries", None) is not None and getattr(args, "film", None) is None:
        raise ValueError("--film-tries sets the tries of the film phase after the run: give --film SECONDS too")
    if args.frames and args.animation == "mp4":
        try:
            import imageio_ffmpeg  # noqa: F401
        except ImportError:
            raise ValueError("--animation mp4 needs the optional package imageio-ffmpeg "
                             "(pip install 'jaxpaint[video]'); or use the default GIF") from None
    formats = getattr(args, "export", None) or ()
    surfaces = [f for f in formats if f in ("ply", "obj")]
    if surfaces and (args.dim or preset.default_dim) != 3:
        raise ValueError(f"--export {','.join(surfaces)}: a liquid surface mesh needs a 3D run and this one is 2D "
                         f"(an x-z slice has no surface); add --dim 3, or export the particles with --export vtk")
    dry = _parse_dry_set(args.dry_set)
    spec = _drying_spec(preset.drying, args, dry, args.scene)
    if spec is not None:
        spec.resolve(preset.materials, **dry)  # names and ranges of the settings, before the build
    return preset, sets, dry


def _drying_spec(spec, args, overrides: dict, name: str):
    """The :class:`~jaxpaint.scene.DryingSpec` that --drying asks for given the scene's own
    ``spec`` (None: no drying); --dry-set without drying is an error."""
    from .scene import DryingSpec

    if args.drying == "off":
        if overrides:
            raise ValueError("--dry-set has no effect with --drying off")
        return None
    if spec is None:
        if args.drying == "auto":
            if overrides:
                raise ValueError(f"--dry-set: the {name} scene does not dry; add --drying on")
            return None
        spec = DryingSpec()
    return spec


def _process_age() -> float | None:
    """Seconds since this process started (from /proc on Linux; None where that is unknown)."""
    import os

    try:
        with open("/proc/self/stat") as f:
            start_ticks = int(f.read().rsplit(")", 1)[1].split()[19])  # field 22, starttime
        with open("/proc/uptime") as f:
            uptime = float(f.read().split()[0])
        return max(0.0, uptime - start_ticks / os.sysconf("SC_CLK_TCK"))
    except (OSError, ValueError, IndexError):
        return None


def _positive_seconds(text: str) -> float:
    """argparse type of ``--film``: a duration in seconds > 0."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number of seconds") from None
    if not (value > 0 and math.isfinite(value)):
        raise argparse.ArgumentTypeError(f"{text!r}: the film phase needs a duration > 0 s")
    return value


def _check_film_tries(args) -> None:
    """``--film-tries N``: the film phase's tries (accepted and rejected steps of Eq. 35), >= 1."""
    tries = getattr(args, "film_tries", None)
    if tries is not None and tries < 1:
        raise ValueError(f"--film-tries must be >= 1 (the film phase's tries, accepted and rejected), got {tries}")


def _film_tries(args) -> dict:
    """The film run's ``max_tries`` (``--film-tries``; else the film phase's default) and the
    option its :class:`~jaxpaint.film.phase.FilmTriesError` tells the user to raise."""
    tries = getattr(args, "film_tries", None)
    return {"tries_option": "--film-tries", **({} if tries is None else {"max_tries": int(tries)})}


def cmd_simulate(args) -> int:
    """`jaxpaint simulate`: run a preset or scene file and write DIR/ (summary.json, states,
    images); returns the exit code (0 ok, 2 bad input, 3 unstable, or its --film phase out of its
    --film-tries). Every argument is checked before the scene is built."""
    import time

    t0 = time.perf_counter()
    # the whole command's time counts from the process start when run as the command, else from here
    startup = (_process_age() if getattr(args, "as_command", False) else None) or 0.0
    import numpy as np

    from .driver import SimulationError, simulate
    from .io import conservation, state_arrays, write_json, write_npz

    if args.scene in FILM_START_SCENES:  # a brush deposit carried by the film phase alone, no SPH run
        return _simulate_film_start(args, t0, startup)
    try:
        _, sets, dry = _check_simulate(args)
        papers = {k[len("paper."):]: sets.pop(k) for k in list(sets) if k.startswith("paper.")}
        scene = _make_coloured(args, {k.rsplit(".", 1)[0]: v for k, v in sets.items() if isinstance(v, str)})
        for key, value in sets.items():
            if not isinstance(value, str):
                scene = scene.with_params(scene.params.set(key, value))
        if papers:  # --set paper.NAME=VALUE: the picture's paper
            from dataclasses import replace

            scene = replace(scene, view=replace(scene.view, paper=scene.view.paper.with_settings(**papers)))
        spec = _drying_spec(scene.drying, args, dry, scene.name)
        drying = None if spec is None else spec.resolve(scene.materials, params=scene.params, **dry)
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    dt = scene.cfg.dt
    if args.steps is not None:
        steps = args.steps
    elif args.time is not None:
        steps = math.ceil(args.time / dt - 1e-9)
    else:
        steps = scene.default_steps
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    write_npz(out / "state0.npz", **state_arrays(scene.state))
    print(f"{scene.name}: {scene.n_fluid} fluid + {scene.n_boundary} boundary particles, dim {scene.cfg.dim}, "
          f"dt = {dt:.3g} s, {steps} steps ({steps * dt:.3g} s)", file=sys.stderr)
    exporter = _start_export(args, scene, out)
    on_frame = exporter if exporter is not None and args.frames else None  # without --frames: t = 0 and the end
    t_built = time.perf_counter()
    try:
        if getattr(args, "adaptive_dt", False):  # the run covers steps * dt seconds, dt picked per chunk
            t_end = args.time if args.time is not None else steps * dt
            res = simulate(scene, t_end=t_end, chunk=args.chunk or SPH_CHUNK, frames=args.frames or 0,
                           progress=not args.quiet, adaptive_dt=True, on_frame=on_frame)
        else:
            res = simulate(scene, steps, chunk=args.chunk or SPH_CHUNK, frames=args.frames or 0, progress=not args.quiet,
                           on_frame=on_frame)
    except SimulationError as e:
        print(f"error: {e}", file=sys.stderr)
        if on_frame is not None:  # the frames before the failure, with their index
            _finish_export(exporter, out, scene)
        return 3
    t_run = time.perf_counter()
    export_in_run = 0.0 if exporter is None else exporter.seconds
    st = res.state
    if exporter is not None and on_frame is None:
        exporter(scene.state)
        exporter(st)
    export = None if exporter is None else _finish_export(exporter, out, scene)
    write_npz(out / "state.npz", **state_arrays(st))
    if args.frames:
        write_npz(out / "frames.npz", t=res.frames_t, x=res.frames_x)
    image = _write_images(out, res, args, drying)
    from .film.phase import FilmStuckError, FilmTriesError

    try:
        film = _run_film(args, res, out) if getattr(args, "film", None) else None
    except (FilmTriesError, FilmStuckError) as e:  # the film ran out of --film-tries, or is stuck at its smallest Δt
        print(f"error: {e}", file=sys.stderr)
        return 3
    t_out = time.perf_counter()
    h = st.health
    summary = {
        "scene": scene.name, "dim": scene.cfg.dim, "n_fluid": scene.n_fluid, "n_boundary": scene.n_boundary,
        "n_paper": int(np.asarray(st.boundary.paper).sum()), "dt": dt, "steps": res.steps,
        "simulated_time": float(st.time),
        # seconds: the simulation (its compilation included, which compile_time is) and the whole
        # command (from the process start when run as `jaxpaint`), split into its parts
        "simulation_wall_time": t_run - t_built - export_in_run, "compile_time": res.compile_s,
        "command_wall_time": startup + (t_out - t0),
        "command_wall_time_parts": {"startup": startup, "checks_and_build": t_built - t0,
                                    "simulation": t_run - t_built - export_in_run,
                                    "states_images_drying_animation": t_out - t_run - (export or {}).get(
                                        "seconds", 0.0) + export_in_run,
                                    "export": (export or {}).get("seconds", 0.0)},
        "kernel": scene.cfg.kernel, "spacing": scene.cfg.spacing, "support": scene.cfg.support,
        "viscosity_solver": scene.cfg.features.viscosity,
        "pressure_solver": scene.cfg.pressure_solver, "wall_pressure": scene.cfg.wall_pressure,
        "params": res.scene.params.as_dict(),
        "neighbors": {"capacity": res.scene.cfg.fluid_neighbors.capacity,
                      "boundary_capacity": res.scene.cfg.boundary_neighbors.capacity,
                      "reallocations": res.reallocations, "rebuilds": int(h.rebuilds)},
        "diagnostics": {"max_density_error": float(h.max_density_error), "max_speed": float(h.max_speed),
                        "pci_max_iterations_used": int(h.pci_iterations), "last_pci_residual": float(h.pci_residual),
                        "max_cg_residual": float(h.cg_residual)},
        "conservation": {"initial": conservation(scene.state), "final": conservation(st)},
        "adaptive_dt": _adaptive_summary(res),
        "export": export,
        "image": image,
        "film": film,
        "machine": {"platform": platform.platform(), "python": platform.python_version()},
        "jaxpaint_version": __version__,
    }
    write_json(out / "summary.json", summary)
    print(f"wrote {out}/summary.json (simulation {summary['simulation_wall_time']:.2f} s wall, incl. "
          f"{res.compile_s:.2f} s compile; "
          f"whole command {summary['command_wall_time']:.2f} s)", file=sys.stderr)
    return 0


def _run_film(args, res, out: Path) -> dict:
    """``--film SECONDS``: hand the run's end state over to the film phase (docs/model.md §12.2)
    and carry it SECONDS on, writing film_final.png, film.npz (and film.gif with --frames);
    returns summary.json's ``"film"``."""
    from .film.output import write_film
    from .film.phase import after_sph

    progress, close = _film_progress(args, float(args.film))
    resolution = None if args.resolution is None else 1.0 / float(args.resolution)
    try:
        run = after_sph(res.scene, res.state, float(args.film), resolution=resolution, frames=args.frames or 0,
                        progress=progress, **_film_tries(args))
    finally:
        close()
    rec = write_film(run, out, pigment_names=res.scene.view.pigments)
    _say_film(rec, out)
    return rec


def _film_progress(args, seconds: float):
    """(progress(t, end), close()) of the film phase's tqdm bar in simulated seconds (none with --quiet)."""
    if args.quiet:
        return None, lambda: None
    from tqdm.auto import tqdm

    bar = tqdm(total=seconds, unit="s", desc="film phase", file=sys.stderr)

    def progress(t, end):
        bar.n = min(t, end)
        bar.refresh()

    return progress, bar.close


def _say_film(rec: dict, out: Path) -> None:
    print(f"film phase: {rec['seconds']:g} s on a {rec['grid'][0]} x {rec['grid'][1]} grid of {rec['cell_m'] * 1e3:.3g} mm "
          f"({rec['accepted']} steps, {rec['rejected']} rejected); liquid drift {rec['liquid_drift']:.1e}; wrote "
          f"{', '.join(str(out / f) for f in rec['files'])}", file=sys.stderr)


# ---------------------------------------------------------------------------------------------
# Scenes that start in the film phase from a brush deposit (issue 14 item 2; docs/model.md §12.3)
# ---------------------------------------------------------------------------------------------

SPH_CHUNK = 50  # --chunk's default for an SPH run (steps per compiled chunk)
FILM_CHUNK = 100  # --chunk's default for a film-start scene (film tries per compiled chunk)
# simulate presets that start in the film phase (fit.toml's [scene] presets of the same names,
# jaxpaint.inverse.film_fit.FILM_SCENES): no particles, the film phase alone
FILM_START_SCENES = ("film_stroke", "film_wash")
STROKE_MARGIN = 5e-3  # m of bare paper on every side of a film_stroke's band (its grid)
FILM_START_RESOLUTION = {"film_stroke": 4000.0, "film_wash": 2000.0}  # default px/m: 0.25 mm, 0.5 mm cells
# the flags of an SPH run that a film-start scene has no use for (a named error, not ignored)
_SPH_ONLY = {"steps": "--steps", "adaptive_dt": "--adaptive-dt", "export": "--export", "dry_set": "--dry-set",
             "dt": "--dt", "spacing": "--spacing", "full": "--full", "relief": "--relief"}


def _film_start_keys(name: str) -> dict[str, dict]:
    """The ``--set`` keys of film-start scene ``name`` and their defaults, by group: ``deposit``
    (film_stroke: the keywords of :func:`jaxpaint.film.deposit.brush_stroke`; film_wash:
    :data:`jaxpaint.inverse.film_fit.WASH_DEFAULTS`), ``paper`` (:data:`~jaxpaint.film.deposit.PAPER`)
    and ``paint`` (:data:`~jaxpaint.film.deposit.WATERCOLOUR_FILM`)."""
    import inspect

    from .film.deposit import PAPER, WATERCOLOUR_FILM, brush_stroke

    if name == "film_stroke":
        deposit = {k: p.default for k, p in inspect.signature(brush_stroke).parameters.items()
                   if k not in ("grid", "centre", "pigments", "dtype")}
    else:
        from .inverse.film_fit import WASH_DEFAULTS

        deposit = dict(WASH_DEFAULTS)
    return {"deposit": deposit, "paper": dict(PAPER), "paint": dict(WATERCOLOUR_FILM)}


def _parse_film_set(name: str, items: list[str] | None) -> tuple[dict[str, dict], str | None]:
    """``--set KEY=VALUE`` items of a film-start scene as its settings by group (defaults filled
    in) and the library pigment of ``--set pigment=NAME`` (None: the default one); an unknown key
    is a ValueError naming it and the closest known key, a value that is not a finite number too."""
    import difflib

    from .colour import pigment_key

    groups = _film_start_keys(name)
    known = [k for g in groups.values() for k in g] + ["pigment"]
    pigment = None
    for item in items or []:
        key, sep, value = item.partition("=")
        key = key.strip()
        if not sep:
            raise ValueError(f"--set expects KEY=VALUE, got {item!r}")
        if key not in known:
            near = difflib.get_close_matches(key, known, n=1, cutoff=0.0)
            hint = f"; did you mean {near[0]!r}?" if near else ""
            raise ValueError(f"--set {key}: {name} has no setting {key!r}{hint} (its keys: {', '.join(known)})")
        if key == "pigment":
            try:
                pigment = pigment_key(value.strip().strip("\"'"))
            except ValueError as e:
                raise ValueError(f"--set pigment: {e}") from None
            continue
        try:
            number = float(value)
        except ValueError:
            number = math.nan
        if not math.isfinite(number):
            raise ValueError(f"--set {key}: value {value!r} is not a finite number")
        next(g for g in groups.values() if key in g)[key] = number
    paint = groups["paint"]
    if not all(paint[k] > 0 for k in ("viscosity", "surface_tension", "density")):
        raise ValueError("--set: the film's viscosity (Pa s), surface_tension (N/m) and density (kg/m³) must be > 0")
    negative = [k for k in paint if k not in ("viscosity", "surface_tension", "density") and paint[k] < 0]
    if negative:
        raise ValueError(f"--set: {', '.join(negative)} must be >= 0")
    if not paint["contact_angle"] <= 0.5 * math.pi:
        raise ValueError(f"--set contact_angle: a wetting paint's angle in [0, π/2] rad, got {paint['contact_angle']}")
    return groups, pigment


def _film_start_grid(name: str, deposit: dict, paper: dict, cell: float):
    """The film grid of a film-start scene (square cells of ``cell`` m, centred on the origin):
    film_stroke, the box around its band (rotated by ``angle``, the arc of ``bend`` included:
    half sizes L/2 along and w/2 + |β| w 2/π across, Eq. 42a) with :data:`STROKE_MARGIN` of bare
    paper on each side; film_wash, its square of side ``size``; each side rounded up to whole
    cells. The paper is ``paper`` (:class:`~jaxpaint.film.phase.FilmGrid` fields)."""
    from .film.phase import FilmGrid

    if name == "film_stroke":
        a, along = float(deposit["angle"]), 0.5 * float(deposit["length"])
        across = float(deposit["width"]) * (0.5 + abs(float(deposit["bend"])) * 2.0 / math.pi)
        half_x = abs(math.cos(a)) * along + abs(math.sin(a)) * across + STROKE_MARGIN
        half_y = abs(math.sin(a)) * along + abs(math.cos(a)) * across + STROKE_MARGIN
    else:
        half_x = half_y = 0.5 * float(deposit["size"])
    if not (half_x > 0 and half_y > 0):
        raise ValueError(f"{name}: the deposit's size must be > 0 (m)")
    nx, ny = (max(2, math.ceil(2.0 * h / cell - 1e-9)) for h in (half_x, half_y))
    if nx * ny > 4_000_000:
        raise ValueError(f"{name}: a {ny} x {nx} grid of {cell * 1e3:.3g} mm cells is too large; lower --resolution")
    return FilmGrid(extent=(-0.5 * nx * cell, 0.5 * nx * cell, -0.5 * ny * cell, 0.5 * ny * cell), shape=(ny, nx),
                    **{k: float(v) for k, v in paper.items()})


def _check_film_start(args) -> tuple[float, dict[str, dict], str | None]:
    """Every argument of a film-start scene checked before anything is built: (the film's
    seconds, the settings by group, the pigment); a flag of an SPH run, a missing --film or a bad
    --set is a ValueError naming it."""
    def given(value):  # (0 is a value given: --relief 0, --steps 0)
        return value is not None and value is not False and not (isinstance(value, (list, tuple)) and not value)

    used = [flag for attr, flag in _SPH_ONLY.items() if given(getattr(args, attr, None))]
    if args.drying != "auto":
        used.append(f"--drying {args.drying}")
    if args.dim == 2:
        used.append("--dim 2")
    if used:
        raise ValueError(f"{args.scene} starts in the film phase from a brush deposit (no SPH run): "
                         f"{', '.join(used)} do not apply (the film's step is adaptive; its evaporation and settling "
                         f"are --set evaporation_rate=..., settling_velocity=...)")
    if args.film is not None and args.time is not None:
        raise ValueError(f"{args.scene}: give the film's duration once, --film SECONDS (--time is its synonym)")
    seconds = args.film if args.film is not None else args.time
    if seconds is None:
        raise ValueError(f"{args.scene} starts in the film phase: give its duration with --film SECONDS "
                         f"(e.g. --film 600 to dry a stroke)")
    if not (seconds > 0 and math.isfinite(seconds)):
        raise ValueError(f"--film must be a positive number of seconds, got {seconds}")
    if args.frames and args.frames < 2:
        raise ValueError("--frames must be at least 2 (the first frame is the deposit)")
    if args.animation != "gif":
        raise ValueError(f"{args.scene}: the film's animation is DIR/film.gif (--animation {args.animation} "
                         "applies to an SPH run's rollout)")
    if args.chunk is not None and args.chunk < 1:
        raise ValueError(f"--chunk must be >= 1, got {args.chunk}")
    if args.resolution is not None and not (args.resolution > 0 and math.isfinite(args.resolution)):
        raise ValueError(f"--resolution must be a positive number of pixels per metre, got {args.resolution}")
    _check_film_tries(args)
    groups, pigment = _parse_film_set(args.scene, args.set)
    return float(seconds), groups, pigment


def _simulate_film_start(args, t0: float, startup: float) -> int:
    """`jaxpaint simulate film_stroke|film_wash --film SECONDS`: lay the brush deposit
    (:func:`jaxpaint.film.deposit.brush_stroke`, Eqs. 42a–c, or :func:`~jaxpaint.film.deposit.wash`,
    Eq. 42f) on its grid (:func:`_film_start_grid`, cells of 1/--resolution m), carry it SECONDS
    wet to dry by the film phase (:func:`jaxpaint.film.phase.carry`, Eqs. 31–41) and write
    film_final.png, film.npz, film.gif (with --frames) and summary.json; exit 0, 2 for a bad
    argument (named before anything runs), or 3 for a film out of its --film-tries or stuck."""
    import time

    import jax.numpy as jnp

    from .film import deposit as dep
    from .film.output import write_film
    from .film.phase import FilmPaint, FilmStuckError, FilmTriesError, carry
    from .io import write_json

    try:
        seconds, groups, pigment = _check_film_start(args)
        res = float(args.resolution) if args.resolution is not None else FILM_START_RESOLUTION[args.scene]
        cell = 1.0 / res
        deposit = dict(groups["deposit"])
        grid = _film_start_grid(args.scene, deposit, groups["paper"], cell)
        if args.scene == "film_stroke":
            state = dep.brush_stroke(grid, **deposit)
        else:
            state = dep.wash(grid, **{k: v for k, v in deposit.items() if k != "size"})
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    paint = FilmPaint(**{k: jnp.asarray(v, jnp.float32) for k, v in groups["paint"].items()})
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    print(f"{args.scene}: a brush deposit on a {grid.shape[0]} x {grid.shape[1]} grid of {cell * 1e3:.3g} mm cells "
          f"({(grid.extent[1] - grid.extent[0]) * 1e3:.3g} x {(grid.extent[3] - grid.extent[2]) * 1e3:.3g} mm), "
          f"{seconds:g} s of film phase", file=sys.stderr)
    progress, close = _film_progress(args, seconds)
    t_built = time.perf_counter()
    try:
        run = carry(state, seconds, paint, grid, frames=args.frames or 0, chunk=args.chunk or FILM_CHUNK,
                    progress=progress, **_film_tries(args))
    except (FilmTriesError, FilmStuckError) as e:  # out of --film-tries, or stuck at its smallest Δt
        close()
        print(f"error: {e}", file=sys.stderr)
        return 3
    close()
    t_run = time.perf_counter()
    rec = write_film(run, out, pigment_names=(pigment,) if pigment else ())
    _say_film(rec, out)
    t_out = time.perf_counter()
    summary = {
        "scene": args.scene, "start": "brush deposit (the film phase alone, no SPH run)",
        "grid": list(grid.shape), "cell_m": cell, "extent_m": list(grid.extent), "film_seconds": seconds,
        "deposit": deposit, "paper": groups["paper"], "paint": groups["paint"], "pigment": pigment,
        "film": rec,
        "film_wall_time": t_run - t_built,  # s: the film phase, its compilation included
        "command_wall_time": startup + (t_out - t0),
        "command_wall_time_parts": {"startup": startup, "checks_and_deposit": t_built - t0,
                                    "film": t_run - t_built, "outputs": t_out - t_run},
        "machine": {"platform": platform.platform(), "python": platform.python_version()},
        "jaxpaint_version": __version__,
    }
    write_json(out / "summary.json", summary)
    print(f"wrote {out}/summary.json (film phase {summary['film_wall_time']:.2f} s wall; whole command "
          f"{summary['command_wall_time']:.2f} s)", file=sys.stderr)
    return 0


def _make_coloured(args, pigments: dict[str, str]):
    """The scene of ``args`` with the ``--set MATERIAL.pigment=NAME`` choices ``pigments``
    (material -> library pigment); a scene that takes none (water) is a ValueError."""
    from .scenes import make_scene

    kw = {"pigments": pigments} if pigments else {}
    try:
        return make_scene(args.scene, dim=args.dim, spacing=args.spacing, dt=args.dt, full=args.full, **kw)
    except TypeError as e:
        if pigments and "pigments" in str(e):
            raise ValueError(f"--set {next(iter(pigments))}.pigment: the {args.scene} scene has no pigment to "
                             "colour") from None
        raise


def _start_export(args, scene, out: Path):
    """The :class:`jaxpaint.export.FrameExporter` of ``--export`` (None without it)."""
    if not getattr(args, "export", None):
        return None
    from .export import FrameExporter

    names = scene.view.pigments if len(scene.view.pigments) == scene.state.fluid.pigment.shape[1] else None
    return FrameExporter(out, args.export, spacing=scene.cfg.spacing, pigment_names=names)


def _finish_export(exporter, out: Path, scene) -> dict:
    """Write the .pvd collections, say what was written, and return summary.json's ``"export"``."""
    pvds = exporter.close()
    files = [p for p in exporter.written if p.suffix != ".pvd"]
    kinds = sorted({p.name.rsplit("_", 1)[0] + p.suffix for p in files})
    n = len(exporter.times)
    print(f"exported {n} frame{'s' if n != 1 else ''} ({', '.join(exporter.formats)}) to {exporter.frames_dir}/: "
          + ", ".join(f"{k.split('.')[0]}_0000{'' if n == 1 else f'..{n - 1:04d}'}.{k.split('.')[1]}" for k in kinds)
          + (f"; ParaView time series: {', '.join(str(p) for p in pvds)}" if pvds else "")
          + (" (a 2D run lies in the x-z plane: view along +y)" if scene.cfg.dim == 2 and pvds else ""),
          file=sys.stderr)
    return {"formats": list(exporter.formats), "frames": n, "times": exporter.times,
            "files": [str(p.relative_to(out)) for p in exporter.written],
            "material_ids": {str(i): name for i, name in enumerate(scene.materials)},
            "units": "SI (m, m/s, kg, kg/m^3, Pa)", "seconds": exporter.seconds}


def _adaptive_summary(res):
    """summary.json's ``"adaptive_dt"``: None for a fixed step, else Δt min / max / mean, the
    bounds that limited it and the per-chunk log (:func:`jaxpaint.driver.dt_summary`)."""
    if res.dt_log is None:
        return None
    from .driver import dt_summary

    return dt_summary(res.dt_log)


def _write_images(out: Path, res, args, drying) -> dict:
    """final.png (sRGB), density.npy [H, W, P] (kg/m²), height.npy [H, W] (m), and with frames a
    side-view animation rollout.gif (or .mp4). With drying, final.png and the arrays show the
    dried paper and wet.png the paper at the end of the run. In 3D final.png is the top view
    (render_state); in 2D it is the side view of the x-z slice (render.side_picture: the liquid
    coloured by its pigment over the paper; dried: the paper band coloured by the dried row),
    while density.npy and height.npy stay the top view's one row [1, W, P]. Returns the
    summary's ``"image"`` entry (with the drying diagnostics, and ``side_view`` in 2D)."""
    import numpy as np

    from .figures import animate, save_image
    from .render import DEFAULT_IMAGE_SIZE, render_state

    st = res.state
    no_pigment = st.fluid.pigment.shape[-1] == 0 or float(np.asarray(st.fluid.pigment).max(initial=0.0)) == 0.0
    relief = args.relief if args.relief is not None else (1.0 if no_pigment else res.scene.view.relief)
    img = render_state(st, res.scene.view.pigments, resolution=args.resolution,
                       rest_density=res.scene.params.rest_density,
                       relief=relief, drying=None if drying is None else drying[0],
                       volatile=None if drying is None else drying[1], paper=res.scene.view.paper,
                       min_size=DEFAULT_IMAGE_SIZE)
    extra = {}
    if st.fluid.x.shape[-1] == 2:  # a 2D scene's picture is its side view (x-z); density.npy keeps the row
        from .render import side_picture

        if args.relief:
            print(f"jaxpaint: --relief {args.relief:g} shades 3D top views only; the 2D final.png is the side view "
                  "(not shaded)", file=sys.stderr)

        dried = "before_drying" in img
        side = side_picture(st, res.scene.view.pigments, size=DEFAULT_IMAGE_SIZE, x_range=tuple(img["extent"][:2]),
                            paper=res.scene.view.paper, liquid=not dried,
                            paper_row=(np.asarray(img["deposited"]) + np.asarray(img["wet"]))[0] if dried else None)
        save_image(side["srgb"], out / "final.png")
        if dried:
            wet_side = side_picture(st, res.scene.view.pigments, size=DEFAULT_IMAGE_SIZE,
                                    x_range=tuple(img["extent"][:2]), paper=res.scene.view.paper)
            save_image(wet_side["srgb"], out / "wet.png")
        extra["side_view"] = {"extent": side["extent"], "shape": side["shape"],
                              "z_exaggeration": side["z_exaggeration"], "units": "m (x0, x1, z0, z1)"}
    else:
        save_image(img["srgb"], out / "final.png")
        if "before_drying" in img:
            save_image(img["before_drying"]["srgb"], out / "wet.png")
    if "before_drying" in img:
        if not img["drying"]["quasi_static"]:
            print(f"warning: drying assumes the film relaxes its shape much faster than it dries; here "
                  f"relaxation/drying = {img['drying']['relaxation_ratio']:.3g} (viscous paint), so the dark "
                  f"edge of final.png is overstated", file=sys.stderr)
        extra.update({"wet_png": "wet.png", "drying": {**img["drying"], "settings": _drying_settings(drying)}})
    np.save(out / "density.npy", np.asarray(img["density"]))
    np.save(out / "height.npy", np.asarray(img["height"]))
    if args.frames:
        animate(res.frames_x, out / f"rollout.{args.animation}", material=np.asarray(st.fluid.material),
                boundary_x=np.asarray(st.boundary.x), times=res.frames_t)
    return {"extent": [float(v) for v in img["extent"]], "shape": [int(v) for v in img["shape"]],
            "units": "m", "png": "final.png", "pigments": img["pigments"], **extra}


def _drying_settings(drying) -> dict:
    d, volatile = drying
    return {**{k: float(getattr(d, k)) for k in d.__dataclass_fields__}, "volatile": list(volatile)}


def cmd_fit(args) -> int:
    """`jaxpaint fit FIT_DIR...`: fit each directory (or all at once with --shard); returns the exit code (0 ok, 2 bad input, 3 the film phase out of its tries)."""
    from .film.phase import FilmTriesError
    from .inverse.fitdir import param_line, run_fit_dir

    dirs = args.fit_dir
    if len(dirs) > 1 and args.out:
        print("error: --out takes one FIT_DIR; with several, each writes its own FIT_DIR/results", file=sys.stderr)
        return 2
    if args.shard and args.resume:
        print("error: --resume continues one fit; a sharded batch fit starts afresh", file=sys.stderr)
        return 2
    try:
        if args.shard:
            from .inverse.batch import run_batch_fit_dirs

            outs = run_batch_fit_dirs(dirs, progress=not args.quiet)
        else:
            outs = [run_fit_dir(d, out=args.out, resume=args.resume, progress=not args.quiet) for d in dirs]
    except (FileNotFoundError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except FilmTriesError as e:  # the film phase ran out of [fit] film_tries before film_seconds
        print(f"error: {e}", file=sys.stderr)
        return 3
    for d, out in zip(dirs, outs):
        print(f"{d}: loss {out['loss']:.4g} in {out['wall_time_s']:.1f} s", file=sys.stderr)
        if "converged" in out:  # the [fit] tolerance met (which criterion), or the budget spent first
            state = "converged" if out["converged"] else "NOT CONVERGED (NotConvergedWarning)"
            print(f"  {state}: {out['stop_reason']}", file=sys.stderr)
        for k, v in out.items():
            if isinstance(v, dict) and "value" in v:  # (a "not determined" one: no ± std)
                print(f"  {param_line(k, v)}", file=sys.stderr)
    return 0


def cmd_bench(args) -> int:
    """`jaxpaint bench KIND`: run a benchmark (see jaxpaint.bench); returns its exit code."""
    if args.kind == "fit":  # gradient vs forward time and memory vs steps (issue 5)
        from .bench.gradient import main as bench_fit

        return bench_fit(args)
    if args.kind == "film":  # the film phase on a brush stroke, wet to dry (issue 14)
        from .bench.film import main as bench_film

        return bench_film((["--quick"] if args.quick else []) + (["--json", args.json] if args.json else []))
    from .bench import run_bench

    return run_bench(args)


def _export_formats(text: str) -> tuple[str, ...]:
    """``--export`` as a tuple of format names (an unknown name: an argparse error naming the choices)."""
    from .export import parse_formats

    try:
        return parse_formats(text)
    except ValueError as e:
        raise argparse.ArgumentTypeError(str(e).removeprefix("--export: ")) from None


def build_parser() -> argparse.ArgumentParser:
    """The argparse parser of the `jaxpaint` command (every subcommand with its help)."""
    p = argparse.ArgumentParser(prog="jaxpaint", description="Differentiable SPH paint simulator (JAX).")
    p.add_argument("--version", action="version", version=f"jaxpaint {__version__}")
    sub = p.add_subparsers(dest="command", required=True)

    from .scenes import preset_names

    s = sub.add_parser("simulate", help="run a named preset scene or a scene file and write its results",
                       description="Run a named preset (or a TOML scene file) and write summary.json, state0.npz, "
                                   "state.npz (and frames.npz with --frames) to --out.")
    s.add_argument("scene", help=f"a scene name ({', '.join(preset_names())}), a scene that starts in the film "
                                 f"phase from a brush deposit, no SPH run ({', '.join(FILM_START_SCENES)}: needs "
                                 "--film SECONDS; settings by --set KEY=VALUE with plain keys, e.g. --set length=0.03 "
                                 "--set viscosity=0.1 --set paper_thickness=2e-4), or a scene file NAME.toml "
                                 "(README: Scenes from a file)")
    s.add_argument("--dim", type=int, choices=(2, 3), help="2 (x-z slice) or 3 (default: the scene's; 2 for presets)")
    g = s.add_mutually_exclusive_group()
    g.add_argument("--steps", type=int, help="number of time steps")
    g.add_argument("--time", type=float, help="simulated time in seconds")
    s.add_argument("--dt", type=float, help="time step in seconds (overrides the scene's)")
    s.add_argument("--spacing", type=float, help="particle spacing in metres")
    s.add_argument("--set", action="append", metavar="MATERIAL.PARAM=VALUE",
                   help="set a material parameter, or a material's library pigment "
                        "(binder.pigment=\"burnt sienna\"), or the picture's paper "
                        "(paper.kind=watercolour|canvas, paper.colour=R,G,B, paper.grain=M, paper.seed=N, "
                        "paper.contrast=C; repeatable); for film_stroke / film_wash plain keys: the deposit's "
                        "(film_stroke: length, width, thickness, concentration, angle, bend, load, edge, streaks, "
                        "streak_period; film_wash: size, thickness, blobs, radius_min, radius_max, blob_thickness, "
                        "concentration, edge, seed, background), the paper's (paper_thickness, paper_porosity, "
                        "deposit_fraction, pinning), the paint's (viscosity, surface_tension, density, "
                        "capillary_radius, contact_angle, diffusivity, evaporation_rate, edge_exponent, "
                        "settling_velocity) in SI units, and pigment=NAME")
    s.add_argument("--frames", type=int, default=0, help="record F frames evenly spaced over the run (first at t=0)")
    s.add_argument("--full", action="store_true", help="the preset's full size instead of the small default")
    s.add_argument("--animation", choices=("gif", "mp4"), default="gif",
                   help="with --frames: write DIR/rollout.gif (default) or DIR/rollout.mp4 (needs imageio-ffmpeg)")
    s.add_argument("--resolution", type=float,
                   help="image pixels per metre of the top view (default 4 per particle spacing, at least 512 pixels "
                        "on the long side); in 2D it sets density.npy's row, final.png being the 512-pixel side view")
    s.add_argument("--relief", type=float,
                   help="impasto shading of the 3D final.png by the paint's height, this many times exaggerated "
                        "(default: the preset's, e.g. 3 for pollock_pour; 0 = flat colour); a 2D final.png is "
                        "the side view, which it does not shade")
    s.add_argument("--drying", choices=("auto", "on", "off"), default="auto",
                   help="dry the liquid left on the paper after the run (edge darkening; "
                        "jaxpaint.film.drying): auto = as the preset says (the watercolour presets do), "
                        "on = every material evaporates unless the preset names its volatile ones")
    s.add_argument("--dry-set", action="append", metavar="NAME=VALUE",
                   help="a drying setting, e.g. settling_velocity=1e-7 or edge_exponent=0 (repeatable)")
    s.add_argument("--chunk", type=int, help=f"steps per compiled chunk (progress and checks between; default "
                                             f"{SPH_CHUNK}); for film_stroke / film_wash the film's tries per chunk "
                                             f"(default {FILM_CHUNK})")
    s.add_argument("--adaptive-dt", action="store_true",
                   help="pick dt per chunk from the CFL, viscous, elastic and diffusion bounds (docs/model.md §6) for "
                        "the same simulated time (--time, or --steps x the scene's dt); summary.json records it")
    s.add_argument("--out", default="out", help="output directory (default ./out)")
    s.add_argument("--export", type=_export_formats, metavar="FORMATS",
                   help="also write each frame (with --frames; else t = 0 and the end) to DIR/frames/ in these "
                        "formats, comma separated: vtk = particles as VTK (particles_NNNN.vtu, boundary_NNNN.vtu, "
                        "with DIR/particles.pvd and DIR/boundary.pvd for ParaView; SI units), ply / obj = the liquid "
                        "surface mesh for Blender (surface_NNNN.ply / .obj; 3D runs only), e.g. --export vtk,ply")
    s.add_argument("--film", type=_positive_seconds, metavar="SECONDS",
                   help="after the SPH run, hand the paint on the paper over to the film phase (docs/model.md "
                        "§12.2: flow, uptake, wicking, dispersion, evaporation, settling on the image grid) and run "
                        "it SECONDS on, e.g. --film 600 to dry a stroke; writes DIR/film_final.png, DIR/film.npz "
                        "(and DIR/film.gif with --frames); --resolution sets its grid. Required by film_stroke and "
                        "film_wash, which start in the film phase (their grid: the stroke's box with 5 mm of paper "
                        "around it, or the wash's square; default --resolution 4000 (0.25 mm) and 2000 (0.5 mm))")
    s.add_argument("--film-tries", type=int, metavar="N",
                   help="with --film: the film phase's tries, accepted and rejected steps (default 20000); a film "
                        "not dry by then stops with an error naming the time it reached (exit 3)")
    s.add_argument("--quiet", action="store_true", help="no progress bar")
    s.set_defaults(func=cmd_simulate)

    f = sub.add_parser("fit", help="fit paint parameters to a target image (FIT_DIR/fit.toml)",
                       description="Read FIT_DIR/fit.toml, fit by gradients through the simulation, and write "
                                   "params.json, history.jsonl, compare.png and loss.png to FIT_DIR/results "
                                   "(or --out). Several FIT_DIRs are fitted one after another, or with --shard all "
                                   "at once, sharded over the local devices (they must share one scene and grid).")
    f.add_argument("fit_dir", nargs="+", help="directory holding fit.toml and the target (one or more)")
    f.add_argument("--out", help="results directory (default FIT_DIR/results)")
    f.add_argument("--resume", action="store_true", help="continue from results/checkpoint.npz without repeating work")
    f.add_argument("--quiet", action="store_true", help="no progress bar")
    f.add_argument("--shard", action="store_true",
                   help="fit all FIT_DIRs as one batch, sharded over jax.devices() (jaxpaint.batch)")
    f.set_defaults(func=cmd_fit)

    b = sub.add_parser("bench", help="benchmarks: accuracy (run time vs error), stability (largest stable dt), speed")
    b.add_argument("kind", choices=("accuracy", "stability", "speed", "report", "fit", "film"),
                   help="accuracy: error vs run time per validation case; stability: dt x viscosity x elasticity x "
                        "resolution grid for the paint presets; speed: ms per step; report: write the README tables from "
                        "their JSON; film: the film phase on a 30 x 8 mm brush stroke over 10 minutes, wet to dry "
                        "(forward and gradient time, sensitivities of the dried image; jaxpaint.bench.film)")
    b.add_argument("--quick", action="store_true", help="small sizes, a few minutes on 2 cores")
    b.add_argument("--json", help="write the records to this JSON file")
    b.add_argument("--out", help="directory for plots")
    b.add_argument("--steps", type=int, default=20, help="timed steps per case")
    b.add_argument("--accuracy", metavar="JSON", help="report: the accuracy records (bench accuracy --json)")
    b.add_argument("--stability", metavar="JSON", help="report: the stability records (bench stability --json)")
    b.add_argument("--speed", metavar="JSON", help="report: the speed records (bench speed --json), optional")
    b.add_argument("--readme", metavar="FILE", help="report: rewrite the tables between the bench markers of FILE")
    b.add_argument("--compare", action="store_true",
                   help="speed only: the db3d block side by side with an installed peer (pysplishsplash, jax_sph) "
                        "at matched particle and neighbour count, each at its own adaptive dt over --t-end simulated s "
                        "(jaxpaint PCISPH and DFSPH, SPlisHSPlasH DFSPH; jaxpaint alone with a message if none is installed)")
    b.add_argument("--n", type=int, help="--compare: db3d block size (n x 2n x n particles; default 29, 17 with --quick)")
    b.add_argument("--t-end", type=float, default=0.3, help="--compare: simulated seconds (default 0.3)")
    b.add_argument("--fixed-dt", action="store_true", help="--compare: per step at jaxpaint's fixed dt instead")
    b.add_argument("--profile", action="store_true",
                   help="speed only: where a step's time goes on db3d (n = 13 with --quick, else 17): each stage "
                        "timed alone, per pressure-solver iteration, neighbour-rebuild amortisation")
    b.add_argument("--trace", action="store_true",
                   help="speed only: a compiled db3d chunk (n = 13 with --quick, else 29, or --n; PCISPH and DFSPH, "
                        "--steps steps) traced with jax.profiler, its op time summed by jaxpaint function and source "
                        "line (where inside a stage or the solver loop the time goes)")
    b.add_argument("--stages", action="store_true",
                   help="speed only: just the cost of each stage on the 3D watercolour drop (ms/step with each "
                        "stage removed, and with elasticity or surface tension forced on)")
    b.add_argument("--reorder", action="store_true",
                   help="speed only: db3d (n = 17 with --quick, else 29, or --n) timed over --steps steps with its "
                        "particles as built, shuffled, and each reordered by cells (Z-order; SimConfig.reorder)")
    b.set_defaults(func=cmd_bench)
    return p


def main(argv=None) -> int:
    """Entry point of the `jaxpaint` command; ``argv`` defaults to ``sys.argv[1:]``. Returns the exit code."""
    args = build_parser().parse_args(argv)
    args.as_command = argv is None  # run as the `jaxpaint` command: its wall time counts from the process start
    return args.func(args)


if __name__ == "__main__":
    sys.exit(main())
