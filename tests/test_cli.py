"""The ``jaxcoh`` command: bad input -> one line on stderr, status 2, no traceback."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

import jaxcoh as jc
from jaxcoh import cli


def run_main(capsys, *argv):
    status = cli.main(list(argv))
    captured = capsys.readouterr()
    return status, captured.out, captured.err


def write_case(tmp_path, text):
    p = tmp_path / "case.toml"
    p.write_text(text)
    return str(p)


@pytest.mark.parametrize("text, words", [
    ("[params]\nrestitution = 1.5\n", ["restitution = 1.5", "[0, 1]"]),
    ("[params]\nrestitutoin = 0.9\n", ["'restitutoin'", "allowed fields"]),
    ("[time]\ndt = -1.0\n", ["dt = -1.0", "(0, inf)"]),
    ("[box]\nsize = [0.0, 1.0]\n", ["size[0] = 0.0"]),
    ("[box]\nsize = [1.0, 1.0]\n[particles]\nplacement = 'given'\n"
     "positions = [[0.5, 0.5], [0.5, 0.5]]\nradii = [0.1]\n", ["overlap"]),
    ("[box\n", ["invalid TOML"]),
])
def test_bad_case_one_line_status_2(tmp_path, capsys, text, words):
    status, out, err = run_main(capsys, "run", write_case(tmp_path, text), "--out",
                                str(tmp_path / "o"), "--quiet")
    assert status == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("jaxcoh: error: ")
    assert "Traceback" not in err
    for w in words:
        assert w in lines[0], (w, lines[0])


def test_missing_case_file(capsys, tmp_path):
    status, _, err = run_main(capsys, "run", str(tmp_path / "nope.toml"))
    assert status == 2 and "does not exist" in err and len(err.splitlines()) == 1


def test_usage_errors_are_one_line_status_2(capsys):
    for argv in (["frobnicate"], ["export", "somewhere"], ["run"]):
        status, _, err = run_main(capsys, *argv)
        assert status == 2
        assert len(err.strip().splitlines()) == 1 and "jaxcoh: error:" in err


def test_plot_and_export_of_missing_run(capsys, tmp_path):
    status, _, err = run_main(capsys, "plot", str(tmp_path))
    assert status == 2 and "no run" in err
    status, _, err = run_main(capsys, "export", str(tmp_path), "--vtk")
    assert status == 2 and "no run" in err


def test_scenarios_lists_builtin_cases(capsys):
    status, out, _ = run_main(capsys, "scenarios")
    assert status == 0
    for name in ("demo", "hypothesis1", "hypothesis2", "hypothesis3"):
        assert name in out
    assert "collisions from:" in out


TINY = ("[case]\nname = 'tiny'\n[box]\nsize = [1e-3, 1e-3]\n[particles]\nn = 2\n"
        "diameter = 2e-5\n")
TABLE = "# observable = rebound_wall\nimpact_speed [m/s],rebound_speed [m/s]\n0.1,0.08\n"


def calibration_inputs(tmp_path, table=TABLE):
    case = write_case(tmp_path, TINY)
    data = tmp_path / "data.csv"
    data.write_text(table)
    return case, str(data)


def test_calibrate_hook(capsys, tmp_path, monkeypatch):
    import types

    calls = []
    fake = types.ModuleType("jaxcoh.calibrate")
    fake.calibrate_cli = lambda case, data, fit, out: calls.append(
        (case, data, fit, out)) or 0
    monkeypatch.setitem(sys.modules, "jaxcoh.calibrate", fake)
    # `from jaxcoh import calibrate` reads the package attribute once imported.
    monkeypatch.setattr(jc, "calibrate", fake, raising=False)
    case, data = calibration_inputs(tmp_path)
    out = str(tmp_path / "o")
    status, _, _ = run_main(capsys, "calibrate", case, data, "--fit",
                            "e,hamaker,contact_distance", "--out", out)
    assert status == 0
    assert calls == [(case, data, ["e", "hamaker", "contact_distance"], out)]


def test_calibrate_missing_module_is_one_line(capsys, monkeypatch, tmp_path):
    monkeypatch.setitem(sys.modules, "jaxcoh.calibrate", None)  # import fails
    monkeypatch.delattr(jc, "calibrate", raising=False)
    case, data = calibration_inputs(tmp_path)
    status, _, err = run_main(capsys, "calibrate", case, data, "--out",
                              str(tmp_path / "o"))
    assert status == 2 and "calibrat" in err and len(err.strip().splitlines()) == 1


def test_subprocess_bad_input_has_no_traceback(tmp_path):
    case = write_case(tmp_path, "[params]\nhamaker = -1.0\n")
    proc = subprocess.run([sys.executable, "-m", "jaxcoh.cli", "run", case],
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 2
    assert "Traceback" not in proc.stderr
    assert proc.stderr.strip().splitlines() == [
        "jaxcoh: error: " + proc.stderr.split("jaxcoh: error: ")[1].strip()]
    assert "hamaker = -1.0" in proc.stderr


# --------------------------------------------------------------------------- issue 16
def one_error_line(err):
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("jaxcoh: error: "), err
    assert "Traceback" not in err
    return lines[0]


@pytest.mark.parametrize("text, words", [
    # a 2-D case with three box extents (issue 16: it used to run and exit 0)
    ("[case]\ndim = 2\n[box]\nsize = [1e-3, 1e-3, 1e-3]\n",
     ["size = [0.001, 0.001, 0.001]", "3 components", "dim = 2 needs 2"]),
    ("[case]\ndim = 3\n[box]\nsize = [1e-3, 1e-3]\n", ["2 components", "dim = 3"]),
    ("[particles]\nvelocity_mean = [0.0, 0.0, 1.0]\n", ["velocity_mean", "3 comp"]),
    ("[particles]\nregion_lo = [0.1]\n", ["region_lo", "1 components"]),
    ("[params]\ngravity = [0.0, -9.81, 0.0]\n", ["gravity", "3 components"]),
    ("[params]\nfluid_velocity = [1.0]\n", ["fluid_velocity", "1 components"]),
    ("[particles]\nplacement = 'given'\npositions = [[5e-4, 5e-4, 5e-4]]\n"
     "radii = [1e-5]\n", ["positions[0]", "3 components"]),
    ("[particles]\nplacement = 'given'\npositions = [[5e-4, 5e-4]]\nradii = [-1e-5]\n",
     ["radii[0] = -1e-05", "(0, inf)"]),
    ("[particles]\nn = 10\ndiameter = 2e-3\n", ["do not fit", "lattice"]),
    ("[case]\ndim = 4\n", ["dim = 4", "one of 2, 3"]),
])
def test_vectors_against_dim_and_host_checks(tmp_path, capsys, text, words):
    status, _, err = run_main(capsys, "run", write_case(tmp_path, text), "--out",
                              str(tmp_path / "o"), "--quiet")
    line = one_error_line(err)
    assert status == 2
    for w in words:
        assert w in line, (w, line)
    assert not (tmp_path / "o" / "run.npz").exists()


@pytest.mark.parametrize("table, words", [
    (TABLE.replace("0.08", "abc"),
     ["line 3", "column 'rebound_speed'", "'abc' is not a number"]),
    (TABLE.replace("0.1,0.08", "1,abc"), ["'abc' is not a number"]),
    (TABLE.replace("0.1,0.08", "0.1"), ["line 3", "1 values", "2 columns"]),
    (TABLE.replace("0.1,0.08", "0.1,0.08,0.3"), ["3 values"]),
    (TABLE.replace("0.08", "inf"), ["'inf' is not finite"]),
    (TABLE.replace("0.1,", "-0.1,"), ["impact_speed", "'-0.1' must be > 0"]),
    (TABLE.replace("rebound_wall", "bounce"), ["observable = 'bounce'", "rebound_wall"]),
    (TABLE.replace("# observable = rebound_wall\n", ""), ["'# observable = ...'"]),
    (TABLE.replace(" [m/s],rebound", ",rebound"), ["'impact_speed' has no unit"]),
    (TABLE.replace("rebound_speed [m/s]", "rebound_speed [cm/s]"),
     ["rebound_speed is in [cm/s]", "[m/s]"]),
    (TABLE.replace("rebound_speed", "impact_speed"), ["'impact_speed' appears twice"]),
    (TABLE.replace("\n0.1,0.08\n", "\n"), ["no data rows"]),
    (TABLE.replace(",rebound_speed [m/s]", ",rebound_speed [m/s],sigma [m/s]").replace(
        "0.08", "0.08,0.0"), ["column 'sigma'", "'0.0' must be > 0"]),
    ("# radius = -1e-6\n" + TABLE, ["# radius = -1e-06", "> 0 (m)"]),
    ("# starts = 2.5\n" + TABLE, ["# starts = 2.5", "an integer >= 1"]),
    ("# axis = 2\n" + TABLE, ["# axis = 2.0", "[0, 1]", "dim = 2"]),
    ("# particle = 5\n" + TABLE, ["# particle = 5.0", "2 particles"]),
    ("", ["no header line"]),
])
def test_calibration_table_errors_are_one_line(tmp_path, capsys, table, words):
    """Every cell and metadata value of a data table is checked before JAX runs."""
    case, data = calibration_inputs(tmp_path, table)
    status, _, err = run_main(capsys, "calibrate", case, data, "--out",
                              str(tmp_path / "o"))
    line = one_error_line(err)
    assert status == 2
    for w in words:
        assert w in line, (w, line)


@pytest.mark.parametrize("fit, words", [
    ("e,colour", ["'colour' is not a parameter", "restitution"]),
    ("e,restitution", ["names a parameter twice"]),
    ("kappa,hamaker", ["either kappa"]),
    (",", ["name at least one parameter"]),
])
def test_calibration_fit_names(tmp_path, capsys, fit, words):
    case, data = calibration_inputs(tmp_path)
    status, _, err = run_main(capsys, "calibrate", case, data, "--fit", fit)
    line = one_error_line(err)
    assert status == 2 and all(w in line for w in words), line


def test_fit_name_tables_match_calibrate():
    """The jax-free checks (jaxcoh.tables) know what jaxcoh.calibrate knows, and the
    calibration reader returns what the checker parses."""
    import dataclasses

    from jaxcoh import calibrate, tables

    assert set(tables.PARAM_FIELDS) == {f.name for f in dataclasses.fields(jc.Params)}
    meta, cols = calibrate.read_table(_write(TABLE))
    meta2, cols2 = tables.check_table(_write(TABLE))
    assert meta == meta2 and {k: list(v) for k, v in cols.items()} == cols2


def _write(text):
    import tempfile

    f = tempfile.NamedTemporaryFile("w", suffix=".csv", delete=False)
    f.write(text)
    f.close()
    return f.name


def test_particle_file_with_a_bad_cell(tmp_path, capsys):
    (tmp_path / "p.csv").write_text("x,y,radius\n1e-4,1e-4,1e-5\n1,abc,1e-5\n")
    case = write_case(tmp_path, "[particles]\nplacement = 'file'\nfile = 'p.csv'\n")
    status, _, err = run_main(capsys, "run", case, "--out", str(tmp_path / "o"))
    line = one_error_line(err)
    assert status == 2 and "line 3, column 'y': 'abc' is not a number" in line


def test_argument_errors(tmp_path, capsys):
    a_file = tmp_path / "f.txt"
    a_file.write_text("x")
    case = write_case(tmp_path, TINY)
    for argv, words in [
        (["run", case, "--out", str(a_file)], ["--out=", "is an existing file"]),
        (["run", str(tmp_path)], ["is a directory"]),
        (["plot", str(tmp_path), "--out", str(a_file)], ["is an existing file"]),
        (["export", str(tmp_path), "--xyz", "--every", "0"], ["--every=0", ">= 1"]),
        (["export", str(tmp_path), "--xyz", "--every", "two"], ["--every", "'two'"]),
        (["export", str(tmp_path), "--xyz", "--out", str(tmp_path)],
         ["is a directory"]),
        (["export", str(tmp_path), "--vtk", "--out", str(a_file)],
         ["is an existing file"]),
        (["demo", "--out", str(a_file)], ["is an existing file"]),
        (["calibrate", case, str(tmp_path / "none.csv")], ["does not exist"]),
        (["calibrate", case, str(tmp_path)], ["is a directory"]),
        (["run", case, "--bogus"], ["unrecognized arguments: --bogus"]),
    ]:
        status, _, err = run_main(capsys, *argv)
        line = one_error_line(err)
        assert status == 2 and all(w in line for w in words), (argv, line)


def test_binary_case_file_and_broken_run(tmp_path, capsys):
    p = tmp_path / "case.toml"
    p.write_bytes(b"\xff\xfe\x00binary")
    status, _, err = run_main(capsys, "run", str(p))
    assert status == 2 and "not a text (TOML) file" in one_error_line(err)
    run = tmp_path / "run"
    run.mkdir()
    (run / "run.npz").write_bytes(b"junk")
    (run / "run.json").write_text("{not json")
    for argv in (["plot", str(run)], ["export", str(run), "--xyz"]):
        status, _, err = run_main(capsys, *argv)
        assert status == 2 and "not valid JSON" in one_error_line(err)
    (run / "run.json").write_text("{}")
    status, _, err = run_main(capsys, "export", str(run), "--vtk")
    assert status == 2 and "unreadable" in one_error_line(err)


_NO_JAX = r"""
import sys
from jaxcoh import cli
codes = []
for argv in ARGVS:
    try:
        codes.append(cli.main(argv))
    except SystemExit as e:  # --help
        codes.append(e.code)
