"""Accuracy benchmark: run time against error for every validation case (issue 6, item 1).

``jaxpaint bench accuracy [--quick] [--json FILE] [--out DIR]`` sweeps the particle spacing
(at least three levels) and the time step of each case, times each run (compile time is
recorded separately and excluded from ``wall_s``), measures the error against the case's
reference, and reports

- a table of every run (printed);
- the observed convergence order: the least-squares slope of log(error) against log(spacing)
  over the runs at the base time-step factor of each (case, variant, kernel, dtype) group;
- per case, the fastest configuration within 1 % error and its wall time (printed, and written
  to ``DIR/accuracy.md`` as a README-ready markdown table);
- a log–log Pareto plot, wall time against error, per case (``DIR/pareto_<case>.png``);
- ``--json FILE``: the list of run records (keys below); ``DIR/accuracy_summary.json`` holds the
  orders and the best configurations.

Cases and references
--------------------
``diffusion``
    Gaussian pigment blob on a static 2D lattice (the Eq. 7 operator of
    :mod:`jaxpaint.physics.diffusion`, constant D = ω_D, i.e. c_κ = 0, explicit Euler with
    one sub-step per step as the engine runs it). Reference: the analytic variance
    σ² (t) = σ0² + 2Dt per axis. Error: |σ²_SPH(t) − σ0² − 2Dt| / (2Dt), the relative error of the
    spreading (of the effective diffusivity). Variants: ``engine`` (``laplacian_scale = 1``,
    what :func:`jaxpaint.step.step` uses) and ``calibrated`` (``laplacian_scale`` =
    :func:`~jaxpaint.physics.diffusion.laplacian_lattice_scale`); extra axes: kernel
    (``muller`` / ``wendland``) and dtype (float32 / float64). ``field_error`` (relative L2
    error of C against the analytic Gaussian) is recorded as well.
``washburn``
    Lucas–Washburn penetration of a static solvent film (2D, 3 mm deep) on a two-layer paper
    sheet: K from :func:`~jaxpaint.physics.absorption.washburn_coefficient` (flower solvent of
    Table 1, p_h = ρ0 g (H − z) at the particle), χ from the soft
    :func:`~jaxpaint.physics.absorption.contact_fraction` (τ = 0.1 d_p, d_c = 1.5 d_p, as in
    the step), l advanced by :func:`~jaxpaint.physics.absorption.penetration_update`.
    Reference: l(t) = √(2Kt) with K at the paper surface (p_h = ρ0 g H) and full contact.
    Error: max over the contact layer of |l − l_ref| / l_ref at t_end; dtype axis.
``hydrostatic_pressure``, ``hydrostatic_density``
    The ``hydrostatic`` scene (2D, 0.2 m deep) settled for 0.8 s with a damping viscosity
    (0.5 Pa s) and run 0.2 s more with water, averaging 20 samples 0.01 s apart (as
    ``tests/test_engine.py`` does with 10: the residual sloshing makes a 10-sample average of the
    pressure slope vary by several per cent between runs that differ only in round-off).
    Errors: |−dp/dz / (ρ0 g) − 1| of the interior least-squares pressure slope, and the mean
    |ρ/ρ0 − 1| of the interior (2h below the surface).
``poiseuille_explicit``, ``poiseuille_implicit``
    Body-force-driven channel (2D, H = 10 mm, μ = 1 Pa s, ρ0 = 1000, g_x = 0.1 m/s², periodic
    in x, two wall layers), run two viscous times H²/ν. Reference: the analytic profile
    g/(2ν)(z − z_b)(z_t − z) with no-slip on the first boundary layer (half a spacing outside
    the fluid). Error: max |v_x − v_exact| / max v_exact. Time steps are multiples of the
    explicit viscous limit 0.125 ρ0 h²/μ; float64 runs at the finest level (all levels in the
    full sweep, which also runs the ``muller`` kernel).
``plasticity``
    Viscoelastic strain (:mod:`jaxpaint.physics.elasticity`, A.3–A.7) on a static 2D lattice,
    periodic in z, under the imposed shear v_x = U sin(2π z / L): the SPH velocity gradient
    (A.4, lattice-corrected kernel as in the step) drives :func:`update_strain` (α = 25 /s,
    γ_Y = 0.1, max ‖D'‖_F = 2.5 /s). Reference: the exact solution of A.7 for that constant
    D' per particle, ‖ε'‖ = ‖D'‖ t until γ_Y, then γ_Y + ‖D'‖/α (1 − e^{−α(t − t_Y)}), which
    tends to the saturation value γ_Y + ‖D'‖_F/α of docs/model.md §10; t_end = t_Y + 4/α.
    Error: max_i |‖ε'_i‖ − ref_i| / max_i ref_i over the interior columns.
``dam_break``
    The ``dam_break`` scene (2D, column a × 2a, a = 2.25 in = 0.05715 m, i.e. Martin & Moyce's
    n² = 2) to T = t √(2g/a) = 3.4. Reference: :data:`MARTIN_MOYCE_N2_2`, surge-front
    positions Z = x/a digitised from Martin & Moyce (1952). Error: mean |Z_SPH − Z_exp| / Z_exp
    over the data points with T ≤ 3.4. **Reference values approximate** (see the table's
    docstring).

Record keys (``--json``): ``case``, ``variant``, ``spacing`` (m), ``dt`` (s), ``dt_factor``
(the time step relative to the case's base step at that spacing), ``kernel``, ``dtype``,
``wall_s`` (run time, compile excluded), ``compile_s``, ``error`` (relative, as above),
``metric`` (what ``error`` measures), ``n_particles``, ``steps``, ``sim_time`` (s), ``extra``
(case-specific diagnostics), ``device``.
"""

