"""Regenerate the README's preset gallery: ``python docs/make_gallery.py [NAME ...]``.

Every paint preset (and the resting tank) runs in 3D at its default size through ``jaxpaint
simulate`` itself — the pictures are the ``final.png`` (and, for the watercolour presets, the
``wet.png``) that command writes, nothing re-rendered — and is copied to
``docs/img/gallery_<preset>.png`` with its title. For the published model's scenes (the Fig. 5
comparison, the Pollock pour, the flower and the CASA drops) the picture stands beside a
description of the paper's figure: what should be seen, so that a reader can judge the run
against it. Each run's ``summary.json`` stays in ``build/gallery/<preset>/`` with the simulated
time and the wall time, printed as the gallery goes (about 10 minutes in all on 2 cores).

``--out DIR`` writes the pictures elsewhere (default ``docs/img``); ``--runs DIR`` keeps the runs
elsewhere (default ``build/gallery``); ``--reuse`` takes a run already in ``--runs`` instead of
simulating it again.
"""

from __future__ import annotations

import argparse
import json
import sys
import textwrap
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent


@dataclass(frozen=True)
class Entry:
    """One gallery picture: the preset, extra ``simulate`` arguments, the title and, for the
    paper's scenes, the figure it reproduces and what that figure shows."""

    preset: str
    title: str
    args: tuple[str, ...] = ()
    figure: str | None = None
    shows: str | None = None
    side: bool = False  # picture the particles from the side, coloured by speed (a scene without pigment)
    differs: str | None = None  # where this run is known to fall short of the figure


GALLERY = (
    Entry("watercolor_drop", "watercolour drop on wet paper, dried"),
    Entry("watercolor_wash", "watercolour wash on dry paper, dried"),
    Entry("watercolor_stroke", "watercolour stroke on wet paper, dried"),
    Entry("viscoelastic_compare", "viscoelastic, viscous and plain paint dropped on canvas", ("--relief", "3"),
          figure="Fig. 5",
          shows="Three equal blobs of paint dropped side by side onto canvas. The viscoelastic "
                "paint (red, elasticity 1000 Pa) springs back and keeps a tall rounded heap; the "
                "viscous paint of the same viscosity without elasticity (blue) slumps into a low "
                "dome; the plain, thin paint (yellow) spreads into a wide flat puddle. No paint "
                "leaves the canvas.",
          differs="The elastic blob fractures into lobes on impact (SPH's tensile instability: the "
                  "elastic force has no artificial-stress correction), and the plain paint spreads as "
                  "scattered single particles, a film thinner than one particle."),
    Entry("pollock_pour", "Pollock pour on canvas", ("--relief", "3"), figure="Fig. 6",
          shows="A rope of viscoelastic acrylic poured from a hand moving over the canvas: the rope "
                "forms as it leaves the can, falls and is laid down along the hand's looping path, "
                "thick and glossy, with its own colour, lying over the canvas weave. The trail grows "
                "through the pour rather than landing all at once.",
          differs="The rope does not coil or meander where it lands: at 5 mm particles it is 4 particles "
                  "across, and the hand moves faster than the paint leaves the nozzle."),
    Entry("flower", "flower: petals of paint in solvent on paper", figure="Fig. 7",
          shows="A flower drawn with drops of paint into a layer of solvent on absorbent paper: "
                "distinct petals radiating from a centre, in two colours, their edges feathered where "
                "pigment diffuses into the solvent, the paper showing between and around them."),
    Entry("logo_drop", "CASA drops falling into a solvent pool", figure="Fig. 8",
          shows="Drops of viscous paint falling one after another into a shallow solvent pool on "
                "paper (the paper's CASA logo is made of such drops): each lands as a round spot of "
                "its own colour, spreading a little and bleeding softly into the wet pool.",
          differs="With Table 1's diffusivity weights about 60 % of the pigment has diffused into the pool "
                  "by the end, tinting it around the spots."),
    Entry("hydrostatic", "water at rest in a tank: particle speeds at the end (side view)", side=True),
)


