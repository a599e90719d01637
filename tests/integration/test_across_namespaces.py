"""A swarm across machines, for real: three Linux network namespaces created by the test.

- ``v``: the vehicles (one ``mavswarm vehicle-host``, ``--bind`` its own address), and a
  bridge joining the other two;
- ``l``: the leader's agent (``mavswarm formation --agent 1``), listening for Zenoh;
- ``f``: the followers' agents (``mavswarm formation --agent 2-4``), connecting to it.

Each agent process reaches the vehicles at the address given with ``--vehicle-host``
(the followers through a swarm file), and nothing uses loopback between them. Addresses
are 198.18.0.0/15 (the benchmarking range) and exist only inside these namespaces; every
namespace (and with it every veth and the bridge) is removed afterwards, and every process
stopped by PID. The swarm must form as offline (formation times within 1 s). Skipped only
where creating a namespace is refused.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import time
import uuid
from pathlib import Path

import pytest

from sitl.offline import OfflineConfig, simulate_to_dir
from sitl.scenarios import builtin_scenario
from tests.procs import REPO, formation_windows

pytestmark = [pytest.mark.integration, pytest.mark.timeout(300)]

NET = "198.18.{k}.{host}"
BASE_PORT = 14540  # fresh namespaces: every port is free
ZENOH_PORT = 7447
DURATION_S = 15


def _ip(*args: str) -> None:
    subprocess.run(["ip", *args], check=True, capture_output=True, timeout=20)


class Namespaces:
    """Namespaces v (with bridge br0), l and f, each joined to br0 by a veth pair."""

    def __init__(self) -> None:
        tag = uuid.uuid4().hex[:6]
        self.k = int(tag[:2], 16) % 250 + 1
        self.names = {role: f"ms{role}-{tag}" for role in ("v", "l", "f")}
        self.addr = {"v": NET.format(k=self.k, host=1), "l": NET.format(k=self.k, host=2),
                     "f": NET.format(k=self.k, host=3)}
        self.made: list[str] = []

    def __enter__(self) -> Namespaces:
        try:
            for name in self.names.values():
                _ip("netns", "add", name)
                self.made.append(name)
                _ip("-n", name, "link", "set", "lo", "up")
            v = self.names["v"]
            _ip("-n", v, "link", "add", "br0", "type", "bridge")
            _ip("-n", v, "addr", "add", f"{self.addr['v']}/24", "dev", "br0")
            _ip("-n", v, "link", "set", "br0", "up")
            for role in ("l", "f"):
                ns = self.names[role]
                _ip("-n", ns, "link", "add", "eth0", "type", "veth", "peer", "name", f"to-{role}", "netns", v)
                _ip("-n", v, "link", "set", f"to-{role}", "master", "br0")
                _ip("-n", v, "link", "set", f"to-{role}", "up")
                _ip("-n", ns, "addr", "add", f"{self.addr[role]}/24", "dev", "eth0")
                _ip("-n", ns, "link", "set", "eth0", "up")
        except BaseException:
            self.__exit__()
            raise
        return self

    def __exit__(self, *_exc: object) -> None:
        for name in reversed(self.made):  # the veths and the bridge go with their namespaces
            subprocess.run(["ip", "netns", "del", name], capture_output=True, timeout=20)
        self.made.clear()

    def run(self, role: str, args: list[str], log: Path) -> subprocess.Popen:
        """``python -m mavswarm ARGS`` inside namespace ``role`` (``ip netns exec`` execs it: same PID)."""
        out = open(log, "wb")
        return subprocess.Popen(["ip", "netns", "exec", self.names[role], sys.executable, "-m", "mavswarm", *args],
                                cwd=REPO, stdout=out, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)


def _namespaces_or_skip() -> Namespaces:
    if shutil.which("ip") is None:
        pytest.skip("no `ip` command (iproute2) to create network namespaces")
    probe = f"msprobe-{uuid.uuid4().hex[:6]}"
    r = subprocess.run(["ip", "netns", "add", probe], capture_output=True, text=True, timeout=20)
    if r.returncode != 0:
        pytest.skip(f"creating a network namespace was refused: {r.stderr.strip() or r.returncode}")
    subprocess.run(["ip", "netns", "del", probe], capture_output=True, timeout=20)
    return Namespaces()


def _stop(p: subprocess.Popen, grace_s: float = 30.0) -> int | None:
    if p.poll() is None:
        p.terminate()
        try:
            p.wait(grace_s)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait(10)
    return p.returncode


def test_vehicles_leader_and_followers_in_three_namespaces_form_as_offline(tmp_path: Path) -> None:
    sc = builtin_scenario("line").with_followers(3)
    ns = _namespaces_or_skip()
    procs: dict[str, subprocess.Popen] = {}
    with ns:
        v, lead, fol = ns.addr["v"], ns.addr["l"], ns.addr["f"]
        specs = [f"--vehicle={s.sysid},{BASE_PORT + s.sysid},{s.p_enu_m[0]},{s.p_enu_m[1]},{s.p_enu_m[2]},0"
                 for s in sc.starts]
        host_log = tmp_path / "host.log"
        try:
            procs["host"] = ns.run("v", ["vehicle-host", *specs, f"--bind={v}", "--log-level=WARNING"], host_log)
            deadline = time.monotonic() + 60
            while host_log.read_text(errors="replace").count("READY sysid=") < len(sc.starts):
                assert procs["host"].poll() is None and time.monotonic() < deadline, host_log.read_text()
                time.sleep(0.2)
            (tmp_path / "swarm.toml").write_text(
                "[vehicles]\n" + "".join(f'{s.sysid} = "{v}:{BASE_PORT + s.sysid}"\n' for s in sc.starts))
            common = ["formation", "--scenario=line", "--followers=3", f"--duration={DURATION_S}",
                      f"--base-port={BASE_PORT}", "--log-level=WARNING", "--no-signing"]  # the host runs open
            procs["f"] = ns.run("f", [*common, "--agent=2-4", f"--swarm-file={tmp_path / 'swarm.toml'}",
                                      f"--zenoh-listen=tcp/{fol}:{ZENOH_PORT}",
                                      f"--zenoh-connect=tcp/{lead}:{ZENOH_PORT}", f"--log-dir={tmp_path / 'f'}"],
                                tmp_path / "followers.log")
            procs["l"] = ns.run("l", [*common, "--agent=1", f"--vehicle-host=1-4={v}",
                                      f"--zenoh-listen=tcp/{lead}:{ZENOH_PORT}", f"--log-dir={tmp_path / 'l'}"],
                                tmp_path / "leader.log")
            for role in ("l", "f"):
                procs[role].wait(240)
        finally:
            codes = {role: _stop(p) for role, p in procs.items()}
    listing = subprocess.run(["ip", "netns", "list"], capture_output=True, text=True).stdout
    logs = {role: (tmp_path / f"{name}.log").read_text(errors="replace")
            for role, name in (("l", "leader"), ("f", "followers"), ("host", "host"))}
    assert codes["l"] == 0 and codes["f"] == 0, (codes, logs)
    assert not any(name in listing for name in ns.names.values()), listing  # removed again
    lead_m = json.loads((tmp_path / "l" / "metrics-1.json").read_text())
    fol_m = json.loads((tmp_path / "f" / "metrics-2-3-4.json").read_text())
    assert lead_m["leader"]["tracking_error_final_m"] < 0.3, lead_m["leader"]
    off = simulate_to_dir(OfflineConfig(sc, duration_s=float(DURATION_S)), tmp_path / "offline", figures=False)
    off_t = {f["sysid"]: f["time_to_formation_s"] for f in off["followers"]}
    assert sorted(f["sysid"] for f in fol_m["followers"]) == [2, 3, 4]
    for f in fol_m["followers"]:
        assert f["formation_error_final_m"] < 0.5, f
        assert off_t[f["sysid"]] is not None and f["time_to_formation_s"] is not None, (f, off_t)
        lo, hi = formation_windows(tmp_path / "offline")[f["sysid"]]  # (within 1 s, threshold-robust)
        assert lo <= f["time_to_formation_s"] <= hi, (f, off_t, lo, hi)
    assert os.path.getsize(tmp_path / "l" / "run-1.csv") > 0
