"""The followers' formulations side by side: formation times, overshoot and ringing.

Runs Example One (line) and Two (spiral) under P2 and P3 with the paper's formulation (the
double integrator) and the lag-aware one, with and without the separation constraints, and
prints for each the worst follower's time to formation, follower 3's overshoot past its slot
along x (the axis it crosses), how often its error rises again above 0.1 m (ringing), and the
closest approach of any two vehicles. ``--figure FILE`` also draws Example One, P2, follower 3:
its formation error and its pitch against the pitch it was asked for, both formulations.

    .venv/bin/python bench/follower_formulations.py [--figure docs/follower-formulations.png]
"""

from __future__ import annotations

import argparse
import logging
import tempfile
from pathlib import Path

import numpy as np

from gcs.control.follower_mpc import FollowerFormulation, FollowerMpcConfig, InfoPattern, SeparationConfig
from gcs.runlog import read_run_log
from sitl.offline import OfflineConfig, simulate_to_dir
from sitl.scenarios import builtin_scenario


def _rebounds(error_m: np.ndarray, above_m: float = 0.1) -> int:
    e = error_m[int(np.argmax(error_m < 1.0)):]
    return int(np.count_nonzero((e[1:-1] > e[:-2]) & (e[1:-1] >= e[2:]) & (e[1:-1] > above_m)))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--figure", default=None, help="write the Example One figure here (PNG)")
    args = ap.parse_args()
    logging.basicConfig(level=logging.WARNING)
    logs = {}
    print(f"{'case':<34}{'formed s':>9}{'f3 overshoot m':>16}{'f3 rebounds':>12}{'min sep m':>11}")
    with tempfile.TemporaryDirectory() as tmp:
        for name in ("line", "spiral"):
            for info in InfoPattern:
                for avoid in (False, True):
                    for form in FollowerFormulation:
                        cfg = OfflineConfig(builtin_scenario(name), info, follower=FollowerMpcConfig(
                            formulation=form, separation=SeparationConfig(enabled=avoid)))
                        out = Path(tmp) / f"{name}-{info.value}-{avoid}-{form.value}"
                        m = simulate_to_dir(cfg, out, figures=False)
                        log = read_run_log(out / "run.csv")
                        f3 = log.vehicles[3]
                        overshoot = float(max(0.0, -(f3["x_m"] - f3["target_x_m"]).min()))
                        times = [f["time_to_formation_s"] for f in m["followers"]]
                        worst = None if None in times else max(times)
                        label = f"{name} {'P2' if info is InfoPattern.FULL else 'P3'} " \
                                f"{form.value}{' +avoid' if avoid else ''}"
                        print(f"{label:<34}{worst!s:>9}{overshoot:>16.2f}{_rebounds(f3['error_m']):>12d}"
                              f"{m['min_separation_m']:>11.2f}", flush=True)
                        if name == "line" and info is InfoPattern.FULL and not avoid:
                            logs[form] = log
        if args.figure:
            _figure(logs, Path(args.figure))
            print(f"wrote {args.figure}")
    return 0


def _figure(logs, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax1, ax2) = plt.subplots(2, 1, figsize=(8, 6), sharex=True)
    for form, style in ((FollowerFormulation.PAPER, "tab:red"), (FollowerFormulation.LAG_AWARE, "tab:blue")):
        f3 = logs[form].vehicles[3]
        t = f3["t_s"]
        ax1.plot(t, f3["error_m"], color=style, label=f"{form.value}")
        ax2.plot(t, np.degrees(f3["pitch_rad"]), color=style, label=f"{form.value}: pitch")
        ax2.step(t, np.degrees(f3["target_pitch_rad"]), where="post", color=style, ls=":", lw=1,
                 label=f"{form.value}: pitch asked for (eq. (21))")
    ax1.axhline(0.1, color="k", lw=0.8, ls="--")
    ax1.set_ylabel("follower 3 formation error, m")
    ax1.set_ylim(0, 2)
    ax1.legend()
    ax2.set_ylabel("pitch, deg")
    ax2.set_xlabel("t, s")
    ax2.set_xlim(0, 15)
    ax2.legend(fontsize=7, ncol=2)
    fig.suptitle("Example One, P2, no separation constraints: paper vs lag-aware P2")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=90)


if __name__ == "__main__":
    raise SystemExit(main())
