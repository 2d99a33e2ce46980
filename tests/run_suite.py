"""Run the test suite one file per process (isolates XLA state between modules).

Usage: python tests/run_suite.py [pytest args...]. Exit status is non-zero if any file fails.
"""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

here = Path(__file__).resolve().parent
files = sorted(here.glob("test_*.py"))
totals = {"passed": 0, "failed": 0, "skipped": 0, "xfailed": 0, "errors": 0}
bad = []
for f in files:
    proc = subprocess.run([sys.executable, "-m", "pytest", "-q", str(f), *sys.argv[1:]], capture_output=True, text=True)
    tail = proc.stdout.strip().splitlines()[-1] if proc.stdout.strip() else ""
    print(f"{f.name}: {tail}", flush=True)
    for n, k in re.findall(r"(\d+) (passed|failed|skipped|xfailed|errors?)", tail):
        totals["errors" if k.startswith("error") else k] += int(n)
    if proc.returncode not in (0,):
        bad.append(f.name)
        print(proc.stdout[-4000:], proc.stderr[-2000:], sep="\n")
print(f"{totals['passed']} passed, {totals['failed'] + totals['errors']} failed, {totals['skipped']} skipped")
sys.exit(1 if bad else 0)
