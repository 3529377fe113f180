"""The step's phases are named in its program, and benchmarks/phases.py sums an XLA
trace's self times by them (benchmarks/phases.py; no timing is asserted here)."""

import gzip
import json
import re

import jax
import numpy as np

import jaxcoh as jc
from benchmarks import phases
from jaxcoh import initial
from tests._util import no_fluid


def test_every_phase_of_the_step_is_named_in_its_program():
    # A box of 8 spheres with drag, gravity and cohesion: every phase is traced.
    box = (0.2, 0.2)
    cfg = jc.Config(dim=2, box=box, dt=2e-3, capacity=8, drag="stokes")
    p = no_fluid(dim=2, restitution=0.8, friction=0.3)
    rng = np.random.default_rng(0)
    r = rng.uniform(0.008, 0.012, 8)
    st = jc.init_state(cfg, p, initial.place(r, box, rng=0), r,
                       velocity=rng.normal(0, 0.5, (8, 2)))
    nbrs = jc.allocate(cfg, st)
    text = jax.jit(jc.make_step(cfg)).lower(p, st, nbrs).as_text(debug_info=True)
    names = set(re.findall(r'loc\("([^"]*)"', text))
    found = {phases.phase_of(n) for n in names}
    assert set(phases.PHASES) <= found, set(phases.PHASES) - found
    # settle's solvers are nested in it: the innermost name counts.
    assert any("settle" in n.split("/") and phases.phase_of(n) == "rest" for n in names)


def test_phase_of_is_the_innermost_phase_named():
    assert phases.phase_of("jit(f)/while/body/settle/cond/branch_0_fun/rest/add") == "rest"
    assert phases.phase_of("jit(f)/while/body/rounds/while/body/mul") == "rounds"
    assert phases.phase_of("jit(f)/while/body/add") == "other"
    # a name that merely contains a phase's name is not that phase
    assert phases.phase_of("jit(f)/restart/listing") == "other"


def test_self_times_subtract_the_events_nested_in_each(tmp_path):
    # One thread: a while (0-100 us) holding a fusion (10-40) and a cond (50-90)
    # that holds a copy (60-70); another thread: a fusion of 5 us.
    ev = [dict(ph="X", pid=1, tid=1, name="while.1", ts=0, dur=100),
          dict(ph="X", pid=1, tid=1, name="fusion.1", ts=10, dur=30),
          dict(ph="X", pid=1, tid=1, name="cond.1", ts=50, dur=40),
          dict(ph="X", pid=1, tid=1, name="copy.1", ts=60, dur=10),
          dict(ph="X", pid=1, tid=2, name="fusion.1", ts=20, dur=5),
          dict(ph="i", pid=1, tid=1, name="marker", ts=5)]
    d = tmp_path / "plugins" / "profile" / "run"
    d.mkdir(parents=True)
    with gzip.open(d / "host.trace.json.gz", "wt") as f:
        json.dump({"traceEvents": ev}, f)
    own, count = phases.self_times(str(tmp_path))
    assert dict(own) == {"while.1": 30, "fusion.1": 35, "cond.1": 30, "copy.1": 10}
    assert dict(count) == {"while.1": 1, "fusion.1": 2, "cond.1": 1, "copy.1": 1}


def test_op_phases_reads_each_instruction_s_op_name():
    hlo = ('  %add.1 = f32[4]{0} add(%a, %b), metadata={op_name="jit(f)/rounds/add"}\n'
           '  ROOT %fusion.2 = f32[4]{0} fusion(%add.1), kind=kLoop, '
           'metadata={op_name="jit(f)/settle/project/mul" stack_frame_id=3}\n'
           '  %copy.3 = f32[4]{0} copy(%fusion.2)\n')
    assert phases.op_phases(hlo) == {"add.1": "rounds", "fusion.2": "project"}
