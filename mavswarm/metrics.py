"""``mavswarm metrics DIR``: rebuild metrics.json from a run directory's run log.

A service killed mid-run (SIGKILL) leaves ``run.csv``, ``latency.csv``, the ``.tlog`` files
and ``faults.json`` complete up to its last step, but no ``metrics.json``; this computes it
again (docs/metrics.md; ``rebuilt_from_run_log: true``), for every ``run*.csv`` of the
directory (a spread swarm's ``run-<sysid>.csv`` too).
"""

from __future__ import annotations

import argparse
from pathlib import Path

from gcs.service.record import rebuild_metrics

__all__ = ["run"]


def run(args: argparse.Namespace) -> int:
    d = Path(args.dir)
    if not d.is_dir():
        raise ValueError(f"{d}: not a directory")
    logs = sorted(d.glob("run*.csv"))
    if not logs:
        raise ValueError(f"{d}: no run log (run.csv or run-<sysid>.csv) to rebuild metrics from")
    for path in logs:
        suffix = path.stem[len("run"):]
        m = rebuild_metrics(d, suffix, scenario=args.scenario, info=args.info)
        lead = m.get("leader")
        parts = [f"leader error {lead['tracking_error_final_m']:.3f} m"] if lead else []
        parts += [f"follower {f['sysid']} error {f['formation_error_final_m']:.3f} m" for f in m["followers"]]
        print(f"wrote {d / f'metrics{suffix}.json'} ({m['control_steps']} steps: {', '.join(parts)})")
    return 0
