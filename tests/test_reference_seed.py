"""The NumPy plain-loop reference of the seed algorithm agrees with jaxcoh.

Case chosen where both algorithms are accurate: three 2-cm spheres in a 2-D box, no
gravity and no drag (free flight is exact in both), no cohesion, a small dt
(v dt = 4e-5 m, 0.4 % of a radius), a few oblique pair collisions and wall bounces.
The reference detects overlaps at the end of a step (and clamps onto walls), jaxcoh
finds the time of impact, so positions agree to O(v dt) per event: the tolerance is
10 v_max dt over the run; the event counts must be equal.
"""

import os
import sys

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import jaxcoh as jc  # noqa: E402
from benchmarks.reference_seed import simulate_seed  # noqa: E402
from jaxcoh import simulate  # noqa: E402

R = 0.01  # m
RHO = 1920.0  # kg/m^3
BOX = (0.1, 0.1)
DT = 2e-4
N_STEPS = 2000  # 0.4 s
EVERY = 50
POS = np.array([[0.025, 0.05], [0.075, 0.053], [0.05, 0.08]])
VEL = np.array([[0.2, 0.0], [-0.2, 0.0], [0.0, -0.2]])


def test_seed_reference_agrees_with_jaxcoh():
    ref = simulate_seed(POS, VEL, np.full(3, R), RHO, box=BOX, dt=DT, n_steps=N_STEPS,
                        e=0.9, f=0.3, hamaker=0.0, gravity=np.zeros(2),
                        fluid_viscosity=1e-30, fluid_density=0.0, record_every=EVERY)
    config = jc.Config(dim=2, box=BOX, dt=DT, capacity=3, drag="none")
    params = jc.Params.tio2(2, restitution=0.9, friction=0.3, hamaker=0.0,
                            particle_density=RHO, fluid_density=0.0,
                            gravity=np.zeros(2))
    state = jc.init_state(config, params, POS, R, velocity=VEL)
    nbrs = jc.allocate(config, state)
    step = jc.make_step(config)
    run = jax.jit(lambda p, s, n: simulate.rollout(
        step, p, s, n, N_STEPS, record_every=EVERY,
        observe=lambda st, tot: st.position, checkpoint=False))
    final, _, total, frames = run(params, state, nbrs)
    frames = np.asarray(frames)
    assert int(total.status) == 0
    # same events
    assert ref["n_collisions"] >= 2 and ref["n_wall_collisions"] >= 2, (
        "the case must exercise pair and wall collisions")
    assert int(total.pair_collisions) == ref["n_collisions"]
    assert int(total.wall_collisions) == ref["n_wall_collisions"]
    assert int(total.merges) == ref["n_merges"] == 0
    # same trajectories within O(v dt)
    v_max = float(np.max(np.linalg.norm(VEL, axis=1)))
    tol = 10.0 * v_max * DT
    err = np.max(np.linalg.norm(frames - ref["trajectory"], axis=-1))
    assert err < tol, (err, tol)
    # and the same final velocities within the O(v dt)-induced angle error
    dv = np.max(np.abs(np.asarray(final.velocity) - ref["velocity"]))
    assert dv < 0.05 * v_max, dv
    assert jnp.all(final.alive)
