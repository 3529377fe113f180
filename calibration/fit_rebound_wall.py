"""Fit e to particle-wall rebound data, in one command:
``python calibration/fit_rebound_wall.py``.

Walls carry no cohesion, so these data determine e alone; the report is written under
``calibration/out/rebound_wall/``.
"""

import subprocess
import sys
from pathlib import Path

HERE = Path(__file__).parent

if __name__ == "__main__":
    import jax

    jax.config.update("jax_enable_x64", True)
    data = HERE / "data" / "rebound_wall.csv"
    if not data.exists():
        subprocess.run([sys.executable, str(HERE / "make_data.py")], check=True)
    from jaxcoh import cli

    sys.exit(cli.main(["calibrate", str(HERE / "cases" / "rebound.toml"), str(data),
                       "--fit", "e", "--out", str(HERE / "out" / "rebound_wall")]))
