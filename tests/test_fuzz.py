"""Fuzz of case files and particle states (issue 15, item 5).

* Invalid case files (one field of a small valid case made wrong: a value out of
  range, NaN or inf, a wrong type, a vector of the wrong length, an unknown field)
  end in one readable ``jaxcoh: error:`` line naming the field, and exit status 2,
  through the CLI entry function in-process (and a few subprocess runs).
* Valid random particle states (placements, sizes, speeds) run a few steps of one
  compiled configuration without leaving the box, without NaN, and without an overlap
  that the step does not report.
"""

import json
import math
import subprocess
import sys

import numpy as np
import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

import jaxcoh as jc
from jaxcoh import cli, initial, scenarios
from tests._util import compiled_rollout

NAN, INF = math.nan, math.inf


def toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, float):
        if math.isnan(v):
            return "nan"
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        return repr(v)
    if isinstance(v, int):
        return str(v)
    return "[" + ", ".join(toml_value(x) for x in v) + "]"


def toml(case: dict) -> str:
    out = []
    for section, fields in case.items():
        out.append(f"[{section}]")
        out += [f"{k} = {toml_value(v)}" for k, v in fields.items()]
    return "\n".join(out) + "\n"


@st.composite
def valid_cases(draw):
    """A small valid case (2-D or 3-D, a few particles)."""
    dim = draw(st.sampled_from([2, 3]))
    box = draw(st.lists(st.floats(2e-4, 2e-3), min_size=dim, max_size=dim))
    return {
        "case": {"dim": dim, "seed": draw(st.integers(0, 2**31 - 1))},
        "box": {"size": box},
        "time": {"dt": draw(st.floats(1e-6, 1e-3)), "duration": 1e-3},
        "particles": {"n": draw(st.integers(1, 12)),
                      "diameter": draw(st.floats(1e-6, 1e-5)),
                      "placement": draw(st.sampled_from(["lattice", "random"])),
                      "velocity_rms": draw(st.floats(0.0, 0.1))},
        "params": {"restitution": draw(st.floats(0.0, 1.0))},
    }


#: (section, field, wrong values); a value may depend on dim (callables).
BAD = [
    ("time", "dt", [-1e-4, 0.0, NAN, INF, "fast", True]),
    ("time", "duration", [-1.0, NAN]),
    ("time", "record_every", [0, 2.5, "ten"]),
    ("case", "dim", [1, 4, "2", 2.0]),
    ("case", "seed", [-1, 1.5]),
    ("box", "size", [lambda d: [1e-3] * (d + 1), lambda d: [1e-3] * (d - 1),
                     lambda d: [-1e-3] * d, lambda d: [NAN] * d, lambda d: ["a"] * d,
                     1e-3]),
    ("particles", "n", [0, -3, 2.5, "ten"]),
    ("particles", "diameter", [0.0, -1e-6, INF, NAN]),
    ("particles", "sigma_g", [0.5, NAN]),
    ("particles", "velocity_mean", [lambda d: [0.0] * (d + 1), lambda d: [INF] * d]),
    ("particles", "velocity_rms", [-0.1, NAN]),
    ("particles", "region_lo", [lambda d: [1.5] * d, lambda d: [0.0] * (d + 1)]),
    ("particles", "placement", ["grid", 1]),
    ("params", "restitution", [1.5, -0.1, NAN, "high"]),
    ("params", "poisson_ratio", [0.5, -1.0]),
    ("params", "hamaker", [-1e-19, INF]),
    ("params", "gravity", [lambda d: [0.0] * (d + 1), lambda d: [NAN] * d]),
    ("params", "preset", ["steel"]),
    ("model", "drag", ["stoke", 3]),
    ("model", "merge", ["yes", 1]),
    ("model", "n_rounds", [0, -2]),
    ("flow", "kind", ["vortex"]),
]


@st.composite
def invalid_cases(draw):
    """A valid case with one field made wrong; returns (case, the field's name)."""
    case = draw(valid_cases())
    dim = case["case"]["dim"]
    if draw(st.integers(0, 9)) == 0:  # an unknown field or section
        name = draw(st.text("abcdefghijklmnopqrstuvwxyz_", min_size=3, max_size=12))
        section = draw(st.sampled_from(["time", "particles", "params", "model", "box"]))
        assume(name not in scenarios.SCHEMA[section])
        case.setdefault(section, {})[name] = 1.0
        return case, name
    section, field, values = draw(st.sampled_from(BAD))
    v = draw(st.sampled_from(values))
    v = v(dim) if callable(v) else v
    case.setdefault(section, {})[field] = v
    return case, field


def _one_line(err: str) -> str:
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith("jaxcoh: error: ") and "Traceback" not in err
    return lines[0]


