"""What a film phase writes (issue 14 item 4): its fields, the dried paper in colour, an animation.

:func:`write_film` takes a :class:`jaxpaint.film.phase.FilmRun` and writes to a directory
``film.npz`` (the final fields and the grid), ``film_final.png`` (the dried paper by
Kubelka–Munk, docs/model.md §9.1, at the grid's resolution), with frames ``film.gif`` (the
pigment on the paper and in the film, frame by frame; identical frames are merged by the
GIF, the record's ``frame_times`` (s) are the states'), and returns the summary record (budgets
at the film's start and end, tries, the hand-off's moving share). The start is the SPH
hand-off (:func:`jaxpaint.film.phase.after_sph`) or, for a scene that starts in the film phase,
the brush deposit (:func:`jaxpaint.film.phase.carry`; ``budgets["hand_off"]`` is then the
deposit's and the moving share 0).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .. import colour as km
from ..figures import animate_images, save_image
from ..io import write_npz
from . import phase


def film_colour(density, pigment_names=(), reference_density: float | None = None):
    """Display-sRGB image ``[H, W, 3]`` of pigment densities ``[H, W, P]`` (kg/m²) on white paper:
    the library pigments named (one per column) or the default ones."""
    density = np.asarray(density)
    npig = density.shape[-1]
    sref = km.suggest_reference_density(density) if reference_density is None else reference_density
    if pigment_names and len(pigment_names) == npig:
        pig = km.pigments(*pigment_names, reference_density=sref)
    else:
        pig = km.default_pigments(npig, sref)
    return km.to_srgb(km.render_colour(density, pig))


def write_film(run: phase.FilmRun, out, pigment_names=(), min_height: int = 64) -> dict:
    """Write ``run``'s outputs to ``out`` (module docstring); returns summary.json's ``"film"``."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    st, grid = run.state, run.grid
    dried = np.asarray(phase.dried(st, grid))
    write_npz(out / "film.npz", height=np.asarray(st.height), suspended=np.asarray(st.suspended),
              deposited=np.asarray(st.deposited), pore_pigment=np.asarray(st.pore_pigment), depth=np.asarray(st.depth), evaporated=np.asarray(st.evaporated),
              dried=dried, extent=np.asarray(grid.extent), time=np.asarray(st.time),
              paper_thickness=grid.paper_thickness, paper_porosity=grid.paper_porosity, precursor=grid.precursor)
    sref = km.suggest_reference_density(dried)
    png = save_image(film_colour(dried, pigment_names, sref), out / "film_final.png", min_height=min_height)
    files = [png.name, "film.npz"]
    times = [float(s.time) for s in run.frames]
    if len(run.frames) > 1:
        images = [film_colour(np.asarray(phase.dried(s, grid)), pigment_names, sref) for s in run.frames]
        files.append(animate_images(images, out / "film.gif", min_height=min_height).name)
    b0, b1 = phase.budgets(run.handoff.state, grid), phase.budgets(st, grid)

    def rec(b):
        return {k: (v.tolist() if isinstance(v, np.ndarray) else float(v)) for k, v in b.items()}

    return {"seconds": float(st.time), "grid": list(grid.shape), "extent_m": list(grid.extent), "cell_m": grid.dx,
            "accepted": run.accepted, "rejected": run.rejected, "moving_at_hand_off": float(run.handoff.moving),
            "paint": {k: float(np.asarray(getattr(run.paint, k))) for k in
                      ("viscosity", "surface_tension", "density", "capillary_radius", "contact_angle", "diffusivity",
                       "evaporation_rate", "edge_exponent", "settling_velocity")},
            "budgets": {"hand_off": rec(b0), "end": rec(b1)},
            "liquid_drift": (b1["liquid_total"] - b0["liquid_total"]) / max(b0["liquid_total"], 1e-300),
            "frame_times": times, "files": files}


__all__ = ["film_colour", "write_film"]
