"""Frames for the tools of the field: particles as VTK for ParaView, the liquid surface as PLY/OBJ for Blender.

Everything is written through `meshio <https://github.com/nschloe/meshio>`_; only the ParaView
collection index (``.pvd``, a few lines of XML listing the frames and their times) is written here.

**Particles** (:func:`particles_to_vtk`, :func:`boundary_to_vtk`) are point clouds in VTK's
XML unstructured-grid format (``.vtu``: binary, zlib-compressed, one ``vertex`` cell per
particle so that every ParaView representation shows them). VTU rather than legacy ``.vtk``
because it is the format ParaView reads as a time series through a ``.pvd`` index with the
frames' real times, compresses, and keeps the arrays' names and types exactly. The fluid and
the boundary (walls and paper) go to separate files, since they carry different fields.

Point data, SI units (docs/model.md §1, "Fluid particle state" and "Boundary particle state"):

* fluid: ``velocity`` (m/s, 3 components), ``material`` (index into the scene's material
  names), ``mass`` (kg; kg/m in 2D), ``density`` ρ_i (kg/m³), ``pressure`` p_i (Pa),
  ``absorbed_fraction`` a_i (1), ``penetration`` l_i (m, §5), ``pigment_<k>`` the pigment mass
  fraction C_i^k (kg/kg) per pigment (``<k>`` its name, :func:`pigment_labels`, or its
  column), and ``strain`` ε_i (1, 3 × 3 = 9 components) where a material is elastic (§3.1).
* boundary: ``paper`` (1 = absorbent paper, 0 = wall), ``volume`` V_b (m³; m² in 2D),
  ``velocity`` (prescribed, m/s), ``absorbed_mass`` M_b (kg), ``saturation`` s_b (1, §5.1),
  ``pigment_<k>`` the deposited pigment P_b^k (kg) and ``pore_pigment_<k>`` the pigment in the
  pores (kg).

**2D states** are x–z slices (gravity along their second axis). They are written in the x–z
plane, point (x, z) ↦ (x, 0, z), so that gravity is −z in every file, as in the 3D scenes and
in Blender's z-up world (``plane="xy"`` writes (x, z) ↦ (x, z, 0) instead). In ParaView look
along +y ("Set view direction to +Y") to see a 2D run face on.

**Surfaces** (:func:`surface_to_mesh`): the Zhu–Bridson liquid surface of a 3D state
(docs/model.md §9, Eq. 11; :func:`jaxpaint.surface.liquid_surface`), a closed triangle mesh in
metres, as binary PLY or as OBJ. A 2D slice has no surface mesh: ValueError.
"""

from __future__ import annotations

import re
import time
from pathlib import Path
from xml.sax.saxutils import quoteattr

import numpy as np

from .state import State

FORMATS = ("vtk", "ply", "obj")
"""What ``jaxpaint simulate --export`` accepts: ``vtk`` particles (``.vtu`` + ``.pvd``),
``ply`` / ``obj`` the liquid surface (3D only)."""

SURFACE_FORMATS = ("ply", "obj")


def parse_formats(text: str) -> tuple[str, ...]:
    """``"vtk,ply"`` as ``("vtk", "ply")`` (comma separated, case and spaces ignored, repeats
    dropped); an unknown or empty name: ValueError naming the valid choices."""
    names = [t.strip().lower() for t in str(text).split(",")]
    out = []
    for name in names:
        if name not in FORMATS:
            shown = repr(name) if name else "an empty name"
            raise ValueError(f"--export: {shown} is not a format; choose from {', '.join(FORMATS)} "
                             f"(a comma-separated list, e.g. vtk,ply)")
        if name not in out:
            out.append(name)
    return tuple(out)


def _as_formats(formats) -> tuple[str, ...]:
    return parse_formats(formats if isinstance(formats, str) else ",".join(formats))


def _points3(x, plane: str = "xz") -> np.ndarray:
    """Positions or vectors [N, dim] as [N, 3] float32: 3D as they are, 2D in the x–z plane
    (``plane="xz"``: (a, b) ↦ (a, 0, b)) or the x–y plane (``"xy"``: (a, b) ↦ (a, b, 0))."""
    x = np.asarray(x, np.float32)
    if x.shape[-1] == 3:
        return np.ascontiguousarray(x)
    if x.shape[-1] != 2:
        raise ValueError(f"positions must have 2 or 3 components, got {x.shape[-1]}")
    out = np.zeros((x.shape[0], 3), np.float32)
    axes = _axes(plane)
    out[:, axes[0]], out[:, axes[1]] = x[:, 0], x[:, 1]
    return out


def _axes(plane: str) -> tuple[int, int]:
    if plane not in ("xz", "xy"):
        raise ValueError(f"plane must be 'xz' or 'xy', got {plane!r}")
    return (0, 2) if plane == "xz" else (0, 1)


