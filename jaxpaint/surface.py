"""The liquid surface in 3D (docs/model.md §9, Eq. 11; Zhu & Bridson 2005) as a triangle mesh.

:func:`implicit_function` samples

    φ(x) = |x − x̄| − r̄,   x̄ = Σ_j w_j x_j,   r̄ = Σ_j w_j r_j,
    w_j = k(|x − x_j|/R) / Σ_l k(|x − x_l|/R),   k(s) = max(0, (1 − s²)³)

on a regular grid (pure JAX, jittable, differentiable in the particle positions). Particles are
weighted by their non-absorbed fraction (1 − a_j), so absorbed particles drop out of the surface
(docs/model.md §9: "over non-absorbed fluid particles only"). Where no particle lies within R,
φ would be +∞; the grid holds ``far = R − r`` there instead, the value φ tends to at the edge
of an isolated particle's support, so the zero set is unchanged and interpolation stays finite.

:func:`marching_tetrahedra` (numpy) extracts φ = 0: each grid cube is cut into the six Kuhn
tetrahedra along its main diagonal (a conforming subdivision, so neighbouring cubes share
faces exactly), and each tetrahedron contributes 0, 1 or 2 triangles with vertices on its
sign-changing edges. Vertices are shared through the grid edge they lie on, so the mesh is
watertight (every edge in exactly two triangles) whenever the negative region stays off the
grid's border, which :func:`liquid_surface` ensures with a margin. Triangles are oriented
with normals pointing to φ > 0 (outwards), so :func:`mesh_volume` is positive.

:func:`write_ply` (binary or ASCII) and :func:`write_obj` write meshes Blender imports, through
meshio (:mod:`jaxpaint.export` writes the frames of a run).
"""

from __future__ import annotations

import functools
import math
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from .state import State


def implicit_function(x: Float[Array, "n 3"], weight: Float[Array, " n"], origin, grid_spacing: float,
                      shape: tuple[int, int, int], search_radius: float, particle_radius: float,
                      far: float | None = None, chunk: int = 4096) -> Float[Array, "gx gy gz"]:
    """Zhu–Bridson φ (Eq. 11; m) at the nodes ``origin + (i, j, k)·grid_spacing`` of a grid of
    ``shape``. ``weight`` (0..1) multiplies each particle's kernel (1 − a_j for the soft
    absorbed fraction), ``search_radius`` is R and ``particle_radius`` r_j = r (m).

    Computed by scattering from each particle onto the grid nodes within R (a window of
    about (2R/Δ + 2)³ nodes per particle), ``chunk`` particles at a time, so the cost is
    N × window and the memory chunk × window, never N × grid. The sums are of offsets
    x_j − x_node, so φ keeps its precision far from the origin in float32.
    """
    gshape = tuple(int(s) for s in shape)
    d = float(grid_spacing)
    rr = float(search_radius)
    far = rr - particle_radius if far is None else float(far)
    o = jnp.asarray(origin, x.dtype)
    ng = gshape[0] * gshape[1] * gshape[2]
    sw = jnp.zeros((ng,), x.dtype)
    swd = jnp.zeros((ng, 3), x.dtype)
    n = x.shape[0]
    for c0 in range(0, n, chunk):
        a, b = _accumulate(x[c0:c0 + chunk], weight[c0:c0 + chunk], o, d, gshape, rr)
        sw, swd = sw + a, swd + b
    has = sw > 0
    off = swd / jnp.where(has, sw, 1.0)[:, None]  # x̄ − x_node
    dist = jnp.sqrt(jnp.maximum(jnp.sum(off * off, -1), 1e-30))
    phi = jnp.where(has, dist - particle_radius, far)  # r̄ = Σ w_j r = r for equal radii
    return phi.reshape(gshape)


@functools.partial(jax.jit, static_argnums=(3, 4, 5))
def _accumulate(x, weight, o, d, gshape, rr):
    """Σ_j k_j and Σ_j k_j (x_j − x_node) on the grid nodes, k_j = w_j max(0, 1 − s²)³."""
    kw = int(math.floor(2.0 * rr / d)) + 2
    start = jnp.ceil((jax.lax.stop_gradient(x) - rr - o) / d).astype(jnp.int32)  # [N, 3]
    idx = start[:, None, :] + jnp.arange(kw, dtype=jnp.int32)[None, :, None]  # [N, kw, 3]
    dl = x[:, None, :] - (o + idx.astype(x.dtype) * d)  # particle − node, per axis [N, kw, 3]
    s2 = (dl[:, :, None, None, 0] ** 2 + dl[:, None, :, None, 1] ** 2 + dl[:, None, None, :, 2] ** 2) / (rr * rr)
    k = jnp.maximum(1.0 - s2, 0.0) ** 3 * weight[:, None, None, None]  # [N, kw, kw, kw]
    ok = [(idx[:, :, a] >= 0) & (idx[:, :, a] < gshape[a]) for a in range(3)]
    inside = ok[0][:, :, None, None] & ok[1][:, None, :, None] & ok[2][:, None, None, :]
    flat = (idx[:, :, None, None, 0] * gshape[1] + idx[:, None, :, None, 1]) * gshape[2] + idx[:, None, None, :, 2]
    ng = gshape[0] * gshape[1] * gshape[2]
    flat = jnp.where(inside, flat, ng).reshape(-1)
    kd = jnp.stack([k * dl[:, :, None, None, 0], k * dl[:, None, :, None, 1], k * dl[:, None, None, :, 2]], -1)
    sw = jnp.zeros((ng,), x.dtype).at[flat].add(k.reshape(-1), mode="drop")
    swd = jnp.zeros((ng, 3), x.dtype).at[flat].add(kd.reshape(-1, 3), mode="drop")
    return sw, swd


