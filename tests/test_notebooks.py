"""The notebooks in notebooks/ run from top to bottom at their small size, and are committed
without outputs.

Each notebook is executed with nbclient in a fresh kernel (the ``python3`` kernel, pinned to
this interpreter), two notebooks at a time, with ``JAXPAINT_NOTEBOOK_SMALL=1`` (tiny sizes) and ``MPLBACKEND=Agg``, in
the notebooks/ folder as working directory. A cell that raises fails the test and the error
names the cell. The suite runs this file in its own pytest process (tests/run_suite.py).
"""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import pytest

nbformat = pytest.importorskip("nbformat", reason="install the test extra: pip install -e '.[test]'")
nbclient = pytest.importorskip("nbclient", reason="install the test extra: pip install -e '.[test]'")

REPO = Path(__file__).resolve().parents[1]
NOTEBOOKS = REPO / "notebooks"
# the notebooks issue 7 asks for: a missing one fails its test rather than being silently skipped
EXPECTED = ("01_quickstart.ipynb", "02_fit_a_real_stroke.ipynb", "03_explore_parameters.ipynb",
            "04_accuracy_and_speed.ipynb")
ALL = sorted(set(EXPECTED) | {p.name for p in NOTEBOOKS.glob("*.ipynb")})
CELL_TIMEOUT_S = 600


@pytest.fixture(scope="module")
def kernel_env(tmp_path_factory):
    """A ``python3`` kernelspec pointing at this interpreter, first on JUPYTER_PATH, so the
    notebooks run in the environment under test (not a user-wide or system kernel)."""
    root = tmp_path_factory.mktemp("jupyter")
    spec = root / "kernels" / "python3"
    spec.mkdir(parents=True)
    (spec / "kernel.json").write_text(json.dumps({
        "argv": [sys.executable, "-m", "ipykernel_launcher", "-f", "{connection_file}"],
        "display_name": f"Python 3 ({sys.executable})", "language": "python"}))
    saved = {k: os.environ.get(k) for k in ("JUPYTER_PATH", "JAXPAINT_NOTEBOOK_SMALL", "MPLBACKEND")}
    os.environ["JUPYTER_PATH"] = os.pathsep.join([str(root)] + ([saved["JUPYTER_PATH"]] if saved["JUPYTER_PATH"] else []))
    os.environ["JAXPAINT_NOTEBOOK_SMALL"] = "1"
    os.environ["MPLBACKEND"] = "Agg"
    from jupyter_client.kernelspec import KernelSpecManager

    resolved = KernelSpecManager().get_kernel_spec("python3")
    assert resolved.argv[0] == sys.executable, f"kernel python3 resolves to {resolved.argv} in {resolved.resource_dir}"
    yield
    for k, v in saved.items():
        if v is None:
            os.environ.pop(k, None)
        else:
            os.environ[k] = v


# executes one notebook (argv: notebook, output notebook, error file) in its own process, so that
# notebooks can run side by side and each kernel's XLA state dies with it
RUNNER = r"""
import sys, time, nbformat, nbclient
from nbclient.exceptions import CellExecutionError
src, dst, err, cwd, python = sys.argv[1:6]
nb = nbformat.read(src, as_version=4)
# a last cell checks that the kernel is the interpreter under test and saw the small-size switch
nb.cells.append(nbformat.v4.new_code_cell(
    "import os as _os, sys as _sys\n"
    f"assert _sys.executable == {python!r}, _sys.executable\n"
    "assert SMALL and _os.environ['MPLBACKEND'] == 'Agg'\n"
    f"assert _os.path.samefile(_os.getcwd(), {cwd!r}), _os.getcwd()"))
t = time.perf_counter()
try:
    nbclient.NotebookClient(nb, kernel_name="python3", timeout=int(sys.argv[6]),
                            resources={"metadata": {"path": cwd}}).execute()
except CellExecutionError as e:  # its message has the cell's source and the traceback
    open(err, "w").write(str(e))
except Exception as e:
    open(err, "w").write(f"{type(e).__name__}: {e}")
nb.metadata["wall_s"] = time.perf_counter() - t
nbformat.write(nb, dst)
"""


