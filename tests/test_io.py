"""Round trips: npz + JSON, VTK (read back with xml.etree), extended XYZ (read as
text); checkpoint-resume bit-identity; same seed, same result."""

import dataclasses
import json
import time
import xml.etree.ElementTree as ET

import numpy as np
import pytest

import jaxcoh as jc
from jaxcoh import io, scenarios, simulate

SMALL = {
    "case": {"name": "small", "seed": 7},
    "box": {"size": [2e-4, 2e-4]},
    "time": {"dt": 1e-4, "duration": 4e-3, "record_every": 5, "chunk_steps": 10},
    "particles": {"n": 6, "size": "lognormal", "diameter": 1e-5, "sigma_g": 1.3,
                  "velocity_rms": 0.05},
    "params": {"fluid_velocity": [0.001, 0.0]},
}


@pytest.fixture(scope="module")
def small():
    case = scenarios.load_case(SMALL)
    config, params, state = scenarios.build(case)
    runner = simulate.Runner(config, 10, 5)
    return case, config, params, state, runner


@pytest.fixture(scope="module")
def saved(small, tmp_path_factory):
    case, config, params, state, runner = small
    res = simulate.run(config, params, state, case.n_steps, chunk_steps=10,
                       record_every=5, runner=runner)
    out = tmp_path_factory.mktemp("run")
    io.save_run(out, res, config, params, case=case)
    return res, out


def test_npz_round_trip_is_exact(small, saved):
    case, config, params, _, _ = small
    res, out = saved
    data = io.load_run(out)
    # Every Config field and every Params field (values and dtypes) comes back.
    assert config.flow is None  # a uniform current: nothing to rebuild
    for f in dataclasses.fields(jc.Config):
        assert getattr(data.config, f.name) == getattr(config, f.name), f.name
    assert data.config == config
    for f in dataclasses.fields(jc.Params):
        a, b = np.asarray(getattr(data.params, f.name)), np.asarray(getattr(params, f.name))
        assert a.dtype == b.dtype and np.array_equal(a, b), f.name
    for name in res.frames:
        assert np.array_equal(data.frames[name], res.frames[name]), name
        assert data.frames[name].dtype == res.frames[name].dtype
    for f in ("position", "velocity", "spin", "radius", "mass", "alive", "n_primary",
              "time", "key"):
        assert np.array_equal(np.asarray(getattr(data.state, f)),
                              np.asarray(getattr(res.state, f))), f
    meta = json.loads((out / "run.json").read_text())
    assert set(meta["versions"]) >= {"jaxcoh", "jax", "jax-md"}
    assert meta["versions"]["jax"] and meta["versions"]["jax-md"]
    assert meta["seed"] == 7 and meta["config"]["dt"] == config.dt
    assert meta["params"]["restitution"] == float(params.restitution)
    assert meta["case"]["particles"]["n"] == 6
    assert meta["totals"]["pair_collisions"] == int(res.totals.pair_collisions)


def test_reloaded_run_continues_like_the_original(small, saved):
    """The reloaded config/params/state, through a runner built from the reloaded
    config, drive the same next chunk bit for bit (a load that lost drag, cohesion or
    any setting would run a different step)."""
    _, config, params, _, runner = small
    res, out = saved
    data = io.load_run(out)
    a = runner.chunk(params, res.state, jc.allocate(config, res.state))[0]
    reloaded = simulate.Runner(data.config, runner.chunk_steps, runner.record_every)
    b = reloaded.chunk(data.params, data.state, jc.allocate(data.config, data.state))[0]
    for f in ("position", "velocity", "spin", "radius", "mass", "alive", "time"):
        assert np.array_equal(np.asarray(getattr(a, f)), np.asarray(getattr(b, f))), f
    # The chunk really moved the bodies (drag and flight), so the comparison bites.
    assert not np.array_equal(np.asarray(a.velocity), np.asarray(res.state.velocity))


def test_vtk_export_reads_back(saved, tmp_path):
    res, out = saved
    pvd = io.export_vtk(out, tmp_path / "vtk")
    coll = ET.parse(pvd).getroot()
    assert coll.get("type") == "Collection"
    sets = coll.find("Collection").findall("DataSet")
    assert len(sets) == len(res.frames["time"])
    for k, ds in enumerate(sets):
        assert float(ds.get("timestep")) == res.frames["time"][k]
        piece = ET.parse(tmp_path / "vtk" / ds.get("file")).getroot().find(
            "PolyData/Piece")
        alive = res.frames["alive"][k]
        n = int(alive.sum())
        assert int(piece.get("NumberOfPoints")) == n == int(piece.get("NumberOfVerts"))
        pts = np.array(piece.find("Points/DataArray").text.split(), float).reshape(n, 3)
        arrays = {a.get("Name"): a for a in piece.find("PointData")}
        rad = np.array(arrays["radius"].text.split(), float)
        vel = np.array(arrays["velocity"].text.split(), float).reshape(n, 3)
        assert arrays["velocity"].get("NumberOfComponents") == "3"
        assert np.array_equal(pts[:, :2], res.frames["position"][k][alive])
        assert np.all(pts[:, 2] == 0)
        assert np.array_equal(rad, res.frames["radius"][k][alive])
        assert np.array_equal(vel[:, :2], res.frames["velocity"][k][alive])


