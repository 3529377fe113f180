"""Shapes never change: a 4096-slot run that merges compiles its chunk once."""

import numpy as np

import jaxcoh as jc
from jaxcoh import initial
from tests._util import no_fluid


def test_4096_slot_merging_run_compiles_once():
    n = 4096
    box = (1.6e-3, 1.6e-3)
    cfg = jc.Config(dim=2, box=box, dt=2e-5, capacity=n, drag="none",
                    criterion="kh_impulse")
    p = no_fluid(gravity=False, restitution=0.5, hamaker=1.5e-19,
                 contact_distance=0.2e-9)
    rng = np.random.default_rng(0)
    r = rng.uniform(4e-6, 6e-6, n)
    pos = initial.place(r, box, rng=0)
    vel = rng.normal(0, 0.05, (n, 2))
    st = jc.init_state(cfg, p, pos, r, velocity=vel)
    runner = jc.simulate.Runner(cfg, chunk_steps=50, record_every=0)
    res = jc.simulate.run(cfg, p, st, 150, runner=runner, record_every=0)
    assert res.reallocations == 0
    assert int(res.totals.merges) > 20
    alive = np.asarray(res.state.alive)
    assert alive.sum() == n - int(res.totals.merges)
    assert res.state.position.shape == (n, 2)  # slots masked, never removed
    assert runner._chunk._cache_size() == 1
