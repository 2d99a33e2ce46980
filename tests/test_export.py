"""Frames for ParaView and Blender (jaxpaint.export, ``jaxpaint simulate --export``; README
"Command line"): every file is read back with meshio and compared with the state it came from."""

from __future__ import annotations

import json
import xml.etree.ElementTree as ET

import equinox as eqx
import jax.numpy as jnp
import meshio
import numpy as np
import pytest

import jaxpaint as jp
from jaxpaint import export, surface
from jaxpaint.cli import main

F32 = float(np.finfo(np.float32).eps)  # positions and fields are stored as float32


def close32(got, want):
    """``got`` (read from a file) equals ``want`` to float32 round-off."""
    want = np.asarray(want, np.float64)
    np.testing.assert_allclose(np.asarray(got, np.float64), want, rtol=F32, atol=0.0)


@pytest.fixture(scope="module")
def drop3d():
    """The 3D watercolour drop on its paper, as built (nothing absorbed yet)."""
    return jp.make_scene("watercolor_drop", dim=3)


@pytest.fixture(scope="module")
def busy3d(drop3d):
    """The drop's state with every exported field set to its own random values (and an elastic
    strain), so a field written under another's name, or a lost component, shows."""
    st = drop3d.state
    n, m, p = st.fluid.n, st.boundary.n, st.fluid.pigment.shape[1]
    rng = np.random.default_rng(7)
    u = lambda *shape: jnp.asarray(rng.uniform(0.1, 1.0, shape), jnp.float32)
    strain = rng.normal(size=(n, 3, 3))
    st = eqx.tree_at(lambda s: s.fluid.strain, st, jnp.asarray(strain + strain.transpose(0, 2, 1), jnp.float32),
                     is_leaf=lambda x: x is None)
    f = (u(n, 3) - 0.5, jnp.asarray(rng.integers(0, 2, n), jnp.int32), 1e3 * u(n), 1e2 * u(n), u(n) * 0.9,
         1e-4 * u(n), 0.3 * u(n, p))
    b = (1e-9 * u(m, p), 1e-9 * u(m, p), 1e-7 * u(m), 1e-6 * u(m, 3))
    return eqx.tree_at(lambda s: (s.fluid.v, s.fluid.material, s.fluid.rho, s.fluid.pressure, s.fluid.absorbed,
                                  s.fluid.penetration, s.fluid.pigment, s.boundary.pigment, s.boundary.pore_pigment,
                                  s.boundary.absorbed_mass, s.boundary.velocity), st, f + b)


def test_formats_are_parsed_and_a_wrong_name_is_named():
    assert export.parse_formats("vtk") == ("vtk",)
    assert export.parse_formats(" VTK, ply ,vtk,obj") == ("vtk", "ply", "obj")
    for bad in ("foo", "vtk,", "vtu"):
        with pytest.raises(ValueError, match="choose from vtk, ply, obj"):
            export.parse_formats(bad)


def test_3d_particles_read_back_with_every_field(busy3d, tmp_path):
    st = busy3d
    f, b = st.fluid, st.boundary
    m = meshio.read(export.particles_to_vtk(st, tmp_path / "p.vtu"))
    assert m.points.shape == (f.n, 3)
    assert [c.type for c in m.cells] == ["vertex"] and m.cells[0].data.shape == (f.n, 1)
    close32(m.points, f.x)
    d = m.point_data
    want = {"velocity": f.v, "material": f.material, "mass": f.mass, "density": f.rho, "pressure": f.pressure,
            "absorbed_fraction": f.absorbed, "penetration": f.penetration,
            "strain": np.asarray(f.strain).reshape(f.n, 9)}
    want.update({f"pigment_{k}": f.pigment[:, k] for k in range(f.pigment.shape[1])})
    assert set(d) == set(want)
    for name, value in want.items():
        assert d[name].shape == np.shape(value), name
        close32(d[name], value)
    assert d["material"].dtype.kind == "i"

    mb = meshio.read(export.boundary_to_vtk(st, tmp_path / "b.vtu"))
    close32(mb.points, b.x)
    db = mb.point_data
    np.testing.assert_array_equal(db["paper"], np.asarray(b.paper).astype(np.uint8))
    assert 0 < db["paper"].sum() < b.n  # the drop's scene has paper and walls, told apart by the flag
    for name, value in {"volume": b.volume, "velocity": b.velocity, "absorbed_mass": b.absorbed_mass,
                        "saturation": b.saturation, "pigment_0": b.pigment[:, 0],
                        "pore_pigment_0": b.pore_pigment[:, 0]}.items():
        close32(db[name], value)
    # the pigments can carry names (a library name's spaces become underscores)
    named = meshio.read(export.particles_to_vtk(st, tmp_path / "n.vtu", pigment_names=["phthalo blue"]))
    close32(named.point_data["pigment_phthalo_blue"], f.pigment[:, 0])
    with pytest.raises(ValueError, match="1 pigments"):
        export.particles_to_vtk(st, tmp_path / "x.vtu", pigment_names=["a", "b"])


