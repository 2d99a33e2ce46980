"""``jaxpaint bench speed --trace``: a compiled chunk's op time by source line (issue 16, item 4).

The chunk the driver runs (:func:`jaxpaint.driver.compiled_chunk`) is run once under
``jax.profiler.trace`` (no plug-in needed: jax writes ``*.trace.json.gz`` itself). Each XLA op of
the trace (a fusion, a gather, a sort, ...) is named in the compiled program, whose HLO text
carries, per instruction, the Python frame that built it (``stack_frame_id`` into the module's
``FileNames`` / ``FunctionNames`` / ``FileLocations`` / ``StackFrames`` tables). Summing the ops'
durations by their innermost frame inside the ``jaxpaint`` package gives where the step's time goes
line by line, across stages and inside the pressure solver's loop, which the per-stage profile
(:mod:`jaxpaint.bench.profile`) cannot split. Durations are op time summed over the CPU threads,
so their total exceeds the wall time when XLA runs ops side by side.

This is how the pair sums over the middle axis of [n, k, 3] arrays were found (docs/bench/README.md).
"""

from __future__ import annotations

import collections
import glob
import gzip
import json
import re
import tempfile

import jax

from .profile import run_records, warmed_chunk

_TABLES = ("FileNames", "FunctionNames", "FileLocations", "StackFrames")


def source_frames(hlo_text: str) -> dict[str, tuple[str, ...]]:
    """For every named instruction of the compiled HLO text, the Python frames that built it,
    innermost first, as ``"path:line function"`` with the path from ``jaxpaint/`` on (frames
    outside the package keep their full path)."""
    files, funcs, locs, frames = {}, {}, {}, {}
    table = None
    for line in hlo_text.splitlines():
        if line in _TABLES:
            table = line
            continue
        m = re.match(r"^(\d+) (.*)$", line)
        if table is None or not m:
            if line.strip():  # a table ends at its first line that is not an entry
                table = None
            continue
        key, rest = int(m.group(1)), m.group(2)
        if table == "FileNames":
            path = rest.strip('"')
            files[key] = path[path.rfind("jaxpaint/"):] if "jaxpaint/" in path else path
        elif table == "FunctionNames":
            funcs[key] = rest.strip('"')
        else:
            fields = {k: int(v) for k, v in re.findall(r"(\w+)=(\d+)", rest)}
            (locs if table == "FileLocations" else frames)[key] = fields

    def chain(frame_id: int) -> tuple[str, ...]:
        out, seen = [], set()
        while frame_id in frames and frame_id not in seen:
            seen.add(frame_id)
            loc = locs.get(frames[frame_id].get("file_location_id"), {})
            out.append(f"{files.get(loc.get('file_name_id'), '?')}:{loc.get('line', '?')} "
                       f"{funcs.get(loc.get('function_name_id'), '?')}")
            frame_id = frames[frame_id].get("parent_frame_id", frame_id)
        return tuple(out)

    return {m.group(1): chain(int(m.group(2)))
            for m in re.finditer(r"^\s*(?:ROOT )?%([\w.\-]+) = .*?stack_frame_id=(\d+)", hlo_text, re.M)}


def op_times(run, directory: str) -> dict[str, float]:
    """Seconds per XLA op name of one call ``run()`` traced into ``directory`` (summed over the
    op's executions and threads). Each event counts its self time, its span less the spans of the
    events nested in it on its thread, so that a while loop or a cond is not counted again for the
    ops of its body (a loop XLA ran as one compiled function keeps its whole span)."""
    with jax.profiler.trace(directory):
        jax.block_until_ready(run())
    found = glob.glob(f"{directory}/**/*.trace.json.gz", recursive=True)
    if not found:
        raise RuntimeError(f"jax.profiler.trace wrote no *.trace.json.gz under {directory}")
    events = [e for e in json.load(gzip.open(found[0]))["traceEvents"] if e.get("ph") == "X" and "dur" in e]
    times: dict[str, float] = collections.Counter()
    by_thread = collections.defaultdict(list)
    for e in events:
        by_thread[(e.get("pid"), e.get("tid"))].append(e)

    def close(item):  # [end, event, its children's time]: count the event's self time
        name = item[1]["name"]
        if not name.startswith(("Thunk", "$", "Pjit", "CommonPjRt")):
            times[name] += max(item[1]["dur"] - item[2], 0.0) * 1e-6

    for thread in by_thread.values():  # self time: an event's span less its direct children's on its thread
        thread.sort(key=lambda e: (e["ts"], -e["dur"]))
        stack: list[list] = []
        for e in thread:
            while stack and stack[-1][0] <= e["ts"]:
                close(stack.pop())
            if stack:
                stack[-1][2] += e["dur"]
            stack.append([e["ts"] + e["dur"], e, 0.0])
        while stack:
            close(stack.pop())
    return dict(times)


def trace_case(name: str, scene, steps: int = 10) -> dict:
    """The op time of ``steps`` steps of ``scene``'s compiled chunk (at the preset Δt, after a
    10-step warm-up that sizes the lists), by innermost ``jaxpaint`` source line and by function;
    ms per step. ``unattributed_ms`` is the ops without a frame in the package."""
    scene, state, fn, dt, wall, _ = warmed_chunk(scene, steps)
    with tempfile.TemporaryDirectory() as tmp:
        ops = op_times(lambda: fn(scene.params, state, steps, dt), tmp)
    frames = source_frames(fn.as_text())
    by_line, by_function = collections.Counter(), collections.Counter()
    unattributed = 0.0
    for op, seconds in ops.items():
        ms = seconds * 1e3 / steps
        inside = [f for f in frames.get(op, ()) if f.startswith("jaxpaint/")]
        if not inside:
            unattributed += ms
            continue
        by_line[inside[0]] += ms
        path_line, function = inside[0].split(" ", 1)
        by_function[f"{path_line.rsplit(':', 1)[0]} {function}"] += ms
    return {"case": name, "n_particles": scene.n_fluid, "steps": steps, "dt": scene.cfg.dt,
            "wall_ms_per_step": wall, "op_ms_per_step": sum(ops.values()) * 1e3 / steps,
            "unattributed_ms": unattributed, "by_line": by_line.most_common(), "by_function": by_function.most_common(),
            "device": jax.devices()[0].device_kind}


def print_trace(rec: dict, top: int = 25) -> None:
    print(f"{rec['case']}: {rec['n_particles']} fluid particles, {rec['steps']} steps at dt = {rec['dt'] * 1e3:.3g} ms: "
          f"{rec['wall_ms_per_step']:.1f} ms/step wall, {rec['op_ms_per_step']:.1f} ms/step of op time "
          f"(summed over threads; {rec['unattributed_ms']:.1f} ms outside the package)")
    for title, rows in (("by function", rec["by_function"]), ("by source line", rec["by_line"])):
        print(f"  {title}:")
        for where, ms in rows[:top]:
            print(f"    {ms:8.2f} ms  {where}")


def main(args) -> int:
    from ..scenes import make_scene

    n = getattr(args, "n", None) or (13 if args.quick else 29)
    cases = [(f"db3d_n{n}_{solver}", lambda solver=solver: make_scene("db3d", dim=3, n=n, pressure_solver=solver))
             for solver in ("pcisph", "dfsph")]
    return run_records(cases, lambda name, scene: trace_case(name, scene, steps=args.steps), print_trace, args.json)
