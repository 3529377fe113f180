"""Initial conditions: sizes, non-overlapping placement, files (placement wall times:
benchmarks/placement.py)."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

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


def _assert_no_overlap(pos, r, box):
    """No two spheres closer than touching (init_state's rule: a surface gap of at
    least minus both contact slacks), over every pair (a k-d tree above 2000)."""
    from jaxcoh.state import _worst_overlap

    i, j, gap = _worst_overlap(pos, r)
    slack = initial.contact_slack(r[i], box) + initial.contact_slack(r[j], box)
    assert i < 0 or gap >= -slack, (i, j, gap, slack)


def test_lattice_places_1e5_particles_inside_without_overlap():
    # Its wall time is benchmarks/placement.py's (no timed assertion here).
    r = initial.lognormal(100_000, 1e-6, 1.5, rng=0, d_max=3e-6)
    pos = initial.place(r, [2e-3, 2e-3], rng=0, method="lattice")
    assert pos.shape == (100_000, 2)
    assert np.all(pos - r[:, None] >= 0) and np.all(pos + r[:, None] <= 2e-3)
    # no overlap anywhere: spheres of adjacent cells may touch (init_state's rule)
    _assert_no_overlap(pos, r, [2e-3, 2e-3])


def test_random_places_5000_particles_inside_without_overlap():
    # Its wall time is benchmarks/placement.py's (no timed assertion here).
    r = initial.lognormal(5000, 1e-6, 1.5, rng=0, d_max=3e-6)
    pos = initial.place(r, [4e-4, 4e-4], rng=0, method="random")
    assert pos.shape == (5000, 2)
    assert np.all(pos - r[:, None] >= 0) and np.all(pos + r[:, None] <= 4e-4)
    _assert_no_overlap(pos, r, [4e-4, 4e-4])
    # uniform, not packed into a corner: each quadrant holds about a quarter
    quad = np.bincount(2 * (pos[:, 0] > 2e-4) + (pos[:, 1] > 2e-4), minlength=4)
    assert np.all(np.abs(quad / 5000 - 0.25) < 0.03), quad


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


# --------------------------------------------------------------------------- issue 16.3
def test_lattice_sphere_on_the_wall_is_accepted():
    """The issue's case: 40 spheres of 5 um in a 400 um 2-D box (lattice, seeds 0-4)
    put a sphere on the wall (y = L - r up to rounding); init_state accepts it."""
    r = initial.monodisperse(40, 10e-6)
    config = jc.Config(dim=2, box=(400e-6, 400e-6), dt=1e-4, capacity=40)
    params = jc.Params.tio2(2)
    for seed in range(5):
        pos = initial.place(r, config.box, rng=seed)
        assert not initial.outside_box(pos, r, config.box).any()
        state = jc.init_state(config, params, pos, r)
        assert int(state.n_alive) == 40


def test_one_definition_of_inside():
    """A sphere touching a wall is inside for place's check and init_state alike; one
    a millionth of its radius beyond the wall is outside for both."""
    config = jc.Config(dim=2, box=(1e-3, 1e-3), dt=1e-4, capacity=1)
    params = jc.Params.tio2(2)
    r = np.array([1e-5])
    touching = np.array([[0.5e-3, 1e-3 - 1e-5]])
    assert not initial.outside_box(touching, r, config.box).any()
    jc.init_state(config, params, touching, r)
    beyond = touching + np.array([[0.0, 1e-11]])
    assert initial.outside_box(beyond, r, config.box)[0, 1]
    with pytest.raises(jc.ConfigError, match="outside the box"):
        jc.init_state(config, params, beyond, r)
    below = np.array([[1e-5 * (1 - 1e-6), 0.5e-3]])
    assert initial.outside_box(below, r, config.box)[0, 0]
    with pytest.raises(jc.ConfigError, match="on axis 0"):
        jc.init_state(config, params, below, r)


_PLACE_PARAMS = jc.Params.tio2(2), jc.Params.tio2(3)


@settings(max_examples=150, deadline=None)
@given(dim=st.sampled_from([2, 3]),
       n=st.integers(1, 60),
       diameter=st.floats(1e-7, 5e-2),
       sigma_g=st.floats(1.0, 2.0),
       box_scale=st.floats(2.0, 40.0),
       aspect=st.lists(st.floats(0.3, 3.0), min_size=3, max_size=3),
       method=st.sampled_from(["lattice", "random"]),
       gap_frac=st.sampled_from([0.0, 0.0, 0.1]),
       seed=st.integers(0, 2**31 - 1))
def test_place_never_returns_what_init_state_refuses(dim, n, diameter, sigma_g,
                                                     box_scale, aspect, method,
                                                     gap_frac, seed):
    """Property (issue 16.3): place either raises ConfigError (the particles do not
    fit) or returns a placement that init_state accepts, over sizes, counts, boxes,
    methods, gaps and seeds."""
    r = initial.lognormal(n, diameter, sigma_g, rng=seed, d_max=2 * diameter)
    box = tuple(float(box_scale * diameter * a * n ** (1 / dim)) for a in aspect[:dim])
    try:
        pos = initial.place(r, box, rng=seed, method=method, gap=gap_frac * diameter)
    except jc.ConfigError as err:
        assert "fit" in str(err) or "free spot" in str(err)
        return
    assert pos.shape == (n, dim) and np.all(np.isfinite(pos))
    config = jc.Config(dim=dim, box=box, dt=1e-4, capacity=n)
    state = jc.init_state(config, _PLACE_PARAMS[dim - 2], pos, r)
    assert int(state.n_alive) == n
    # no real overlap, no sphere beyond a wall by more than rounding
    if n > 1:
        assert min_gap(pos, r) >= -1e-9 * 2 * r.max() - 1e-15 * max(box)
    assert np.all(pos - r[:, None] >= -1e-12 * max(box))
    assert np.all(pos + r[:, None] <= np.asarray(box) + 1e-12 * max(box))


def test_particle_csv_bad_cells_are_named(tmp_path):
    p = tmp_path / "p.csv"
    p.write_text("x,y,radius\n1e-4,1e-4,1e-5\n2e-4,abc,1e-5\n")
    with pytest.raises(jc.ConfigError, match=r"line 3, column 'y': 'abc' is not a num"):
        initial.from_file(p)
    p.write_text("x,y,radius\n1e-4,1e-4\n")
    with pytest.raises(jc.ConfigError, match=r"line 2: 2 values"):
        initial.from_file(p)
    p.write_text("x,y,radius\n1e-4,nan,1e-5\n")
    with pytest.raises(jc.ConfigError, match=r"'nan' is not finite"):
        initial.from_file(p)
    p.write_text("x,y,radius\n")
    with pytest.raises(jc.ConfigError, match="no particles"):
        initial.from_file(p)
    q = tmp_path / "p.npz"
    q.write_bytes(b"not a zip file")
    with pytest.raises(jc.ConfigError, match="not a readable .npz"):
        initial.from_file(q)


def test_overlap_check_of_a_large_start_finds_the_planted_pair():
    """Above 2000 bodies (the k-d tree path): a 5000-body polydisperse start with one
    body moved to overlap another by 1e-7 m. The worst pair is that one, its gap
    -1e-7 m (the closed form: the centres r_i + r_j - 1e-7 apart), and init_state
    names both; without the planted pair no gap is negative."""
    import jaxcoh as jc
    from jaxcoh.state import _worst_overlap

    r = initial.lognormal(5000, 1e-6, 1.5, rng=1, d_max=3e-6)
    box = [1e-3, 1e-3]
    pos = initial.place(r, box, rng=1, method="lattice")
    assert _worst_overlap(pos, r)[2] >= 0
    a, b = 17, 4000
    pos = pos.copy()
    pos[a] = pos[b] + np.array([r[a] + r[b] - 1e-7, 0.0])
    i, j, gap = _worst_overlap(pos, r)
    assert {i, j} == {a, b}
    np.testing.assert_allclose(gap, -1e-7, rtol=1e-6)
    cfg = jc.Config(dim=2, box=tuple(box), dt=1e-6, capacity=5000)
    named = f"particles ({a} and {b}|{b} and {a}) overlap"
    with pytest.raises(jc.ConfigError, match=named):
        jc.init_state(cfg, jc.Params.tio2(2), pos, r)