def _tet_table():
    """The six Kuhn tetrahedra of the unit cube, as corner indices (bit 0 = x, 1 = y, 2 = z)."""
    import itertools

    tets = []
    for perm in itertools.permutations(range(3)):
        c = [0]
        v = 0
        for a in perm:
            v |= 1 << a
            c.append(v)
        tets.append(c)
    return np.asarray(tets, np.int64)


def marching_tetrahedra(phi: np.ndarray, origin, grid_spacing: float, level: float = 0.0
                        ) -> tuple[np.ndarray, np.ndarray]:
    """Triangle mesh ``(vertices [V, 3] m, faces [F, 3] int)`` of {φ = level} on a grid with node
    (i, j, k) at ``origin + (i, j, k)·grid_spacing`` (numpy; see the module docstring).
    Nodes with φ < level are inside; normals point outwards (towards φ > level)."""
    phi = np.asarray(phi, np.float64) - level
    gx, gy, gz = phi.shape
    o = np.asarray(origin, np.float64)
    ii, jj, kk = np.meshgrid(np.arange(gx - 1), np.arange(gy - 1), np.arange(gz - 1), indexing="ij")
    base = ((ii * gy + jj) * gz + kk).ravel()
    inside_node = (phi < 0).ravel()
    # keep only cubes with a sign change
    corner_off = np.array([((c & 1) * gy + ((c >> 1) & 1)) * gz + ((c >> 2) & 1) for c in range(8)], np.int64)
    cin = inside_node[base[:, None] + corner_off[None, :]]
    mixed = cin.any(1) & ~cin.all(1)
    base = base[mixed]
    tets = _tet_table()
    tv = (base[:, None, None] + corner_off[tets][None, :, :]).reshape(-1, 4)  # [T, 4] global node ids
    tin = inside_node[tv]
    cnt = tin.sum(1)
    keep = (cnt > 0) & (cnt < 4)
    tv, tin, cnt = tv[keep], tin[keep], cnt[keep]
    # order each tet's nodes: inside first
    order = np.argsort(~tin, axis=1, kind="stable")
    sv = np.take_along_axis(tv, order, 1)

    flat_phi = phi.ravel()

    edges = []  # (a, b) node pairs per triangle vertex, a inside, b outside
    tris_inside_ref = []  # a point inside for orientation
    tris_outside_ref = []
    for c, pattern in ((1, [((0, 1), (0, 2), (0, 3))]),
                       (3, [((0, 3), (1, 3), (2, 3))]),
                       (2, [((0, 2), (0, 3), (1, 3)), ((0, 2), (1, 3), (1, 2))])):
        sel = sv[cnt == c]
        if sel.shape[0] == 0:
            continue
        for tri in pattern:
            edges.append(np.stack([np.stack([sel[:, a], sel[:, b]], -1) for a, b in tri], 1))  # [t, 3, 2]
            tris_inside_ref.append(sel[:, :c])
            tris_outside_ref.append(sel[:, c:])
    if not edges:
        return np.zeros((0, 3)), np.zeros((0, 3), np.int64)
    e = np.concatenate(edges)  # [F, 3, 2] (inside node, outside node)
    nn = gx * gy * gz
    key = e[..., 0] * nn + e[..., 1]
    uniq, inv = np.unique(key.ravel(), return_inverse=True)
    a, b = uniq // nn, uniq % nn

    def xyz(ids):
        i = ids // (gy * gz)
        j = (ids // gz) % gy
        k = ids % gz
        return o + np.stack([i, j, k], -1) * grid_spacing

    pa, pb = flat_phi[a], flat_phi[b]
    t = pa / (pa - pb)  # pa < 0 ≤ pb
    verts = xyz(a) + t[:, None] * (xyz(b) - xyz(a))
    faces = inv.reshape(-1, 3)
    # orient outward: normal · (outside centroid − inside centroid) > 0
    cin_ = np.concatenate([xyz(r).mean(1) for r in tris_inside_ref])
    cout = np.concatenate([xyz(r).mean(1) for r in tris_outside_ref])
    nrm = np.cross(verts[faces[:, 1]] - verts[faces[:, 0]], verts[faces[:, 2]] - verts[faces[:, 0]])
    flip = np.sum(nrm * (cout - cin_), -1) < 0
    faces[flip] = faces[flip][:, ::-1]
    return verts, faces.astype(np.int64)


def mesh_volume(vertices: np.ndarray, faces: np.ndarray) -> float:
    """Enclosed volume (m³) of a closed, outward-oriented triangle mesh (divergence theorem)."""
    v = np.asarray(vertices, np.float64)
    f = np.asarray(faces)
    return float(np.sum(np.einsum("ij,ij->i", v[f[:, 0]], np.cross(v[f[:, 1]], v[f[:, 2]]))) / 6.0)


def edge_face_counts(faces: np.ndarray) -> np.ndarray:
    """How many faces share each undirected edge (2 everywhere for a closed mesh)."""
    f = np.asarray(faces, np.int64)
    e = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    e = np.sort(e, 1)
    _, counts = np.unique(e[:, 0] * (f.max() + 1) + e[:, 1], return_counts=True)
    return counts


def liquid_surface(state: State, spacing: float | None = None, grid_spacing: float | None = None,
                   search_radius: float | None = None, particle_radius: float | None = None,
                   min_weight: float = 0.5) -> tuple[np.ndarray, np.ndarray]:
    """Mesh ``(vertices [V, 3] m, faces [F, 3])`` of the liquid surface of a 3D state (host side).

    Defaults (docs/model.md §9): r = d_p/2, R = 2 d_p, grid spacing d_p/2, with d_p estimated from
    the particle volumes when ``spacing`` is not given. Particles with non-absorbed fraction
    1 − a < ``min_weight`` are left out of the grid bounds (they still enter φ, weighted by 1 − a).
    """
    from .render import estimate_spacing

    x = state.fluid.x
    if x.shape[-1] != 3:
        raise ValueError("liquid_surface needs a 3D state (a 2D x–z slice has no surface mesh)")
    dp = float(spacing) if spacing is not None else estimate_spacing(state)
    rr = 2.0 * dp if search_radius is None else float(search_radius)
    pr = 0.5 * dp if particle_radius is None else float(particle_radius)
    d = 0.5 * dp if grid_spacing is None else float(grid_spacing)
    w = 1.0 - state.fluid.absorbed
    xn = np.asarray(x, np.float64)
    live = np.asarray(w) >= min_weight
    if not np.any(live):
        return np.zeros((0, 3)), np.zeros((0, 3), np.int64)
    lo = xn[live].min(0) - rr - 2 * d
    hi = xn[live].max(0) + rr + 2 * d
    shape = tuple(int(s) for s in np.ceil((hi - lo) / d).astype(int) + 1)
    phi = implicit_function(x, w.astype(x.dtype), lo, d, shape, rr, pr)
    return marching_tetrahedra(np.asarray(phi), lo, d)


def _triangles(vertices, faces):
    import meshio

    v = np.asarray(vertices, np.float32).reshape(-1, 3)  # float32: what Blender's importers read
    return meshio.Mesh(v, [("triangle", np.asarray(faces, np.int32).reshape(-1, 3))])


def write_ply(path, vertices: np.ndarray, faces: np.ndarray, binary: bool = True) -> Path:
    """Write a triangle mesh (vertices in m, stored as float32) as PLY, binary little-endian by
    default or ASCII, through meshio."""
    import meshio

    path = Path(path)
    meshio.write(path, _triangles(vertices, faces), file_format="ply", binary=binary)
    return path


def write_obj(path, vertices: np.ndarray, faces: np.ndarray) -> Path:
    """Write a triangle mesh (vertices in m) as Wavefront OBJ, through meshio."""
    import meshio

    path = Path(path)
    meshio.write(path, _triangles(vertices, faces), file_format="obj")
    return path


def read_mesh(path) -> tuple[np.ndarray, np.ndarray]:
    """Read a triangle mesh (PLY, either encoding, or OBJ) through meshio:
    ``(vertices [V, 3] float64 m, faces [F, 3] int64)``."""
    import meshio

    m = meshio.read(Path(path))
    tris = [c.data for c in m.cells if c.type == "triangle"]
    f = np.concatenate(tris).astype(np.int64) if tris else np.zeros((0, 3), np.int64)
    return np.asarray(m.points, np.float64).reshape(-1, 3), f


def read_ply(path) -> tuple[np.ndarray, np.ndarray]:
    """Read back a triangle PLY (e.g. from :func:`write_ply`): :func:`read_mesh`."""
    return read_mesh(path)
