"""``bench speed --profile`` (issue 16, item 4): every part of a step is timed, and the pressure
solver's cost per iteration comes out of fixed-iteration solves."""

from __future__ import annotations

import math

import pytest

import jaxpaint as jp
from jaxpaint.bench.profile import profile_case
from jaxpaint.physics import stages_for


@pytest.fixture(scope="module")
def record():
    scene = jp.make_scene("dam_break", dim=2)
    return scene, profile_case("dam_break_2d", scene, steps=8, reps=2, iterations=(1, 6))


def test_profile_names_every_stage_of_the_step(record):
    scene, rec = record
    names = [r["part"] for r in rec["parts"]]
    assert names[0].startswith("neighbour rebuild") and names[1].startswith("step context")
    assert names[-1] == "integrate + health"
    assert names[2:-1] == [f"stage {s.name} ({s.phase})" for s in stages_for(scene.cfg)]
    for r in rec["parts"]:
        assert r["ms"] > 0 and math.isfinite(r["ms"]), r
        assert r["percent_of_step"] == pytest.approx(100 * r["ms"] / rec["step_ms"])
    assert rec["rebuild_ms_amortised"] == pytest.approx(rec["parts"][0]["ms"] * rec["rebuilds"] / rec["steps"])
    assert rec["sum_of_parts_ms"] == pytest.approx(sum(r["ms"] for r in rec["parts"][1:]) + rec["rebuild_ms_amortised"])


def test_profile_costs_a_pressure_iteration(record):
    _, rec = record
    s = rec["solver"]
    assert s["stage"] == "pressure" and s["fixed_iterations"] == [1, 6]
    # six fixed iterations cost more than one: the slope is the cost of an iteration
    assert s["ms_at_fixed"][1] > s["ms_at_fixed"][0] and s["ms_per_iteration"] > 0
    assert s["ms_per_iteration"] == pytest.approx((s["ms_at_fixed"][1] - s["ms_at_fixed"][0]) / 5)
    assert 1 <= s["iterations_used"] <= s["iterations_max_in_chunk"] <= 10


# ---------------------------------------------------------------- bench speed --trace
def test_trace_puts_the_step_time_on_the_source_lines_of_its_stages():
    """A traced chunk of the 2D dam break: its op time lands on lines of jaxpaint's own files (the
    pressure solve and the step's integration among them), and the lines add up to the total less
    the ops without a frame in the package."""
    from jaxpaint.bench.trace import print_trace, trace_case

    rec = trace_case("dam_break_2d", jp.make_scene("dam_break", dim=2), steps=4)
    assert rec["wall_ms_per_step"] > 0 and rec["op_ms_per_step"] > 0
    lines = dict(rec["by_line"])
    assert all(where.startswith("jaxpaint/") for where in lines)
    files = {where.split(":")[0] for where in lines}
    assert "jaxpaint/physics/pressure.py" in files or "jaxpaint/sph/operators.py" in files, files
    assert "jaxpaint/step.py" in files, files  # the integration and the health record
    assert sum(lines.values()) + rec["unattributed_ms"] == pytest.approx(rec["op_ms_per_step"], rel=1e-6)
    assert sum(dict(rec["by_function"]).values()) == pytest.approx(sum(lines.values()), rel=1e-9)
    assert sum(lines.values()) > 0.5 * rec["op_ms_per_step"]  # most of the step has a source line
    print_trace(rec, top=3)
