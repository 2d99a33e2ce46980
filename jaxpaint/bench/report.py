"""README tables generated from the benchmarks' JSON, not typed (issue 6).

``jaxpaint bench report --accuracy A.json --stability S.json [--speed P.json] --readme README.md``
rewrites the text between marker comments in the README and leaves every other byte alone:

- ``<!-- bench:accuracy -->`` … ``<!-- /bench:accuracy -->``: per validation case, the fastest
  configuration within 1 % error and its wall time (:func:`accuracy_table`, the selection of
  :func:`jaxpaint.bench.accuracy.best_within`);
- ``<!-- bench:stability -->`` … ``<!-- /bench:stability -->``: the largest stable time step per
  preset with explicit and with implicit viscosity, at the preset's own parameters
  (:func:`stability_table`);
- ``<!-- bench:speed -->`` … ``<!-- /bench:speed -->`` (only with ``--speed``): ms per step per case.

Without ``--readme`` the tables are printed. A marker that is missing, repeated or out of
order is an error that names it.
"""

from __future__ import annotations

import json

from .accuracy import REFERENCES, TOLERANCE, best_within

NAMES = ("accuracy", "stability", "speed")


def markers(name: str) -> tuple[str, str]:
    return f"<!-- bench:{name} -->", f"<!-- /bench:{name} -->"


def _ms(v) -> str:
    return "-" if v is None else f"{v * 1e3:.3g}"


def _config(r: dict) -> str:
    return (f"{r['variant']}, d_p = {r['spacing'] * 1e3:.3g} mm, Δt = {r['dt']:.3g} s, {r['kernel']}, {r['dtype']}, "
            f"N = {r['n_particles']}")


def accuracy_table(records: list[dict], source: str = "", meta: dict | None = None) -> str:
    """Per case: the fastest run within 1 % error (or, if none is, the most accurate run)."""
    if not records:
        raise ValueError("no accuracy records")
    lines = [f"| case | fastest configuration within {TOLERANCE:.0%} error | wall time (s) | error | reference |",
             "|---|---|---|---|---|"]
    for b in best_within(records):
        r = b["record"]
        cfg = _config(r) if b["within"] else f"none within {TOLERANCE:.0%}; most accurate: {_config(r)}"
        lines.append(f"| {r['case']} | {cfg} | {r['wall_s']:.3g} | {r['error'] * 100:.3g} % | "
                     f"{REFERENCES.get(r['case'], '')} |")
    lines += ["", _footer(records[0].get("device", ""), source, meta, "wall time per run, compilation excluded")]
    return "\n".join(lines)


def _nominal(summary: list[dict]) -> dict[tuple[str, str], dict]:
    out = {}
    for s in summary:
        if s["viscosity_factor"] == 1.0 and s["elasticity_factor"] == 1.0 and s.get("spacing") is not None:
            key = (s["preset"], s["solver"])
            if key not in out or s["spacing"] > out[key]["spacing"]:  # the preset's own (coarsest) spacing
                out[key] = s
    return out


def _largest(s: dict | None) -> str:
    if s is None:
        return "not run"
    best = s["largest_stable_dt"]
    if best is None:
        return f"< {_ms(min(s['tested_dts']))}" if s["tested_dts"] else "-"
    return ("≥ " if s["lower_bound"] else "") + _ms(best)


def stability_table(data: dict, source: str = "") -> str:
    """Largest stable Δt per preset, explicit and implicit viscosity, at the preset's own μ_v, μ_e."""
    summary = data["summary"]
    nominal = _nominal(summary)
    presets = list(dict.fromkeys(p for p, _ in nominal))
    if not presets:
        raise ValueError("no stability summary rows at the presets' own parameters")
    lines = ["| preset | d_p (mm) | preset's Δt (ms) | largest stable Δt, explicit viscosity (ms) | "
             "largest stable Δt, implicit viscosity (ms) | viscous bound (ms) | CFL bound (ms) | elastic bound (ms) |",
             "|---|---|---|---|---|---|---|---|"]
    for p in presets:
        ex, im = nominal.get((p, "explicit")), nominal.get((p, "implicit"))
        ref = ex or im
        own = ref["preset_solver"]
        b = (ex or im)["bounds"]
        cfl = min(x["bounds"]["cfl"] for x in (ex, im) if x is not None and x["bounds"]["cfl"] is not None) \
            if any(x is not None and x["bounds"]["cfl"] is not None for x in (ex, im)) else None
        mark = {"explicit": " (preset)" if own == "explicit" else "", "implicit": " (preset)" if own == "implicit" else ""}
        lines.append(f"| {p} | {ref['spacing'] * 1e3:.3g} | {_ms(ref['default_dt'])} | {_largest(ex)}{mark['explicit']} | "
                     f"{_largest(im)}{mark['implicit']} | {_ms(ex['bounds']['viscous'] if ex else None)} | "
                     f"{_ms(cfl)} | {_ms(b['elastic'])} |")
    meta = data.get("meta", {})
    lines += ["", "Steps walked on the ladder preset Δt × 2^k; a step counts as stable when every start (lattice, "
              "jittered, clustered) ran without a loud failure and kept the density error of the second half of the "
              f"run below {meta.get('density_limit', 0.05):.0%}; '≥': stable at the top of the walk, '<': unstable at "
              "every step tried. Bounds of docs/model.md §6 (CFL at the largest speed of the stable runs; implicit viscosity "
              "has none).",
              "", _footer(meta.get("device", ""), source, meta, "")]
    return "\n".join(lines)


