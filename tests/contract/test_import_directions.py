"""docs/architecture.md: the import directions between rooms hold (import-linter)."""

import ast
import pathlib
import shutil
import subprocess
import sys

ROOT = pathlib.Path(__file__).resolve().parents[2]


def test_import_linter_contracts_hold():
    lint = shutil.which("lint-imports", path=str(pathlib.Path(sys.executable).parent))
    assert lint, "import-linter is not installed in this environment"
    out = subprocess.run([lint, str(ROOT / "pyproject.toml")], cwd=ROOT,
                         capture_output=True, text=True)
    assert out.returncode == 0, out.stdout + out.stderr


def _imported_modules(path: pathlib.Path) -> set[str]:
    names: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            names.update(a.name.split(".")[0] for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.add(node.module.split(".")[0])
    return names


PURE_ALLOWED = {"__future__", "math", "dataclasses", "enum", "typing", "collections", "functools",
                "itertools", "types", "abc", "numpy", "casadi", "osqp", "scipy", "vehicles", "gcs",
                "logging", "warnings", "os", "tempfile", "hashlib", "pathlib", "shutil", "subprocess",
                "sysconfig"}
CLOCKS_AND_IO = {"time", "datetime", "socket", "select", "threading", "asyncio", "pymavlink", "zenoh", "viser"}


def test_control_math_and_onboard_controllers_use_no_clocks_or_io():
    pure = list((ROOT / "gcs" / "control").glob("*.py"))
    pure += [ROOT / "vehicles" / f"{m}.py" for m in
             ("params", "frames", "dynamics", "integrators", "translational", "plant",
              "autopilot", "commands", "attitude_mpc", "position_control", "batch", "fleet", "compiled")]
    for path in pure:
        if not path.exists():
            continue
        bad = _imported_modules(path) & CLOCKS_AND_IO
        assert not bad, f"{path.relative_to(ROOT)} imports {sorted(bad)}"


# Adapters (argparse in, exit code out; what the terminal shows) live in mavswarm/ only. These
# are being moved there on other branches: drop each from the list when it lands.
ADAPTERS_PENDING = {"vehicles/process.py", "sitl/launcher.py"}


def _library_files():
    for room in ("gcs", "vehicles", "sitl", "web"):
        for path in (ROOT / room).rglob("*.py"):
            if str(path.relative_to(ROOT)) not in ADAPTERS_PENDING:
                yield path


def test_library_rooms_hold_no_argparse_and_no_print():
    for path in _library_files():
        tree = ast.parse(path.read_text())
        assert "argparse" not in _imported_modules(path), f"{path.relative_to(ROOT)} imports argparse"
        calls = [n for n in ast.walk(tree) if isinstance(n, ast.Call) and isinstance(n.func, ast.Name)
                 and n.func.id == "print"]
        assert not calls, f"{path.relative_to(ROOT)} prints (line {calls[0].lineno}): log, or print in mavswarm/"