@pytest.fixture(scope="module")
def executed(kernel_env, tmp_path_factory, request):
    """Start every notebook at once, ``WORKERS`` at a time (default 2: compilation is mostly
    single-threaded, so two kernels keep two cores busy); each test waits for its own."""
    out = tmp_path_factory.mktemp("executed")
    workers = int(os.environ.get("JAXPAINT_NOTEBOOK_WORKERS", min(2, os.cpu_count() or 1)))

    def run(path: Path):
        dst, err = out / path.name, out / (path.stem + ".error.txt")
        proc = subprocess.run([sys.executable, "-c", RUNNER, str(path), str(dst), str(err), str(NOTEBOOKS),
                               sys.executable, str(CELL_TIMEOUT_S)], capture_output=True, text=True)
        return proc, dst, err

    pool = ThreadPoolExecutor(max_workers=max(1, workers))
    # only the notebooks this session's selected tests ask for (``-k 02`` runs one)
    wanted = {item.callspec.params["name"] for item in request.session.items
              if getattr(item, "originalname", "") == "test_notebook_runs"}
    futures = {name: pool.submit(run, NOTEBOOKS / name) for name in ALL
               if name in wanted and (NOTEBOOKS / name).is_file()}
    yield futures
    pool.shutdown(wait=True, cancel_futures=True)


def _result(executed, name: str):
    path = NOTEBOOKS / name
    assert path.is_file(), f"notebooks/{name} is missing"
    proc, dst, err = executed[name].result()
    if err.exists():
        pytest.fail(f"{name}: a cell raised:\n{err.read_text()[-6000:]}", pytrace=False)
    assert proc.returncode == 0 and dst.exists(), f"{name}: the runner failed:\n{proc.stderr[-4000:]}"
    nb = nbformat.read(dst, as_version=4)
    print(f"{name}: {nb.metadata['wall_s']:.1f} s")
    return nb


def _images(cell) -> int:
    return sum(1 for o in cell.get("outputs", []) if o.get("output_type") in ("display_data", "execute_result")
               and any(k.startswith("image/") for k in o.get("data", {})))


@pytest.mark.parametrize("name", ALL)
def test_notebook_runs(name, executed):
    nb = _result(executed, name)
    code = [c for c in nb.cells if c.cell_type == "code"]
    for c in code:
        errors = [o for o in c.outputs if o.get("output_type") == "error"]
        assert not errors, f"{name}: cell raised {errors[0].get('ename')}: {errors[0].get('evalue')}"
    # a figure that silently fails to display (e.g. a library switched matplotlib's backend) is a failure too
    for c in code:
        if re.search(r"^\s*(show\(fig\)|display\(Image)", c.source, re.M):
            assert _images(c) > 0, f"{name}: this cell draws a figure but displayed no image:\n{c.source[:300]}"
    assert sum(_images(c) for c in code) >= 2, f"{name}: fewer than two figures shown"


@pytest.mark.parametrize("name", ALL)
def test_notebook_is_committed_without_outputs(name):
    path = NOTEBOOKS / name
    assert path.is_file(), f"notebooks/{name} is missing"
    nb = nbformat.read(path, as_version=4)
    nbformat.validate(nb)
    code = [c for c in nb.cells if c.cell_type == "code"]
    assert code, f"{name} has no code cells"
    for i, c in enumerate(nb.cells):
        if c.cell_type != "code":
            continue
        assert c.get("outputs") == [], f"{name}: cell {i} has stored outputs (clear them before committing)"
        assert c.get("execution_count") is None, f"{name}: cell {i} has an execution count"
    # every notebook has the size switch the suite relies on, near the top
    first = "\n".join(c.source for c in code[:2])
    assert 'SMALL = os.environ.get("JAXPAINT_NOTEBOOK_SMALL", "0") == "1"' in first, f"{name}: no SMALL switch at the top"
    assert any(c.cell_type == "markdown" for c in nb.cells), f"{name}: no markdown explaining it"
