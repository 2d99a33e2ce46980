"""Static configuration: everything that changing recompiles (docs/design.md, "three kinds of data").

A :class:`SimConfig` is a frozen, hashable dataclass passed as a static argument to the jitted
step. It says which physics stages exist (:class:`Features`), how the pressure and viscosity
solvers run, and how neighbours are searched (:class:`~jaxpaint.sph.neighbors.NeighborSpec`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np

from .sph.kernels import KERNEL_NAMES, Kernel, lattice_corrected, lattice_gradient_sums, lattice_volume
from .sph.neighbors import NeighborSpec

VISCOSITY_SOLVERS = ("explicit", "implicit", "none")
PRESSURE_SOLVERS = ("pcisph", "dfsph")
WALL_PRESSURES = ("single", "mirror", "adami")  # the DFSPH wall term (docs/model.md §3.3)
REORDER_MODES = ("none", "cells")  # SimConfig.reorder (jaxpaint.locality)
SPEED_LIMIT_FACTOR = 10.0  # paint presets: speed_limit = this × the energy bound of :func:`free_fall_speed_limit`


def free_fall_speed_limit(initial_speed: float, height: float, g: float = 9.81,
                          factor: float = SPEED_LIMIT_FACTOR) -> float:
    """A speed no particle of a gravity-driven scene reaches while the rollout is healthy (m/s).

    Energy conservation caps a particle's speed at its initial speed plus the free-fall speed
    √(2 g H) from the top of the scene (height ``height`` above the floor); viscosity and
    boundaries only take energy away. ``factor`` leaves room for pressure splashes. A blow-up
    (an explicit-viscosity or a too-large-Δt explosion) sends particles to hundreds or
    thousands of m/s, so with this limit it fails loudly at once instead of when NaN appears.
    """
    if not (initial_speed >= 0 and height >= 0 and math.isfinite(initial_speed) and math.isfinite(height)):
        raise ValueError(f"initial_speed and height must be finite and >= 0, got {initial_speed}, {height}")
    return factor * (initial_speed + math.sqrt(2.0 * g * height))


@dataclass(frozen=True)
class Features:
    """Which physics stages a scene compiles (docs/design.md decision 3)."""

    viscosity: str = "explicit"  # "explicit" | "implicit" | "none"
    elastic: bool = False
    diffusion: bool = False
    absorption: bool = False
    surface_tension: bool = False  # cohesion, curvature and adhesion (jaxpaint.physics.surface_tension)
    wicking: bool = False  # liquid spreading inside the paper's pores (jaxpaint.physics.wicking)
    n_pigments: int = 0

    def __post_init__(self):
        if self.viscosity not in VISCOSITY_SOLVERS:
            raise ValueError(f"viscosity solver must be one of {VISCOSITY_SOLVERS}, got {self.viscosity!r}")
        if self.n_pigments < 0:
            raise ValueError(f"n_pigments must be >= 0, got {self.n_pigments}")


@dataclass(frozen=True)
class SimConfig:
    """Static simulation settings. Lengths in metres, times in seconds.

    ``spacing`` is the initial particle spacing d_p and ``support`` the kernel support radius h
    (docs/model.md §2; default 2 d_p). ``pci_fixed`` runs exactly ``pci_iterations`` PCISPH
    iterations (needed for reverse-mode gradients); otherwise the loop stops once the density
    error is below ``pci_tol`` after at least ``pci_min_iterations`` and at most
    ``pci_iterations`` iterations. ``pressure_solver`` picks the pressure stage: ``"pcisph"``
    (:mod:`jaxpaint.physics.pressure`) or ``"dfsph"`` (:mod:`jaxpaint.physics.dfsph`, which reads
    the same ``pci_*`` iteration settings, with the mean rather than the largest density error
    against ``pci_tol``, and stops its divergence-free solve at a mean relative density change per
    step of ``dfsph_divergence_tol`` after at least ``dfsph_divergence_min_iterations`` updates,
    default ``pci_min_iterations``; ``dfsph_relaxation`` is its Jacobi relaxation ω).
    ``wall_pressure`` is the wall term of the DFSPH pressure acceleration (docs/model.md §3.3):
    ``"single"`` (Eq. 3, the wall counted once, the default), ``"mirror"`` (a mirrored wall
    pressure extrapolated hydrostatically from each fluid particle, pairwise) or ``"adami"`` (the
    wall particle's pressure interpolated from all its fluid neighbours with the hydrostatic term,
    Adami, Hu & Adams 2012, Eq. 3b); both DFSPH only. ``dfsph_warm_start``
    is the share of the last step's pressure each DFSPH solve starts from, at every particle with
    ``dfsph_warm_everywhere`` (else only where its source compresses); ``dfsph_compression_only``
    clamps the constant-density source at 0 (only compression corrected); ``dfsph_error_filter``
    Shepard-averages the constant-density error at the warm start over filled neighbourhoods
    (docs/model.md Eq. 3c), so that the solve is not asked to remove a checkerboard of density
    errors its gradient operator cannot see.

    ``wall_rows`` makes the fluid–wall neighbour list compact (``NeighborSpec.target_capacity``):
    only the fluid particles with a wall particle within the search radius get a row, with room
    for those near a wall at the start times ``wall_rows`` (at least a tenth of the fluid), grown
    as lists are when more come (an overflow re-runs the chunk, and recompiles). It pays where
    most of the liquid is away from its walls (a tank, a splash); ``None`` (default) gives every
    fluid particle a row. It sizes the list the scene builds; a ``boundary_neighbors`` spec given
    with the configuration is used as it is.
    """

    dim: int
    spacing: float
    dt: float
    support: float = 0.0  # 0 → 2 * spacing
    kernel: str = "wendland"
    gravity: tuple[float, ...] = ()
    features: Features = field(default_factory=Features)
    pci_iterations: int = 10
    pci_min_iterations: int = 3
    pci_tol: float = 0.01
    pci_fixed: bool = False
    pci_relaxation: float = 0.5
    pressure_solver: str = "pcisph"  # "pcisph" | "dfsph"
    dfsph_divergence_tol: float = 0.01
    dfsph_divergence_min_iterations: int | None = None  # None → pci_min_iterations
    dfsph_relaxation: float = 0.5
    wall_pressure: str = "single"  # "single" | "mirror" | "adami" (DFSPH only; docs/model.md §3.3)
    dfsph_warm_start: float = 0.5
    dfsph_warm_everywhere: bool = False
    dfsph_compression_only: bool = False
    dfsph_error_filter: bool = False
    cg_tol: float = 1e-5
    cg_max_iterations: int = 100
    boundary_friction: bool = True
    skin: float = 0.0  # 0 → 0.1 * support
    fluid_neighbors: NeighborSpec | None = None
    boundary_neighbors: NeighborSpec | None = None
    wall_rows: float | None = None  # compact fluid–wall list: room for the near-wall fluid × this
    periodic_length: tuple[float, ...] = ()
    # paint stages (used only when the matching Features flag is on)
    curvature_coeff: float = 1.0  # c_κ of Eq. (8); 0 → constant diffusivity ω_D
    curvature_max: float = 3.0  # κ̂_max of Eq. (8): D ≤ ω_D (1 + c_κ κ̂_max)
    diffusion_substeps: int = 1
    diffusion_harmonic: bool = True
    plastic_smooth: float = 0.0  # softplus temperature of the yield switch (0 → exact max)
    contact_distance: float = 0.0  # d_c (m); 0 → 1.5 d_p
    paper_thickness: float = 2e-4  # H of the porous paper layer (m), §5
    paper_porosity: float = 0.5  # φ of the paper (pore volume per paper volume), §5
    deposit_fraction: float = 1.0  # f_dep: share of the pigment carried in that is filtered at the surface
    wicking_substeps: int = 1  # explicit sub-steps of the wicking exchange per step (§5.2)
    speed_limit: float = math.inf  # m/s; a rollout faster than this fails loudly
    density_limit: float = 0.5  # relative compression past which a rollout fails loudly
    solver_limit: float = 0.1  # relative residual of an implicit solve past which a rollout fails loudly
    # stages beyond the built-in ones (instances of jaxpaint.physics.Stage; see jaxpaint.physics.base)
    extra_stages: tuple = ()
    # memory locality (jaxpaint.locality, docs/model.md §6.1): "cells" makes the driver reorder the fluid
    # particles by Z-order of their neighbour-grid cells at every chunk boundary (frames and the returned
    # state stay in the scene's order); "none" keeps the scene's order
    reorder: str = "none"

    def __post_init__(self):
        if self.dim not in (2, 3):
            raise ValueError(f"dim must be 2 or 3, got {self.dim}")
        for name in ("spacing", "dt"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and v > 0 and math.isfinite(v)):
                raise ValueError(f"{name} must be a positive finite number, got {v!r}")
        if self.kernel not in KERNEL_NAMES:
            raise ValueError(f"unknown kernel {self.kernel!r}; choose one of {KERNEL_NAMES}")
        if self.support == 0.0:
            object.__setattr__(self, "support", 2.0 * self.spacing)
        if self.skin == 0.0:
            object.__setattr__(self, "skin", 0.1 * self.support)
        if self.contact_distance == 0.0:
            object.__setattr__(self, "contact_distance", 1.5 * self.spacing)
        for name, low, high in (("paper_thickness", 0.0, math.inf), ("paper_porosity", 0.0, 1.0)):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and low < v <= high and math.isfinite(v)):
                raise ValueError(f"{name} must be in ({low}, {high}], got {v!r}")
        if not (isinstance(self.deposit_fraction, (int, float)) and 0.0 <= self.deposit_fraction <= 1.0):
            raise ValueError(f"deposit_fraction is a share in [0, 1], got {self.deposit_fraction!r}")
        if not (isinstance(self.wicking_substeps, int) and self.wicking_substeps >= 1):
            raise ValueError(f"wicking_substeps must be a positive integer, got {self.wicking_substeps!r}")
        if not self.gravity:
            g = (0.0, -9.81) if self.dim == 2 else (0.0, 0.0, -9.81)
            object.__setattr__(self, "gravity", g)
        if len(self.gravity) != self.dim:
            raise ValueError(f"gravity must have {self.dim} components, got {self.gravity}")
        if not self.periodic_length:
            object.__setattr__(self, "periodic_length", (0.0,) * self.dim)
        try:
            lengths = [float(v) for v in self.periodic_length]
        except (TypeError, ValueError):
            lengths = []
        if len(lengths) != self.dim or not all(v >= 0 and math.isfinite(v) for v in lengths):
            raise ValueError(f"periodic_length needs {self.dim} lengths >= 0 in m (0: not periodic), "
                             f"got {self.periodic_length!r}")
        if self.wall_rows is not None and not (isinstance(self.wall_rows, (int, float)) and self.wall_rows >= 1
                                               and math.isfinite(self.wall_rows)):
            raise ValueError(f"wall_rows is the room for the fluid near a wall as a multiple (>= 1) of those "
                             f"near one at the start, or None, got {self.wall_rows!r}")
        if self.pci_iterations < 1 or self.pci_min_iterations < 1:
            raise ValueError("PCISPH needs at least one iteration")
        if self.dfsph_divergence_min_iterations is not None and not (
                isinstance(self.dfsph_divergence_min_iterations, (int, np.integer))
                and not isinstance(self.dfsph_divergence_min_iterations, bool)
                and self.dfsph_divergence_min_iterations >= 1):
            raise ValueError(f"dfsph_divergence_min_iterations must be an integer >= 1 or None, "
                             f"got {self.dfsph_divergence_min_iterations!r}")
        if not (0 < self.pci_tol < 1):
            raise ValueError(f"pci_tol is a relative density error in (0, 1), got {self.pci_tol}")
        if self.pressure_solver not in PRESSURE_SOLVERS:
            raise ValueError(f"pressure_solver must be one of {PRESSURE_SOLVERS}, got {self.pressure_solver!r}")
        if self.reorder not in REORDER_MODES:
            raise ValueError(f"reorder must be one of {REORDER_MODES}, got {self.reorder!r}")
        if not (0 < self.dfsph_divergence_tol < 1):
            raise ValueError(f"dfsph_divergence_tol is a relative density change per step in (0, 1), "
                             f"got {self.dfsph_divergence_tol}")
        if not (0 < self.dfsph_relaxation <= 1):
            raise ValueError(f"dfsph_relaxation is a Jacobi relaxation in (0, 1], got {self.dfsph_relaxation}")
        if self.wall_pressure not in WALL_PRESSURES:
            raise ValueError(f"wall_pressure must be one of {WALL_PRESSURES}, got {self.wall_pressure!r}")
        if self.wall_pressure != "single" and self.pressure_solver != "dfsph":
            raise ValueError(f"wall_pressure={self.wall_pressure!r} is implemented for the DFSPH stage only "
                             f"(pressure_solver='dfsph'); PCISPH counts the wall once (wall_pressure='single')")
        if not (isinstance(self.dfsph_warm_start, (int, float)) and 0.0 <= self.dfsph_warm_start <= 1.0):
            raise ValueError(f"dfsph_warm_start is a share in [0, 1], got {self.dfsph_warm_start!r}")
        if not (self.curvature_max > 0 and math.isfinite(self.curvature_max)):
            raise ValueError(f"curvature_max (κ̂_max of Eq. 8) must be a positive number, got {self.curvature_max!r}")
        from .physics.base import PHASES, Stage  # (the stages import nothing from here at import time)

        object.__setattr__(self, "extra_stages", tuple(self.extra_stages))
        for s in self.extra_stages:
            if not isinstance(s, Stage) or s.phase not in PHASES:
                raise TypeError(f"extra_stages holds jaxpaint.physics.Stage instances with a phase in {PHASES}, "
                                f"got {s!r}")

    @property
    def kern(self) -> Kernel:
        """The kernel, gradient and Laplacian corrected to be exact on the initial lattice."""
        return lattice_corrected(Kernel(self.kernel, self.dim, self.support), self.spacing)

    @property
    def search_radius(self) -> float:
        """Neighbour search radius (m): the support radius h plus the Verlet skin."""
        return self.support + self.skin

    @property
    def particle_volume(self) -> float:
        """V = 1/Σ_lattice W: the volume that puts a cubic lattice exactly at ρ0 (docs/model.md §1)."""
        return lattice_volume(self.kern, self.spacing)

    @property
    def pcisph_delta(self) -> float:
        """PCISPH coefficient δ (docs/model.md §3.2) from a filled prototype neighbourhood, Pa·m³/kg."""
        s2, g2 = lattice_gradient_sums(self.kern, self.spacing)
        denom = s2 + g2
        beta = 2.0 * (self.dt * self.particle_volume) ** 2
        return 1.0 / (beta * denom)

    def with_dt(self, dt: float) -> "SimConfig":
        """This configuration with time step ``dt`` (s)."""
        return replace(self, dt=float(dt))