from __future__ import annotations

import functools
import json
import math
import os
import platform
import time

import jax
import jax.numpy as jnp
import numpy as np

from ..config import Features, SimConfig
from ..driver import simulate
from ..params import Materials
from ..physics import absorption, diffusion, elasticity
from ..physics.boundary import box_walls, plane
from ..scene import build_scene
from ..scenes import make_scene
from ..scenes.engine import DAM_A
from ..scenes.geometry import lattice_block
from ..sph.neighbors import allocate, make_grid, update
from ..sph.operators import Box, make_pairs

G = 9.81
TOLERANCE = 0.01  # "within 1 % error"

# Martin, J.C. & Moyce, W.J. (1952) "Part IV. An experimental study of the collapse of liquid
# columns on a rigid horizontal plane", Phil. Trans. R. Soc. Lond. A 244 (882), 312–324,
# doi:10.1098/rsta.1952.0006. Surge front of the n² = 2 column (height 2a, width a) with
# a = 2.25 in (= 0.05715 m, the ``dam_break`` scene's a), Fig. 3: Z = x/a against
# T = t √(2g/a) (for n² = 2 this equals Martin & Moyce's n t √(g/a)).
#
# REFERENCE VALUES APPROXIMATE. The numbers are not copied from the paper's own tables: they
# are the widely reproduced digitisation of Fig. 3 (the same values ship with PySPH's dam-break
# example, pysph/examples/db_exp_data.py). Digitisation uncertainty is a few hundredths in both
# T and Z, and the experiment's first instants are affected by the removal of the retaining
# plate, so errors below ~2 % against this table are not meaningful. (Issue brief mentioned a
# "square column n² = 1"; the jaxpaint scene is the a × 2a column, so the n² = 2 series is
# the matching one.)
MARTIN_MOYCE_N2_2 = (  # (T, Z)
    (0.832, 1.217), (1.219, 1.474), (1.997, 2.292), (2.547, 2.995), (3.345, 4.134), (4.034, 4.944),
    (4.418, 5.881), (5.091, 6.980), (5.685, 7.945), (6.306, 8.966), (6.822, 9.986),
)
MARTIN_MOYCE_CITATION = ("Martin & Moyce (1952), Phil. Trans. R. Soc. A 244, 312-324, Fig. 3, n^2 = 2, "
                         "a = 2.25 in (digitised; approximate)")

# sweep levels: quick (a few minutes on 2 cores) and full
LEVELS = {
    True: {
        "diffusion": {"spacing": (2e-3, 1e-3, 5e-4), "courant": (1.0,), "mid_courant": (0.5,)},
        "washburn": {"spacing": (1e-3, 5e-4, 2.5e-4), "dt": (1e-2,), "mid_dt": (1e-3,)},
        "plasticity": {"spacing": (2e-3, 1e-3, 5e-4), "alpha_dt": (0.1,), "mid_alpha_dt": (0.05,)},
        "hydrostatic": {"spacing": (0.02, 0.01, 0.005), "dt_factor": (1.0,), "mid_dt_factor": (0.5,)},
        "poiseuille": {"n": (5, 10, 20), "explicit": (0.5,), "mid_explicit": (0.25,), "implicit": (20.0,),
                       "mid_implicit": (5.0,), "muller": False, "float64_n": (20,)},
        "dam_break": {"n": (10, 20, 40), "dt_factor": (1.0,), "mid_dt_factor": (0.5,), "float64": False},
    },
    False: {
        "diffusion": {"spacing": (2e-3, 1e-3, 5e-4, 2.5e-4), "courant": (1.0, 0.5, 0.25), "mid_courant": ()},
        "washburn": {"spacing": (1e-3, 5e-4, 2.5e-4, 1.25e-4), "dt": (1e-2, 1e-3, 1e-4), "mid_dt": ()},
        "plasticity": {"spacing": (2e-3, 1e-3, 5e-4, 2.5e-4), "alpha_dt": (0.1, 0.05, 0.025), "mid_alpha_dt": ()},
        "hydrostatic": {"spacing": (0.02, 0.01, 0.005, 0.0025), "dt_factor": (1.0, 0.5), "mid_dt_factor": (0.25,)},
        "poiseuille": {"n": (5, 10, 20, 40), "explicit": (0.5, 0.25), "mid_explicit": (), "implicit": (20.0, 5.0),
                       "mid_implicit": (1.0,), "muller": True, "float64_n": (5, 10, 20), "explicit_max_n": 20},
        "dam_break": {"n": (10, 20, 40, 80), "dt_factor": (1.0, 0.5), "mid_dt_factor": (), "float64": True},
    },
}


def _sweep(values, extra, mid_index=None):
    """(level, factor) pairs: every level at ``values``, the middle level also at ``extra``."""
    out = []
    n = len(values[0])
    mid = min(1, n - 1) if mid_index is None else mid_index
    for i, s in enumerate(values[0]):
        for f in values[1]:
            out.append((s, f))
        if i == mid:
            for f in extra:
                out.append((s, f))
    return out


def _device() -> str:
    return jax.devices()[0].device_kind


def _dtype_name(x64: bool) -> str:
    return "float64" if x64 else "float32"


def _record(case, variant, spacing, dt, dt_factor, kernel, dtype, wall_s, compile_s, error, metric, n, steps,
            sim_time, **extra) -> dict:
    return {"case": case, "variant": variant, "spacing": float(spacing), "dt": float(dt), "dt_factor": float(dt_factor),
            "kernel": kernel, "dtype": dtype, "wall_s": float(wall_s), "compile_s": float(compile_s),
            "error": float(error), "metric": metric, "n_particles": int(n), "steps": int(steps),
            "sim_time": float(sim_time), "extra": {k: _plain(v) for k, v in extra.items()}, "device": _device()}