def _tensor9(t, plane: str = "xz") -> np.ndarray:
    """Tensors [N, dim, dim] as [N, 9] float32 (row-major 3 × 3; a 2D tensor in the plane's rows and columns)."""
    t = np.asarray(t, np.float32)
    n, d = t.shape[0], t.shape[-1]
    if d == 3:
        return np.ascontiguousarray(t.reshape(n, 9))
    out = np.zeros((n, 3, 3), np.float32)
    a = _axes(plane)
    for i in range(2):
        for j in range(2):
            out[:, a[i], a[j]] = t[:, i, j]
    return out.reshape(n, 9)


def pigment_labels(p: int, names=None) -> list[str]:
    """What follows ``pigment_`` in the names of the ``p`` pigment arrays: the pigment's name
    (e.g. a library name of :mod:`jaxpaint.colour`, ``"phthalo blue"`` -> ``phthalo_blue``: runs
    of anything but letters and digits become ``_``), or its column index without names."""
    if names is None or len(names) == 0:
        return [str(k) for k in range(p)]
    if len(names) != p:
        raise ValueError(f"pigment_names: {len(names)} names for {p} pigments")
    labels = [re.sub(r"[^0-9A-Za-z]+", "_", str(n)).strip("_") or str(k) for k, n in enumerate(names)]
    if len(set(labels)) != p:
        raise ValueError(f"pigment_names {list(names)} do not give {p} distinct array names")
    return labels


def fluid_point_data(state: State, pigment_names=None, plane: str = "xz") -> dict[str, np.ndarray]:
    """The fluid's per-particle fields as written to VTK (names and units: the module docstring)."""
    f = state.fluid
    data = {
        "velocity": _points3(f.v, plane),
        "material": np.asarray(f.material, np.int32),
        "mass": np.asarray(f.mass, np.float32),
        "density": np.asarray(f.rho, np.float32),
        "pressure": np.asarray(f.pressure, np.float32),
        "absorbed_fraction": np.asarray(f.absorbed, np.float32),
        "penetration": np.asarray(f.penetration, np.float32),
    }
    pig = np.asarray(f.pigment, np.float32)
    for k, label in enumerate(pigment_labels(pig.shape[1], pigment_names)):
        data[f"pigment_{label}"] = np.ascontiguousarray(pig[:, k])
    if f.strain is not None:
        data["strain"] = _tensor9(f.strain, plane)
    return data


def boundary_point_data(state: State, pigment_names=None, plane: str = "xz") -> dict[str, np.ndarray]:
    """The boundary's (walls and paper) per-particle fields as written to VTK (the module docstring)."""
    b = state.boundary
    data = {
        "paper": np.asarray(b.paper).astype(np.uint8),
        "volume": np.asarray(b.volume, np.float32),
        "velocity": _points3(b.velocity, plane),
        "absorbed_mass": np.asarray(b.absorbed_mass, np.float32),
        "saturation": np.asarray(b.saturation, np.float32),
    }
    pig, pore = np.asarray(b.pigment, np.float32), np.asarray(b.pore_pigment, np.float32)
    for k, label in enumerate(pigment_labels(pig.shape[1], pigment_names)):
        data[f"pigment_{label}"] = np.ascontiguousarray(pig[:, k])
        data[f"pore_pigment_{label}"] = np.ascontiguousarray(pore[:, k])
    return data


def _write_cloud(path, x, point_data, plane) -> Path:
    import meshio

    path = Path(path)
    if path.suffix != ".vtu":
        raise ValueError(f"{path}: particle files are VTK XML unstructured grids, name them *.vtu")
    pts = _points3(x, plane)
    cells = [("vertex", np.arange(len(pts), dtype=np.int64)[:, None])]
    meshio.write(path, meshio.Mesh(pts, cells, point_data=point_data), file_format="vtu", binary=True,
                 compression="zlib")
    return path


def particles_to_vtk(state: State, path, pigment_names=None, plane: str = "xz") -> Path:
    """Write the fluid particles of ``state`` to ``path`` (``.vtu``): positions (m, float32) and
    :func:`fluid_point_data`. Returns the path."""
    return _write_cloud(path, state.fluid.x, fluid_point_data(state, pigment_names, plane), plane)


def boundary_to_vtk(state: State, path, pigment_names=None, plane: str = "xz") -> Path:
    """Write the boundary particles (walls and paper, ``paper`` = 1 on paper) to ``path`` (``.vtu``)."""
    return _write_cloud(path, state.boundary.x, boundary_point_data(state, pigment_names, plane), plane)


def write_mesh(path, vertices, faces, binary: bool = True) -> Path:
    """Write a triangle mesh (vertices [V, 3] m, stored as float32; faces [F, 3]) as PLY (binary
    little-endian by default, or ASCII) or OBJ, by ``path``'s suffix, through meshio
    (:func:`jaxpaint.surface.write_ply`, :func:`jaxpaint.surface.write_obj`)."""
    from .surface import write_obj, write_ply

    path = Path(path)
    fmt = path.suffix.lower().lstrip(".")
    if fmt not in SURFACE_FORMATS:
        raise ValueError(f"{path}: a surface mesh is written as .ply or .obj")
    return write_ply(path, vertices, faces, binary=binary) if fmt == "ply" else write_obj(path, vertices, faces)


