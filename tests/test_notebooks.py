"""The paper-reproduction notebooks: they execute (quick mode), stored with outputs.

Each notebook runs in a fresh ``python3`` kernel of this interpreter (ipykernel ships
that kernelspec inside the venv) with ``JAXCOH_NOTEBOOK_QUICK=1``; any cell error fails
the test. The stored copies must carry the figures of a full (not quick) run.
"""

import base64
import sys
from pathlib import Path

import jax
import pytest

nbformat = pytest.importorskip("nbformat")
nbclient = pytest.importorskip("nbclient")

ROOT = Path(__file__).resolve().parent.parent
NB_DIR = ROOT / "notebooks"
sys.path.insert(0, str(NB_DIR))
import build  # noqa: E402

NAMES = sorted(build.NOTEBOOKS.items())
# What a quick run must print besides reaching its end (03: the calibration recovers
# the known truth within its 95 % intervals and reports the A-D_c ridge).
EXPECT = {"03": ("truth inside the 95 % intervals: True",
                 "not determined by these data",
                 "only kappa = A/D_c^2 enters the collision model")}


def _kernel_ok():
    from jupyter_client.kernelspec import KernelSpecManager, NoSuchKernel
    try:
        spec = KernelSpecManager().get_kernel_spec("python3")
    except NoSuchKernel:
        return False
    return spec is not None


def _streams(nb):
    return "".join(o.get("text", "") for c in nb.cells if c.cell_type == "code"
                   for o in c.get("outputs", []) if o.output_type == "stream")


def _pngs(nb):
    return [o["data"]["image/png"] for c in nb.cells if c.cell_type == "code"
            for o in c.get("outputs", []) if "image/png" in o.get("data", {})]


@pytest.mark.parametrize("key,name", NAMES)
def test_notebook_executes_quick(key, name, monkeypatch):
    if not _kernel_ok():
        pytest.fail("no 'python3' kernelspec visible from this interpreter")
    monkeypatch.setenv("JAXCOH_NOTEBOOK_QUICK", "1")
    # the suite's own compilation cache (conftest; JAXCOH_TEST_JAX_CACHE moves it)
    monkeypatch.setenv("JAXCOH_JAX_CACHE", str(jax.config.jax_compilation_cache_dir))
    monkeypatch.setenv("MPLBACKEND", "module://matplotlib_inline.backend_inline")
    nb = build.make(key)
    # the kernel must be this interpreter's (the venv's) python
    client = nbclient.NotebookClient(nb, timeout=600, kernel_name="python3",
                                     resources={"metadata": {"path": str(NB_DIR)}})
    client.execute()  # raises CellExecutionError on any failing cell
    assert not [o for c in nb.cells if c.cell_type == "code" for o in c.outputs
                if o.output_type == "error"]
    assert _pngs(nb), f"{name}: no figure produced"
    text = _streams(nb)
    assert "notebook wall time" in text, f"{name}: did not reach its end"
    for phrase in EXPECT.get(key, ()):
        assert phrase in text, f"{name}: output lacks {phrase!r}"


@pytest.mark.parametrize("key,name", NAMES)
def test_stored_notebook_has_full_outputs(key, name):
    path = NB_DIR / f"{name}.ipynb"
    assert path.exists(), f"{path} missing: run notebooks/build.py"
    assert path.stat().st_size < 2.5e6, f"{path} is {path.stat().st_size / 1e6:.1f} MB"
    nb = nbformat.read(path, as_version=4)
    fresh = build.make(key)
    assert [c.source for c in nb.cells] == [c.source for c in fresh.cells], (
        f"{name}: stored cells differ from nb{key}_cells.py; rerun notebooks/build.py")
    pngs = _pngs(nb)
    assert pngs, f"{name}: stored without figures"
    assert all(base64.b64decode(p)[:8] == b"\x89PNG\r\n\x1a\n" for p in pngs)
    text = _streams(nb)
    assert "QUICK = False" in text, f"{name}: stored from a quick run"
    assert not [o for c in nb.cells if c.cell_type == "code"
                for o in c.get("outputs", []) if o.output_type == "error"], (
        f"{name}: stored with an error")
