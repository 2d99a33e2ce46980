"""The inverse layer (issue 5): targets from photos (:mod:`.targets`), losses, fitting."""

from .targets import (Photo, Target, centroid_and_axis, crop_box, grid_cells, km_density,
                      largest_dark_region, load_image, load_target, optical_density, paper_white,
                      pixel_size_m, resample, save_target, scale_from_bar, srgb_to_linear,
                      stroke_from_sheet, strokes_from_sheet)

__all__ = ["Photo", "Target", "centroid_and_axis", "crop_box", "grid_cells", "km_density",
           "largest_dark_region", "load_image", "load_target", "optical_density", "paper_white",
           "pixel_size_m", "resample", "save_target", "scale_from_bar", "srgb_to_linear",
           "stroke_from_sheet", "strokes_from_sheet"]
