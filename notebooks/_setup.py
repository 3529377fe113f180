"""The set-up every notebook starts with (import it before anything imports jax).

    from _setup import QUICK, T0, jax, np, plt

* ``QUICK``: ``JAXCOH_NOTEBOOK_QUICK=1`` (``make test``) asks for the reduced-size run;
  printed as ``QUICK = ...`` (the stored copies are checked for ``QUICK = False``);
* XLA at backend optimisation level 0 (compiles several times faster; these are small
  programs), unless ``XLA_FLAGS`` already says otherwise;
* float64 (``jax_enable_x64``) and, with ``JAXCOH_JAX_CACHE=DIR``, the persistent
  compilation cache in DIR (the notebook test points it at ``.pytest_cache/jax``);
* inline figures at 72 dpi, font size 9; ``T0`` is the notebook's start time.

The notebooks are executed with ``notebooks/`` as the working directory, so this module
is importable from them (``notebooks/build.py``, ``tests/test_notebooks.py``).
"""

import os
import time

QUICK = os.environ.get("JAXCOH_NOTEBOOK_QUICK", "0") == "1"
print("QUICK =", QUICK)
if "xla_backend_optimization_level" not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") +
                               " --xla_backend_optimization_level=0").strip()
if "xla_cpu_use_fusion_emitters" not in os.environ.get("XLA_FLAGS", ""):  # jaxcoh.compiling
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") +
                               " --xla_cpu_use_fusion_emitters=false").strip()
if "xla_cpu_experimental_ynn_fusion_type" not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") +
                               " --xla_cpu_experimental_ynn_fusion_type=").strip()

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)
if os.environ.get("JAXCOH_JAX_CACHE"):
    jax.config.update("jax_compilation_cache_dir", os.environ["JAXCOH_JAX_CACHE"])
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

try:  # inside a notebook: figures inline (before the rc settings, which it would reset)
    from IPython import get_ipython
except ImportError:
    get_ipython = None
if get_ipython is not None and get_ipython() is not None:
    get_ipython().run_line_magic("matplotlib", "inline")
plt.rcParams.update({"figure.dpi": 72, "font.size": 9})
T0 = time.perf_counter()

__all__ = ["QUICK", "T0", "jax", "np", "plt"]
