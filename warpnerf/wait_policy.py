"""OpenMP's wait policy, chosen from how busy the machine is when a command starts.

Torch's CPU kernels run on libgomp, whose idle threads spin (the default, "ACTIVE" for a while)
or sleep ("PASSIVE") between parallel regions. On an idle machine spinning wins: the UNet's ~50
small convolutions each wake the pool, and a sleeping pool pays a wake-up per region. Beside a
CPU-bound neighbour spinning loses badly: a thread spins at a barrier while the thread it waits
for is descheduled (docs/generation.md, "Threads on a busy machine", has the numbers). libgomp
reads ``OMP_WAIT_POLICY`` once, when torch loads it, so the choice is made before torch is
imported: PASSIVE when other processes keep at least ``BUSY_CORES`` cores busy, or when another
warpnerf command is running (two commands started together each see an idle machine, and both
would spin), libgomp's default otherwise. A policy the user set is kept.
"""

from __future__ import annotations

import os
import sys
import time

BUSY_CORES = 0.75
"""Cores other processes keep busy from which the pool sleeps instead of spinning (a
CPU-bound neighbour reads about 1; a shell pipeline starting beside the command up to 0.5)."""
SAMPLE_S = 0.2
"""Seconds over which the machine's CPU use is sampled."""


def _cpu_times() -> tuple[int, int] | None:
    """(busy, total) jiffies over all cores from /proc/stat; None where there is none."""
    try:
        with open("/proc/stat") as handle:
            fields = [int(v) for v in handle.readline().split()[1:]]
    except (OSError, ValueError):
        return None
    idle = fields[3] + (fields[4] if len(fields) > 4 else 0)  # idle + iowait
    return sum(fields) - idle, sum(fields)


def busy_cores(sample_s: float = SAMPLE_S) -> float:
    """Cores kept busy by other processes over ``sample_s`` seconds (this one sleeps); 0 where
    the machine does not say."""
    first = _cpu_times()
    time.sleep(sample_s)
    second = _cpu_times()
    if first is None or second is None or second[1] == first[1]:
        return 0.0
    return (second[0] - first[0]) / (second[1] - first[1]) * (os.cpu_count() or 1)


def _is_warpnerf(argv: list[str]) -> bool:
    """Whether a command line runs the ``warpnerf`` CLI (its script or ``-m warpnerf``)."""
    head = [os.path.basename(a) for a in argv[:2]]
    return "warpnerf" in head or argv[1:3] == ["-m", "warpnerf"]


def other_warpnerf_commands() -> set[int]:
    """The pids of other processes that run the ``warpnerf`` CLI (from /proc; none where there
    is no /proc). This process and its parent are left out."""
    found, mine = set(), {os.getpid(), os.getppid()}
    try:
        entries = os.listdir("/proc")
    except OSError:
        return found
    for entry in entries:
        if not entry.isdigit() or int(entry) in mine:
            continue
        try:
            with open(f"/proc/{entry}/cmdline", "rb") as handle:
                argv = [a.decode(errors="replace") for a in handle.read().split(b"\0") if a]
        except OSError:  # gone, or not ours to read
            continue
        if _is_warpnerf(argv):
            found.add(int(entry))
    return found


def choose(planned_busy: int = 0) -> str:
    """Set ``OMP_WAIT_POLICY`` for this process (module docstring) and return the policy in
    effect. ``planned_busy``: busy processes the command will start itself (``bench step
    --busy``)."""
    if "OMP_WAIT_POLICY" in os.environ:
        return os.environ["OMP_WAIT_POLICY"].upper()
    if "torch" in sys.modules:  # libgomp is loaded: too late to choose
        return "default"
    if planned_busy + len(other_warpnerf_commands()) + busy_cores() >= BUSY_CORES:
        os.environ["OMP_WAIT_POLICY"] = "PASSIVE"
        return "PASSIVE"
    return "default"


def current() -> str:
    """The policy this process runs with."""
    return os.environ.get("OMP_WAIT_POLICY", "default")
