"""The ``jaxcoh`` command: bad input -> one line on stderr, status 2, no traceback."""

import subprocess
import sys

import pytest

import jaxcoh as jc
from jaxcoh import cli

pytestmark = pytest.mark.filterwarnings(
    "ignore:scatter inputs have incompatible types:FutureWarning")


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


def test_calibrate_hook(capsys, tmp_path, monkeypatch):
    import types

    calls = []
    fake = types.ModuleType("jaxcoh.calibrate")
    fake.calibrate_cli = lambda case, data, fit, out: calls.append(
        (case, data, fit, out)) or 0
    monkeypatch.setitem(sys.modules, "jaxcoh.calibrate", fake)
    # `from jaxcoh import calibrate` reads the package attribute once imported.
    monkeypatch.setattr(jc, "calibrate", fake, raising=False)
    status, _, _ = run_main(capsys, "calibrate", "c.toml", "d.csv", "--fit",
                            "e,hamaker,contact_distance", "--out", "o")
    assert status == 0
    assert calls == [("c.toml", "d.csv", ["e", "hamaker", "contact_distance"], "o")]


def test_calibrate_missing_module_is_one_line(capsys, monkeypatch):
    monkeypatch.setitem(sys.modules, "jaxcoh.calibrate", None)  # import fails
    monkeypatch.delattr(jc, "calibrate", raising=False)
    status, _, err = run_main(capsys, "calibrate", "c.toml", "d.csv")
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
