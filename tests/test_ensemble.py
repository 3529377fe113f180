"""Ensembles: vmap == loop, sharded == unsharded, uneven batches, batch-wide recovery.

The multi-device checks run once, in a subprocess with four host CPU devices
(``XLA_FLAGS=--xla_force_host_platform_device_count=4``), so this pytest process keeps
its single device. The script shares compiled chunks between the checks (same config,
same shapes) to keep the suite fast; each test below asserts one property of its output.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxcoh as jc
from jaxcoh import ensemble as en

# Tolerances (float64): members run the same arithmetic; only the order of a few
# scatter-adds may differ between a padded batch list and a member's own list.
POS_ATOL = 1e-12  # m, in a 2 cm box
VEL_ATOL = 1e-10  # m/s

SCRIPT = textwrap.dedent(
    r'''
    import json, sys
    import jax
    jax.config.update("jax_enable_x64", True)
    import numpy as np
    import jaxcoh as jc
    from jaxcoh import ensemble as en, simulate

    assert len(jax.devices()) == 4, jax.devices()
    CHUNK, EVERY, STEPS = 100, 20, 200
    # A fixed cutoff (no cell list) so that every list of this file has the same
    # static parts and equally wide lists share one compiled chunk.
    cfg = jc.Config(dim=2, box=(0.02, 0.02), dt=1e-4, capacity=16, drag="none",
                    n_rounds=2, wall_rounds=1, projection_iterations=2,
                    cutoff=5e-3, skin=2.5e-3)
    base = jc.Params.tio2(2, fluid_viscosity=0.0)
    grid = (np.stack(np.meshgrid(np.arange(4), np.arange(4)), -1).reshape(-1, 2)
            * 4e-3 + 4e-3)
    R = 5e-4

    def shaken(i, speed):
        v = np.random.default_rng(i).normal(0.0, speed, (16, 2))
        return jc.init_state(cfg, base, grid, R, velocity=v, seed=i)

    def columns(speed):
        # Two columns of 8, 16 mm apart (beyond cutoff + skin), closing head-on: the
        # list gains the cross pairs, and each row is one isolated binary collision
        # (a well-conditioned, non-chaotic history that a rerun reproduces).
        y = 1.5e-3 + 2.4e-3 * np.arange(8)
        x = np.concatenate([np.stack([np.full(8, 2e-3), y], -1),
                            np.stack([np.full(8, 18e-3), y], -1)])
        v = np.zeros((16, 2))
        v[:8, 0], v[8:, 0] = speed, -speed
        return jc.init_state(cfg, base, x, R, velocity=v)

    def out(res):
        return dict(position=res.state.position.tolist(),
                    velocity=res.state.velocity.tolist(),
                    collisions=res.totals.pair_collisions.tolist(),
                    wall_collisions=res.totals.wall_collisions.tolist(),
                    frames_collisions=res.frames["collisions"].tolist(),
                    frames_time=res.frames["time"].tolist(),
                    status=res.totals.status.tolist(),
                    n_devices=res.n_devices, padded_size=res.padded_size,
                    reallocations=[dict(step=r.step, members=list(r.members),
                                        statuses=[int(s) for s in r.statuses])
                                   for r in res.reallocations],
                    width=int(np.shape(res.nbrs.idx)[-1]))

    result = {}
    # 1. three members (uneven on 4 devices) differing in params, state and seed.
    states = en.stack([shaken(i, 0.3) for i in range(3)])
    params = en.sweep(base, restitution=[0.5, 0.7, 0.95], friction=[0.1, 0.3, 0.5])
    sharded = en.Ensemble(cfg, CHUNK, EVERY, vectorize="vmap")
    single_dev = en.Ensemble(cfg, CHUNK, EVERY, devices=jax.devices()[:1],
                             vectorize="vmap")
    result["sharded"] = out(sharded.run(params, states, STEPS))
    result["unsharded"] = out(single_dev.run(params, states, STEPS))
    by_map = en.Ensemble(cfg, CHUNK, EVERY, vectorize="map")
    result["sharded_map"] = out(by_map.run(params, states, STEPS))

    # 2. the reference: a Python loop of single runs (plain jit, no vmap, no mesh).
    #    Each member's own list is a one-member allocation (same builder, so the
    #    single run compiles once; test_allocate_* checks it lists jc.allocate's
    #    pairs).
    step = jc.make_step(cfg)
    one = jax.jit(lambda p, s, n: simulate.rollout(step, p, s, n, STEPS, EVERY,
                                                   en.observe_counts,
                                                   checkpoint=False))

    def own_list(s):
        return en.member(en.allocate(cfg, en.stack([s])), 0)

    loop = []
    for i in range(3):
        s_i = en.member(states, i)
        n_i = own_list(s_i)
        s, _, tot, rec = one(en.member(params, i), s_i, n_i)
        loop.append(dict(position=np.asarray(s.position).tolist(),
                         velocity=np.asarray(s.velocity).tolist(),
                         collisions=int(tot.pair_collisions),
                         wall_collisions=int(tot.wall_collisions),
                         frames_collisions=np.asarray(rec["collisions"]).tolist(),
                         status=int(tot.status)))
    result["loop"] = loop

    # 3. overflow in one member: member 1's columns close in, its pairs outgrow a
    #    list that was allocated with no room to spare; the batch regrows and repeats.
    ostates = en.stack([shaken(10, 0.01), columns(0.6), shaken(12, 0.01)])
    tight = en.allocate(cfg, ostates, extra_capacity=0)
    result["tight_width"] = int(np.shape(tight.idx)[-1])
    result["overflow"] = out(sharded.run(base, ostates, STEPS, nbrs=tight))
    s1 = en.member(ostates, 1)
    s, _, tot, _ = one(base, s1, own_list(s1))
    result["overflow_ref"] = dict(position=np.asarray(s.position).tolist(),
                                  collisions=int(tot.pair_collisions),
                                  status=int(tot.status))
    try:
        sharded.run(base, ostates, STEPS, nbrs=tight, max_reallocations=0)
        result["give_up"] = None
    except en.EnsembleOverflow as err:
        result["give_up"] = dict(members=list(err.members), message=str(err))

    # 4. a member that goes non-finite is named (params NaN in member 1 only).
    bad = params.replace(gravity=params.gravity.at[1, 1].set(np.nan))
    try:
        single_dev.run(bad, states, STEPS, validate=False)
        result["nonfinite"] = None
    except en.EnsembleError as err:
        result["nonfinite"] = dict(members=list(err.members), message=str(err),
                                   status=int(err.status))
    json.dump(result, open(sys.argv[1], "w"))
    '''
)


@pytest.fixture(scope="module")
def multi(tmp_path_factory):
    """Run the 4-device script once; its JSON output, shared by the tests below."""
    tmp = tmp_path_factory.mktemp("ensemble")
    script = tmp / "ensemble_check.py"
    script.write_text(SCRIPT)
    out = tmp / "out.json"
    env = dict(os.environ)
    env["XLA_FLAGS"] = (env.get("XLA_FLAGS", "") +
                        " --xla_force_host_platform_device_count=4").strip()
    env["JAX_PLATFORMS"] = "cpu"
    proc = subprocess.run([sys.executable, str(script), str(out)], env=env,
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-4000:]
    return json.loads(out.read_text())


def _assert_same(a, b):
    np.testing.assert_allclose(a["position"], b["position"], rtol=0, atol=POS_ATOL)
    np.testing.assert_allclose(a["velocity"], b["velocity"], rtol=0, atol=VEL_ATOL)


def test_sharded_equals_unsharded(multi):
    sh, un = multi["sharded"], multi["unsharded"]
    assert sh["n_devices"] == 4 and un["n_devices"] == 1
    _assert_same(sh, un)
    assert sh["collisions"] == un["collisions"]
    assert sh["wall_collisions"] == un["wall_collisions"]
    assert sh["frames_collisions"] == un["frames_collisions"]


def test_lax_map_members_equal_vmapped_members(multi):
    vm, mp = multi["sharded"], multi["sharded_map"]
    _assert_same(vm, mp)
    assert vm["frames_collisions"] == mp["frames_collisions"]


def test_ensemble_equals_loop_of_single_runs(multi):
    sh, loop = multi["sharded"], multi["loop"]
    # The members really differ (a mix-up of members would be seen)...
    pos = np.asarray(sh["position"])
    assert np.abs(pos[0] - pos[1]).max() > 1e-4
    assert min(sh["collisions"]) > 0
    # ...and each equals its own single run (bare rollouts: each must end clean).
    assert [ref["status"] for ref in loop] == [0, 0, 0]
    for i, ref in enumerate(loop):
        _assert_same({k: v[i] for k, v in sh.items() if k in ("position", "velocity")},
                     ref)
        assert sh["collisions"][i] == ref["collisions"]
        assert sh["wall_collisions"][i] == ref["wall_collisions"]
        assert sh["frames_collisions"][i] == ref["frames_collisions"]


def test_uneven_batch_is_padded_and_masked(multi):
    sh = multi["sharded"]
    assert sh["padded_size"] == 4  # 3 members on 4 devices: one padding member
    assert np.shape(sh["position"]) == (3, 16, 2)
    assert len(sh["collisions"]) == 3 and sh["status"] == [0, 0, 0]
    np.testing.assert_allclose(sh["frames_time"][0], np.arange(1, 11) * 20 * 1e-4,
                               rtol=1e-12)


def test_overflow_in_one_member_recovered_for_the_batch(multi):
    ov, ref = multi["overflow"], multi["overflow_ref"]
    assert ov["reallocations"], "the tight list never overflowed: test is vacuous"
    first = ov["reallocations"][0]
    assert first["members"] == [1]
    assert first["statuses"][0] & int(jc.Status.NEIGHBOR_OVERFLOW)
    assert ov["width"] > multi["tight_width"]
    assert ov["status"] == [0, 0, 0]
    # Member 1 collided through the overflow and equals a run with a roomy list.
    # The reference is a bare rollout (no driver): it must not have overflowed itself.
    assert ref["status"] == 0, jc.errors.describe_status(ref["status"])
    assert ref["collisions"] > 0 and ov["collisions"][1] == ref["collisions"]
    np.testing.assert_allclose(ov["position"][1], ref["position"], rtol=0,
                               atol=POS_ATOL)


def test_overflow_that_cannot_be_recovered_names_the_member(multi):
    give_up = multi["give_up"]
    assert give_up is not None
    assert give_up["members"] == [1]
    assert "member 1" in give_up["message"] and "member 0" not in give_up["message"]


def test_nonfinite_member_is_named(multi):
    nf = multi["nonfinite"]
    assert nf is not None
    assert nf["members"] == [1]
    assert nf["status"] & int(jc.Status.NONFINITE)
    assert "member 1: NONFINITE" in nf["message"]


# ---------------------------------------------------------------- host-side helpers
def test_sweep_and_replicate():
    p = jc.Params.tio2(2)
    batch = en.sweep(p, restitution=[0.5, 0.9], gravity=[[0.0, -1.0], [0.0, -2.0]])
    assert en.is_batched_params(batch) and not en.is_batched_params(p)
    np.testing.assert_array_equal(en.parameter(batch, "restitution"), [0.5, 0.9])
    np.testing.assert_array_equal(batch.gravity[:, 1], [-1.0, -2.0])
    np.testing.assert_array_equal(batch.friction, [p.friction] * 2)
    with pytest.raises(ValueError, match="different lengths"):
        en.sweep(p, restitution=[0.5], friction=[0.1, 0.2])
    cfg = jc.Config(dim=2, box=(1.0, 1.0), capacity=2)
    s = jc.init_state(cfg, p, [[0.3, 0.5], [0.7, 0.5]], 0.1)
    b = en.replicate(s, seeds=[1, 2, 3])
    assert en.batch_size(b) == 3
    assert not np.array_equal(b.key[0], b.key[1])
    np.testing.assert_array_equal(b.key[2], jax.random.key_data(jax.random.PRNGKey(3)))
    np.testing.assert_array_equal(en.member(b, 1).position, s.position)


@pytest.mark.parametrize("size, n_dev, want", [(3, 4, 4), (5, 4, 8), (8, 4, 8),
                                               (1, 1, 1), (7, 1, 7)])
def test_padded_size(size, n_dev, want):
    assert en.padded_size(size, n_dev) == want


def test_allocate_pads_members_to_a_shared_width():
    cfg = jc.Config(dim=2, box=(0.02, 0.02), dt=1e-4, capacity=8, drag="none")
    p = jc.Params.tio2(2, fluid_viscosity=0.0)
    sparse = np.array([[2e-3 + 4e-3 * i, 2e-3 + 4e-3 * j] for i in range(4)
                       for j in range(2)])
    dense = np.array([[8e-3 + 1.1e-3 * i, 8e-3 + 1.1e-3 * j] for i in range(4)
                      for j in range(2)])
    states = en.stack([jc.init_state(cfg, p, sparse, 5e-4),
                       jc.init_state(cfg, p, dense, 5e-4)])
    nbrs = en.allocate(cfg, states, extra_capacity=0)
    own = [jc.allocate(cfg, en.member(states, i), cutoff=nbrs.cutoff, skin=nbrs.skin,
                       extra_capacity=0) for i in range(2)]
    assert own[0].idx.shape[1] < own[1].idx.shape[1]
    assert nbrs.idx.shape == (2, 2, own[1].idx.shape[1])
    for i in range(2):
        assert jc.neighbors.listed_pairs(en.member(nbrs, i)) == \
            jc.neighbors.listed_pairs(own[i])
    # The sparse member's extra entries are padding (== capacity, empty).
    row = np.asarray(nbrs.idx[0])
    assert np.all(row[:, own[0].idx.shape[1]:] == cfg.capacity)
    # One treedef for the batch: members share the template's static parts.
    assert jax.tree.structure(en.member(nbrs, 0)) == jax.tree.structure(
        en.member(nbrs, 1))


# ---------------------------------------------------------------- summaries
def test_count_statistics():
    counts = np.array([[16, 14, 10], [16, 12, 8], [16, 13, 6], [16, 13, 8]])
    time = np.tile([0.1, 0.2, 0.3], (4, 1))
    st = en.count_statistics({"n_bodies": counts, "time": time}, "n_bodies")
    np.testing.assert_allclose(st["mean"], [16, 13, 8])
    np.testing.assert_allclose(st["std"], [0, np.std([14, 12, 13, 13], ddof=1),
                                           np.std([10, 8, 6, 8], ddof=1)])
    np.testing.assert_allclose(st["sem"], st["std"] / 2)
    np.testing.assert_array_equal(st["min"], [16, 12, 6])
    np.testing.assert_array_equal(st["max"], [16, 14, 10])
    np.testing.assert_allclose(st["q"][1], [16, 13, 8])
    np.testing.assert_allclose(st["time"], [0.1, 0.2, 0.3])
    with pytest.raises(KeyError, match="largest"):
        en.count_statistics({"n_bodies": counts}, "largest")


def test_largest_distribution_from_state():
    n_primary = jnp.array([[1, 3, 1, 0], [2, 2, 1, 1], [5, 1, 1, 9]], jnp.int32)
    alive = jnp.array([[1, 1, 1, 0], [1, 1, 1, 1], [1, 1, 1, 0]], bool)
    state = jc.ParticleState(
        position=jnp.zeros((3, 4, 2)), velocity=jnp.zeros((3, 4, 2)),
        spin=jnp.zeros((3, 4, 1)), radius=jnp.ones((3, 4)), mass=jnp.ones((3, 4)),
        alive=alive, n_primary=n_primary, time=jnp.zeros(3),
        key=jnp.zeros((3, 2), jnp.uint32))
    d = en.largest_distribution(state)
    np.testing.assert_array_equal(d["sizes"], [3, 2, 5])  # dead slot (9) ignored
    np.testing.assert_array_equal(d["values"], [2, 3, 5])
    np.testing.assert_array_equal(d["counts"], [1, 1, 1])
    np.testing.assert_allclose(d["probability"], [1 / 3] * 3)
    assert d["mean"] == pytest.approx(10 / 3) and d["median"] == 3.0


def test_sensitivity_recovers_a_known_slope():
    rng = np.random.default_rng(0)
    x = np.linspace(0.5, 0.9, 9)
    y_exact = 3.0 - 2.0 * x
    y = np.stack([y_exact, 4.0 * x**2], axis=1)  # two observables
    s = en.sensitivity(x, y)
    np.testing.assert_allclose(s["slope"][0], -2.0, rtol=1e-12)
    np.testing.assert_allclose(s["intercept"][0], 3.0, rtol=1e-12)
    np.testing.assert_allclose(s["r"][0], -1.0, rtol=1e-12)
    assert s["stderr"][0] < 1e-12
    np.testing.assert_allclose(s["slope"][1], np.polyfit(x, y[:, 1], 1)[0], rtol=1e-10)
    np.testing.assert_allclose(s["elasticity"][0], -2.0 * x.mean() / y_exact.mean())
    noisy = en.sensitivity(x, y_exact + rng.normal(0, 0.01, x.size))
    assert abs(noisy["slope"] + 2.0) < 5 * noisy["stderr"]
    with pytest.raises(ValueError, match="constant"):
        en.sensitivity(np.ones(3), np.arange(3.0))


def test_members_with_cell_lists_equal_their_single_runs():
    """Lists rebuilt on sorted cells (400 bodies a member, > 256 slots) under vmap,
    where the list's conditional is a select: the movers' check
    (neighbors.needs_rebuild) and the blocked rebuild run for every member every step.
    Each member of a two-member ensemble ends as its own single run does (collisions,
    wall collisions, positions to 1e-12 m in a 1 m box after 150 steps), with status
    0, and its list was rebuilt on the way (the bodies travel ~4 list radii at 2 m/s
    rms; over 400 steps the gas's collisions grow the rounding to 2e-8 m)."""
    from jaxcoh import initial

    n, dim = 400, 2
    cfg = jc.Config(dim=dim, box=(1.0, 1.0), dt=1e-3, capacity=n, drag="none",
                    cohesion="none", criterion="none", cutoff=0.05, skin=0.02)
    p = jc.Params.tio2(dim, fluid_viscosity=0.0, gravity=(0.0, 0.0), restitution=0.9)
    r = np.full(n, 0.004)
    members = []
    for seed in (1, 2):
        rng = np.random.default_rng(seed)
        members.append(jc.init_state(cfg, p, initial.place(r, cfg.box, rng=seed), r,
                                     velocity=rng.normal(0.0, 2.0, (n, dim))))
    states = en.stack(members)
    ens = en.run(cfg, p, states, 150, chunk_steps=150, record_every=0,
                 devices=jax.devices()[:1])
    assert hasattr(ens.nbrs.rebuild, "sorted_cells")
    for i, st in enumerate(members):
        one = jc.simulate.run(cfg, p, st, 150, chunk_steps=150, record_every=0)
        assert int(ens.totals.status[i]) == 0 and int(one.totals.status) == 0
        assert int(one.totals.pair_collisions) > 50
        assert int(ens.totals.pair_collisions[i]) == int(one.totals.pair_collisions)
        assert int(ens.totals.wall_collisions[i]) == int(one.totals.wall_collisions)
        np.testing.assert_allclose(np.asarray(ens.state.position)[i],
                                   np.asarray(one.state.position), rtol=0, atol=1e-12)
        ref = np.asarray(en.member(ens.nbrs, i).nl.reference_position)
        assert not np.array_equal(ref, np.asarray(st.position))  # rebuilt
