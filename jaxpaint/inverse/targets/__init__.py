"""Fitting targets from photos and scans of real paint (issue 5, item 2).

Everything here runs on the host in NumPy and SciPy (Pillow reads the files; ``scipy.ndimage``
labels components, filters and interpolates). The output is a :class:`Target`: a 2D
pigment-density image with its physical extent, ready to be compared with
:func:`jaxpaint.render.density_image`. The modules, in the order of the chain:

- :mod:`.photo`: reading images, their dpi, sRGB → linear light;
- :mod:`.density`: colour → density (optical density or Kubelka–Munk K/S against the paper white);
- :mod:`.segmentation`: pixel boxes, connected components, thresholds, the largest dark region;
- :mod:`.sheet`: scanned stroke sheets (grid, cells, scale bars, cell numbers);
- :mod:`.geometry`: the image's frame on the paper, moments, a stroke's brush geometry;
- :mod:`.resample`: an image onto another extent and grid;
- :mod:`.target`: the :class:`Target` type, :func:`load_target` (the ``[target]`` table of
  ``fit.toml``, docs/targets.md), :func:`save_target`, :func:`stroke_from_sheet`.

Every public name is importable from ``jaxpaint.inverse.targets``.

The chain, and the units at each step
-------------------------------------
1. :func:`load_image` → :class:`Photo`: display sRGB in [0, 1] ``[H, W, 3]`` (float32), the
   resolution from the file's metadata (``dpi``, pixels per inch) when present, and the path.
   (:func:`photo_density` does steps 2–4 in one lean pass for a large scan.)
2. :func:`srgb_to_linear`: linear-light reflectance in [0, 1] (IEC 61966-2-1 inverse OETF).
3. :func:`paper_white`: the paper's linear RGB (robust: per-channel median of the bright mode).
4. :func:`optical_density` (−log10 R/R_paper, dimensionless, ≥ 0) or :func:`km_density`
   (Kubelka–Munk K/S of R/R_paper, dimensionless, ≥ 0). Either is a proxy for areal pigment
   density σ (kg/m²): optical density is proportional to σ for a non-scattering (Beer–Lambert)
   layer, K/S is proportional to σ for a scattering layer thick enough to hide the paper
   (docs/model.md §9.1). The fit's loss is scale-free in the target's amplitude or fits a scale.
5. :func:`largest_dark_region` / :func:`crop_box`: one stroke, cut out with a margin.
6. Scale: :func:`pixel_size_m` from the dpi (400 dpi → 63.5 µm), or :func:`scale_from_bar`
   from a printed scale bar, or a given pixel size.
7. Alignment: :func:`centroid_and_axis` (image moments: centroid, principal-axis angle, length
   and width of the equivalent uniform rectangle), :func:`stroke_geometry` (those in the
   ``watercolor_stroke`` preset's terms, with the signed bend of the centre line and the
   dry-brush load where the image shows them) and :func:`resample` (bilinear, optionally
   anti-aliased, onto another extent and shape).

Coordinates
-----------
Images are arrays ``[row, col]`` with row 0 at the top. The physical frame is the paper plane
with x to the right and y **up**, in metres, as in :mod:`jaxpaint.render`: an image covering
``extent = (x0, x1, y0, y1)`` with shape ``(H, W)`` has pixel (i, j) centred at
``x = x0 + (j + ½) Δx``, ``y = y1 − (i + ½) Δy`` with Δx = (x1 − x0)/W, Δy = (y1 − y0)/H.
A photo's own frame has its origin at the bottom-left corner of the whole image, so a crop
keeps its position on the sheet; :meth:`Target.centred` moves the origin to the centroid.
Boxes are integer pixel boxes ``(y0, y1, x0, x1)``, half-open (NumPy slicing ``[y0:y1, x0:x1]``).
Stroke sheets are described in :mod:`.sheet`.
"""

from .density import (as_density, km_density, optical_density, paper_white, photo_density,
                      reflectance_ratio, to_density)
from .geometry import (Extent, StrokeGeometry, centroid_and_axis, check_extent, image_extent,
                       pixel_centres, stroke_geometry)
from .photo import INCH, LUMA, Photo, load_image, luminance, pixel_size_m, srgb_to_linear
from .resample import resample
from .segmentation import Box, auto_threshold, check_box, crop_box, label_components, largest_dark_region
from .sheet import (LABEL_CORNER, SHEET_MARGINS, grid_cells, grid_lines, remove_cell_label,
                    resolve_scale, scale_from_bar, sheet_scale)
from .target import (TARGET_KEYS, Target, load_target, save_target, stroke_from_sheet, strokes_from_sheet,
                     summary_extent)

__all__ = [
    "Photo", "Target", "Box", "Extent",
    "load_image", "srgb_to_linear", "luminance", "paper_white", "reflectance_ratio",
    "optical_density", "km_density", "to_density", "photo_density",
    "crop_box", "label_components", "largest_dark_region", "auto_threshold",
    "grid_lines", "grid_cells", "stroke_from_sheet", "strokes_from_sheet", "SHEET_MARGINS",
    "pixel_size_m", "scale_from_bar", "sheet_scale",
    "centroid_and_axis", "stroke_geometry", "StrokeGeometry", "resample", "image_extent",
    "load_target", "save_target", "TARGET_KEYS", "summary_extent",
    # helpers shared by the modules of this package
    "as_density", "check_box", "check_extent", "pixel_centres", "remove_cell_label", "resolve_scale",
    "INCH", "LUMA", "LABEL_CORNER",
]