def _plain(v):
    if isinstance(v, (np.floating, np.integer)):
        return v.item()
    if isinstance(v, np.ndarray):
        return v.tolist()
    if isinstance(v, (list, tuple)):
        return [_plain(u) for u in v]
    return v


@functools.partial(jax.jit, static_argnums=(0, 1))
def _diffusion_run(h, scale, ff, C, D, m, rho, nsteps, dt):
    """``nsteps`` engine-style steps of Eq. (7): one explicit sub-step each, coefficients per step."""
    return jax.lax.fori_loop(0, nsteps, lambda _, c: diffusion.diffuse(ff, c, D, m, rho, h, dt, 1,
                                                                       laplacian_scale=scale), C)


@functools.partial(jax.jit, static_argnums=(0, 1))
def _washburn_setup(d_c, tau, fb, paper, ph, r_c, gamma, theta, eta):
    chi = absorption.contact_fraction(fb, paper, d_c, tau)
    return chi, absorption.washburn_coefficient(r_c, gamma, theta, eta, ph)


@jax.jit
def _washburn_run(l0, K, chi, nsteps, dt):
    return jax.lax.fori_loop(0, nsteps, lambda _, l: absorption.penetration_update(l, K, chi, dt), l0)


@functools.partial(jax.jit, static_argnums=(0,))
def _strain_run(smooth, e0, grad_v, alpha, gamma, nsteps, dt):
    elastic = jnp.ones(e0.shape[0], bool)
    return jax.lax.fori_loop(0, nsteps, lambda _, e: elasticity.update_strain(e, grad_v, dt, alpha, gamma, elastic,
                                                                              smooth), e0)


def _timed(fn, *args, static: int = 0, repeats: int = 1):
    """(result, compile seconds, best run seconds) of a jitted ``fn`` whose first ``static``
    arguments are static."""
    t = time.perf_counter()
    compiled = fn.lower(*args).compile()
    compile_s = time.perf_counter() - t
    best, spent, k = math.inf, 0.0, 0
    out = None
    while k < max(repeats, 1) or (spent < 0.2 and k < 5):  # short runs: best of up to 5
        t = time.perf_counter()
        out = jax.block_until_ready(compiled(*args[static:]))
        dt = time.perf_counter() - t
        best, spent, k = min(best, dt), spent + dt, k + 1
    return out, compile_s, best


_IDX_CACHE: dict = {}


def _pairs(kern, x, x_src=None, periodic_length=None, lower=None, upper=None):
    """Pairs over a neighbour list built with the package's cell lists (host side).

    The list itself is built in float32 (indices do not depend on the dtype); the pair
    geometry is evaluated in the dtype of ``x``.
    """
    xn = np.asarray(x)
    src = xn if x_src is None else np.asarray(x_src)
    allp = np.concatenate([xn, src])
    lo = allp.min(0) if lower is None else np.asarray(lower, float)
    hi = allp.max(0) if upper is None else np.asarray(upper, float)
    key = (xn.shape, src.shape, float(kern.h), x_src is None, tuple(periodic_length or ()),
           xn.astype(np.float32).tobytes(),
           src.astype(np.float32).tobytes())
    idx = _IDX_CACHE.get(key)
    if idx is None:
        with jax.enable_x64(False):
            grid = make_grid(lo, hi, kern.h, periodic_length=periodic_length)
            x32, s32 = xn.astype(np.float32), src.astype(np.float32)
            spec = allocate(x32, s32, kern.h, grid, exclude_self=x_src is None)
            nl = jax.jit(update, static_argnums=0)(spec, jnp.asarray(x32), jnp.asarray(s32))
            if bool(nl.overflow):
                raise RuntimeError("neighbour list overflowed while setting up a benchmark lattice")
            idx = np.asarray(nl.idx)
        if len(_IDX_CACHE) > 16:
            _IDX_CACHE.clear()
        _IDX_CACHE[key] = idx
    plen = periodic_length if periodic_length is not None else (0.0,) * xn.shape[1]
    box = Box(length=tuple(float(v) for v in plen))
    return _make_pairs(kern, box, jnp.asarray(xn), jnp.asarray(src), jnp.asarray(idx))


_make_pairs = jax.jit(make_pairs, static_argnums=(0, 1))


# ------------------------------------------------------------------------------------- cases
DIFFUSION_AXES = (("wendland", False), ("muller", False), ("wendland", True))  # (kernel, float64)


