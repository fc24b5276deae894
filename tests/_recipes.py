"""Running a recipe as a script, as a user does (the ``slow`` tier's recipe tests)."""
from __future__ import annotations

import os
import subprocess
import sys
from collections.abc import Sequence
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def run_script(script: Path, args: Sequence[str],
               timeout: float = 900) -> subprocess.CompletedProcess:
    """``python <script> <args>`` from the repository root with this interpreter (MUJOCO_GL=egl);
    asserts it exits 0, showing the end of its stderr otherwise."""
    # a ParallelEnv the script starts gets more than TorchRL's 300 s to start its workers: on 2
    # cores beside the other slow tests' processes, that start took longer once
    env = dict(os.environ, MUJOCO_GL="egl",
               BATCHED_PIPE_TIMEOUT=os.environ.get("BATCHED_PIPE_TIMEOUT", "900"))
    proc = subprocess.run([sys.executable, str(script), *args], cwd=ROOT, env=env,
                          capture_output=True, text=True, timeout=timeout)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return proc
