"""The bit-exact claims also hold at XLA's default optimisation level (users' level).

conftest compiles the suite at ``--xla_backend_optimization_level=0`` (faster
compiles, the same IEEE arithmetic), so a claim that two runs agree bit for bit is
otherwise never tried with the optimisations (fusion, reordering of independent
operations) that a user's ``jaxcoh run`` gets. This test reruns those tests in one
pytest subprocess with the flag removed (``JAXCOH_TEST_XLA_DEFAULT=1`` tells
conftest to keep the default; it fails there if a level is still set) and the
persistent compilation cache passed on (its keys include the XLA flags, so the two
levels never share an executable).
"""

import os
import pathlib
import subprocess
import sys
import xml.etree.ElementTree as ET

import jax

ROOT = pathlib.Path(__file__).resolve().parent.parent

#: resume == uninterrupted run, reloaded == original, same seed == same result,
#: (4A, 2 D_c) == (A, D_c) (PHYSICS.md 10.13), jit == no-jit, vmap == loop.
CLAIMS = (
    "tests/test_io.py::test_checkpoint_resume_is_bit_identical",
    "tests/test_io.py::test_reloaded_run_continues_like_the_original",
    "tests/test_io.py::test_same_seed_same_result_other_seed_differs",
    "tests/test_agglomerate.py::test_a_dc_invariance_of_trajectories",
    "tests/test_step.py::test_jit_equals_no_jit",
    "tests/test_step.py::test_vmap_over_params_equals_loop_and_no_recompile",
)


def test_bit_exact_claims_hold_at_the_default_xla_level(tmp_path):
    env = dict(os.environ)
    flags = [f for f in env.get("XLA_FLAGS", "").split()
             if "xla_backend_optimization_level" not in f]
    env["XLA_FLAGS"] = " ".join(flags)
    env["JAXCOH_TEST_XLA_DEFAULT"] = "1"
    env["JAXCOH_TEST_JAX_CACHE"] = str(jax.config.jax_compilation_cache_dir)
    junit = tmp_path / "claims.xml"
    proc = subprocess.run(
        [sys.executable, "-m", "pytest", "-q", "-p", "no:xdist", "-p", "no:cacheprovider",
         f"--junitxml={junit}", *CLAIMS],
        cwd=ROOT, env=env, capture_output=True, text=True, timeout=1200)
    assert proc.returncode == 0, proc.stdout[-6000:] + proc.stderr[-2000:]
    # Every claim ran and passed (none deselected, skipped or xfailed on the way).
    cases = ET.parse(junit).getroot().iter("testcase")
    ran = {f"{c.get('classname').replace('.', '/')}.py::{c.get('name')}": c for c in cases}
    assert set(ran) == set(CLAIMS), sorted(ran)
    for name, case in ran.items():
        assert not list(case), (name, [child.tag for child in case])
