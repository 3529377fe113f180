"""Initial conditions: sizes, non-overlapping placement (fast at 1e5), files."""

import time

import numpy as np
import pytest

import jaxcoh as jc
from jaxcoh import initial


def min_gap(pos, r):
    """Smallest surface gap by brute force (small n)."""
    d = np.linalg.norm(pos[:, None] - pos[None], axis=-1)
    gap = d - r[:, None] - r[None]
    np.fill_diagonal(gap, np.inf)
    return gap.min()


@pytest.mark.parametrize("method", ["lattice", "random"])
@pytest.mark.parametrize("dim", [2, 3])
def test_placement_inside_and_non_overlapping(method, dim):
    box = np.array([1.0, 0.8, 0.6][:dim])
    r = initial.lognormal(300, 0.02, 1.4, rng=1, d_max=0.04)
    pos = initial.place(r, box, rng=2, method=method)
    assert pos.shape == (300, dim)
    assert np.all(pos - r[:, None] >= 0) and np.all(pos + r[:, None] <= box)
    assert min_gap(pos, r) >= 0
    # and the library's own validation agrees
    config = jc.Config(dim=dim, box=tuple(box), dt=1e-3, capacity=300)
    jc.init_state(config, jc.Params.tio2(dim), pos, r)


def test_gap_and_region_are_respected():
    r = initial.monodisperse(50, 0.02)
    lo, hi = np.array([0.2, 0.0]), np.array([0.8, 0.3])
    pos = initial.place(r, [1.0, 1.0], rng=0, method="random", region=(lo, hi),
                        gap=0.005)
    assert np.all(pos - r[:, None] >= lo) and np.all(pos + r[:, None] <= hi)
    assert min_gap(pos, r) >= 0.005 * (1 - 1e-12)


def test_same_seed_same_placement_other_seed_differs():
    r = initial.monodisperse(100, 0.01)
    a = initial.place(r, [1.0, 1.0], rng=5)
    b = initial.place(r, [1.0, 1.0], rng=5)
    c = initial.place(r, [1.0, 1.0], rng=6)
    assert np.array_equal(a, b) and not np.array_equal(a, c)


def test_lattice_is_fast_for_1e5_particles():
    r = initial.lognormal(100_000, 1e-6, 1.5, rng=0, d_max=3e-6)
    t = time.perf_counter()
    pos = initial.place(r, [2e-3, 2e-3], rng=0, method="lattice")
    elapsed = time.perf_counter() - t
    assert elapsed < 5.0
    assert pos.shape == (100_000, 2)
    assert np.all(pos - r[:, None] >= 0) and np.all(pos + r[:, None] <= 2e-3)
    # no overlap: the cell-grid check of init_state (O(n)) on a sample region
    from jaxcoh.state import _worst_overlap

    sel = np.all(pos < 3e-4, axis=1)
    _, _, gap = _worst_overlap(pos[sel], r[sel])
    assert gap >= 0


def test_random_is_reasonably_fast():
    r = initial.lognormal(5000, 1e-6, 1.5, rng=0, d_max=3e-6)
    t = time.perf_counter()
    initial.place(r, [4e-4, 4e-4], rng=0, method="random")
    assert time.perf_counter() - t < 10.0


def test_lognormal_statistics_and_clipping():
    r = initial.lognormal(20_000, 2e-6, 1.6, rng=3)
    d = 2 * r
    assert np.median(d) == pytest.approx(2e-6, rel=0.03)
    assert np.exp(np.std(np.log(d))) == pytest.approx(1.6, rel=0.03)
    c = initial.lognormal(1000, 2e-6, 1.6, rng=3, d_min=1e-6, d_max=3e-6)
    assert 2 * c.min() >= 1e-6 and 2 * c.max() <= 3e-6


def test_monodisperse_and_velocities():
    assert np.all(initial.monodisperse(5, 2e-6) == 1e-6)
    v = initial.velocities(20_000, 2, mean=[0.1, 0.0], rms=0.05, rng=1)
    assert v.mean(0) == pytest.approx([0.1, 0.0], abs=2e-3)
    assert v.std(0) == pytest.approx([0.05, 0.05], rel=0.03)


def test_does_not_fit_raises():
    with pytest.raises(jc.ConfigError, match="do not fit"):
        initial.place(initial.monodisperse(200, 0.2), [1.0, 1.0], method="lattice")
    with pytest.raises(jc.ConfigError, match="no free spot"):
        initial.place(initial.monodisperse(200, 0.2), [1.0, 1.0], method="random")
    with pytest.raises(jc.ConfigError, match="sigma_g"):
        initial.lognormal(10, 1e-6, 0.5)
    with pytest.raises(jc.ConfigError, match="placement"):
        initial.place([0.1], [1.0, 1.0], method="grid")


def test_from_npz_and_csv(tmp_path):
    pos = np.array([[0.1, 0.2], [0.5, 0.5]])
    rad = np.array([0.01, 0.02])
    vel = np.array([[1.0, 0.0], [0.0, -1.0]])
    np.savez(tmp_path / "p.npz", position=pos, radius=rad, velocity=vel)
    got = initial.from_file(tmp_path / "p.npz")
    assert np.array_equal(got["position"], pos) and np.array_equal(got["radius"], rad)
    assert np.array_equal(got["velocity"], vel)
    (tmp_path / "p.csv").write_text("x,y,radius,vx,vy\n0.1,0.2,0.01,1,0\n"
                                    "0.5,0.5,0.02,0,-1\n")
    got = initial.from_file(tmp_path / "p.csv")
    assert np.allclose(got["position"], pos) and np.allclose(got["velocity"], vel)
    with pytest.raises(jc.ConfigError, match="lacks arrays"):
        np.savez(tmp_path / "bad.npz", pos=pos)
        initial.from_file(tmp_path / "bad.npz")