def run_preset(entry: Entry, runs: Path, reuse: bool) -> tuple[Path, dict]:
    """Run ``jaxpaint simulate`` for ``entry`` in 3D into ``runs/<preset>`` (or reuse it) and
    return the run folder and its summary.json."""
    from jaxpaint.cli import main as jaxpaint

    out = runs / entry.preset
    if not (reuse and (out / "summary.json").exists()):
        code = jaxpaint(["simulate", entry.preset, "--dim", "3", "--out", str(out), "--quiet", *entry.args])
        if code != 0:
            raise SystemExit(f"jaxpaint simulate {entry.preset} failed with exit code {code}")
    return out, json.loads((out / "summary.json").read_text())


def side_picture(out: Path) -> Path:
    """``out/side.png``: the final particles of the run in ``out`` seen from the side, coloured
    by their speed (m/s) (state.npz holds no walls: they are not drawn)."""
    from jaxpaint.figures import side_view

    st = np.load(out / "state.npz")
    return side_view(st["x"], out / "side.png", values=np.linalg.norm(st["v"], axis=1), value_label="speed (m/s)",
                     cmap="magma")


def _described(ax, entry: Entry, summary: dict) -> None:
    """The text panel beside a paper scene's picture: the figure, what it shows, and the run."""
    ax.axis("off")
    body = textwrap.fill(entry.shows, 44)
    run = (f"this run: {summary.get('n_fluid', '?')} paint particles, "
           f"{summary.get('simulated_time', float('nan')):.2f} s simulated")
    ax.text(0.0, 1.0, f"The paper's {entry.figure} shows:", fontsize=11, weight="bold", va="top",
            transform=ax.transAxes)
    if entry.differs:
        body += "\n\nThis run differs: " + textwrap.fill(entry.differs, 44)
    ax.text(0.0, 0.9, body, fontsize=9, va="top", transform=ax.transAxes, linespacing=1.3)
    ax.text(0.0, 0.02, textwrap.fill(run, 50), fontsize=8, color="0.35", va="bottom", transform=ax.transAxes)


def compose(picture: np.ndarray, entry: Entry, summary: dict, path: Path, title: str) -> Path:
    """Write ``picture`` (an RGB array) with ``title``; beside the description of the paper's
    figure when the entry has one."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    h, w = picture.shape[:2]
    side = 4.8
    wide = entry.shows is not None
    tall = max(side * h / w, 3.9 if wide else 0.0)  # room for the description beside a wide picture
    fig = plt.figure(figsize=(side * (2.0 if wide else 1.0), tall + 0.5), dpi=120)
    ax = fig.add_axes([0.0, 0.0, 0.5 if wide else 1.0, tall / (tall + 0.5)])
    ax.imshow(picture, interpolation="lanczos")
    ax.axis("off")
    fig.suptitle(title, fontsize=11)
    if wide:
        _described(fig.add_axes([0.53, 0.06, 0.45, 0.8]), entry, summary)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)
    return path


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("names", nargs="*", help="presets to render (default: the whole gallery)")
    ap.add_argument("--out", type=Path, default=ROOT / "docs" / "img")
    ap.add_argument("--runs", type=Path, default=ROOT / "build" / "gallery")
    ap.add_argument("--reuse", action="store_true")
    args = ap.parse_args(argv)
    from PIL import Image

    known = {e.preset: e for e in GALLERY}
    unknown = [n for n in args.names if n not in known]
    if unknown:
        raise SystemExit(f"not in the gallery: {', '.join(unknown)}; it has {', '.join(known)}")
    for entry in [known[n] for n in args.names] or GALLERY:
        t = time.perf_counter()
        out, summary = run_preset(entry, args.runs, args.reuse)
        final = np.asarray(Image.open(side_picture(out) if entry.side else out / "final.png").convert("RGB"))
        title = entry.title + (f" ({entry.figure})" if entry.figure else "")
        compose(final, entry, summary, args.out / f"gallery_{entry.preset}.png", title)
        if (out / "wet.png").exists():
            wet = np.asarray(Image.open(out / "wet.png").convert("RGB"))
            compose(wet, Entry(entry.preset, entry.title), summary, args.out / f"gallery_{entry.preset}_wet.png",
                    entry.title.replace(", dried", "") + ", wet (end of the SPH phase)")
        print(f"{entry.preset}: {summary.get('n_fluid', '?')} particles, {summary.get('steps', '?')} steps, "
              f"{summary.get('simulated_time', float('nan')):.2f} s simulated, {time.perf_counter() - t:.0f} s",
              flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
