"""Fit both cohesion laws to the same JKR-shaped rebound curve (one command).

    python calibration/fit_jkr_curve.py

Runs ``jaxcoh calibrate calibration/cases/rebound.toml calibration/data/rebound_pair_jkr.csv
--fit e,kappa --law LAW`` for ``LAW`` = ``jkr`` (the energy-based law the data were made
with) and ``consistent`` (the Kosinski-Hoffmann impulse law), writing the reports
(figure with residuals) under ``calibration/out/jkr_curve_<law>/``, and prints the
sticking speed each fit implies next to the truth's.
"""

import subprocess
import sys
from pathlib import Path

HERE = Path(__file__).parent


def main(argv=None):
    data = HERE / "data" / "rebound_pair_jkr.csv"
    if not data.exists():
        subprocess.run([sys.executable, str(HERE / "make_data.py"), data.name], check=True)
    import json

    import jaxcoh as jc
    from jaxcoh import agglomerate, cli

    status = 0
    m = jc.state.sphere_mass(0.5e-6, 4230.0)
    truth = jc.Params.tio2(2, restitution=0.83)
    cfg = {law: jc.Config(cohesion=law) for law in ("jkr", "consistent")}
    print("truth v_crit (jkr law): "
          f"{agglomerate.critical_velocity(cfg['jkr'], truth, m, m, 0.5e-6, 0.5e-6):.4g}"
          " m/s")
    for law in ("jkr", "consistent"):
        out = HERE / "out" / f"jkr_curve_{law}"
        status |= cli.main(["calibrate", str(HERE / "cases" / "rebound.toml"), str(data),
                            "--fit", "e,kappa", "--law", law, "--out", str(out)])
        est = json.loads((out / "fit.json").read_text())["estimate"]
        p = truth.replace(restitution=est["restitution"],
                          hamaker=est["cohesion_strength"] * truth.contact_distance**2)
        vc = agglomerate.critical_velocity(cfg[law], p, m, m, 0.5e-6, 0.5e-6)
        print(f"{law}: e = {est['restitution']:.4f}, kappa = "
              f"{est['cohesion_strength']:.4g} N/m, v_crit = {vc:.4g} m/s")
    return status


if __name__ == "__main__":
    import jax

    jax.config.update("jax_enable_x64", True)
    sys.exit(main())
