"""Config validation: the cases accepted silently before are refused at load, one line naming
the file and the entry; through the CLI, one line on stderr and exit code 2, no traceback."""

from __future__ import annotations

import subprocess
import sys

import pytest

from sitl.scenarios import load_scenario
from tests.procs import REPO
from tests.unit.test_scenario_files import GOOD, write

THIRD = "[[vehicle]]\nsysid = 3\nposition = [4.0, 0.0, 0.0]\n[[edge]]\nfollower = 3\nneighbour = 1\noffset = {}\n"

CASES = {
    "two followers on one slot": (GOOD + THIRD.format("[1.0, 0.0, 1.0]"),
                                  r"edge #2 \(3 -> 1.*followers 2 and 3 are on one slot"),
    "a slot on the leader": (GOOD.replace("offset = [1.0, 0.0, 1.0]", "offset = [0.0, 0.0, 0.0]"),
                             r"edge #1 \(2 -> 1.*slot is the leader's own position"),
    "a slot at z = -5": (GOOD.replace("offset = [1.0, 0.0, 1.0]", "offset = [1.0, 0.0, -5.0]"),
                         r"edge #1 \(2 -> 1.*below the ground"),
    "a 1e6 m offset": (GOOD.replace("offset = [1.0, 0.0, 1.0]", "offset = [1e6, 0.0, 1.0]"),
                       r"edge #1 \(2 -> 1.*off the simulated map"),
}


@pytest.mark.parametrize("case", sorted(CASES))
def test_a_bad_formation_is_refused_at_load_naming_the_file_and_entry(tmp_path, case):
    text, message = CASES[case]
    path = write(tmp_path, text)
    with pytest.raises(ValueError, match=message) as e:
        load_scenario(path)
    assert str(e.value).startswith(str(path)) and "\n" not in str(e.value)


def test_a_binary_scenario_file_is_refused_in_one_line(tmp_path):
    path = tmp_path / "s.toml"
    path.write_bytes(bytes(range(256)) * 4)
    with pytest.raises(ValueError, match="not a text file") as e:
        load_scenario(path)
    assert str(e.value).startswith(str(path)) and "\n" not in str(e.value)


def _cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "mavswarm", *args], cwd=REPO, capture_output=True, text=True,
                          timeout=120, stdin=subprocess.DEVNULL)


def test_the_cli_says_one_line_and_exits_2(tmp_path):
    bad = write(tmp_path, CASES["two followers on one slot"][0])
    binary = tmp_path / "b.toml"
    binary.write_bytes(b"\x00\xff\xfe" * 100)
    for args in (["simulate", "--scenario", str(bad), "--out", str(tmp_path / "o")],
                 ["simulate", "--scenario", str(binary), "--out", str(tmp_path / "o")],
                 ["vehicle", "--sysid", "1", "--x", "1e300"],
                 ["vehicle", "--sysid", "1", "--z", "-5"]):
        r = _cli(*args)
        lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
        assert r.returncode == 2 and "Traceback" not in r.stderr, (args, r.stderr)
        assert len(lines) == 1 or lines[0].startswith("usage:"), (args, r.stderr)
    assert not (tmp_path / "o").exists()  # bad input changes nothing