def test_surface_files_read_back_closed_with_the_liquid_volume(drop3d, tmp_path):
    st = drop3d.state
    dp = drop3d.cfg.spacing
    v, f = surface.liquid_surface(st, spacing=dp)
    paths = export.write_frame_exports(st, tmp_path, 3, ("ply", "obj"), spacing=dp)
    assert [p.name for p in paths] == ["surface_0003.ply", "surface_0003.obj"]
    # the liquid's volume: each particle's remaining mass over its material's rest density
    rho0 = np.asarray(drop3d.params.rest_density, np.float64)[np.asarray(st.fluid.material)]
    liquid = float(np.sum(np.asarray(st.fluid.mass, np.float64) * (1 - np.asarray(st.fluid.absorbed)) / rho0))
    for path in paths:
        m = meshio.read(path)
        tri = np.concatenate([c.data for c in m.cells if c.type == "triangle"])
        assert m.points.shape == v.shape and tri.shape == f.shape
        close32(m.points, v)
        np.testing.assert_array_equal(tri, f)
        assert np.all(surface.edge_face_counts(tri) == 2)  # closed: every edge in two faces
        vol = surface.mesh_volume(m.points, tri)
        e1, e2 = m.points[tri[:, 1]] - m.points[tri[:, 0]], m.points[tri[:, 2]] - m.points[tri[:, 0]]
        area = 0.5 * np.linalg.norm(np.cross(e1, e2), axis=1).sum()
        # The mesh is the φ = 0 set of Eq. 11 on a grid of d_p/2, linear along the grid's edges:
        # it lies within half a grid step (d_p/4) of the surface of the liquid's particle cells,
        # so the volumes differ by at most area × d_p/4 (here about 12 % of the volume).
        assert abs(vol - liquid) <= area * dp / 4, (vol, liquid, area * dp / 4)


def test_pvd_lists_the_frames_with_their_times(tmp_path):
    pvd = export.write_pvd(tmp_path / "a.pvd", [(0.0, "frames/p_0000.vtu"), (1.25e-3, "frames/p & q.vtu")])
    root = ET.parse(pvd).getroot()
    assert root.get("type") == "Collection"
    sets = root.find("Collection").findall("DataSet")
    assert [(float(s.get("timestep")), s.get("file")) for s in sets] == [(0.0, "frames/p_0000.vtu"),
                                                                         (1.25e-3, "frames/p & q.vtu")]


# --------------------------------------------------------------------------------------------
# The command line
# --------------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def run2d(tmp_path_factory):
    """`jaxpaint simulate watercolor_drop --steps 2 --export vtk` (2D, paper and pigment; without
    --frames the export is of t = 0 and the end)."""
    out = tmp_path_factory.mktemp("export_cli")
    rc = main(["simulate", "watercolor_drop", "--steps", "2", "--drying", "off", "--quiet",
               "--export", "vtk", "--out", str(out)])
    assert rc == 0
    return out