def test_xyz_export_reads_back(saved, tmp_path):
    res, out = saved
    path = io.export_xyz(out, tmp_path / "run.xyz")
    lines = path.read_text().splitlines()
    k = i = 0
    while i < len(lines):
        n = int(lines[i])
        header = lines[i + 1]
        assert "Properties=species:S:1:pos:R:3:radius:R:1:velo:R:3" in header
        assert 'Lattice="' in header and 'pbc="F F F"' in header
        t = float(header.split("Time=")[1].split()[0])
        assert t == res.frames["time"][k]
        rows = [line.split() for line in lines[i + 2:i + 2 + n]]
        alive = res.frames["alive"][k]
        assert n == int(alive.sum())
        pos = np.array([[float(v) for v in r[1:4]] for r in rows])
        rad = np.array([float(r[4]) for r in rows])
        vel = np.array([[float(v) for v in r[5:8]] for r in rows])
        assert np.array_equal(pos[:, :2], res.frames["position"][k][alive])
        assert np.array_equal(rad, res.frames["radius"][k][alive])
        assert np.array_equal(vel[:, :2], res.frames["velocity"][k][alive])
        assert all(r[0] == "TiO2" for r in rows)
        i += n + 2
        k += 1
    assert k == len(res.frames["time"])


def test_checkpoint_resume_is_bit_identical(small, tmp_path):
    case, config, params, state, runner = small
    ck = tmp_path / "ck.npz"
    n = 40
    full = simulate.run(config, params, state, n, chunk_steps=10, record_every=5,
                        runner=runner, checkpoint_every=2, checkpoint_path=ck)
    assert ck.exists()  # written after chunk 2 of 4 (the "interruption" point)
    with np.load(ck) as z:
        assert json.loads(str(z["meta"]))["chunk"] == 2
    resumed = simulate.run(config, params, state, n, chunk_steps=10, record_every=5,
                           runner=runner, checkpoint_path=ck, resume=True)
    for f in ("position", "velocity", "spin", "radius", "mass", "alive", "time"):
        assert np.array_equal(np.asarray(getattr(full.state, f)),
                              np.asarray(getattr(resumed.state, f))), f
    assert set(full.frames) == set(resumed.frames)
    for key in full.frames:
        assert np.array_equal(full.frames[key], resumed.frames[key]), key
    for name in ("pair_collisions", "wall_collisions", "merges", "cohesive_impulse"):
        assert np.array_equal(np.asarray(getattr(full.totals, name)),
                              np.asarray(getattr(resumed.totals, name)))
    assert int(full.totals.wall_collisions) > 0  # something happened


def test_same_seed_same_result_other_seed_differs(small):
    case, config, params, state, runner = small
    a = simulate.run(config, params, state, 20, chunk_steps=10, record_every=5,
                     runner=runner)
    _, _, state_b = scenarios.build(case)
    b = simulate.run(config, params, state_b, 20, chunk_steps=10, record_every=5,
                     runner=runner)
    assert np.array_equal(np.asarray(a.state.position), np.asarray(b.state.position))
    other = case.override(case={"seed": 8})
    _, _, state_c = scenarios.build(other)
    assert not np.array_equal(np.asarray(state_b.position),
                              np.asarray(state_c.position))


def test_progress_reports_steps_time_rate_eta(small):
    case, config, params, state, runner = small
    seen, when = [], []

    def note(p):
        when.append(time.perf_counter())
        seen.append(p)

    simulate.run(config, params, state, 30, chunk_steps=10, record_every=5,
                 runner=runner, progress=note)
    assert [p["steps"] for p in seen] == [10, 20, 30]
    assert seen[-1]["eta"] == 0 and seen[0]["rate"] > 0
    assert seen[-1]["time"] == pytest.approx(30 * config.dt)
    # After the first chunk (which compiles) the rate is the run's own: the later
    # chunks' steps over their wall time, not over the time since the start.
    assert seen[2]["rate"] == pytest.approx(20 / (when[2] - when[0]), rel=0.1)
    assert seen[1]["eta"] == pytest.approx(10 / seen[1]["rate"])
    import io as _io

    buf = _io.StringIO()
    show = simulate.print_progress(buf, min_interval=0)
    for p in seen:
        show(p)
    assert "step 30/30" in buf.getvalue() and "ETA" in buf.getvalue()


def test_run_from_previous_run(saved, tmp_path):
    """placement = 'file' continues from a saved run's final bodies."""
    res, out = saved
    case = scenarios.load_case({**SMALL, "particles": {"placement": "file",
                                                       "file": str(out)}})
    _, _, state = scenarios.build(case)
    alive = np.asarray(res.state.alive)
    assert int(state.n_alive) == alive.sum()
    assert np.array_equal(np.asarray(state.position)[:alive.sum()],
                          np.asarray(res.state.position)[alive])


def test_load_run_missing_is_config_error(tmp_path):
    with pytest.raises(jc.ConfigError, match="no run"):
        io.load_run(tmp_path)