def case_diffusion(quick: bool, levels: dict | None = None, axes=DIFFUSION_AXES) -> list[dict]:
    lv = levels or LEVELS[quick]["diffusion"]
    D, sigma0, rho0 = 1e-6, 4e-3, 1000.0
    t_end = sigma0 ** 2 / (2 * D)  # the variance doubles
    half = 5.0 * math.sqrt(sigma0 ** 2 + 2 * D * t_end)  # 5 σ_end: truncation below 1e-5
    out = []
    for kernel, x64 in axes:  # kernel and dtype axes
        with jax.enable_x64(x64):
            dtype = jnp.float64 if x64 else jnp.float32
            for dp, courant in _sweep((lv["spacing"], lv["courant"]), lv["mid_courant"]):
                n = int(math.ceil(2 * half / dp))
                x = lattice_block((-n * dp / 2, -n * dp / 2), (n, n), dp)
                cfg = SimConfig(dim=2, spacing=dp, dt=1.0, kernel=kernel)
                kern = cfg.kern
                ff = _pairs(kern, x.astype(np.float64 if x64 else np.float32))
                m = jnp.full(len(x), rho0 * cfg.particle_volume, dtype)
                C0 = np.exp(-np.sum(x ** 2, 1) / (2 * sigma0 ** 2))[:, None]
                rho, Dfield = _diffusion_setup(kern, ff, m, jnp.asarray(C0, dtype), jnp.full(len(x), D, dtype))
                for variant in ("engine", "calibrated"):
                    scale = 1.0 if variant == "engine" else diffusion.laplacian_lattice_scale(kern, dp)
                    rate = float(_diffusion_rate(kern.h, scale, ff, Dfield, m, rho))
                    steps = int(math.ceil(t_end * rate / courant))
                    dt = t_end / steps
                    C, comp, wall = _timed(_diffusion_run, kern.h, scale, ff, jnp.asarray(C0, dtype), Dfield, m,
                                           rho, steps, jnp.asarray(dt, dtype), static=2, repeats=2)
                    C = np.asarray(C, np.float64)[:, 0]
                    w = np.asarray(m, np.float64) * C
                    mean = (w[:, None] * x).sum(0) / w.sum()
                    var = float(np.mean((w[:, None] * (x - mean) ** 2).sum(0) / w.sum()))
                    ref = sigma0 ** 2 + 2 * D * t_end
                    err = abs(var - ref) / (2 * D * t_end)
                    exact = sigma0 ** 2 / ref * np.exp(-np.sum(x ** 2, 1) / (2 * ref))
                    field = float(np.linalg.norm(C - exact) / np.linalg.norm(exact))
                    m0 = float((np.asarray(m, np.float64) * C0[:, 0]).sum())
                    extra = dict(field_error=field, variance_error=err, variance=var, reference_variance=ref,
                                 laplacian_scale=scale, courant=courant, mass_drift=abs(float(w.sum()) - m0) / m0)
                    args = (variant, dp, dt, courant, kernel, _dtype_name(x64), wall, comp)
                    out.append(_record("diffusion", *args, err, "relative error of the variance growth 2Dt",
                                       len(x), steps, t_end, **extra))
                    out.append(_record("diffusion_field", *args, field, "relative L2 error of C vs the Gaussian",
                                       len(x), steps, t_end, **extra))
    return out


@functools.partial(jax.jit, static_argnums=(0,))
def _diffusion_setup(kern, ff, m, C0, omega):
    rho = m * kern.w0() + jnp.sum(jnp.take(m, ff.j, mode="fill", fill_value=0) * ff.w, axis=1)
    return rho, diffusion.diffusivity(ff, C0, m, rho, kern.h, omega, curvature_coeff=0.0)


@functools.partial(jax.jit, static_argnums=(0, 1))
def _diffusion_rate(h, scale, ff, D, m, rho):
    return diffusion.diffusion_number(ff, D, m, rho, h, 1.0, laplacian_scale=scale)


WASHBURN = {"capillary_radius": 2.5e-5, "surface_tension": 0.07275, "contact_angle": 0.0, "viscosity": 5.0}


def case_washburn(quick: bool, levels: dict | None = None, dtypes=(False, True)) -> list[dict]:
    lv = levels or LEVELS[quick]["washburn"]
    H, width, rho0 = 3e-3, 20e-3, 1000.0
    p = WASHBURN
    K_ref = float(absorption.washburn_coefficient(p["capillary_radius"], p["surface_tension"], p["contact_angle"],
                                                  p["viscosity"], rho0 * G * H))
    l_end = 0.5e-3
    t_end = l_end ** 2 / (2 * K_ref)
    out = []
    for x64 in dtypes:
        with jax.enable_x64(x64):
            dtype = jnp.float64 if x64 else jnp.float32
            for dp, dt0 in _sweep((lv["spacing"], lv["dt"]), lv["mid_dt"]):
                nx, nz = int(round(width / dp)), int(round(H / dp))
                x = lattice_block((0.0, 0.0), (nx, nz), dp)
                xb = plane((-4 * dp,), (width + 4 * dp,), dp, height=-dp / 2, layers=2)
                cfg = SimConfig(dim=2, spacing=dp, dt=dt0)
                kern = cfg.kern
                fdt = np.float64 if x64 else np.float32
                fb = _pairs(kern, x.astype(fdt), xb.astype(fdt))
                n = len(x)
                ph = jnp.asarray(rho0 * G * (H - x[:, 1]), dtype)
                for variant, tau in (("soft contact", 0.1 * dp), ("hard contact", 0.0)):
                    chi, K = _washburn_setup(float(cfg.contact_distance), tau, fb, jnp.ones(len(xb), bool), ph,
                                             *(jnp.full(n, p[k], dtype) for k in ("capillary_radius", "surface_tension",
                                                                                   "contact_angle", "viscosity")))
                    steps = int(math.ceil(t_end / dt0))
                    dt = t_end / steps
                    l, comp, wall = _timed(_washburn_run, jnp.zeros(n, dtype), K, chi, steps, jnp.asarray(dt, dtype),
                                           repeats=2)
                    l = np.asarray(l, np.float64)
                    chi_n = np.asarray(chi, np.float64)
                    contact = chi_n > 0.5
                    l_ref = math.sqrt(2 * K_ref * t_end)
                    err = float(np.max(np.abs(l[contact] - l_ref)) / l_ref)
                    out.append(_record("washburn", variant, dp, dt, dt0 / lv["dt"][0], "wendland", _dtype_name(x64),
                                       wall, comp, err, "max relative error of l(t_end) over the contact layer", n,
                                       steps, t_end, K_ref=K_ref, l_ref=l_ref, tau=tau,
                                       chi_mean=float(chi_n[contact].mean()), n_contact=int(contact.sum()),
                                       n_no_contact_with_l=int(np.sum(l[~contact] > 0))))
    return out


