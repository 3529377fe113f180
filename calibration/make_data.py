"""Write the example datasets of this folder (synthetic, known truth, stated noise).

    python calibration/make_data.py

Truth: rutile TiO2 (Params.tio2) with e = 0.83, A = 1.5e-19 J, D_c = 0.4 nm
(kappa = A / D_c^2 = 0.9375 N/m). Data are the engine's own output at the truth plus
Gaussian noise of the stated sigma (seeded, so the files are reproducible):

* data/rebound_pair.csv: 12 head-on impacts of two 1 um spheres, 0.25-2.5 m/s,
  sigma = 0.01 m/s on the rebound speed (-> e and kappa);
* data/rebound_pair_exact.csv: the same without noise;
* data/rebound_wall.csv: 8 wall impacts of a 1 um sphere, sigma = 0.01 m/s (-> e only;
  walls have no cohesion);
* data/rebound_pair_jkr.csv: a JKR-shaped curve, 12 head-on impacts of two 1 um
  spheres from just above the JKR sticking speed (0.0415 m/s at the truth) to 0.5 m/s,
  made with the energy-based JKR law (``cohesion = "jkr"``,
  v+ = e sqrt(v^2 - v_crit^2)), sigma = 0.002 m/s (-> both laws fitted to it).
"""

from pathlib import Path

import jax
import numpy as np

jax.config.update("jax_enable_x64", True)

import jaxcoh as jc  # noqa: E402
from jaxcoh import calibrate as cal  # noqa: E402

HERE = Path(__file__).parent
TRUTH = dict(restitution=0.83, hamaker=1.5e-19, contact_distance=0.4e-9)
RADIUS = 0.5e-6
UNITS = dict(impact_speed="m/s", rebound_speed="m/s", sigma="m/s")


def rebound(kind, speeds, sigma, seed, name, cohesion="consistent"):
    truth = jc.Params.tio2(2, **TRUTH)
    pr = cal.rebound_problem(kind, speeds, np.zeros_like(speeds), RADIUS,
                             cohesion=cohesion)
    y = np.asarray(pr.predict(truth))
    rng = np.random.default_rng(seed)
    noisy = y + sigma * rng.normal(size=y.size) if sigma else y
    cols = dict(impact_speed=speeds, rebound_speed=noisy)
    if sigma:
        cols["sigma"] = np.full(y.size, sigma)
    comment = (f"synthetic {kind} rebound data from jaxcoh at e = 0.83, A = 1.5e-19 J, "
               f"D_c = 0.4 nm;\nGaussian noise sigma = {sigma} m/s, seed {seed}")
    if cohesion != "consistent":
        comment += f"; cohesion law {cohesion!r}"
    return cal.write_table(HERE / "data" / name, f"rebound_{kind}", cols, UNITS,
                           meta=dict(radius=RADIUS), comment=comment)


TABLES = {
    "rebound_pair.csv": lambda: rebound("pair", np.geomspace(0.25, 2.5, 12), 0.01, 1,
                                        "rebound_pair.csv"),
    "rebound_pair_exact.csv": lambda: rebound("pair", np.geomspace(0.25, 2.5, 12), 0.0,
                                              0, "rebound_pair_exact.csv"),
    "rebound_wall.csv": lambda: rebound("wall", np.geomspace(0.25, 2.5, 8), 0.01, 2,
                                        "rebound_wall.csv"),
    "rebound_pair_jkr.csv": lambda: rebound("pair", np.geomspace(0.045, 0.5, 12), 0.002,
                                            3, "rebound_pair_jkr.csv", cohesion="jkr"),
}


def main(names=None):
    """Write the tables ``names`` (default: all), e.g. ``rebound_pair_jkr.csv``."""
    for name in names or TABLES:
        print("wrote", TABLES[name]())


if __name__ == "__main__":
    import sys

    main(sys.argv[1:])
