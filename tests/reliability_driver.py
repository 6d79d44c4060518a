"""Runs ``warpnerf`` segments that are killed at planted points (tests/test_reliability.py).

    python tests/reliability_driver.py PLAN.json

PLAN.json: ``{"runs": [{"argv": [...], "kill": null | ["checkpoint" | "metrics" | "step", n]},
...]}``. The driver imports warpnerf once, then forks one child per run; the child plants its
kill (SIGKILL to itself in the middle of its n-th checkpoint write, halfway through its n-th
metrics line, or at the start of its n-th step), runs ``warpnerf.cli.main(argv)`` and exits with
its status. The driver prints one JSON line: each child's exit status (-9 for a kill).
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import sys

import torch

torch.set_num_threads(1)

# the prior's model classes take seconds to import: once here, not in each forked child
from diffusers import AutoencoderKL, UNet2DConditionModel  # noqa: E402, F401
from transformers import AutoTokenizer, CLIPTextModel  # noqa: E402, F401

from warpnerf import cli, cli_runs, loop, runfolder  # noqa: E402, F401 (after the thread count)


def _die() -> None:
    os.kill(os.getpid(), signal.SIGKILL)


def plant(kind: str, n: int) -> None:
    """Make this process SIGKILL itself at the n-th (1-based) event of ``kind``."""
    count = {"n": 0}

    def hit() -> bool:
        count["n"] += 1
        return count["n"] == n

    if kind == "checkpoint":
        original = runfolder.atomic_write

        def atomic_write(path, data):
            if os.path.basename(path) == runfolder.CHECKPOINT and hit():
                with open(
                    os.path.join(os.path.dirname(path), ".checkpoint.pt.torn.tmp"), "wb"
                ) as f:
                    f.write(data[: len(data) // 2])
                    f.flush()
                _die()
            return original(path, data)

        runfolder.atomic_write = atomic_write
    elif kind == "metrics":

        @contextlib.contextmanager
        def metrics_writer(self):
            with open(self.path / runfolder.METRICS, "a") as handle:

                def write(row: dict) -> None:
                    line = json.dumps(row) + "\n"
                    if hit():
                        handle.write(line[: len(line) // 2])
                        handle.flush()
                        _die()
                    handle.write(line)
                    handle.flush()

                yield write

        runfolder.RunFolder.metrics_writer = metrics_writer
    elif kind == "step":
        original_step = loop.Loop.step

        def step(self):
            if hit():
                _die()
            return original_step(self)

        loop.Loop.step = step
    else:
        raise ValueError(f"unknown kill kind {kind!r}")


def main(plan_path: str) -> int:
    with open(plan_path) as handle:
        plan = json.load(handle)
    statuses = []
    for run in plan["runs"]:
        pid = os.fork()
        if pid == 0:  # the child
            try:
                if run.get("kill"):
                    plant(*run["kill"])
                code = cli.main(run["argv"])
            except BaseException:  # noqa: BLE001
                code = 99
            os._exit(code)
        _, status = os.waitpid(pid, 0)
        statuses.append(-os.WTERMSIG(status) if os.WIFSIGNALED(status) else os.WEXITSTATUS(status))
    print(json.dumps({"statuses": statuses}))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1]))
