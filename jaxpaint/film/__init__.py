"""Stages on the paper's image grid, after the SPH phase (docs/model.md §12–§13).

The SPH stages (:mod:`jaxpaint.physics`) move particles; the stages here work on fields over the
paper — film height, suspended and deposited pigment per pixel — at the image's resolution.
:mod:`.drying` dries the liquid the SPH phase leaves on the paper ([PROPOSAL], §13); the
thin-film phase of §12 (planned) will join it here.
"""
