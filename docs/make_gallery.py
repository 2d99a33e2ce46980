"""Regenerate the README's preset gallery: ``python docs/make_gallery.py`` (a few minutes on 2 cores).

Each preset runs in 3D at its default size through the same calls ``jaxpaint simulate`` makes,
and its Kubelka–Munk top view (and, for the falling scenes, a side view) is written to
``docs/img/gallery_<preset>.png``. The watercolour presets dry after the run as ``simulate``
does (jaxpaint.film.drying); their picture at the end of the SPH phase, still wet, is
``gallery_<preset>_wet.png``.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np

import jaxpaint as jp
from jaxpaint import figures, render

OUT = Path(__file__).resolve().parent / "img"
TOP = ("watercolor_wash", "watercolor_stroke", "flower", "pollock_pour", "logo_drop")
SIDE = ("viscoelastic_compare", "pollock_pour")


def main(names=None) -> int:
    OUT.mkdir(parents=True, exist_ok=True)
    for name in names or TOP + tuple(n for n in SIDE if n not in TOP):
        t = time.perf_counter()
        scene = jp.make_scene(name, dim=3)
        res = jp.simulate(scene, scene.default_steps)
        st = res.state
        if name in TOP:
            drying = render.drying_for(scene, params=scene.params)
            img = render.render_state(st, scene.view.pigments, resolution=8.0 / scene.cfg.spacing,
                                      rest_density=res.scene.params.rest_density,
                                      drying=drying and drying[0], volatile=drying and drying[1],
                                      relief=scene.view.relief, paper=scene.view.paper)
            figures.colour_figure(img["srgb"], img["extent"], OUT / f"gallery_{name}.png",
                                  title=f"{name}, dried" if drying else name)
            if drying:
                figures.colour_figure(img["before_drying"]["srgb"], img["extent"], OUT / f"gallery_{name}_wet.png",
                                      title=f"{name}, wet (end of the SPH phase)")
        if name in SIDE:
            figures.side_view(st.fluid.x, OUT / f"gallery_{name}_side.png", material=np.asarray(st.fluid.material),
                              boundary_x=np.asarray(st.boundary.x))
        print(f"{name}: {scene.n_fluid} particles, {scene.default_steps} steps, {time.perf_counter() - t:.0f} s",
              flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:] or None))