print("CODES", codes)
print("LOADED", sorted({m.split(".")[0] for m in sys.modules}
                      & {"jax", "jax_md", "jaxlib"}))
"""


def test_non_simulating_commands_do_not_import_jax(tmp_path, saved_run):
    """help, scenarios, plot, export and every input error run without importing JAX
    or jax-md (issue 16.1; a check of sys.modules, not a timing)."""
    bad = write_case(tmp_path, "[params]\nrestitutoin = 0.9\n")
    box3 = tmp_path / "box3.toml"
    box3.write_text("[case]\ndim = 2\n[box]\nsize = [1e-3, 1e-3, 1e-3]\n")
    good = tmp_path / "good.toml"
    good.write_text(TINY)
    table = tmp_path / "bad.csv"
    table.write_text(TABLE.replace("0.08", "abc"))
    argvs = [["--help"], ["scenarios"], ["run", bad], ["run", str(box3)],
             ["calibrate", str(good), str(table)], ["plot", str(tmp_path / "none")],
             ["export", saved_run, "--xyz", "--out", str(tmp_path / "r.xyz")],
             ["export", saved_run, "--vtk", "--out", str(tmp_path / "vtk")],
             ["plot", saved_run, "--no-gif", "--out", str(tmp_path / "fig")]]
    proc = subprocess.run([sys.executable, "-c", _NO_JAX.replace("ARGVS", repr(argvs))],
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    out = proc.stdout.splitlines()
    assert [ln for ln in out if ln.startswith("CODES")] == [
        "CODES [0, 0, 2, 2, 2, 2, 0, 0, 0]"], proc.stdout + proc.stderr
    assert [ln for ln in out if ln.startswith("LOADED")] == ["LOADED []"]
    assert (tmp_path / "r.xyz").exists() and (tmp_path / "vtk" / "run.pvd").exists()
    assert (tmp_path / "fig" / "trajectories.png").exists()


@pytest.fixture(scope="module")
def saved_run(tmp_path_factory):
    """A saved run of 3 particles written without simulating (2 frames)."""
    import types

    import numpy as np

    from jaxcoh import io

    config = jc.Config(dim=2, box=(1e-3, 1e-3), dt=1e-4, capacity=4)
    params = jc.Params.tio2(2)
    pos = np.array([[2e-4, 2e-4], [5e-4, 5e-4], [8e-4, 3e-4]])
    state = jc.init_state(config, params, pos, 1e-5)
    s = {k: np.asarray(getattr(state, k)) for k in ("position", "velocity", "radius",
                                                     "alive", "n_primary")}
    frames = {k: np.stack([v, v]) for k, v in s.items()}
    frames["time"] = np.array([0.0, 1e-4])
    for k in ("collisions", "wall_collisions", "merges"):
        frames[k] = np.zeros(2, np.int32)
    frames["cohesive_impulse"] = np.zeros(2)
    result = types.SimpleNamespace(frames=frames, state=state, totals=None, steps=1,
                                   wall_time=0.0, reallocations=0)
    out = tmp_path_factory.mktemp("saved") / "run"
    io.save_run(out, result, config, params)
    return str(out)


_LEAN = r"""
import sys
import numpy as np
import jaxcoh as jc
cfg = jc.Config(dim=2, box=(1e-3, 1e-3), dt=1e-4, capacity=4)
p = jc.Params.tio2(2)
s = jc.init_state(cfg, p, np.array([[2e-4, 2e-4], [6e-4, 6e-4], [3e-4, 7e-4]]), 1e-5)
step = jc.make_step(cfg)
nbrs = jc.allocate(cfg, s)
s1, nbrs, info = step(p, s, nbrs)
print("PAIRS", sorted(jc.neighbors.listed_pairs(nbrs)), int(info.status))
print("LOADED", sorted(m for m in sys.modules
                      if m.split(".")[0] in ("jax_md", "e3nn_jax", "sympy")))
