"""`jaxcoh demo --quick` end to end: outputs exist and are sane, the summary's counts
match the saved data; `plot` and `export` work on the result."""

import json
import xml.etree.ElementTree as ET

import numpy as np
import pytest

from jaxcoh import cli, io

PNG = b"\x89PNG\r\n\x1a\n"
FIGURES = ("trajectories.png", "height.png", "velocities.png", "collisions.png",
           "sizes.png")


@pytest.fixture(scope="module")
def demo(tmp_path_factory):
    out = tmp_path_factory.mktemp("demo")
    assert cli.main(["demo", "--quick", "--quiet", "--out", str(out)]) == 0
    return out


def test_demo_writes_figures_gif_data_summary(demo):
    for name in FIGURES:
        data = (demo / name).read_bytes()
        assert data[:8] == PNG and len(data) > 5000, name
    gif = (demo / "animation.gif").read_bytes()
    assert gif[:6] in (b"GIF89a", b"GIF87a") and gif.count(b"\x2c") > 3
    from PIL import Image

    with Image.open(demo / "animation.gif") as im:
        assert im.n_frames > 3
    for name in ("run.npz", "run.json", "summary.txt", "summary.json"):
        assert (demo / name).stat().st_size > 0


def test_gif_frames_follow_the_records_over_one_background(demo):
    from PIL import Image, ImageSequence

    n = len(io.load_run(demo).frames["time"])
    with Image.open(demo / "animation.gif") as im:
        frames = [np.asarray(f.convert("L"), float) for f in ImageSequence.Iterator(im)]
    assert len(frames) == min(n, 60)
    h = frames[0].shape[0]
    inside = slice(int(0.15 * h), int(0.85 * h))  # below the title, above the x axis
    assert not np.array_equal(frames[0][inside] < 128, frames[-1][inside] < 128)
    # the axes are drawn once, as background: the x label and ticks under the axes
    # are in every frame, unchanged (dark pixels; each frame has its own palette)
    below = [f[-int(0.08 * f.shape[0]):] < 128 for f in frames]
    assert below[0].sum() > 20
    assert all(np.array_equal(b, below[0]) for b in below)


def test_summary_counts_match_the_data(demo):
    s = json.loads((demo / "summary.json").read_text())
    data = io.load_run(demo)
    f = data.frames
    alive = f["alive"][-1]
    n_prim = f["n_primary"][-1][alive]
    assert s["particles"] == 40 == int(f["alive"][0].sum())
    assert s["bodies"] == int(alive.sum())
    assert s["agglomerates"] == int((n_prim > 1).sum())
    assert s["largest_agglomerate"] == int(n_prim.max())
    assert s["pair_collisions"] == int(data.totals["pair_collisions"])
    assert s["merges"] == int(data.totals["merges"])
    assert s["wall_collisions"] == int(data.totals["wall_collisions"])
    # resting contacts are counted apart from impacts (issue 16, item 6)
    assert s["pair_resting"] == int(data.totals["pair_resting"]) <= s["pair_collisions"]
    assert s["wall_resting"] == int(data.totals["wall_resting"]) <= s["wall_collisions"]
    # invariants: primaries are conserved, every merge frees one slot
    assert int(n_prim.sum()) == s["particles"]
    assert s["bodies"] == s["particles"] - s["merges"]
    assert s["merges"] <= s["pair_collisions"]
    assert s["pair_collisions"] > 0  # the demo's mechanism makes collisions
    text = (demo / "summary.txt").read_text()
    for key, label in (("particles", "particles"), ("agglomerates", "agglomerates"),
                       ("merges", "merges"),
                       ("pair_collisions", "particle-particle collisions")):
        assert f"{label}: {s[key]}" in text
    impacts = s["pair_collisions"] - s["pair_resting"]
    assert f"({impacts} impacts, {s['pair_resting']} resting contacts)" in text
    assert f["time"][0] == 0.0 and np.all(np.diff(f["time"]) > 0)


def test_plot_and_export_commands_on_the_demo(demo, tmp_path):
    assert cli.main(["plot", str(demo), "--out", str(tmp_path / "fig"),
                     "--no-gif"]) == 0
    for name in FIGURES:
        assert (tmp_path / "fig" / name).read_bytes()[:8] == PNG
    assert cli.main(["export", str(demo), "--vtk", "--out", str(tmp_path / "vtk"),
                     "--every", "5"]) == 0
    pvd = ET.parse(tmp_path / "vtk" / "run.pvd").getroot()
    assert len(pvd.find("Collection").findall("DataSet")) == 3  # frames 0, 5, 10
    assert cli.main(["export", str(demo), "--xyz", "--out",
                     str(tmp_path / "r.xyz")]) == 0
    first = (tmp_path / "r.xyz").read_text().splitlines()[0]
    assert int(first) == 40