def surface_to_mesh(state: State, path, spacing: float | None = None, binary: bool = True
                    ) -> tuple[Path, int, int]:
    """Write the liquid surface of a 3D ``state`` (docs/model.md §9, Eq. 11;
    :func:`jaxpaint.surface.liquid_surface` with particle spacing ``spacing`` in m, estimated from
    the particle volumes when None) to ``path`` (``.ply`` or ``.obj``). Returns ``(path,
    vertex count, face count)``; a 2D state: ValueError."""
    from .surface import liquid_surface

    if state.fluid.x.shape[-1] != 3:
        raise ValueError("a liquid surface mesh needs a 3D state; a 2D x–z slice has none "
                         "(export its particles with vtk)")
    v, f = liquid_surface(state, spacing=spacing)
    return write_mesh(path, v, f, binary=binary), len(v), len(f)


def write_pvd(path, entries) -> Path:
    """Write a ParaView collection ``path`` (``.pvd``) listing ``entries``, pairs ``(time in s,
    file)``, the files relative to the .pvd's folder (or absolute). ParaView opens it as one
    time series with these times."""
    path = Path(path)
    lines = ['<?xml version="1.0"?>',
             '<VTKFile type="Collection" version="0.1" byte_order="LittleEndian">',
             "  <Collection>"]
    for t, file in entries:
        lines.append(f'    <DataSet timestep="{float(t)!r}" group="" part="0" file={quoteattr(Path(file).as_posix())}/>')
    lines += ["  </Collection>", "</VTKFile>", ""]
    path.write_text("\n".join(lines), encoding="utf-8")
    return path


def write_frame_exports(state: State, frames_dir, index: int, formats, spacing: float | None = None,
                        pigment_names=None) -> list[Path]:
    """Write frame ``index`` of a run in each of ``formats`` (names of :data:`FORMATS`) into
    ``frames_dir``: ``particles_NNNN.vtu`` and ``boundary_NNNN.vtu`` (when there are boundary
    particles) for ``vtk``, ``surface_NNNN.ply`` / ``.obj`` for ``ply`` / ``obj`` (3D only:
    ValueError for a 2D state). Returns the paths written."""
    formats = _as_formats(formats)
    surfaces = [f for f in formats if f in SURFACE_FORMATS]
    if surfaces and state.fluid.x.shape[-1] != 3:
        raise ValueError("a liquid surface mesh (ply, obj) needs a 3D state; a 2D x–z slice has none "
                         "(export its particles with vtk)")
    frames_dir = Path(frames_dir)
    frames_dir.mkdir(parents=True, exist_ok=True)
    written = []
    tag = f"{int(index):04d}"
    if "vtk" in formats:
        written.append(particles_to_vtk(state, frames_dir / f"particles_{tag}.vtu", pigment_names))
        if state.boundary.n:
            written.append(boundary_to_vtk(state, frames_dir / f"boundary_{tag}.vtu", pigment_names))
    if surfaces:
        from .surface import liquid_surface

        v, f = liquid_surface(state, spacing=spacing)  # once for every surface format
        written += [write_mesh(frames_dir / f"surface_{tag}.{fmt}", v, f) for fmt in surfaces]
    return written


class FrameExporter:
    """Writes a run's frames as they come (``exporter(state)``, frame 0, 1, …) with
    :func:`write_frame_exports` into ``out/frames/``, and with ``vtk`` the collections
    ``out/particles.pvd`` (and ``out/boundary.pvd``) listing them with their times (s) on
    :meth:`close`. ``written`` holds every path written, ``seconds`` the wall time spent writing."""

    def __init__(self, out, formats, spacing: float | None = None, pigment_names=None):
        self.out = Path(out)
        self.frames_dir = self.out / "frames"
        self.formats = _as_formats(formats)
        self.spacing, self.pigment_names = spacing, pigment_names
        self.written: list[Path] = []
        self.times: list[float] = []
        self.seconds = 0.0

    def __call__(self, state: State) -> None:
        t0 = time.perf_counter()
        index = len(self.times)
        self.written += write_frame_exports(state, self.frames_dir, index, self.formats, self.spacing,
                                            self.pigment_names)
        self.times.append(float(state.time))
        self.seconds += time.perf_counter() - t0

    def close(self) -> list[Path]:
        """Write the .pvd collections (for ``vtk``); returns them."""
        t0 = time.perf_counter()
        pvds = []
        if "vtk" in self.formats and self.times:
            for kind in ("particles", "boundary"):
                files = [self.frames_dir.name + f"/{kind}_{i:04d}.vtu" for i in range(len(self.times))]
                if (self.out / files[0]).exists():
                    pvds.append(write_pvd(self.out / f"{kind}.pvd", list(zip(self.times, files))))
        self.written += pvds
        self.seconds += time.perf_counter() - t0
        return pvds