def case_plasticity(quick: bool) -> list[dict]:
    lv = LEVELS[quick]["plasticity"]
    Lz, alpha, gamma, dmax, rho0 = 20e-3, 25.0, 0.1, 2.5, 1000.0
    k = 2 * math.pi / Lz
    U = dmax * math.sqrt(2) / k  # ‖D'‖_F = |U k cos(kz)| / √2 in 2D
    t_end = gamma / dmax + 4.0 / alpha
    out = []
    for dp, adt in _sweep((lv["spacing"], lv["alpha_dt"]), lv["mid_alpha_dt"]):
        nz = int(round(Lz / dp))
        nx = 12
        x = lattice_block((0.0, 0.0), (nx, nz), dp)
        cfg = SimConfig(dim=2, spacing=dp, dt=adt / alpha)
        kern = cfg.kern
        ff = _pairs(kern, x.astype(np.float32), periodic_length=(0.0, Lz), lower=(0.0, 0.0), upper=(nx * dp, Lz))
        n = len(x)
        m = jnp.full(n, rho0 * cfg.particle_volume)
        rho = m * kern.w0() + jnp.sum(jnp.take(m, ff.j, mode="fill", fill_value=0) * ff.w, axis=1)
        v = np.zeros((n, 2))
        v[:, 0] = U * np.sin(k * x[:, 1])
        grad_v = elasticity.velocity_gradient(ff, jnp.asarray(v, jnp.float32), m, rho)
        steps = int(math.ceil(t_end * alpha / adt))
        dt = t_end / steps

        eps, comp, wall = _timed(_strain_run, cfg.plastic_smooth, jnp.zeros((n, 2, 2)), grad_v, jnp.full(n, alpha),
                                 jnp.full(n, gamma), steps, jnp.asarray(dt, jnp.float32), static=1, repeats=2)
        eps = np.asarray(eps, np.float64)
        dev = eps - np.trace(eps, axis1=1, axis2=2)[:, None, None] / 2 * np.eye(2)
        norm = np.sqrt(np.sum(dev ** 2, axis=(1, 2)))
        dn = np.abs(U * k * np.cos(k * x[:, 1])) / math.sqrt(2)  # analytic ‖D'‖_F per particle
        t_y = np.where(dn > 0, gamma / np.maximum(dn, 1e-300), np.inf)
        relax = 1 - np.exp(-alpha * np.maximum(t_end - t_y, 0.0))
        ref = np.where(t_end <= t_y, dn * t_end, gamma + dn / alpha * relax)
        interior = (x[:, 0] > kern.h) & (x[:, 0] < nx * dp - kern.h)
        err = float(np.max(np.abs(norm[interior] - ref[interior])) / np.max(ref[interior]))
        top = interior & (dn > 0.999 * dmax)
        sat = gamma + dmax / alpha
        out.append(_record("plasticity", "shear", dp, dt, adt / lv["alpha_dt"][0], "wendland", "float32", wall, comp,
                           err, "max |‖ε'‖ − exact| / max exact at t_end", n, steps, t_end,
                           alpha_dt=adt, saturation=sat,
                           reference_at_max_rate=float(ref[top].mean()) if top.any() else None,
                           measured_at_max_rate=float(norm[top].mean()) if top.any() else None))
    return out


TANK_SAMPLES = 20  # pressure and density averaged over this many samples, 0.01 s apart


def _settled_tank(dp: float, dt: float, x64: bool):
    with jax.enable_x64(x64):
        scene = make_scene("hydrostatic", dim=2, spacing=dp, dt=dt, pressure_solver="pcisph")
        water = scene.params
        steps = int(round(0.8 / dt))
        r = simulate(scene.with_params(water.set("water.viscosity", 0.5)), steps, chunk=steps)
        wall, comp = r.wall_s, r.compile_s
        scene = r.scene.with_params(water)
        every = max(1, int(round(0.01 / dt)))
        p, rho = [], []
        for _ in range(TANK_SAMPLES):
            r = simulate(scene, every, chunk=every)
            wall += r.wall_s
            comp += r.compile_s
            scene = r.scene
            p.append(np.asarray(scene.state.fluid.pressure, np.float64))
            rho.append(np.asarray(scene.state.fluid.rho, np.float64))
        return scene, np.mean(p, 0), np.mean(rho, 0), wall, comp, steps + TANK_SAMPLES * every


