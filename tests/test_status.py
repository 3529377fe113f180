"""Every status bit has a test that sets it and one that does not; the host driver
turns bits into typed errors or recovers (neighbour growth)."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxcoh as jc
from jaxcoh.errors import Status
from tests._util import assert_same_to_rounding, no_fluid

# One set-up: 8 spheres (r = 1 cm) in a 1 m box, an explicit cutoff, 1 ms steps.
CFG = jc.Config(dim=2, box=(1.0, 1.0), dt=1e-3, capacity=8, drag="none",
                cohesion="none", criterion="none", cutoff=0.06, skin=0.02)
P = no_fluid(gravity=False, restitution=0.9)
R = 0.01
SPREAD = np.array([[0.1 + 0.11 * k, 0.5] for k in range(8)])


def _step():
    return jax.jit(jc.make_step(CFG))


def _status(state, nbrs, params=P, n=1):
    step = _step()
    total = 0
    for _ in range(n):
        state, nbrs, info = step(params, state, nbrs)
        total |= int(info.status)
    return Status(total)


def test_no_bit_in_a_clean_run():
    st = jc.init_state(CFG, P, SPREAD, R, velocity=np.full((8, 2), 0.1))
    assert _status(st, jc.allocate(CFG, st), n=5) == Status.OK


def test_neighbor_overflow_bit():
    st = jc.init_state(CFG, P, SPREAD, R)
    lst = jc.allocate(CFG, st, capacity_multiplier=1.0, extra_capacity=0)
    packed = np.array([[0.5 + 0.021 * (k % 4), 0.5 + 0.021 * (k // 4)] for k in range(8)])
    st2 = jc.init_state(CFG, P, packed, R)
    assert Status.NEIGHBOR_OVERFLOW in _status(st2, lst)
    # A list allocated for the packed state has room: no bit.
    assert Status.NEIGHBOR_OVERFLOW not in _status(st2, jc.allocate(CFG, st2))


def test_cutoff_too_small_bit():
    st = jc.init_state(CFG, P, SPREAD, R)
    lst = jc.allocate(CFG, st)
    fast = st.replace(velocity=st.velocity.at[0, 0].set(30.0))  # 3 cm per step
    assert Status.CUTOFF_TOO_SMALL in _status(fast, lst)
    assert Status.CUTOFF_TOO_SMALL not in _status(st, lst)


def test_nonfinite_bit_and_error():
    st = jc.init_state(CFG, P, SPREAD, R, velocity=np.full((8, 2), 0.1))
    bad = P.replace(gravity=jnp.array([0.0, jnp.nan]))
    assert Status.NONFINITE in _status(st, jc.allocate(CFG, st), params=bad)
    with pytest.raises(jc.SimulationError, match="non-finite"):
        jc.simulate.run(CFG, bad, st, 10, chunk_steps=10, record_every=0,
                        validate=False)
    with pytest.raises(jc.ConfigError, match="gravity"):
        bad.validate()


def test_outside_box_bit_and_error():
    pos = SPREAD.copy()
    pos[3] = [1.5, 0.5]
    st = jc.init_state(CFG, P, pos, R, check=False)
    assert Status.OUTSIDE_BOX in _status(st, jc.allocate(CFG, st))
    with pytest.raises(jc.ConfigError, match="outside the box"):
        jc.init_state(CFG, P, pos, R)


def test_pair_overflow_bit_and_recovery():
    cfg = CFG.replace(pair_capacity=1)
    packed = np.array([[0.3 + 0.0205 * k, 0.5] for k in range(8)])
    vel = np.zeros((8, 2))
    vel[::2, 0] = 1.0
    st = jc.init_state(cfg, P, packed, R, velocity=vel)
    step = jax.jit(jc.make_step(cfg))
    _, _, info = step(P, st, jc.allocate(cfg, st))
    assert Status.PAIR_OVERFLOW in Status(int(info.status))
    assert int(info.candidates) > 1
    res = jc.simulate.run(cfg, P, st, 20, chunk_steps=10, record_every=0)
    assert res.reallocations >= 1
    assert Status(int(res.totals.status)) == Status.OK


def test_run_recovers_from_neighbour_overflow():
    st = jc.init_state(CFG, P, SPREAD, R)
    lst = jc.allocate(CFG, st, capacity_multiplier=1.0, extra_capacity=0)
    packed = np.array([[0.5 + 0.021 * (k % 4), 0.5 + 0.021 * (k // 4)] for k in range(8)])
    st2 = jc.init_state(CFG, P, packed, R)
    res = jc.simulate.run(CFG, P, st2, 20, nbrs=lst, chunk_steps=10, record_every=0)
    assert res.reallocations >= 1
    assert Status(int(res.totals.status)) == Status.OK
    with pytest.raises(jc.NeighborListOverflow, match="reallocations"):
        jc.simulate.run(CFG, P, st2, 20, nbrs=lst, chunk_steps=10, record_every=0,
                        max_reallocations=0)


def _flying_into_a_row():
    """SPREAD's 8 spheres, each flying to its place in a row 0.022 m apart (18 pairs
    within the list radius), reached in 0.15 s."""
    target = 0.5 + 2.2 * R * (np.arange(8) - 3.5)
    vel = np.stack([(target - SPREAD[:, 0]) / 0.15, np.zeros(8)], axis=1)
    return jc.init_state(CFG, P, SPREAD, R, velocity=vel)


def test_run_grows_the_list_past_twice_its_start_need_within_one_chunk():
    """A chunk whose neighbour need outgrows twice its start's: 8 spheres 0.11 m
    apart (no pair within the 0.08 m list radius: a buffer of 8 slots) fly into a
    row 0.022 m apart (18 pairs within it) and collide there, all within the one
    200-step chunk. Each regrowth reallocates from the chunk's start; the run ends
    with the result of a run whose list had room from the start (no collision
    dropped), momentum conserved. A regrowth that only adds half the buffer per
    body to the start's need stays at 8 slots and gives up after max_reallocations;
    the extra slots now double when the same chunk overflows again."""
    st = _flying_into_a_row()
    lst = jc.allocate(CFG, st)
    assert lst.idx.shape[1] == 8
    res = jc.simulate.run(CFG, P, st, 200, chunk_steps=200, record_every=0)
    assert res.reallocations >= 2
    assert Status(int(res.totals.status)) == Status.OK
    assert int(res.totals.pair_collisions) > 0
    roomy = jc.allocate(CFG, st, extra_capacity=8)
    ref = jc.simulate.run(CFG, P, st, 200, nbrs=roomy, chunk_steps=200, record_every=0)
    assert ref.reallocations == 0
    assert int(res.totals.pair_collisions) == int(ref.totals.pair_collisions)
    for f in ("position", "velocity"):
        assert_same_to_rounding(np.asarray(getattr(res.state, f)),
                                np.asarray(getattr(ref.state, f)), f)
    p0 = np.sum(np.asarray(st.mass)[:, None] * np.asarray(st.velocity), axis=0)
    p1 = np.sum(np.asarray(res.state.mass)[:, None] * np.asarray(res.state.velocity),
                axis=0)
    np.testing.assert_allclose(p1, p0, rtol=1e-12, atol=1e-12 * np.abs(p0).max())


def test_ensemble_grows_the_list_past_twice_its_start_need_within_one_chunk():
    """The ensemble driver's regrowth on the start of the test above (one member,
    one device): the member's list overflows again from the same chunk start and its
    extra slots double, so the one 200-step chunk ends with the collisions and state
    (to rounding: a vmapped program) of a single run whose list had room from the
    start. Without the doubling: EnsembleOverflow after 8 reallocations."""
    from jaxcoh import ensemble as en

    st = _flying_into_a_row()
    ens = en.run(CFG, P, en.stack([st]), 200, chunk_steps=200, record_every=0,
                 devices=jax.devices()[:1])
    assert len(ens.reallocations) >= 2
    assert all(r.members == (0,) for r in ens.reallocations)
    assert Status(int(ens.totals.status[0])) == Status.OK
    roomy = jc.allocate(CFG, st, extra_capacity=8)
    ref = jc.simulate.run(CFG, P, st, 200, nbrs=roomy, chunk_steps=200, record_every=0)
    assert ref.reallocations == 0 and int(ref.totals.pair_collisions) > 0
    assert int(ens.totals.pair_collisions[0]) == int(ref.totals.pair_collisions)
    for f in ("position", "velocity"):
        assert_same_to_rounding(np.asarray(getattr(ens.state, f))[0],
                                np.asarray(getattr(ref.state, f)), f)


def _touching_row(cfg):
    """8 spheres in a row, each touching the next (7 touching pairs), at rest."""
    packed = np.array([[0.3 + 2 * R * k, 0.5] for k in range(8)])
    return jc.init_state(cfg, P, packed, R)


def test_contact_overflow_bit_and_recovery():
    cfg = CFG.replace(contact_capacity=3)
    st = _touching_row(cfg)
    step = jax.jit(jc.make_step(cfg))
    _, _, info = step(P, st, jc.allocate(cfg, st))
    assert Status.CONTACT_OVERFLOW in Status(int(info.status))
    assert int(info.contacts) == 7
    # A buffer that holds the 7 touching pairs: no bit.
    roomy = CFG.replace(contact_capacity=8)
    _, _, info = jax.jit(jc.make_step(roomy))(P, st, jc.allocate(roomy, st))
    assert Status.CONTACT_OVERFLOW not in Status(int(info.status))
    # run() grows the buffer and repeats the chunk: the result equals a roomy run.
    res = jc.simulate.run(cfg, P, st, 20, chunk_steps=10, record_every=0)
    ref = jc.simulate.run(roomy, P, st, 20, chunk_steps=10, record_every=0)
    assert res.reallocations >= 1
    assert Status(int(res.totals.status)) == Status.OK
    np.testing.assert_array_equal(np.asarray(res.state.position),
                                  np.asarray(ref.state.position))
    np.testing.assert_array_equal(np.asarray(res.state.velocity),
                                  np.asarray(ref.state.velocity))


def test_second_run_with_an_equal_config_compiles_nothing(record_compiles):
    """simulate.run reuses its compiled chunks (and buffer sizing) across calls."""
    st = jc.init_state(CFG, P, SPREAD, R, velocity=np.full((8, 2), 0.1))
    jc.simulate.run(CFG, P, st, 20, chunk_steps=10, record_every=5)
    other = P.replace(restitution=P.restitution * 0.9)  # (an eager multiply compiles)
    with record_compiles() as compiles:
        res = jc.simulate.run(CFG, other, st, 20, chunk_steps=10, record_every=5)
    assert res.steps == 20
    assert compiles == []


def test_a_run_compiles_nothing_after_its_first_chunk(record_compiles):
    """After the first chunk (which compiles the chunk), a run compiles nothing: the
    drivers add up the chunks' totals on the host. Eager jnp arithmetic there
    compiled a small program per field and dtype the first time, in the second
    chunk (0.3 s of the demo's), and again on the numpy scalars the sums become."""
    jax.clear_caches()  # no eager program left compiled by an earlier test
    st = jc.init_state(CFG, P, SPREAD, R, velocity=np.full((8, 2), 0.1))
    marks = []
    with record_compiles() as compiles:
        res = jc.simulate.run(CFG, P, st, 40, chunk_steps=10, record_every=5,
                              progress=lambda _: marks.append(len(compiles)))
    assert len(marks) == 4 and marks[0] >= 1  # the first chunk compiled
    assert compiles[marks[0]:] == []
    assert res.steps == 40


def test_ensemble_recovers_as_run_does_with_the_same_progress(record_compiles):
    """simulate.run and ensemble.run share one chunk loop (jaxcoh.driver): both size
    the automatic candidate buffer from the initial state; a contact overflow in the
    ensemble grows the buffer and repeats the chunk as run() does, gives the roomy
    run's result, and reports progress with the same keys (which print_progress
    reads)."""
    from jaxcoh import ensemble as en

    cfg = CFG.replace(contact_capacity=3)
    st = _touching_row(cfg).replace(velocity=jnp.zeros((8, 2)).at[0, 0].set(0.05))
    # The roomy reference holds the 7 touching pairs twice over: the buffer the
    # regrowth makes (2 x 7), so the grown run reuses its compiled chunk.
    ref = jc.simulate.run(CFG.replace(contact_capacity=14), P, st, 20, chunk_steps=10,
                          record_every=5)
    seen_run, seen_ens = [], []
    res = jc.simulate.run(cfg, P, st, 20, chunk_steps=10, record_every=5,
                          progress=seen_run.append)
    ens = en.run(cfg, P, en.stack([st]), 20, chunk_steps=10, record_every=5,
                 observe=jc.simulate.default_observe, devices=jax.devices()[:1],
                 progress=seen_ens.append)
    assert res.reallocations >= 1 and len(ens.reallocations) >= 1
    assert ens.reallocations[0].members == (0,)
    assert Status.CONTACT_OVERFLOW in ens.reallocations[0].statuses[0]
    assert ens.config.contact_capacity == 14 and int(ens.totals.status[0]) == 0
    # Both size the automatic candidate buffer from the initial state alike.
    assert cfg.pair_capacity == 0
    assert ens.config.pair_capacity == jc.simulate.sized(
        cfg, P, st, jc.allocate(cfg, st)).pair_capacity > 0
    np.testing.assert_allclose(np.asarray(ens.state.position[0]),
                               np.asarray(ref.state.position), rtol=0, atol=1e-15)
    # The cumulative frame counters run on across chunks (axis 1: members, frames).
    np.testing.assert_array_equal(ens.frames["wall_collisions"][0],
                                  ref.frames["wall_collisions"])
    assert int(ref.frames["collisions"][-1]) == int(ref.totals.pair_collisions) > 0
    np.testing.assert_array_equal(ens.frames["collisions"][0], ref.frames["collisions"])
    assert [sorted(p) for p in seen_ens] == [sorted(p) for p in seen_run]
    assert [p["steps"] for p in seen_ens] == [10, 20] and seen_ens[-1]["eta"] == 0
    assert seen_ens[-1]["time"] == pytest.approx(20 * CFG.dt)
    import io

    buf = io.StringIO()
    show = jc.simulate.print_progress(buf, min_interval=0)
    for p in seen_ens:
        show(p | dict(members=3))
    assert "step 20/20" in buf.getvalue() and "x 3 members" in buf.getvalue()


def test_shrink_rule():
    """driver.shrunk_buffers: an automatic buffer the need fell to an eighth of is
    fitted to twice the need (at least 64 / 32 slots, at most every pair); a buffer
    the user set, or one still needed, is kept. worth_shrinking: the rest of the
    run must take SHRINK_PAYBACK times the compile."""
    from jaxcoh import driver

    cfg = CFG.replace(capacity=100, pair_capacity=2000, contact_capacity=800)
    small = driver.shrunk_buffers(cfg, 40, 3, (True, True))
    assert (small.pair_capacity, small.contact_capacity) == (80, 32)
    assert driver.shrunk_buffers(cfg, 40, 3, (False, True)).pair_capacity == 2000
    assert driver.shrunk_buffers(cfg, 40, 3, (True, False)).contact_capacity == 800
    assert driver.shrunk_buffers(cfg, 251, 101, (True, True)) == cfg  # > 1/8 used
    assert driver.shrunk_buffers(cfg, 250, 100, (True, True)).pair_capacity == 500
    assert driver.shrunk_buffers(cfg.replace(pair_capacity=64), 0, 0,
                                 (True, False)).pair_capacity == 64  # the floor
    assert driver.shrunk_buffers(CFG.replace(pair_capacity=64), 0, 0,
                                 (True, False)).pair_capacity == 8 * 7 // 2  # all
    assert driver.worth_shrinking(10.0, 10.0 / driver.SHRINK_PAYBACK)
    assert not driver.worth_shrinking(10.0, 1.01 * 10.0 / driver.SHRINK_PAYBACK)


def test_run_shrinks_automatic_buffers_once_the_need_falls(monkeypatch):
    """A fast start that relaxes (48 bodies at 0.5 m/s rms, drag-dominated): run
    sizes the candidate buffer from the start (every pair, 1128); the need then
    falls below an eighth, and run fits the buffer to it once (SHRINK_PAYBACK = 0:
    whenever oversized). The result equals a run that keeps the start's buffer (set
    by hand, so never shrunk): the event counts exactly, the state and the frames
    to rounding (1e-12 of each field's largest value). The two are different XLA
    programs (buffers of 1128 and 64 slots), which XLA:CPU fuses differently: a
    position has come out 1 ulp apart, where a dropped or doubled pair would move
    bodies by far more and change the counts."""
    from jaxcoh import driver, scenarios

    case = scenarios.load_case("demo").override(particles=dict(n=48, velocity_rms=0.5))
    cfg, p, st = scenarios.build(case)
    start = jc.simulate.sized(cfg, p, st, jc.allocate(cfg, st))
    assert start.pair_capacity == 48 * 47 // 2
    monkeypatch.setattr(driver, "SHRINK_PAYBACK", 0.0)
    res = jc.simulate.run(cfg, p, st, 400, chunk_steps=100, record_every=50)
    assert res.config.pair_capacity < start.pair_capacity // 8
    assert res.reallocations == 0 and Status(int(res.totals.status)) == Status.OK
    ref = jc.simulate.run(start, p, st, 400, chunk_steps=100, record_every=50)
    assert ref.config.pair_capacity == start.pair_capacity
    assert int(ref.totals.pair_collisions) > 0 and int(ref.totals.merges) > 0
    for f in ("pair_collisions", "wall_collisions", "pair_resting", "merges"):
        assert int(getattr(res.totals, f)) == int(getattr(ref.totals, f)), f

    for f in ("position", "velocity", "spin", "radius", "alive"):
        assert_same_to_rounding(getattr(res.state, f), getattr(ref.state, f), f)
    for key in ref.frames:
        assert_same_to_rounding(res.frames[key], ref.frames[key], key)


def test_a_grown_cutoff_keeps_the_skins_ratio():
    """neighbors.grow_kwargs on a short cutoff: the regrown list's skin keeps its
    ratio to the cutoff, a skin allocate() was given (a fifth) as the default one
    (a half); a skin the config names stays as it is."""
    from jaxcoh import initial
    from jaxcoh import neighbors as nb

    cfg = CFG.replace(capacity=300, cutoff=None, skin=None)
    r = np.full(300, 2e-3)
    st = jc.init_state(cfg, P, initial.place(r, cfg.box, rng=0), r)
    for skin, ratio in ((None, 0.5), (0.002, 0.2)):
        lst = jc.allocate(cfg, st, cutoff=0.01, skin=skin)
        assert not lst.all_pairs and lst.skin == pytest.approx(ratio * 0.01)
        grown = jc.allocate(cfg, st, **nb.grow_kwargs(cfg, lst, 0.03))
        assert grown.cutoff == pytest.approx(0.03)
        assert grown.skin == pytest.approx(ratio * 0.03)
    named = cfg.replace(skin=0.004)
    lst = jc.allocate(named, st, cutoff=0.01)
    grown = jc.allocate(named, st, **nb.grow_kwargs(named, lst, 0.03))
    assert lst.skin == pytest.approx(0.004) and grown.skin == pytest.approx(0.004)


def test_one_regrowth_rule():
    """driver.regrowth: buffers at least double, a short cutoff grows at least
    geometrically (the chunk-start state may not show the travel), a pair or
    contact overflow alone keeps the neighbour list."""
    from jaxcoh import driver

    cfg = CFG.replace(pair_capacity=10, contact_capacity=4)
    g = driver.regrowth(cfg, Status.PAIR_OVERFLOW | Status.CONTACT_OVERFLOW, 13, 3,
                        0.06, lambda: 1 / 0)
    assert (g.config.pair_capacity, g.config.contact_capacity) == (26, 8)
    assert not g.relist and g.need_cutoff is None
    g = driver.regrowth(cfg, Status.CUTOFF_TOO_SMALL, 0, 0, 0.06, lambda: 0.01)
    assert g.relist and g.need_cutoff == pytest.approx(0.12) and g.config == cfg
    g = driver.regrowth(cfg, Status.CUTOFF_TOO_SMALL, 0, 0, 0.06, lambda: 0.1)
    assert g.need_cutoff == pytest.approx(0.15)
    g = driver.regrowth(cfg, Status.NEIGHBOR_OVERFLOW, 0, 0, 0.06, lambda: 1 / 0)
    assert g.relist and g.need_cutoff is None


def test_regrown_list_has_the_cutoff_the_rule_asks_for():
    """A short cutoff is rebuilt at the cutoff :func:`driver.regrowth` gives (its
    margins are the rule's, not compounded by the list: 1.5 times more listed 2.25x
    the pairs in 2-D), with the config's skin, and the rebuilt list holds every
    pair within cutoff + skin (brute force)."""
    from jaxcoh import driver
    from jaxcoh import neighbors as nb

    st = jc.init_state(CFG, P, SPREAD, R)
    lst = jc.allocate(CFG, st)
    g = driver.regrowth(CFG, Status.CUTOFF_TOO_SMALL, 0, 0, lst.cutoff, lambda: 0.1)
    new = nb.grow(CFG, st, lst, g.need_cutoff)
    assert new.cutoff == pytest.approx(0.15) and new.skin == pytest.approx(0.02)
    listed = {frozenset((int(a), int(b))) for a, b in np.asarray(new.idx).T
              if a < 8 and b < 8}
    d = np.linalg.norm(SPREAD[:, None] - SPREAD[None], axis=-1)
    want = {frozenset((i, j)) for i in range(8) for j in range(i + 1, 8)
            if d[i, j] < new.cutoff + new.skin}
    assert len(want) == 7 and want <= listed


def test_ensemble_checkpoint_resume_is_bit_identical(tmp_path):
    """Checkpoints are the shared driver's: an ensemble interrupted after 2 of 4
    chunks and resumed from its file ends bit for bit as the uninterrupted run
    (state, cumulative frames, totals), as simulate.run's does (tests/test_io.py)."""
    from jaxcoh import ensemble as en

    rng = np.random.default_rng(4)
    members = [jc.init_state(CFG, P, SPREAD, R, velocity=rng.normal(0, 3.0, (8, 2)),
                             seed=i) for i in range(2)]
    states = en.stack(members)
    params = en.sweep(P, restitution=[0.9, 0.5])
    ens = en.Ensemble(CFG, chunk_steps=10, record_every=5,
                      observe=jc.simulate.default_observe, devices=jax.devices()[:1])
    ck = tmp_path / "ens.npz"
    full = ens.run(params, states, 40, checkpoint_every=2, checkpoint_path=ck)
    with np.load(ck) as z:
        assert json.loads(str(z["meta"]))["chunk"] == 2
        assert z["state/position"].shape == (2, 8, 2)
    resumed = ens.run(params, states, 40, checkpoint_path=ck, resume=True)
    for f in ("position", "velocity", "spin", "alive", "time"):
        np.testing.assert_array_equal(np.asarray(getattr(full.state, f)),
                                      np.asarray(getattr(resumed.state, f)), f)
    assert set(full.frames) == set(resumed.frames)
    for key in full.frames:
        np.testing.assert_array_equal(full.frames[key], resumed.frames[key], key)
    for name in ("pair_collisions", "wall_collisions", "cohesive_impulse"):
        np.testing.assert_array_equal(np.asarray(getattr(full.totals, name)),
                                      np.asarray(getattr(resumed.totals, name)), name)
    events = (np.asarray(full.totals.pair_collisions)
              + np.asarray(full.totals.wall_collisions))
    assert np.all(events > 0) and np.asarray(full.totals.pair_collisions).sum() > 0
    assert full.frames["collisions"].shape == (2, 8)
    np.testing.assert_array_equal(full.frames["collisions"][:, -1],
                                  np.asarray(full.totals.pair_collisions))
    with pytest.raises(ValueError, match="checkpoint_path"):
        ens.run(params, states, 40, checkpoint_every=2)
