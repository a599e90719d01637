"""``mavswarm simulate``: the offline runner's command-line adapter (flags in, a summary and an exit code out)."""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

from gcs.control.follower_mpc import FollowerFormulation, FollowerMpcConfig, QpBackend, SeparationConfig
from gcs.control.info import InfoPattern
from gcs.control.leader_nmpc import LeaderMpcConfig, LeaderScheme
from gcs.control.shapes import FormationShape
from sitl.offline import OfflineConfig, simulate_to_dir
from sitl.scenario_faults import schedule_with_flags
from sitl.scenarios import Scenario, resolve_scenario
from sitl.vehicle_models import FollowerModel
from vehicles.dynamics import DynamicsModel

__all__ = ["run", "config_from_args", "follower_config_from_args", "summary_lines"]

log = logging.getLogger(__name__)


def follower_config_from_args(args: argparse.Namespace, scenario: Scenario) -> FollowerMpcConfig:
    """P2/P3's settings from ``--follower-formulation``, ``--follower-qp`` and
    ``--no-avoidance``, with the scenario's d_safe."""
    return FollowerMpcConfig(
        formulation=FollowerFormulation(getattr(args, "follower_formulation", "lag-aware")),
        backend=QpBackend(getattr(args, "follower_qp", "daqp")),
        separation=SeparationConfig(enabled=not getattr(args, "no_avoidance", False), d_safe_m=scenario.d_safe_m))


def config_from_args(args: argparse.Namespace) -> OfflineConfig:
    scenario = resolve_scenario(args.scenario)
    if args.followers is not None:
        scenario = scenario.with_followers(args.followers, shape=FormationShape(args.shape))
    follower = follower_config_from_args(args, scenario)
    return OfflineConfig(scenario, InfoPattern(args.info), args.duration, DynamicsModel(args.model),
                         leader=LeaderMpcConfig(scheme=LeaderScheme(args.leader_scheme)), follower=follower,
                         follower_model=FollowerModel(args.follower_model),
                         links=schedule_with_flags(args, scenario.faults.links))


def run(args: argparse.Namespace) -> int:
    config = config_from_args(args)  # ValueError -> one-line error, exit 2 (mavswarm.cli)
    out = Path(args.out)
    metrics = simulate_to_dir(config, out, figures=not args.no_figures, figure_format=args.figure_format,
                              progress=not args.no_progress and sys.stderr.isatty())
    for line in summary_lines(metrics, config.info):
        print(line)
    print(f"wrote {out / 'metrics.json'}, {out / 'run.csv'}" + ("" if args.no_figures else f", {out / 'figures'}/"))
    return 0


def summary_lines(metrics: dict, info: InfoPattern) -> list[str]:
    """A run's story in a few lines, from its ``metrics.json`` (``simulate`` and ``demo --headless``)."""
    lead = metrics["leader"]
    lines = [f"{metrics['scenario']} / {metrics['info']}: leader error {lead['tracking_error_final_m']:.2e} m "
             f"(tracking from {lead['time_to_track_s']} s), P1 median {lead['solve_ms']['median']:.2f} ms"]
    for f in metrics["followers"]:
        lines.append(f"  follower {f['sysid']}: formation error {f['formation_error_final_m']:.2e} m "
                     f"(formed at {f['time_to_formation_s']} s), {info.problem} "
                     f"median {f['upper_solve_ms']['median']:.3f} ms")
    parts = ", ".join(f"{k} {v:.2f}" for k, v in sorted(metrics.get("wall_parts_s", {}).items(),
                                                           key=lambda kv: -kv[1]))
    wall = f", wall {metrics['wall_s']:.2f} s ({parts})" if "wall_s" in metrics else ""
    figs = f", figures {metrics['figures_wall_s']:.2f} s" if "figures_wall_s" in metrics else ""
    fallbacks = f", fallbacks {metrics['fallbacks']}" if "fallbacks" in metrics else ""
    lines.append(f"constraint violations {metrics['constraint_violations']}{fallbacks}, "
                 f"neighbour traffic {metrics['neighbour_bytes_per_s']:.0f} B/s{wall}{figs}")
    return lines