def case_hydrostatic(quick: bool) -> list[dict]:
    lv = LEVELS[quick]["hydrostatic"]
    out = []
    runs = [(dp, f, False) for dp, f in _sweep((lv["spacing"], lv["dt_factor"]), lv["mid_dt_factor"])]
    for dp, f, x64 in runs:
        base = 0.25 * dp / math.sqrt(G * 0.2)  # the scene's default step
        dt = f * base
        scene, p, rho, wall, comp, steps = _settled_tank(dp, dt, x64)
        x = np.asarray(scene.state.fluid.x, np.float64)
        z = x[:, 1]
        h = scene.cfg.support
        interior = z < z.max() - 2 * h
        sel = interior & (z > 2 * dp)
        slope = float(np.polyfit(z[sel], p[sel], 1)[0]) if sel.sum() >= 3 else float("nan")
        slope_err = abs(-slope / (1000.0 * G) - 1.0)
        dens = np.abs(rho[interior] / 1000.0 - 1.0)
        common = dict(spacing=dp, dt=dt, dt_factor=f, kernel=scene.cfg.kernel, dtype=_dtype_name(x64), wall_s=wall,
                      compile_s=comp, n=scene.n_fluid, steps=steps, sim_time=float(scene.state.time))
        extra = dict(pressure_slope=slope, mean_density_error=float(dens.mean()), max_density_error=float(dens.max()),
                     n_interior=int(interior.sum()))
        out.append(_record("hydrostatic_pressure", "settled", common["spacing"], common["dt"], f, common["kernel"],
                           common["dtype"], wall, comp, slope_err, "|-dp/dz / (rho0 g) - 1|", common["n"], steps,
                           common["sim_time"], **extra))
        out.append(_record("hydrostatic_density", "settled", common["spacing"], common["dt"], f, common["kernel"],
                           common["dtype"], wall, comp, float(dens.mean()), "mean |rho/rho0 - 1| (interior)",
                           common["n"], steps, common["sim_time"], **extra))
    return out


VISCOUS_TIMES = 2.0  # run length in H²/ν: the slowest transient mode is then below 1e-7 of the profile


def _poiseuille(solver: str, n: int, dt_factor: float, kernel: str, x64: bool):
    H, mu, rho, g = 10e-3, 1.0, 1000.0, 0.1
    dp = H / n
    nx = max(n, 8)  # periodic length ≥ 3 search radii
    L = nx * dp
    with jax.enable_x64(x64):
        x = lattice_block((0.0, 0.0), (nx, n), dp)
        walls = box_walls((0.0, 0.0), (L, H), dp, layers=2, open_top=False, periodic=(True, False))
        dt_visc = 0.125 * rho * (2 * dp) ** 2 / mu
        cfg = SimConfig(dim=2, spacing=dp, dt=dt_factor * dt_visc, gravity=(g, 0.0), kernel=kernel,
                        features=Features(viscosity=solver), periodic_length=(L, 0.0))
        scene = build_scene("channel", cfg, Materials.create({"w": {"viscosity": mu}}), x, np.zeros(len(x), np.int32),
                            boundary_x=walls, periodic_origin=(0.0, 0.0))
        steps = int(math.ceil(VISCOUS_TIMES * H * H / (mu / rho) / cfg.dt))
        r = simulate(scene, steps, chunk=steps)
        st = r.state
        z = np.asarray(st.fluid.x, np.float64)[:, 1]
        v = np.asarray(st.fluid.v, np.float64)
        zb, zt, nu = -dp / 2, H + dp / 2, mu / rho
        exact = g / (2 * nu) * (z - zb) * (zt - z)
        err = float(np.max(np.abs(v[:, 0] - exact)) / exact.max())
        return _record(f"poiseuille_{solver}", solver, dp, cfg.dt, dt_factor, kernel, _dtype_name(x64), r.wall_s,
                       r.compile_s, err, "max |v - v_exact| / max v_exact", len(x), steps, float(st.time),
                       dt_over_viscous_limit=dt_factor, max_transverse=float(np.max(np.abs(v[:, 1])) / exact.max()),
                       cg_residual_max=float(st.health.cg_residual))


def case_poiseuille(quick: bool) -> list[dict]:
    lv = LEVELS[quick]["poiseuille"]
    out = []
    ns = lv["n"]
    mid = ns[1]
    max_n = lv.get("explicit_max_n", max(ns))
    for n, f in _sweep((tuple(v for v in ns if v <= max_n), lv["explicit"]), lv["mid_explicit"]):
        out.append(_poiseuille("explicit", n, f, "wendland", False))
    if lv["muller"]:
        out.append(_poiseuille("explicit", mid, lv["explicit"][0], "muller", False))
    for n, f in _sweep((ns, lv["implicit"]), lv["mid_implicit"]):
        out.append(_poiseuille("implicit", n, f, "wendland", False))
    for n in lv["float64_n"]:  # dtype axis: is the error float32 round-off?
        out.append(_poiseuille("explicit", n, lv["explicit"][0], "wendland", True))
        out.append(_poiseuille("implicit", n, lv["implicit"][0], "wendland", True))
    return out


def _front(x: np.ndarray, dp: float) -> float:
    """Surge front x/a: the fluid's right edge (last particle plus half a spacing)."""
    return (float(np.max(x[:, 0])) + dp / 2) / DAM_A


def _dam_break(n: int, f: float, kernel: str, x64: bool, t_star_end: float = 3.4):
    dp = DAM_A / n
    scale = math.sqrt(2 * G / DAM_A)
    with jax.enable_x64(x64):
        dt = f * 0.2 * dp / math.sqrt(2 * G * 2 * DAM_A)  # the scene's default step times f
        scene = make_scene("dam_break", dim=2, spacing=dp, dt=dt, kernel=kernel)
        steps = int(math.ceil(t_star_end / scale / dt))
        frames = int(round(t_star_end / 0.1)) + 1
        r = simulate(scene, steps, chunk=steps, frames=frames)
        T = np.asarray(r.frames_t) * scale
        Z = np.array([_front(fx, dp) for fx in r.frames_x])
        data = np.asarray([d for d in MARTIN_MOYCE_N2_2 if d[0] <= T[-1] + 1e-9])
        Zs = np.interp(data[:, 0], T, Z)
        rel = np.abs(Zs - data[:, 1]) / data[:, 1]
        return _record("dam_break", "2D", dp, dt, f, kernel, _dtype_name(x64), r.wall_s, r.compile_s,
                       float(rel.mean()), "mean |Z - Z_MM| / Z_MM (Martin & Moyce 1952, approximate)",
                       scene.n_fluid, steps, float(r.state.time), T_data=data[:, 0], Z_data=data[:, 1],
                       Z_sim=Zs, max_rel_error=float(rel.max()),
                       signed_mean=float(np.mean((Zs - data[:, 1]) / data[:, 1])),
                       max_density_error=float(r.state.health.max_density_error),
                       reference="approximate: " + MARTIN_MOYCE_CITATION)


