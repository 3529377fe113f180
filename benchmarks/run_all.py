"""Run every benchmark with --json, save benchmarks/results/*.json, draw the plots.

Usage (from the repository root; ``make bench`` runs the first form)::

  python benchmarks/run_all.py              # full sizes (long on a CPU)
  python benchmarks/run_all.py --quick      # every script in --quick mode
  python benchmarks/run_all.py --plots-only # redraw PNGs from the saved JSON
  python benchmarks/run_all.py --only throughput,roofline

Each script runs in its own process (so JAX settings and memory do not leak between
them); a script that fails or is missing is reported and skipped, the others still
run. The plots (log-log cost against N) go to ``benchmarks/results/*.png``.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
RESULTS = os.path.join(HERE, "results")

#: (name, script, extra args); gradient.py is optional (skipped when missing).
#: ``--profile`` (8 more jaxcoh configurations at N = 1e4) is left out of --quick runs.
SCRIPTS = [
    ("throughput", "throughput.py", ["--profile"]),
    ("reference_seed", "reference_seed.py", []),
    ("vs_lammps", "vs_lammps.py", []),
    ("roofline", "roofline.py", []),
    ("ensemble", "ensemble.py", []),
    ("gradient", "gradient.py", []),
    ("startup", "startup.py", []),
    ("rebuild", "rebuild.py", []),
    ("placement", "placement.py", []),
    ("phases", "phases.py", []),
]


def run_script(name, script, extra, quick, timeout):
    path = os.path.join(HERE, script)
    if not os.path.exists(path):
        return dict(name=name, skipped=f"{script} missing")
    if quick:
        extra = [a for a in extra if a != "--profile"]
    cmd = [sys.executable, path, "--json"] + (["--quick"] if quick else []) + extra
    t0 = time.perf_counter()
    try:
        proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True,
                              timeout=timeout)
    except subprocess.TimeoutExpired:
        return dict(name=name, error=f"timed out after {timeout} s")
    wall = time.perf_counter() - t0
    if proc.returncode != 0:
        return dict(name=name, error=f"exit {proc.returncode}",
                    stderr=proc.stderr[-2000:])
    lines = [ln for ln in proc.stdout.splitlines() if ln.strip().startswith("{")]
    if not lines:
        return dict(name=name, error="no JSON object on stdout",
                    stdout=proc.stdout[-2000:])
    data = json.loads(lines[-1])
    data.setdefault("wall_s", wall)
    with open(os.path.join(RESULTS, f"{name}.json"), "w") as fh:
        json.dump(data, fh, indent=1)
    return dict(name=name, ok=True, wall_s=wall)


def _load(name):
    path = os.path.join(RESULTS, f"{name}.json")
    if not os.path.exists(path):
        return None
    try:
        with open(path) as fh:
            return json.load(fh)
    except (OSError, ValueError):
        return None


def plots():
    """Log-log plots of cost against N from whatever results exist."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    made = []
    tp = _load("throughput")
    if tp and tp.get("cases"):
        fig, ax = plt.subplots(figsize=(5.5, 4))
        for dim, mark in ((2, "o"), (3, "s")):
            rows = sorted((c for c in tp["cases"] if c["dim"] == dim),
                          key=lambda c: c["N"])
            if not rows:
                continue
            n = [c["N"] for c in rows]
            ax.loglog(n, [c["jaxcoh_s_per_step"] for c in rows], mark + "-",
                      label=f"jaxcoh {dim}-D")
            ax.loglog(n, [c["jaxmd_s_per_step"] for c in rows], mark + "--",
                      label=f"jax-md soft sphere {dim}-D")
        ax.set_xlabel("N particles")
        ax.set_ylabel("wall s per step")
        ax.set_title("Step cost, same neighbour list")
        ax.legend(fontsize=8)
        ax.grid(True, which="both", alpha=0.3)
        fig.tight_layout()
        fig.savefig(os.path.join(RESULTS, "throughput.png"), dpi=120)
        plt.close(fig)
        made.append("throughput.png")
    rs = _load("reference_seed")
    if rs and rs.get("cases"):
        fig, ax = plt.subplots(figsize=(5.5, 4))
        n = [c["N"] for c in rs["cases"]]
        ax.loglog(n, [c["seed_s_per_step"] for c in rs["cases"]], "o-",
                  label=f"seed loop (NumPy), slope {rs['exponent_seed']:.2f}")
        ax.loglog(n, [c["jaxcoh_s_per_step"] for c in rs["cases"]], "s-",
                  label=f"jaxcoh, slope {rs['exponent_jaxcoh']:.2f}")
        slope = rs.get("exponent_jaxcoh_scaling", rs.get("exponent_jaxcoh_1e3_1e6"))
        if rs.get("jaxcoh_scaling") and slope is not None:
            sc = rs["jaxcoh_scaling"]
            lo, hi = min(r["N"] for r in sc), max(r["N"] for r in sc)
            ax.loglog([r["N"] for r in sc], [r["jaxcoh_s_per_step"] for r in sc],
                      "s:", label=f"jaxcoh alone {lo:.0e}..{hi:.0e}, slope "
                      f"{slope:.2f}")
        ax.set_xlabel("N particles")
        ax.set_ylabel("wall s per step")
        ax.set_title("Seed algorithm vs jaxcoh (3-D, same dt)")
        ax.legend(fontsize=8)
        ax.grid(True, which="both", alpha=0.3)
        fig.tight_layout()
        fig.savefig(os.path.join(RESULTS, "reference_seed.png"), dpi=120)
        plt.close(fig)
        made.append("reference_seed.png")
    vl = _load("vs_lammps")
    if vl and vl.get("cases"):
        fig, ax = plt.subplots(figsize=(5.5, 4))
        n = [c["N"] for c in vl["cases"]]
        ax.loglog(n, [1.0 / c["jaxcoh_sim_s_per_wall_s"] for c in vl["cases"]], "s-",
                  label=f"jaxcoh (dt = {vl['cases'][0]['jaxcoh_dt']:.1e} s)")
        ax.loglog(n, [1.0 / c["lammps_sim_s_per_wall_s"] for c in vl["cases"]], "o-",
                  label=f"LAMMPS JKR (dt = {vl['cases'][0]['lammps_dt']:.1e} s)")
        ax.set_xlabel("N particles")
        ax.set_ylabel("wall s per simulated s")
        ax.set_title("Cohesive TiO2 box, each code at its dt")
        ax.legend(fontsize=8)
        ax.grid(True, which="both", alpha=0.3)
        fig.tight_layout()
        fig.savefig(os.path.join(RESULTS, "vs_lammps.png"), dpi=120)
        plt.close(fig)
        made.append("vs_lammps.png")
    return made