def test_cli_writes_2d_frames_paraview_reads(run2d, capsys):
    out = run2d
    summary = json.loads((out / "summary.json").read_text())
    ex = summary["export"]
    assert ex["formats"] == ["vtk"] and ex["frames"] == 2
    assert ex["times"] == [0.0, pytest.approx(summary["simulated_time"], rel=1e-6)]
    assert ex["material_ids"] == {"0": "binder", "1": "solvent"}
    parts = summary["command_wall_time_parts"]  # the export's own part, the parts still summing to the whole
    assert parts["export"] == ex["seconds"] > 0
    assert summary["command_wall_time"] == pytest.approx(sum(parts.values()), rel=1e-9)
    names = jp.make_scene("watercolor_drop", dim=2).view.pigments  # the pigment arrays are named after them
    assert len(names) == 1
    for i, npz in enumerate(("state0.npz", "state.npz")):  # frame 0 is the initial state, frame 1 the last
        s = np.load(out / npz)
        m = meshio.read(out / "frames" / f"particles_{i:04d}.vtu")
        n = len(s["x"])
        assert m.points.shape == (n, 3)
        close32(m.points[:, [0, 2]], s["x"])  # the x–z slice in the x–z plane
        assert np.all(m.points[:, 1] == 0)
        d = m.point_data
        close32(d["velocity"][:, [0, 2]], s["v"])
        assert np.all(d["velocity"][:, 1] == 0)
        for name, key in (("material", "material"), ("mass", "mass"), ("density", "rho"), ("pressure", "pressure"),
                          ("absorbed_fraction", "absorbed_fraction"), ("penetration", "penetration_length")):
            assert d[name].shape == (n,)
            close32(d[name], s[key])
        assert [k for k in d if k.startswith("pigment_")] == [f"pigment_{name.replace(' ', '_')}" for name in names]
        for k, name in enumerate(names):
            close32(d[f"pigment_{name.replace(' ', '_')}"], s["pigment"][:, k])
        b = meshio.read(out / "frames" / f"boundary_{i:04d}.vtu")
        paper = b.point_data["paper"] == 1
        close32(b.points[paper][:, [0, 2]], s["paper_x"])
        close32(b.point_data["absorbed_mass"][paper], s["absorbed_mass"])
        close32(b.point_data["saturation"][paper], s["paper_saturation"])
        for k, name in enumerate(names):
            close32(b.point_data[f"pigment_{name.replace(' ', '_')}"][paper], s["paper_pigment"][:, k])
    assert float(np.asarray(d["absorbed_fraction"]).max()) > 0  # the run did absorb: frame 1 is not frame 0
    for kind in ("particles", "boundary"):
        sets = ET.parse(out / f"{kind}.pvd").getroot().find("Collection").findall("DataSet")
        assert [s.get("file") for s in sets] == [f"frames/{kind}_0000.vtu", f"frames/{kind}_0001.vtu"]
        assert [float(s.get("timestep")) for s in sets] == ex["times"]


def test_every_frame_of_a_run_reaches_the_exporter(run2d, tmp_path):
    """simulate(..., frames=F, on_frame=FrameExporter) writes F frames as the run goes (the path of
    ``simulate --frames F --export``); the 2D scene and its compiled step are those of run2d."""
    scene = jp.make_scene("watercolor_drop", dim=2)
    ex = export.FrameExporter(tmp_path, "vtk")
    res = jp.simulate(scene, 2, frames=3, on_frame=ex)
    ex.close()
    assert ex.times == pytest.approx(list(res.frames_t), rel=1e-7) and len(ex.times) == 3
    for i in range(3):
        m = meshio.read(tmp_path / "frames" / f"particles_{i:04d}.vtu")
        close32(m.points[:, [0, 2]], res.frames_x[i])
    close32(m.point_data["absorbed_fraction"], res.state.fluid.absorbed)
    close32(m.point_data["density"], res.state.fluid.rho)
    sets = ET.parse(tmp_path / "particles.pvd").getroot().find("Collection").findall("DataSet")
    assert [float(s.get("timestep")) for s in sets] == ex.times


def test_cli_refuses_bad_exports_before_building_anything(tmp_path, capsys):
    with pytest.raises(SystemExit) as e:
        main(["simulate", "watercolor_drop", "--export", "vtk,foo", "--out", str(tmp_path / "a")])
    assert e.value.code == 2
    assert "'foo' is not a format; choose from vtk, ply, obj" in capsys.readouterr().err
    # a surface of a 2D run: refused, with what to do instead
    assert main(["simulate", "watercolor_drop", "--export", "vtk,ply", "--out", str(tmp_path / "b")]) == 2
    err = capsys.readouterr().err
    assert "needs a 3D run" in err and "--dim 3" in err
    assert not (tmp_path / "a").exists() and not (tmp_path / "b").exists()
    # and through the library (the 2D scene is built already, by run2d when it ran)
    flat = jp.make_scene("watercolor_drop", dim=2).state
    for call in (lambda: export.surface_to_mesh(flat, tmp_path / "s.ply"),
                 lambda: export.write_frame_exports(flat, tmp_path / "f", 0, "vtk,obj")):
        with pytest.raises(ValueError, match="needs a 3D state"):
            call()
    assert not (tmp_path / "s.ply").exists() and not (tmp_path / "f").exists()
    # a 2D slice can also be written in the x–y plane (ParaView's default view)
    m = meshio.read(export.particles_to_vtk(flat, tmp_path / "xy.vtu", plane="xy"))
    close32(m.points[:, :2], flat.fluid.x)
    assert np.all(m.points[:, 2] == 0) and np.all(m.point_data["velocity"][:, 2] == 0)