def speed_table(records: list[dict], source: str = "") -> str:
    if not records:
        raise ValueError("no speed records")
    lines = ["| case | dim | N | mean nbrs | Δt (ms) | ms/step | wall-s per sim-s | compile (s) |",
             "|---|---|---|---|---|---|---|---|"]
    for r in records:
        lines.append(f"| {r['case']} | {r['dim']} | {r['n_particles']:,} | {r['mean_neighbors']:.1f} | "
                     f"{r['dt'] * 1e3:.3g} | {r['ms_per_step']:.3g} | {r['wall_s_per_sim_s']:.3g} | "
                     f"{r['compile_s']:.2g} |")
    lines += ["", _footer(records[0].get("device", ""), source, None, "")]
    return "\n".join(lines)


def _footer(device: str, source: str, meta: dict | None, what: str) -> str:
    bits = []
    if what:
        bits.append(what.capitalize())
    if device:
        bits.append(f"device: {device}")
    if meta and meta.get("total_wall_s") is not None:
        mode = "quick" if meta.get("quick") else "full"
        bits.append(f"the {mode} benchmark took {meta['total_wall_s']:.0f} s")
    if source:
        bits.append(f"generated by `jaxpaint bench report` from `{source}`")
    return ("_" + "; ".join(bits) + "._") if bits else ""


def replace_between(text: str, name: str, body: str) -> str:
    """``text`` with the lines between ``name``'s two markers replaced by ``body``."""
    start, end = markers(name)
    for m in (start, end):
        c = text.count(m)
        if c != 1:
            raise ValueError(f"marker {m!r} appears {c} times in the README (expected once)")
    i, j = text.index(start), text.index(end)
    if j < i:
        raise ValueError(f"marker {end!r} comes before {start!r}")
    return text[:i + len(start)] + "\n" + body.strip("\n") + "\n" + text[j:]


def write_readme(path: str, tables: dict[str, str]) -> str:
    with open(path, encoding="utf-8") as fh:
        text = fh.read()
    new = text
    for name, body in tables.items():
        new = replace_between(new, name, body)
    if new != text:
        with open(path, "w", encoding="utf-8") as fh:
            fh.write(new)
    return new


def _load(path: str):
    try:
        with open(path, encoding="utf-8") as fh:
            return json.load(fh)
    except FileNotFoundError:
        raise ValueError(f"benchmark JSON not found: {path}") from None
    except json.JSONDecodeError as e:
        raise ValueError(f"{path} is not JSON: {e}") from None


def tables_from(accuracy: str | None = None, stability: str | None = None, speed: str | None = None) -> dict[str, str]:
    out = {}
    if accuracy:
        recs = _load(accuracy)
        if not isinstance(recs, list):
            raise ValueError(f"{accuracy}: expected the list of records that `bench accuracy --json` writes")
        out["accuracy"] = accuracy_table(recs, accuracy, _accuracy_meta(accuracy))
    if stability:
        data = _load(stability)
        if not (isinstance(data, dict) and "summary" in data):
            raise ValueError(f"{stability}: expected {{'meta', 'cells', 'summary'}} as `bench stability --json` writes")
        out["stability"] = stability_table(data, stability)
    if speed:
        recs = _load(speed)
        if not isinstance(recs, list):
            raise ValueError(f"{speed}: expected the list of records that `bench speed --json` writes")
        out["speed"] = speed_table(recs, speed)
    return out


def _accuracy_meta(path: str) -> dict | None:
    """The run's meta (total wall time, quick) from the ``accuracy_summary.json`` that
    ``bench accuracy --out DIR`` writes, when it sits next to the records."""
    import os

    side = os.path.join(os.path.dirname(path) or ".", "accuracy_summary.json")
    if os.path.exists(side):
        m = _load(side)
        return m.get("meta") if isinstance(m, dict) else None
    return None


def main(args) -> int:
    acc, stab, spd = getattr(args, "accuracy", None), getattr(args, "stability", None), getattr(args, "speed", None)
    if not (acc or stab or spd):
        print("error: bench report needs --accuracy, --stability and/or --speed JSON files")
        return 2
    try:
        tables = tables_from(acc, stab, spd)
        if getattr(args, "readme", None):
            write_readme(args.readme, tables)
            print(f"wrote {', '.join(tables)} table(s) into {args.readme}")
        else:
            for name, body in tables.items():
                print(f"{markers(name)[0]}\n{body}\n{markers(name)[1]}\n")
    except (ValueError, KeyError) as e:
        print(f"error: {e}")
        return 2
    return 0