def case_dam_break(quick: bool) -> list[dict]:
    lv = LEVELS[quick]["dam_break"]
    out = []
    for n, f in _sweep((lv["n"], lv["dt_factor"]), lv["mid_dt_factor"]):
        out.append(_dam_break(n, f, "wendland", False))
    mid = lv["n"][1]
    if not quick:
        out.append(_dam_break(mid, 1.0, "muller", False))
    if lv["float64"]:
        out.append(_dam_break(mid, 1.0, "wendland", True))
    return out


CASES = {
    "diffusion": case_diffusion,
    "washburn": case_washburn,
    "plasticity": case_plasticity,
    "hydrostatic": case_hydrostatic,
    "poiseuille": case_poiseuille,
    "dam_break": case_dam_break,
}


# ------------------------------------------------------------------------------------- analysis
def _group_key(r: dict) -> tuple:
    return (r["case"], r["variant"], r["kernel"], r["dtype"])


def convergence_orders(records: list[dict]) -> list[dict]:
    """Slope of log(error) vs log(spacing) per (case, variant, kernel, dtype), over the runs at
    the smallest time-step factor that every spacing of the group was run at."""
    groups: dict[tuple, list[dict]] = {}
    for r in records:
        groups.setdefault(_group_key(r), []).append(r)
    out = []
    for key, rs in groups.items():
        spacings = sorted({r["spacing"] for r in rs})
        if len(spacings) < 3:
            continue
        common = set.intersection(*({r["dt_factor"] for r in rs if r["spacing"] == s} for s in spacings))
        if not common:
            continue
        f = min(common)
        pts = sorted((r["spacing"], r["error"]) for r in rs if r["dt_factor"] == f)
        s = np.array([p[0] for p in pts])
        e = np.array([p[1] for p in pts])
        ok = np.isfinite(e) & (e > 0)
        order = float(np.polyfit(np.log(s[ok]), np.log(e[ok]), 1)[0]) if ok.sum() >= 2 else float("nan")
        if np.max(e) < 1e-5:
            note = "error at round-off level: no order"
        elif abs(order) < 0.3:
            note = "no convergence: a resolution-independent error dominates"
        elif order < 0:
            note = "error grows with resolution"
        else:
            note = ""
        out.append({"case": key[0], "variant": key[1], "kernel": key[2], "dtype": key[3], "dt_factor": f,
                    "order": order, "spacings": s.tolist(), "errors": e.tolist(), "note": note})
    return out


def best_within(records: list[dict], tol: float = TOLERANCE) -> list[dict]:
    """Per case: the fastest run with error ≤ ``tol`` (or the most accurate one if none is)."""
    out = []
    for case in dict.fromkeys(r["case"] for r in records):
        rs = [r for r in records if r["case"] == case and math.isfinite(r["error"])]
        ok = [r for r in rs if r["error"] <= tol]
        if ok:
            b = min(ok, key=lambda r: r["wall_s"])
            out.append({"case": case, "within": True, "record": b})
        elif rs:
            out.append({"case": case, "within": False, "record": min(rs, key=lambda r: r["error"])})
    return out


def _config(r: dict) -> str:
    return (f"{r['variant']}, d_p = {r['spacing'] * 1e3:.3g} mm, dt = {r['dt']:.3g} s, {r['kernel']}, {r['dtype']} "
            f"(N = {r['n_particles']})")


def markdown(records: list[dict], orders: list[dict], best: list[dict]) -> str:
    lines = ["| case | fastest configuration within 1 % error | wall time (s) | error | reference |",
             "|---|---|---|---|---|"]
    for b in best:
        r = b["record"]
        ref = REFERENCES.get(r["case"], "")
        if b["within"]:
            lines.append(f"| {r['case']} | {_config(r)} | {r['wall_s']:.3g} | {r['error'] * 100:.2g} % | {ref} |")
        else:
            lines.append(f"| {r['case']} | none within 1 % (most accurate: {_config(r)}) | {r['wall_s']:.3g} | "
                         f"{r['error'] * 100:.2g} % | {ref} |")
    lines += ["", "Observed convergence order (slope of log error against log spacing, at the base time step):", "",
              "| case | variant | kernel | dtype | order | errors (coarse → fine) | note |",
              "|---|---|---|---|---|---|---|"]
    for o in orders:
        errs = ", ".join(f"{e:.2g}" for e in o["errors"][::-1])
        lines.append(f"| {o['case']} | {o['variant']} | {o['kernel']} | {o['dtype']} | {o['order']:.2f} | {errs} | "
                     f"{o['note']} |")
    dev = records[0]["device"] if records else ""
    lines += ["", f"Wall times exclude compilation; device: {dev}, {os.cpu_count()} CPU cores. The dam-break reference "
              f"is approximate ({MARTIN_MOYCE_CITATION})."]
    return "\n".join(lines) + "\n"


REFERENCES = {
    "diffusion": "analytic variance σ0² + 2Dt",
    "diffusion_field": "analytic Gaussian C(x, t)",
    "washburn": "analytic l = √(2Kt)",
    "hydrostatic_pressure": "ρ0 g pressure gradient",
    "hydrostatic_density": "rest density ρ0",
    "poiseuille_explicit": "analytic Poiseuille profile",
    "poiseuille_implicit": "analytic Poiseuille profile",
    "plasticity": "exact A.7 solution → γ_Y + ‖D'‖/α",
    "dam_break": "Martin & Moyce 1952 (approximate)",
}


