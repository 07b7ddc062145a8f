"""`import workbench` alone registers the Gymnasium env id."""

from __future__ import annotations

import subprocess
import sys


def test_import_workbench_registers_hev_v0() -> None:
    code = (
        "import gymnasium as gym, workbench\n"
        "env = gym.make('workbench/HEV-v0')\n"
        "obs, info = env.reset(seed=0)\n"
        "print(obs.shape, env.spec.id)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "(3,) workbench/HEV-v0"
