"""Fit e and kappa = A / D_c^2 to particle-particle rebound data (one command).

    python calibration/fit_rebound_pair.py            # e, kappa from the noisy data
    python calibration/fit_rebound_pair.py --ridge    # e, A, D_c: reports the ridge

Runs ``jaxcoh calibrate calibration/cases/rebound.toml calibration/data/rebound_pair.csv
--fit ...`` (making the data first if missing) and writes the report under
``calibration/out/rebound_pair[_ridge]/``.
"""

import subprocess
import sys
from pathlib import Path

HERE = Path(__file__).parent


def main(argv=None):
    argv = sys.argv[1:] if argv is None else argv
    ridge = "--ridge" in argv
    data = HERE / "data" / "rebound_pair.csv"
    if not data.exists():
        subprocess.run([sys.executable, str(HERE / "make_data.py")], check=True)
    from jaxcoh import cli

    fit = "e,hamaker,contact_distance" if ridge else "e,kappa"
    out = HERE / "out" / ("rebound_pair_ridge" if ridge else "rebound_pair")
    return cli.main(["calibrate", str(HERE / "cases" / "rebound.toml"), str(data),
                     "--fit", fit, "--out", str(out)])


if __name__ == "__main__":
    import jax

    jax.config.update("jax_enable_x64", True)
    sys.exit(main())