def plot_pareto(records: list[dict], out_dir: str) -> list[str]:
    """One log–log plot of wall time against error per case: ``OUT/pareto_<case>.png``."""
    from ..figures import subplots
    import matplotlib.ticker  # noqa: F401

    os.makedirs(out_dir, exist_ok=True)
    paths = []
    for case in dict.fromkeys(r["case"] for r in records):
        rs = [r for r in records if r["case"] == case]
        fig, ax = subplots(figsize=(6.4, 4.6))
        groups: dict[tuple, list[dict]] = {}
        for r in rs:
            groups.setdefault(_group_key(r)[1:], []).append(r)
        markers = "osD^v<>p*h"
        for gi, (key, g) in enumerate(groups.items()):
            t = np.array([r["wall_s"] for r in g])
            e = np.array([max(r["error"], 1e-16) for r in g])
            ax.scatter(t, e, marker=markers[gi % len(markers)], label=" / ".join(key), zorder=3)
            for r, ti, ei in zip(g, t, e):
                ax.annotate(f"{r['spacing'] * 1e3:.3g}mm, {r['dt']:.2g}s", (ti, ei), fontsize=6,
                            textcoords="offset points", xytext=(3, 3))
        pts = sorted((r["wall_s"], max(r["error"], 1e-16)) for r in rs if math.isfinite(r["error"]))
        front, best = [], math.inf
        for t, e in pts:  # Pareto front: no faster run is more accurate
            if e < best:
                front.append((t, e))
                best = e
        if front:
            ax.step(*zip(*front), where="post", color="0.5", lw=1, zorder=2, label="Pareto front")
        ax.axhline(TOLERANCE, color="tab:red", lw=0.8, ls="--", label="1 %")
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.xaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())
        ax.yaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())
        ax.set_xlabel("wall time per run (s, compile excluded)")
        ax.set_ylabel("relative error")
        title = f"{case}: {REFERENCES.get(case, '')}"
        ax.set_title(title, fontsize=9)
        ax.legend(fontsize=7)
        ax.grid(True, which="both", alpha=0.3)
        fig.tight_layout()
        path = os.path.join(out_dir, f"pareto_{case}.png")
        fig.savefig(path, dpi=120)
        paths.append(path)
    return paths


def enable_compile_cache() -> None:
    """Persistent XLA cache for the benchmarks (re-runs skip most compilation); set
    ``JAXPAINT_COMPILE_CACHE=0`` to disable, or to a directory to choose where it lives."""
    where = os.environ.get("JAXPAINT_COMPILE_CACHE", os.path.join(os.path.expanduser("~"), ".cache", "jaxpaint", "xla"))
    if where in ("0", ""):
        return
    try:
        jax.config.update("jax_compilation_cache_dir", where)
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.2)
    except Exception:  # pragma: no cover - an old or unusual jax: run without the cache
        pass


def print_table(records: list[dict]) -> None:
    print(f"{'case':<22}{'variant':<13}{'kernel':<9}{'dtype':<8}{'dp (mm)':>9}{'dt (s)':>10}{'N':>7}{'steps':>7}"
          f"{'wall s':>9}{'compile s':>10}{'error':>11}")
    for r in records:
        print(f"{r['case']:<22}{r['variant']:<13}{r['kernel']:<9}{r['dtype']:<8}{r['spacing'] * 1e3:>9.3g}"
              f"{r['dt']:>10.3g}{r['n_particles']:>7}{r['steps']:>7}{r['wall_s']:>9.3f}{r['compile_s']:>10.2f}"
              f"{r['error']:>11.3e}", flush=True)


def run(quick: bool = True, cases=None, progress: bool = True) -> list[dict]:
    """Run the chosen cases (default all) and return their records."""
    records = []
    for name, fn in CASES.items():
        if cases is not None and name not in cases:
            continue
        t = time.perf_counter()
        rs = fn(quick)
        records += rs
        if progress:
            print_table(rs)
            print(f"  [{name}: {time.perf_counter() - t:.1f} s including compilation]", flush=True)
    return records


def main(args) -> int:
    enable_compile_cache()
    t0 = time.perf_counter()
    quick = bool(getattr(args, "quick", False))
    print(f"jaxpaint bench accuracy ({'quick' if quick else 'full'}) on {_device()}, {os.cpu_count()} cores",
          flush=True)
    records = run(quick)
    orders = convergence_orders(records)
    best = best_within(records)
    md = markdown(records, orders, best)
    total = time.perf_counter() - t0
    print("\nAll runs:")
    print_table(records)
    print()
    print(md)
    print(f"total wall time {total:.1f} s")
    meta = {"machine": platform.platform(), "processor": platform.processor(), "jax": jax.__version__,
            "quick": quick, "total_wall_s": total}
    if getattr(args, "json", None):
        with open(args.json, "w") as fh:
            json.dump(records, fh, indent=2)
    out = getattr(args, "out", None)
    if out:
        os.makedirs(out, exist_ok=True)
        with open(os.path.join(out, "accuracy.md"), "w") as fh:
            fh.write(md)
        with open(os.path.join(out, "accuracy_summary.json"), "w") as fh:
            json.dump({"meta": meta, "orders": orders,
                       "best": [{"case": b["case"], "within_1_percent": b["within"], **b["record"]} for b in best]},
                      fh, indent=2)
        plot_pareto(records, out)
    return 0