partition = sys.modules["jax_md.partition"]
import jax_md  # the whole package, as user code or a benchmark imports it
print("SAME", jax_md.partition is partition, jax_md.space is sys.modules["jax_md.space"],
      callable(jax_md.energy.soft_sphere_pair))
"""


def test_a_run_imports_only_the_jax_md_modules_it_uses():
    """A step loads jax-md's partition and space modules only (not energy -> e3nn ->
    scipy.signal, sympy, which cost ~6 s of CPU per process), and a later
    ``import jax_md`` still gives the whole package with those same modules."""
    proc = subprocess.run([sys.executable, "-c", _LEAN], capture_output=True, text=True,
                          timeout=300)
    assert proc.returncode == 0, proc.stderr
    out = {ln.split()[0]: ln.split(None, 1)[1] for ln in proc.stdout.splitlines()}
    # 4 slots (<= neighbors.SMALL): every pair of slots is listed, the dead one too.
    assert out["PAIRS"] == "[(0, 1), (0, 2), (0, 3), (1, 2), (1, 3), (2, 3)] 0"
    assert out["LOADED"] == str(["jax_md.dataclasses", "jax_md.partition",
                                 "jax_md.space", "jax_md.util"])
    assert out["SAME"] == "True True True"


_CACHE = r"""
import json, os, sys
import jax
from jaxcoh import cli

