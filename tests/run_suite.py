"""Run the test suite one file per process (isolates XLA state between modules).

Usage: python tests/run_suite.py [pytest args...]. Exit status is non-zero if any file fails.

Files run ``JAXPAINT_TEST_JOBS`` at a time (default: the number of CPU cores, at most 4), the
longest first: the suite is dominated by XLA compilation, which is single-threaded, so two
files on two cores take about half the wall time of one after the other. Each file's result
line is printed as it finishes, with its wall time.

The files share one persistent XLA compilation cache, a fresh temporary folder per run (so a
run never sees executables compiled by other code): a computation that several files (or
several jit wrappers in one file) compile identically is compiled once, however short its
compilation (measured on 2 cores, watercolor_drop 2D built and its chunk compiled in a second
process: 11.1 + 8.6 CPU s cold, 3.5 + 1.5 s from the cache with every entry kept, 5.4 + 1.6 s
with JAX's default of keeping only compilations over 1 s). ``JAXPAINT_TEST_CACHE=0`` turns it off.

XLA's CPU code generator is chosen by tests/conftest.py (the legacy fusion emitters: a third
less compilation); each pytest process reads it from there.

Tests marked ``slow`` (whole CLI fits that the suite's faster tests cover piece by piece) are
deselected unless ``JAXPAINT_TEST_SLOW=1`` or the arguments give their own ``-m``.
"""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor, as_completed
from pathlib import Path

here = Path(__file__).resolve().parent
files = sorted(here.glob("test_*.py"))
# start the long ones first, in the order of their wall times in the latest fresh-clone run
# (2169 s in all, 2 files at a time on the 2-core machine; s: test_presets 848, test_shard 590,
# test_fit 327, test_engine 326, test_targets 283, test_film_phase 261, test_notebooks 237; the
# rest shorter).
LONG_FIRST = ["test_presets.py", "test_shard.py", "test_fit.py", "test_engine.py", "test_targets.py",
              "test_film_phase.py", "test_notebooks.py", "test_drying.py"]
files.sort(key=lambda f: (LONG_FIRST.index(f.name) if f.name in LONG_FIRST else len(LONG_FIRST), f.name))
jobs = int(os.environ.get("JAXPAINT_TEST_JOBS", min(os.cpu_count() or 1, 4)))


env = dict(os.environ)
cache_dir = None
if os.environ.get("JAXPAINT_TEST_CACHE", "1") != "0":
    cache_dir = tempfile.mkdtemp(prefix="jaxpaint-xla-cache-")
    env.update(JAX_COMPILATION_CACHE_DIR=cache_dir, JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0",
               JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES="0")


slow = [] if os.environ.get("JAXPAINT_TEST_SLOW") == "1" or "-m" in sys.argv[1:] else ["-m", "not slow"]


def run(f: Path):
    t = time.perf_counter()
    proc = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", str(f), *slow, *sys.argv[1:]],
                          check=False, capture_output=True, text=True, env=env)
    return f, proc, time.perf_counter() - t


totals = {"passed": 0, "failed": 0, "skipped": 0, "xfailed": 0, "errors": 0}
bad = []
start = time.perf_counter()
with ThreadPoolExecutor(max_workers=max(jobs, 1)) as pool:
    for fut in as_completed([pool.submit(run, f) for f in files]):
        f, proc, wall = fut.result()
        tail = proc.stdout.strip().splitlines()[-1] if proc.stdout.strip() else ""
        print(f"{f.name}: {tail} [{wall:.0f} s]", flush=True)
        for n, k in re.findall(r"(\d+) (passed|failed|skipped|xfailed|errors?)", tail):
            totals["errors" if k.startswith("error") else k] += int(n)
        # pytest's 5 ("no tests collected") is a failure for the plain suite, not when -k/-m
        # arguments deselect every test of a file
        if proc.returncode != 0 and not (proc.returncode == 5 and sys.argv[1:]):
            bad.append(f.name)
            print(proc.stdout[-4000:], proc.stderr[-2000:], sep="\n", flush=True)
if cache_dir:
    shutil.rmtree(cache_dir, ignore_errors=True)
print(f"{totals['passed']} passed, {totals['failed'] + totals['errors']} failed, {totals['skipped']} skipped "
      f"in {time.perf_counter() - start:.0f} s ({jobs} at a time)")
sys.exit(1 if bad else 0)