def markdown():
    """Markdown tables of the saved results (for benchmarks/README.md)."""
    out = []
    tp = _load("throughput")
    if tp and tp.get("cases"):
        out += ["| dim | N | jaxcoh psps | jax-md soft-sphere psps | ratio |",
                "|---|---|---|---|---|"]
        out += [f"| {c['dim']} | {c['N']} | {c['jaxcoh_psps']:.3g} | "
                f"{c['jaxmd_softsphere_psps']:.3g} | {c['ratio']:.2f} |"
                for c in tp["cases"]]
        out.append("")
    rs = _load("reference_seed")
    if rs and rs.get("cases"):
        out += ["| N | seed s/step | jaxcoh s/step | speed-up |", "|---|---|---|---|"]
        out += [f"| {c['N']} | {c['seed_s_per_step']:.3g} | "
                f"{c['jaxcoh_s_per_step']:.3g} | {c['speedup']:.0f} |"
                for c in rs["cases"]]
        out.append(f"\nexponents: seed {rs['exponent_seed']:.2f}, jaxcoh "
                   f"{rs['exponent_jaxcoh']:.2f}\n")
        slope = rs.get("exponent_jaxcoh_scaling", rs.get("exponent_jaxcoh_1e3_1e6"))
        if rs.get("jaxcoh_scaling") and slope is not None:
            out += ["| N (jaxcoh alone) | jaxcoh s/step |", "|---|---|"]
            out += [f"| {r['N']} | {r['jaxcoh_s_per_step']:.3g} |"
                    for r in rs["jaxcoh_scaling"]]
            out.append(f"\njaxcoh exponent {slope:.2f}\n")
            out += [f"local slope {a['N'][0]}..{a['N'][1]}: {a['slope']:.2f}"
                    for a in rs.get("local_slopes", [])]
            out += [f"N = {r['N']} refused: {r['error']}"
                    for r in rs.get("jaxcoh_scaling_refused", [])]
    vl = _load("vs_lammps")
    if vl and vl.get("cases"):
        out += ["| N | LAMMPS dt | jaxcoh dt | LAMMPS psps | jaxcoh psps | "
                "LAMMPS sim s/wall s | jaxcoh sim s/wall s | ratio |",
                "|---|---|---|---|---|---|---|---|"]
        out += [f"| {c['N']} | {c['lammps_dt']:.2g} | {c['jaxcoh_dt']:.2g} | "
                f"{c['lammps_psps']:.3g} | {c['jaxcoh_psps']:.3g} | "
                f"{c['lammps_sim_s_per_wall_s']:.3g} | "
                f"{c['jaxcoh_sim_s_per_wall_s']:.3g} | {c['ratio']:.3g} |"
                for c in vl["cases"]]
        out.append("")
    rf = _load("roofline")
    if rf:
        out.append(f"roofline N={rf['N']}: bandwidth {rf['bandwidth_gbs']:.2f} GB/s, "
                   f"{rf['bytes_per_particle_step']:.0f} B and "
                   f"{rf['flops_per_particle_step']:.0f} flop per particle-step, "
                   f"achieved {rf['achieved_gbs']:.2f} GB/s = {rf['fraction']:.1%}")
    return "\n".join(out)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true")
    p.add_argument("--plots-only", action="store_true")
    p.add_argument("--markdown", action="store_true", help="print result tables")
    p.add_argument("--only", default=None, help="comma list of benchmark names")
    p.add_argument("--timeout", type=float, default=7200.0, help="per script, s")
    args = p.parse_args(argv)
    os.makedirs(RESULTS, exist_ok=True)
    if args.markdown:
        print(markdown())
        return 0
    summary = []
    if not args.plots_only:
        only = set(args.only.split(",")) if args.only else None
        for name, script, extra in SCRIPTS:
            if only and name not in only:
                continue
            print(f"[bench] {name} ...", flush=True)
            res = run_script(name, script, extra, args.quick, args.timeout)
            print(f"[bench] {name}: {res}", flush=True)
            summary.append(res)
    made = plots()
    print(f"[bench] plots: {made}", flush=True)
    failed = [r for r in summary if r.get("error")]
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