def case(env):
    for k in ("JAXCOH_CACHE_DIR", "XDG_CACHE_HOME"):
        os.environ.pop(k, None)
    os.environ.update(env)
    jax.config.update("jax_compilation_cache_dir", None)
    got = cli.compile_cache()
    return [got, jax.config.jax_compilation_cache_dir,
            jax.config.jax_persistent_cache_min_compile_time_secs]

out = dict(explicit=case({"JAXCOH_CACHE_DIR": "/tmp/a"}),
           xdg=case({"XDG_CACHE_HOME": "/tmp/x"}),
           off=case({"JAXCOH_CACHE_DIR": ""}),
           home=case({}))
os.environ["JAXCOH_CACHE_DIR"] = "/tmp/a"
jax.config.update("jax_compilation_cache_dir", "/tmp/mine")
out["kept"] = [cli.compile_cache(), jax.config.jax_compilation_cache_dir]
print(json.dumps(out))
"""


def test_commands_keep_compiled_programs_in_a_cache():
    """`jaxcoh run` / `demo` turn on JAX's persistent compilation cache: at
    $JAXCOH_CACHE_DIR, else $XDG_CACHE_HOME/jaxcoh/xla, else ~/.cache/jaxcoh/xla;
    JAXCOH_CACHE_DIR="" turns it off; a cache the caller set is kept."""
    proc = subprocess.run([sys.executable, "-c", _CACHE], capture_output=True, text=True,
                          timeout=300)
    assert proc.returncode == 0, proc.stderr
    out = json.loads(proc.stdout.strip().splitlines()[-1])
    assert out["explicit"] == ["/tmp/a", "/tmp/a", 1.0]
    assert out["xdg"][:2] == ["/tmp/x/jaxcoh/xla"] * 2
    assert out["off"][:2] == [None, None]
    home = str(Path.home() / ".cache" / "jaxcoh" / "xla")
    assert out["home"][:2] == [home, home]
    assert out["kept"] == ["/tmp/mine", "/tmp/mine"]