@settings(max_examples=40, deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(bad=invalid_cases())
def test_invalid_case_files_give_one_line_and_status_2(tmp_path, capsys, bad):
    case, field = bad
    path = tmp_path / "case.toml"
    path.write_text(toml(case))
    status = cli.main(["run", str(path), "--out", str(tmp_path / "o"), "--quiet"])
    line = _one_line(capsys.readouterr().err)
    assert status == 2
    assert field in line, (field, line)
    assert not (tmp_path / "o" / "run.npz").exists()


@settings(max_examples=30, deadline=None)
@given(case=valid_cases())
def test_valid_case_files_prepare_or_say_why(case):
    """A valid case is prepared without JAX (or refused with a ConfigError naming the
    particles that do not fit); what it prepares init_state accepts."""
    c = scenarios.load_case(case)
    try:
        host = scenarios.prepare(c)
    except jc.ConfigError as err:
        assert "fit" in str(err) or "free spot" in str(err), err
        return
    parts = host["particles"]
    n = case["particles"]["n"]
    assert parts["position"].shape == (n, case["case"]["dim"])
    assert not initial.outside_box(parts["position"], parts["radius"],
                                   host["config"].box).any()
    state = jc.init_state(host["config"], scenarios.make_params(c), parts["position"],
                          parts["radius"], velocity=parts["velocity"])
    assert int(state.n_alive) == n


@pytest.mark.parametrize("text, field", [
    ("[time]\ndt = nan\n", "dt"),
    ("[case]\ndim = 2\n[box]\nsize = [1e-3, 1e-3, 1e-3]\n", "size"),
])
def test_invalid_case_subprocess(tmp_path, text, field):
    path = tmp_path / "case.toml"
    path.write_text(text)
    proc = subprocess.run([sys.executable, "-m", "jaxcoh.cli", "run", str(path)],
                          capture_output=True, text=True, timeout=300, cwd=tmp_path)
    assert proc.returncode == 2
    assert field in _one_line(proc.stderr)


# --------------------------------------------------------------------------- states
#: One configuration for every example (the step compiles once): up to 6 spheres in
#: a 2-D box of 200 um, TiO2 in air, cohesion and merging on.
CONFIG = jc.Config(dim=2, box=(2e-4, 2e-4), dt=2e-5, capacity=6)
PARAMS = jc.Params.tio2(2)
STEPS = 5


@settings(max_examples=25, deadline=None)
@given(n=st.integers(1, 6),
       diameter=st.floats(2e-6, 2e-5),
       sigma_g=st.floats(1.0, 1.6),
       speed=st.floats(0.0, 1.0),
       method=st.sampled_from(["lattice", "random"]),
       seed=st.integers(0, 2**31 - 1))
def test_valid_states_run_without_leaving_the_box_nan_or_silent_overlap(
        n, diameter, sigma_g, speed, method, seed):
    rng = np.random.default_rng(seed)
    r = initial.lognormal(n, diameter, sigma_g, rng, d_max=2 * diameter)
    try:
        pos = initial.place(r, CONFIG.box, rng, method)
    except jc.ConfigError:
        assume(False)
    vel = initial.velocities(n, 2, rms=speed, rng=rng)
    state = jc.init_state(CONFIG, PARAMS, pos, r, velocity=vel)
    nbrs = jc.allocate(CONFIG, state)
    run = compiled_rollout(CONFIG, STEPS)
    out, totals, _ = run(PARAMS, state, nbrs)
    status = jc.Status(int(totals.status))
    assert not status & (jc.Status.NONFINITE | jc.Status.OUTSIDE_BOX), status
    alive = np.asarray(out.alive)
    x = np.asarray(out.position)[alive]
    rad = np.asarray(out.radius)[alive]
    assert np.all(np.isfinite(x)) and np.all(np.isfinite(np.asarray(out.velocity)))
    # mass is conserved (merges included)
    assert float(np.sum(np.asarray(out.mass)[alive])) == pytest.approx(
        float(np.sum(np.asarray(state.mass)[:n])), rel=1e-12)
    tol = CONFIG.overlap_tolerance
    reported = int(totals.overlaps) > 0
    inside = np.all(x - rad[:, None] >= -tol * rad[:, None]) and np.all(
        x + rad[:, None] <= np.asarray(CONFIG.box) + tol * rad[:, None])
    assert inside or reported, (x, rad)
    if len(rad) > 1:
        d = np.linalg.norm(x[:, None] - x[None], axis=-1)
        gap = d - rad[:, None] - rad[None]
        np.fill_diagonal(gap, np.inf)
        rel = gap / (rad[:, None] + rad[None])
        assert rel.min() >= -tol or reported, rel.min()
