"""Real capped LIBERO episodes through ``team-vla eval`` (tiny random model), one run per
method, all in one child process: cheap (one import), and it keeps MuJoCo's EGL contexts out
of the test process (after many environments in one process, creating another one fails in
``eglChooseConfig``). Used by the per-method CLI tests of the single-frame and temporal methods."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

DRIVER = """
import json, sys
cases, folder, max_steps, one_thread = json.loads(sys.argv[1]), sys.argv[2], sys.argv[3], sys.argv[4] == "1"
random_model = sys.argv[5]
if one_thread:
    import torch
    torch.set_num_threads(1)  # tiny model: with other busy processes, 2 OpenMP threads were many times slower
from team_vla import cli
codes = {}
for method, options in cases.items():
    print(f"=== {method}", flush=True)
    codes[method] = cli.main(["eval", "--suite", "libero_spatial", "--random-model", random_model, "--method", method,
                              "--tasks", "0", "--trials", "1", "--max-steps", max_steps, "--db", f"{folder}/{method}.sqlite",
                              "--no-progress", *options])
print("CODES " + json.dumps(codes), flush=True)
"""


def run_cli_episodes(
    folder: Path, cases: dict[str, list[str]], max_steps: int, one_thread: bool = False, random_model: str = "tiny"
) -> tuple[Path, dict[str, int], str]:
    """One episode of libero_spatial task 0 per method (``cases``: method -> extra CLI args),
    each into ``folder/<method>.sqlite``; returns (folder, exit code per method, the log).
    ``random_model``: the ``--random-model`` name (``"openvla-tiny"``: the original OpenVLA)."""
    env = {k: v for k, v in os.environ.items() if k != "TEAM_VLA_DEBUG"}
    proc = subprocess.run(
        [sys.executable, "-c", DRIVER, json.dumps(cases), str(folder), str(max_steps), "1" if one_thread else "0",
         random_model],
        cwd=folder, env=env, capture_output=True, text=True, timeout=900,
    )
    codes = json.loads(proc.stdout.split("CODES ", 1)[1]) if "CODES " in proc.stdout else {}
    return folder, codes, proc.stdout + proc.stderr[-3000:]
