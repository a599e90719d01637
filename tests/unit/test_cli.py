"""The command line's contract: one line per error (the reason first, no usage), a port in
use names the flag that moves it, ``--version``, and every default in ``--help``."""

from __future__ import annotations

import argparse
import re
import socket
import subprocess
import sys
from pathlib import Path

import pytest

from mavswarm.cli import build_parser
from sitl.launcher import free_base_port
from sitl.scenarios import resolve_scenario

REPO = Path(__file__).resolve().parents[2]


def mavswarm(*argv: str, timeout_s: float = 120.0) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "mavswarm", *argv], cwd=REPO, capture_output=True, text=True,
                          timeout=timeout_s)


def one_error_line(proc: subprocess.CompletedProcess, prog: str) -> str:
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1, proc.stderr
    assert lines[0].startswith(f"{prog}: error: "), lines[0]
    assert "usage:" not in proc.stderr and "Traceback" not in proc.stderr
    return lines[0]


@pytest.mark.parametrize("argv, prog, reason", [
    (["demo", "--speedup", "-1"], "mavswarm demo", "argument --speedup: must be a finite number > 0"),
    (["demo", "--info", "partial"], "mavswarm demo", "argument --info: invalid choice: 'partial'"),
    (["demo", "--no-such-flag"], "mavswarm demo", "unrecognized arguments: --no-such-flag"),
    (["vehicle"], "mavswarm vehicle", "the following arguments are required: --sysid"),
    (["sitl", "--vehicles", "x"], "mavswarm sitl", "argument --vehicles: not an integer"),
    (["simulate", "--out", "o", "--figure-format", "gif"], "mavswarm simulate", "argument --figure-format"),
    (["nosuch"], "mavswarm", "argument COMMAND: invalid choice: 'nosuch'"),
    ([], "mavswarm", "the following arguments are required: COMMAND"),
])
def test_argument_errors_are_one_line_reason_first(argv, prog, reason):
    proc = mavswarm(*argv, timeout_s=60)
    assert proc.returncode == 2 and proc.stdout == ""
    line = one_error_line(proc, prog)
    assert line.startswith(f"{prog}: error: {reason}"), line
    assert line.endswith(f"(see {prog} --help)"), line


def test_version():
    proc = mavswarm("--version", timeout_s=60)
    assert proc.returncode == 0 and re.fullmatch(r"mavswarm \d+\.\d+\S*\n", proc.stdout), proc.stdout


def _subparsers(parser: argparse.ArgumentParser) -> dict[str, argparse.ArgumentParser]:
    action = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    return dict(action.choices)


def test_every_default_is_in_help():
    for name, sub in _subparsers(build_parser()).items():
        text = " ".join(sub.format_help().split())
        for a in sub._actions:
            if not a.option_strings or a.default in (None, False, [], argparse.SUPPRESS):
                continue
            entry = " ".join((a.help or "").split())
            assert "default" in entry or f"(default: {a.default})" in text, (name, a.option_strings, entry)


def test_demo_viewer_port_in_use_names_the_flag():
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        proc = mavswarm("demo", "--port", str(port), "--base-port", str(free_base_port(5)), "--log-level=WARNING")
    assert proc.returncode == 2 and "demo:" not in proc.stdout  # nothing was started
    line = one_error_line(proc, "mavswarm demo")
    assert f"viewer port {port} is in use" in line and "--port" in line


def test_demo_vehicle_port_in_use_names_the_flag():
    base = free_base_port(3)
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as busy:
        busy.bind(("127.0.0.1", base + 2))
        # (WARNING: a first run's INFO lines about new bus credentials are not errors)
        proc = mavswarm("demo", "--headless", "--scenario", "line", "--base-port", str(base), "--log-level=WARNING")
    assert proc.returncode == 1 and "demo:" not in proc.stdout
    line = one_error_line(proc, "mavswarm demo")
    assert f"{base + 2} (sysid 2)" in line and "--base-port" in line


def test_vehicle_port_in_use_names_the_flag():
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as busy:
        busy.bind(("127.0.0.1", 0))
        port = busy.getsockname()[1]
        proc = mavswarm("vehicle", "--sysid", "1", "--port", str(port), timeout_s=60)
    assert proc.returncode == 1 and proc.stdout == ""
    line = one_error_line(proc, "mavswarm vehicle")
    assert f":{port} " in line and "Address already in use" in line and "--port" in line


def test_demo_flies_the_spiral_with_four_followers_unless_told():
    from mavswarm.demo import _with_demo_defaults
    from mavswarm.formation import scenario_from_args

    parser = build_parser()
    sc = scenario_from_args(_with_demo_defaults(parser.parse_args(["demo"])))
    assert sc.name == "spiral-4f" and len(sc.starts) == 5 and len(sc.formation.followers) == 4
    assert scenario_from_args(_with_demo_defaults(parser.parse_args(["demo", "--followers", "2"]))).name == "spiral-2f"
    assert scenario_from_args(_with_demo_defaults(parser.parse_args(["demo", "--scenario", "line"]))).name == "line"


def test_live_commands_take_no_avoidance_as_simulate_does():
    from mavswarm.simulate import follower_config_from_args

    parser = build_parser()
    for cmd in (["demo"], ["formation", "--scenario", "line"], ["simulate", "--out", "x"]):
        sc = resolve_scenario("line")
        assert follower_config_from_args(parser.parse_args(cmd), sc).separation.enabled
        assert not follower_config_from_args(parser.parse_args([*cmd, "--no-avoidance"]), sc).separation.enabled
