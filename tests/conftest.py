"""Test configuration: float64 by default (the library itself never flips x64).

Compilation dominates the suite's time on a 2-core machine, so the tests use XLA's
lowest backend optimisation level (numerics are unchanged: no fast-math) and JAX's
persistent compilation cache, so that identical programs compile once per run. The
few long physics runs whose run time dominates are marked ``runtime_bound`` and
compile at XLA's default level instead. The bit-exact claims are rerun at the default
level by tests/test_xla_default.py, and tests/test_float32.py runs the physics users
rely on with x64 off.
"""

import contextlib
import os
import pathlib

import pytest

os.environ.setdefault("MPLBACKEND", "Agg")
# JAXCOH_TEST_XLA_DEFAULT=1 (tests/test_xla_default.py sets it for the subprocess that
# reruns the bit-exact claims): keep XLA's default optimisation level, as users run.
if os.environ.get("JAXCOH_TEST_XLA_DEFAULT") == "1":
    assert "xla_backend_optimization_level" not in os.environ.get("XLA_FLAGS", ""), (
        "JAXCOH_TEST_XLA_DEFAULT=1 but XLA_FLAGS sets an optimisation level")
elif "xla_backend_optimization_level" not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") +
                               " --xla_backend_optimization_level=0").strip()
# The classic CPU emitters and no YNNPACK reductions, as jaxcoh's own programs use
# (jaxcoh.compiling): also for the steps the tests jit themselves, and for the
# subprocesses (they inherit it).
if "xla_cpu_use_fusion_emitters" not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") +
                               " --xla_cpu_use_fusion_emitters=false").strip()
if "xla_cpu_experimental_ynn_fusion_type" not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") +
                               " --xla_cpu_experimental_ynn_fusion_type=").strip()

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)
_cache = os.environ.get("JAXCOH_TEST_JAX_CACHE") or (
    pathlib.Path(__file__).resolve().parent.parent / ".pytest_cache" / "jax")
jax.config.update("jax_compilation_cache_dir", str(_cache))
jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)


# Longest files first: `make test` hands whole files to two workers (--dist loadfile),
# so starting the heaviest ones first keeps one worker from finishing alone on a long
# file at the end (longest-processing-time-first scheduling). Order from per-test
# timings on this 2-core machine; files not listed keep their order after these.
_HEAVY_FIRST = (
    "test_calibrate.py", "test_step.py", "test_calibrate_gradients.py",
    "test_coagulation.py", "test_agglomerate.py", "test_float32.py", "test_status.py",
    "test_closed_forms.py", "test_notebooks.py", "test_xla_default.py",
    "test_ensemble.py", "test_brownian.py", "test_jkr.py", "test_cli.py",
    "test_compile_once.py", "test_wall_cohesion.py", "test_demo.py", "test_contact.py",
)


@contextlib.contextmanager
def _recording_compiles():
    compiles = []

    def listen(event, duration, **kw):
        if event == "/jax/core/compile/backend_compile_duration":
            compiles.append(duration)

    jax.monitoring.register_event_duration_secs_listener(listen)
    try:
        yield compiles
    finally:
        jax.monitoring.unregister_event_duration_listener(listen)


@pytest.fixture(autouse=True)
def _xla_level_of_runtime_bound_tests(request, monkeypatch):
    """Tests marked ``runtime_bound`` compile through :mod:`jaxcoh.compiling` (its
    ``jit``, ``simulate.run``, ensembles) at XLA's default level (2)."""
    if request.node.get_closest_marker("runtime_bound"):
        from jaxcoh import compiling

        monkeypatch.setitem(compiling.COMPILER_OPTIONS, "xla_backend_optimization_level",
                            2)


@pytest.fixture
def record_compiles():
    """``with record_compiles() as c: ...``: ``c`` lists the XLA compilations inside
    the block (their durations)."""
    return _recording_compiles


_XLA_DEFAULT_TEST = ("tests/test_xla_default.py::"
                     "test_bit_exact_claims_hold_at_the_default_xla_level")


@pytest.hookimpl(trylast=True)  # after -k / -m have deselected theirs
def pytest_collection_modifyitems(session, config, items):
    rank = {name: k for k, name in enumerate(_HEAVY_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))
    # A session that runs tests/test_xla_default.py leaves the bit-exact claims it
    # reruns (its CLAIMS) to it: they run there, at XLA's default level (the one
    # users get), not a second time here at level 0 (~23 s of the suite's worker
    # time). Run alone, or in a session without that test, each runs here as usual.
    if os.environ.get("JAXCOH_TEST_XLA_DEFAULT") == "1":
        return
    if not any(item.nodeid == _XLA_DEFAULT_TEST for item in items):
        return
    from test_xla_default import CLAIMS

    moved = [item for item in items if item.nodeid in CLAIMS]
    if moved:
        config.hook.pytest_deselected(items=moved)
        items[:] = [item for item in items if item.nodeid not in CLAIMS]
