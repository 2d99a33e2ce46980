"""Batches over parameter sets and targets, sharded over devices (jaxpaint.batch, jaxpaint.inverse.batch; issue 7).

The sharded cases run in a subprocess with ``XLA_FLAGS=--xla_force_host_platform_device_count=4``
(the flag must be set before JAX starts, so it cannot apply to this pytest process).
"""

import json
import os
import subprocess
import sys
import textwrap
from dataclasses import replace

import jax
import numpy as np
import pytest

import jaxpaint as jp
from jaxpaint.batch import batch_images, params_grid, stack_params

FITTED = ["binder.diffusivity_weight", "solvent.capillary_radius"]

SHARDED_SCRIPT = textwrap.dedent("""
    import json, sys
    import jax, numpy as np
    import jaxpaint as jp
    from jaxpaint.batch import batch_images, local_mesh, params_grid
    from jaxpaint.inverse.batch import batch_fit
    from jaxpaint.inverse.fit import FitProblem, ParamSpace, differentiable, run_fit

    out = {"devices": len(jax.devices())}
    mesh = local_mesh()
    from jaxpaint.scene import reallocate
    scene = differentiable(jp.make_scene("watercolor_drop", dim=2, fitted=%(fitted)r), pci_iterations=2)
    # capacities that hold for the whole run, so the lone run_fit (which does not grow them) is valid
    scene = reallocate(scene, scene.state, jp.simulate(scene, 20, chunk=20).state)
    x = np.asarray(scene.state.fluid.x)
    extent = (float(x[:, 0].min()) - 4e-3, float(x[:, 0].max()) + 4e-3, -0.5, 0.5)
    # a 3-element sweep on 4 devices: exercises the padding of a batch to the device count
    P, _ = params_grid(scene.params, {"binder.diffusivity_weight": [1e-7, 1e-6, 1e-5]})
    serial = np.asarray(batch_images(scene, P, 20, extent, (1, 24)))
    shard = np.asarray(batch_images(scene, P, 20, extent, (1, 24), mesh=mesh))
    out["images_serial"] = serial.tolist()
    out["images_sharded"] = shard.tolist()

    truth, _ = params_grid(scene.params, {"binder.diffusivity_weight": [3e-7, 3e-6], "solvent.capillary_radius": [2e-6]})
    targets = np.asarray(batch_images(scene, truth, 20, extent, (1, 24))).sum(axis=-1)
    space = ParamSpace.create(%(fitted)r, bounds={"binder.diffusivity_weight": (1e-9, 1e-4),
                                                  "solvent.capillary_radius": (1e-8, 1e-4)})
    problem = FitProblem(scene=scene, space=space, steps=20, target=targets[0], extent=extent)
    init = {"binder.diffusivity_weight": 1e-6, "solvent.capillary_radius": 5e-6}
    kw = dict(lr=0.2, uncertainty=False)
    a = batch_fit(problem, targets, init, 3, mesh=mesh, **kw)
    b = batch_fit(problem, targets, init, 3, mesh=None, **kw)
    alone = [run_fit(FitProblem(scene=scene, space=space, steps=20, target=targets[0], extent=extent), init, 3,
                     lr=0.2, uncertainty=False)]
    out["fit_sharded"] = {"values": a.values, "loss": a.loss, "hist": [[h["loss"] for h in e] for e in a.history]}
    out["fit_serial"] = {"values": b.values, "loss": b.loss, "hist": [[h["loss"] for h in e] for e in b.history]}
    out["fit_alone"] = {"values": [r.values for r in alone], "loss": [r.loss for r in alone],
                        "hist": [[h["loss"] for h in r.history] for r in alone]}
    print("RESULT" + json.dumps(out))
""") % {"fitted": FITTED}


