"""``mavswarm simulate``: the offline runner from the command line."""

from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path

from gcs.control.follower_mpc import InfoPattern
from gcs.control.leader_nmpc import LeaderMpcConfig, LeaderScheme
from sitl.offline import OfflineConfig, simulate_to_dir
from sitl.scenarios import resolve_scenario
from vehicles.dynamics import DynamicsModel

__all__ = ["run", "config_from_args"]

log = logging.getLogger(__name__)


def config_from_args(args: argparse.Namespace) -> OfflineConfig:
    scenario = resolve_scenario(args.scenario)
    if args.followers is not None:
        scenario = scenario.with_followers(args.followers)
    return OfflineConfig(scenario, InfoPattern(args.info), args.duration, DynamicsModel(args.model),
                         leader=LeaderMpcConfig(scheme=LeaderScheme(args.leader_scheme)))


def run(args: argparse.Namespace) -> int:
    config = config_from_args(args)  # ValueError -> one-line error, exit 2 (mavswarm.cli)
    out = Path(args.out)
    metrics = simulate_to_dir(config, out, figures=not args.no_figures,
                              progress=not args.no_progress and sys.stderr.isatty())
    lead = metrics["leader"]
    print(f"{config.scenario.name} / {config.info.value}: leader error {lead['tracking_error_final_m']:.2e} m "
          f"(tracking from {lead['time_to_track_s']} s), P1 median {lead['solve_ms']['median']:.2f} ms")
    for f in metrics["followers"]:
        print(f"  follower {f['sysid']}: formation error {f['formation_error_final_m']:.2e} m "
              f"(formed at {f['time_to_formation_s']} s), P{2 if config.info is InfoPattern.FULL else 3} "
              f"median {f['upper_solve_ms']['median']:.3f} ms")
    print(f"constraint violations {metrics['constraint_violations']}, fallbacks {metrics['fallbacks']}, "
          f"neighbour traffic {metrics['neighbour_bytes_per_s']:.0f} B/s, wall {metrics['wall_s']:.2f} s")
    print(f"wrote {out / 'metrics.json'}, {out / 'run.csv'}" + ("" if args.no_figures else f", {out / 'figures'}/"))
    return 0
