"""Settings every test of a session shares."""

from __future__ import annotations

import atexit
import os
import shutil
import tempfile

# A swarm's secrets directory (gcs.swarm_dir: bus credentials, signing key) defaults to
# $XDG_STATE_HOME/mavswarm/<swarm>. A test session keeps its own, which the processes its
# tests start inherit: nothing is written under the user's home, and every session starts
# with no credentials at all (so their creation is exercised too).
_STATE = tempfile.mkdtemp(prefix="mavswarm-test-state-")
os.environ["XDG_STATE_HOME"] = _STATE
atexit.register(shutil.rmtree, _STATE, ignore_errors=True)