@pytest.fixture(scope="module")
def sharded_run():
    # float64: the fits compare losses near their optimum, sums of nearly cancelled residuals,
    # where float32 round-off of the (sharded or serial) layout is amplified ~100x (measured on
    # 50cf49c: first losses 4.1634e-07 vs 4.1640e-07, images equal to 1e-5); in float64 the
    # layouts must agree to the tolerances below with round-off far beneath them
    flags = (os.environ.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=4").strip()
    env = dict(os.environ, XLA_FLAGS=flags, JAX_PLATFORMS="cpu",
               JAX_ENABLE_X64="1")
    proc = subprocess.run([sys.executable, "-c", SHARDED_SCRIPT], check=False, capture_output=True, text=True, env=env,
                          timeout=1500)
    assert proc.returncode == 0, proc.stderr[-4000:]
    line = [ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT")][-1]
    return json.loads(line[len("RESULT"):])


def test_shard_runs_on_four_forced_cpu_devices(sharded_run):
    assert sharded_run["devices"] == 4


def test_shard_batch_images_match_serial_batch(sharded_run):
    serial = np.asarray(sharded_run["images_serial"])
    shard = np.asarray(sharded_run["images_sharded"])
    assert serial.shape == shard.shape == (3, 1, 24, 1)
    assert serial.sum() > 0
    np.testing.assert_allclose(shard, serial, rtol=1e-5, atol=1e-6 * serial.max())
    # the three diffusivities give three different images (the sweep is not one image repeated)
    assert np.abs(serial[0] - serial[2]).max() > 1e-3 * serial.max()


def test_shard_batch_fit_matches_serial_batch_and_lone_fits(sharded_run):
    a, b, alone = sharded_run["fit_sharded"], sharded_run["fit_serial"], sharded_run["fit_alone"]
    for i in range(2):
        # round-off is relative to the loss scale: near the optimum the loss is a small sum of
        # nearly cancelled residuals (it falls ~300x in 3 steps), so compare against the start
        scale = a["hist"][i][0]
        np.testing.assert_allclose(a["hist"][i], b["hist"][i], rtol=1e-5, atol=1e-6 * scale)
        for k in FITTED:
            np.testing.assert_allclose(a["values"][i][k], b["values"][i][k], rtol=1e-5)
        # each element fits its own target: the loss went down from the common start
        assert a["hist"][i][-1] < a["hist"][i][0]
    # an element follows the path of run_fit on its target alone
    np.testing.assert_allclose(a["hist"][0], alone["hist"][0], rtol=1e-4, atol=1e-6 * a["hist"][0][0])
    for k in FITTED:
        np.testing.assert_allclose(a["values"][0][k], alone["values"][0][k], rtol=1e-4)
    # each element is compared with its own target: same start, different losses
    assert a["hist"][0][0] != pytest.approx(a["hist"][1][0], rel=1e-3)


# ---- in-process (one device): building batches and their errors ------------------------------

@pytest.fixture(scope="module")
def scene():
    return jp.make_scene("watercolor_drop", dim=2, fitted=FITTED)


def test_params_grid_is_the_cartesian_product_last_key_fastest(scene):
    P, shape = params_grid(scene.params, {"binder.diffusivity_weight": [1e-7, 2e-7, 3e-7],
                                          "solvent.capillary_radius": [1e-6, 2e-6]})
    assert shape == (3, 2)
    ib, isv = scene.params.index("binder"), scene.params.index("solvent")
    np.testing.assert_allclose(np.asarray(P.diffusivity_weight)[:, ib], [1e-7, 1e-7, 2e-7, 2e-7, 3e-7, 3e-7],
                               rtol=1e-6)
    np.testing.assert_allclose(np.asarray(P.capillary_radius)[:, isv], [1e-6, 2e-6] * 3, rtol=1e-6)
    # untouched parameters are the base's in every element
    np.testing.assert_allclose(np.asarray(P.viscosity), np.tile(np.asarray(scene.params.viscosity), (6, 1)))


def test_batch_element_equals_a_single_run_and_grows_an_overflowing_capacity(scene):
    from jaxpaint.render import density_image
    from jaxpaint.scene import fresh_state

    # a fluid–wall list with room for the drop above its paper only (5 per particle; the build
    # sizes it for the paper's surface): it overflows within 10 steps, once the drop lands
    walls = replace(scene.cfg.boundary_neighbors, capacity=5)
    cfg = replace(scene.cfg, boundary_neighbors=walls)
    scene = replace(scene, cfg=cfg, state=fresh_state(cfg, scene.state.fluid, scene.state.boundary,
                                                      scene.state.pigment_internal.shape[0], scene.state.fluid.x.dtype))
    P, _ = params_grid(scene.params, {"binder.diffusivity_weight": [1e-7, 1e-5]})
    x = np.asarray(scene.state.fluid.x)
    extent = (float(x[:, 0].min()) - 4e-3, float(x[:, 0].max()) + 4e-3, -0.5, 0.5)
    images = np.asarray(batch_images(scene, P, 10, extent, (1, 16)))

    # the single run: the forward driver, which re-runs from the start with grown lists when
    # one overflowed; the boundary capacity overflows within 10 steps of this drop, so the
    # batch had to grow it too
    single = jp.simulate(scene.with_params(scene.params.set("binder.diffusivity_weight", 1e-5)), 10, chunk=10)
    assert single.reallocations >= 1
    assert single.scene.cfg.boundary_neighbors.capacity > scene.cfg.boundary_neighbors.capacity
    final = single.state
    assert not bool(final.boundary_nbrs.overflow) and int(final.step) == 10
    ref = np.asarray(density_image(final, extent, (1, 16), 2.0 * scene.cfg.spacing))
    np.testing.assert_allclose(images[1], ref, rtol=1e-5, atol=1e-6 * ref.max())


def test_bad_batches_are_clear_errors(scene):
    with pytest.raises(ValueError, match="nowhere"):
        params_grid(scene.params, {"nowhere.viscosity": [1.0]})
    with pytest.raises(ValueError, match="no values"):
        params_grid(scene.params, {"binder.viscosity": []})
    with pytest.raises(ValueError, match="at least one"):
        stack_params([])
    with pytest.raises(ValueError, match="not a stacked batch"):
        batch_images(scene, scene.params, 1, (0, 1, 0, 1), (2, 2))
    from jaxpaint.inverse.batch import batch_fit
    from jaxpaint.inverse.fit import FitProblem, ParamSpace

    # (size_lists=False: batch_fit checks its inputs before any rollout, so the problem's lists
    # need no sizing run, which compiled a 1-step rollout for nothing)
    problem = FitProblem(scene=scene, space=ParamSpace.create(FITTED, around={k: 1e-6 for k in FITTED}), steps=1,
                         target=np.zeros((1, 8)), extent=(0.0, 1.0, -0.5, 0.5), size_lists=False)
    with pytest.raises(ValueError, match=r"targets must be \[B, 1, 8\]"):
        batch_fit(problem, np.zeros((2, 3, 8)), {k: 1e-6 for k in FITTED}, 1)
    with pytest.raises(ValueError, match="NaN"):
        batch_fit(problem, np.full((2, 1, 8), np.nan), {k: 1e-6 for k in FITTED}, 1)
    with pytest.raises(ValueError, match="3 start values for 2 targets"):
        batch_fit(problem, np.zeros((2, 1, 8)), [{k: 1e-6 for k in FITTED}] * 3, 1)
    with pytest.raises(ValueError, match=r"of an SPH run, not layer 'film' \(the film phase after the SPH run\)"):
        batch_fit(replace(problem, layer="film"), np.zeros((2, 1, 8)), {k: 1e-6 for k in FITTED}, 1)
    assert jax.devices()  # the in-process cases ran on the default device set


# ---- jaxpaint fit DIR1 DIR2 --shard ------------------------------------------------------------

BATCH_TOML = """
[scene]
preset = "watercolor_stroke"
dim = 2
steps = 8
[target]
image = "target.png"
kind = "photo"
crop = "none"
pixels = 24
[fit]
params = ["solvent.capillary_radius"]
iterations = 2
tolerance = {{ loss = 0, step = 0 }}  # both iterations run: this is about the batch, not convergence
[fit.init]
"solvent.capillary_radius" = {start}
[fit.bounds]
"solvent.capillary_radius" = [1e-8, 1e-4]
"""


def _case(root, name, band, start="1e-6", toml=BATCH_TOML):
    from PIL import Image

    d = root / name
    d.mkdir()
    img = np.full((40, 80, 3), 240, np.uint8)
    img[12:28, band[0]:band[1]] = 30
    Image.fromarray(img).save(d / "target.png", dpi=(400, 400))
    (d / "fit.toml").write_text(toml.format(start=start))
    return d


def test_fit_cli_shard_fits_each_directory_and_names_incompatible_ones(tmp_path, capsys):
    import json

    from jaxpaint.cli import main

    a = _case(tmp_path, "a", (10, 70))
    b = _case(tmp_path, "b", (25, 55), start="3e-6")
    assert main(["fit", str(a), str(b), "--shard", "--quiet"]) == 0
    pa = json.loads((a / "results" / "params.json").read_text())
    pb = json.loads((b / "results" / "params.json").read_text())
    assert pa["batch"]["size"] == pb["batch"]["size"] == 2
    assert pa["solvent.capillary_radius"]["start"] == 1e-6 and pb["solvent.capillary_radius"]["start"] == 3e-6
    for d in (a, b):
        hist = [json.loads(x) for x in (d / "results" / "history.jsonl").read_text().splitlines()]
        assert [h["iteration"] for h in hist] == [0, 1] and all(np.isfinite(h["loss"]) for h in hist)
        assert (d / "results" / "compare.png").stat().st_size > 0
    # different targets, different losses
    assert pa["loss"] != pytest.approx(pb["loss"], rel=1e-3)

    c = _case(tmp_path, "c", (10, 70), toml=BATCH_TOML.replace("steps = 8", "steps = 9"))
    assert main(["fit", str(a), str(c), "--shard", "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "steps" in err and str(c) in err
    assert main(["fit", str(a), str(b), "--out", str(tmp_path / "o")]) == 2
    assert "--out takes one FIT_DIR" in capsys.readouterr().err


FILM_TOML = """
[scene]
preset = "film_stroke"
from_target = true
options = {{ paper_thickness = 1e-4 }}
[target]
image = "target.png"
kind = "photo"
crop = "none"
pixels = 24
[fit]
params = ["paint.viscosity"]
iterations = 2
film_seconds = 200
film_tries = 3
"""


def test_fit_cli_shard_of_film_start_scenes_is_a_named_error_not_a_silent_nan(tmp_path, capsys):
    """A film fit (film_stroke: no SPH run) with 3 film tries, which a lone fit stops with a
    FilmTriesError, is not batch fitted (the batch compares an SPH run's image and would not
    name a film out of its tries): `jaxpaint fit A B --shard` names the first directory and what
    it asks for, exit 2, before any fit (no results/); one directory alone, the same. Fitted
    alone (no --shard) the film out of its 3 tries is named: exit 3."""
    from jaxpaint.cli import main

    a = _case(tmp_path, "a", (10, 70), toml=FILM_TOML)
    b = _case(tmp_path, "b", (25, 55), toml=FILM_TOML)
    assert main(["fit", str(b), "--quiet"]) == 3
    assert "in 3 tries" in capsys.readouterr().err
    assert not (b / "results" / "params.json").exists()
    for dirs in ([a, b], [a]):
        assert main(["fit", *map(str, dirs), "--shard", "--quiet"]) == 2
        err = capsys.readouterr().err
        assert f"{a}: batch fits support layer 'total', 'deposited', 'dried' of an SPH run" in err
        assert "starts in the film phase" in err and "without --shard" in err
        assert not (a / "results").exists()


def test_a_batch_names_a_wrong_layer_without_calling_it_the_film():
    """check_batch_layer: layer 'layers' (valid for a lone fit) is named as itself, 'film' as the film phase."""
    from types import SimpleNamespace

    from jaxpaint.inverse.batch import check_batch_layer

    with pytest.raises(ValueError, match=r"not layer 'layers': fit these") as err:
        check_batch_layer(SimpleNamespace(layer="layers", scene=None))
    assert "film phase" not in str(err.value).split(": fit these")[0]
    with pytest.raises(ValueError, match=r"not layer 'film' \(the film phase after the SPH run\)"):
        check_batch_layer(SimpleNamespace(layer="film", scene=None))
    check_batch_layer(SimpleNamespace(layer="dried", scene=None))  # a batch layer passes
