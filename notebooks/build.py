"""Write the notebooks from their cell files and (optionally) execute them.

    .venv/bin/python notebooks/build.py            # write + execute (full size), store outputs
    .venv/bin/python notebooks/build.py --write    # write only (no outputs)
    JAXCOH_NOTEBOOK_QUICK=1 .venv/bin/python notebooks/build.py --only 01

Cells live in ``nbNN_cells.py`` (one string, cells split on ``# %%``; ``# %% md`` marks a
markdown cell) so that they can be reviewed and diffed as code.
"""

import argparse
import importlib.util
import sys
import time
from pathlib import Path

import nbformat

HERE = Path(__file__).resolve().parent
NOTEBOOKS = {"01": "01_paper_hypotheses", "02": "02_ensembles", "03": "03_calibration"}


def cells_of(key):
    spec = importlib.util.spec_from_file_location(f"nb{key}", HERE / f"nb{key}_cells.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    out = []
    for chunk in mod.CELLS.split("# %%")[1:]:
        head, _, body = chunk.partition("\n")
        body = body.strip("\n")
        out.append(nbformat.v4.new_markdown_cell(body) if head.strip() == "md"
                   else nbformat.v4.new_code_cell(body))
    return out


def make(key) -> nbformat.NotebookNode:
    nb = nbformat.v4.new_notebook()
    nb.cells = cells_of(key)
    nb.metadata["kernelspec"] = {"name": "python3", "display_name": "Python 3",
                                 "language": "python"}
    return nb


def execute(nb, timeout=3000):
    from nbclient import NotebookClient
    NotebookClient(nb, timeout=timeout, kernel_name="python3",
                   resources={"metadata": {"path": str(HERE)}}).execute()
    return nb


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--write", action="store_true", help="write without executing")
    ap.add_argument("--only", nargs="*", default=list(NOTEBOOKS))
    args = ap.parse_args(argv)
    for key in args.only:
        nb = make(key)
        t = time.perf_counter()
        if not args.write:
            execute(nb)
        path = HERE / f"{NOTEBOOKS[key]}.ipynb"
        nbformat.write(nb, path)
        print(f"wrote {path} ({path.stat().st_size / 1e6:.2f} MB, "
              f"{time.perf_counter() - t:.0f} s)", flush=True)


if __name__ == "__main__":
    sys.exit(main())
