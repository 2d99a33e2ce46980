#!/usr/bin/env python
# Run: python docs/bench/health_cost.py [STEPS_3D [REPS [OUT.json]]]  (the 2D case runs 10x the steps)
"""Cost of the in-jit health checks: ms/step with step._check_health as written vs replaced by
a pass-through (same step otherwise), interleaved A/B to share the machine's load."""
import json, os, sys, time
import jax, numpy as np
import jaxpaint as jp
import importlib
from jaxpaint import driver
stepmod = importlib.import_module("jaxpaint.step")

real = stepmod._check_health
def passthrough(cfg, h, step_index, fluid, rho, rho0, weight, pres, cg_its):
    return h

def build(name, **kw):
    sc = jp.make_scene(name, **kw)
    warm = driver.simulate(sc, 10, chunk=10)  # capacities grown
    return warm.scene

def compiled(sc, checks):
    stepmod._check_health = real if checks else passthrough
    driver._chunk_fn.cache_clear(); driver._COMPILED.clear()
    fn = jax.jit(lambda p, s, n: jax.lax.fori_loop(0, n, lambda _, q: stepmod.step(sc.cfg, p, q), s)).lower(
        sc.params, sc.state, 1).compile()
    stepmod._check_health = real
    return fn

out = {}
steps = int(sys.argv[1]) if len(sys.argv) > 1 else 10
reps = int(sys.argv[2]) if len(sys.argv) > 2 else 5
for label, kw, k in (("dam_break_2d_full", dict(name="dam_break", dim=2, full=True), steps * 10),
                     ("db3d_n17", dict(name="db3d", dim=3, n=17), steps)):
    sc = build(**kw)
    fa, fb = compiled(sc, True), compiled(sc, False)
    jax.block_until_ready(fa(sc.params, sc.state, 2)); jax.block_until_ready(fb(sc.params, sc.state, 2))
    ta, tb = [], []
    for r in range(reps):
        for f, t in ((fa, ta), (fb, tb)) if r % 2 == 0 else ((fb, tb), (fa, ta)):
            t0 = time.perf_counter(); res = jax.block_until_ready(f(sc.params, sc.state, k)); t.append((time.perf_counter() - t0) / k * 1e3)
    a, b = min(ta), min(tb)
    pair = np.array(ta) / np.array(tb)  # each A/B pair ran back to back: their ratio cancels slow load drift
    out[label] = {"n": sc.n_fluid, "ms_per_step_with_checks_min": a, "ms_per_step_without_min": b,
                  "ms_with_median": float(np.median(ta)), "ms_without_median": float(np.median(tb)),
                  "overhead_min_pct": (a - b) / b * 100, "overhead_median_pct": (np.median(ta) - np.median(tb)) / np.median(tb) * 100,
                  "overhead_paired_median_pct": float((np.median(pair) - 1) * 100),
                  "paired_ratio_quartiles": [float(q) for q in np.percentile(pair, [25, 50, 75])],
                  "all_with": ta, "all_without": tb, "steps": k, "reps": reps, "load": os.getloadavg()}
    print(label, json.dumps(out[label]), flush=True)
json.dump(out, open(sys.argv[3] if len(sys.argv) > 3 else "health_cost.json", "w"), indent=2)

# the checks alone, jitted on each case's state: an upper bound on what they add inside the step
from collections import namedtuple
Pres = namedtuple("Pres", "residual iterations")
for label, kw in (("dam_break_2d_full", dict(name="dam_break", dim=2, full=True)), ("db3d_n17", dict(name="db3d", dim=3, n=17))):
    sc = build(**kw)
    st, cfg = sc.state, sc.cfg
    rho0 = sc.params.rest_density[st.fluid.material]
    import jax.numpy as jnp
    f = jax.jit(lambda h, fl, rho, w: real(cfg, h, st.step, fl, rho, rho0, w, Pres(jnp.float32(0), jnp.int32(3)), jnp.int32(0)))
    args = (st.health, st.fluid, st.fluid.rho, 1.0 - st.fluid.absorbed)
    jax.block_until_ready(f(*args))
    best = []
    for _ in range(5):
        t0 = time.perf_counter()
        for _ in range(200):
            r = f(*args)
        jax.block_until_ready(r)
        best.append((time.perf_counter() - t0) / 200 * 1e3)
    out[label]["checks_alone_ms_min"] = min(best)
    out[label]["checks_alone_ms_all"] = best
    out[label]["checks_alone_vs_step_pct"] = min(best) / out[label]["ms_per_step_without_min"] * 100
    print(label, "checks alone: %.4f ms per call (min of 5 x 200), %.2f %% of the step" % (min(best), out[label]["checks_alone_vs_step_pct"]), flush=True)
json.dump(out, open(sys.argv[3] if len(sys.argv) > 3 else "health_cost.json", "w"), indent=2)
