"""The OpenMP wait policy (warpnerf.wait_policy): sleep beside busy neighbours, spin otherwise,
never override the user, and never pretend to choose once torch is loaded."""

from __future__ import annotations

import subprocess
import sys

from warpnerf import wait_policy

#: No other warpnerf command counts (the suite may run CLI commands beside the test).
ALONE = "w.other_warpnerf_commands = set; "


def _policy_in_a_fresh_process(code: str, env_extra: dict | None = None) -> str:
    import os

    env = {k: v for k, v in os.environ.items() if k != "OMP_WAIT_POLICY"}
    env.update(env_extra or {})
    out = subprocess.run(
        [sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True
    )
    return out.stdout.strip()


def test_busy_neighbours_make_the_pool_sleep_before_torch_loads():
    code = (
        "import os; from warpnerf import wait_policy as w; w.busy_cores = lambda s=0: 1.0; "
        + ALONE
        + "print(w.choose(), os.environ.get('OMP_WAIT_POLICY'))"
    )
    assert _policy_in_a_fresh_process(code) == "PASSIVE PASSIVE"


def test_an_idle_machine_keeps_libgomps_default():
    code = (
        "import os; from warpnerf import wait_policy as w; w.busy_cores = lambda s=0: 0.1; "
        + ALONE
        + "print(w.choose(), os.environ.get('OMP_WAIT_POLICY'))"
    )
    assert _policy_in_a_fresh_process(code) == "default None"


def test_planned_busy_processes_count_as_busy():
    code = (
        "from warpnerf import wait_policy as w; w.busy_cores = lambda s=0: 0.0; "
        + ALONE
        + "print(w.choose(planned_busy=1))"
    )
    assert _policy_in_a_fresh_process(code) == "PASSIVE"


def test_the_users_policy_is_kept():
    code = "from warpnerf import wait_policy as w; w.busy_cores = lambda s=0: 2; print(w.choose())"
    assert _policy_in_a_fresh_process(code, {"OMP_WAIT_POLICY": "active"}) == "ACTIVE"


def test_once_torch_is_loaded_nothing_is_set(monkeypatch):
    monkeypatch.delenv("OMP_WAIT_POLICY", raising=False)
    monkeypatch.setattr(wait_policy, "busy_cores", lambda s=0: 2.0)
    assert "torch" in sys.modules  # pytest's conftest imports it
    assert wait_policy.choose() == "default"
    import os

    assert "OMP_WAIT_POLICY" not in os.environ


def test_busy_cores_sees_a_spinning_neighbour():
    hog = subprocess.Popen([sys.executable, "-c", "while True: pass"])
    try:
        import time

        time.sleep(0.3)
        assert wait_policy.busy_cores(0.5) >= 0.5
    finally:
        hog.kill()
        hog.wait()


def test_another_warpnerf_command_makes_the_pool_sleep():
    """Two commands started together each see an idle machine: the second counts the first."""
    code = (
        "import os; from warpnerf import wait_policy as w; w.busy_cores = lambda s=0: 0.0; "
        "w.other_warpnerf_commands = lambda: {12345}; "
        "print(w.choose(), os.environ.get('OMP_WAIT_POLICY'))"
    )
    assert _policy_in_a_fresh_process(code) == "PASSIVE PASSIVE"


def test_warpnerf_command_lines_are_recognised():
    assert wait_policy._is_warpnerf(["/venv/bin/python3", "/venv/bin/warpnerf", "generate"])
    assert wait_policy._is_warpnerf(["/venv/bin/warpnerf", "fit", "cube"])
    assert wait_policy._is_warpnerf(["python", "-m", "warpnerf", "generate"])
    assert not wait_policy._is_warpnerf(["/usr/bin/time", "-f", "%e", "warpnerf", "generate"])
    assert not wait_policy._is_warpnerf(["python", "-c", "import warpnerf"])
    assert not wait_policy._is_warpnerf([])


def test_a_running_warpnerf_process_is_found(tmp_path):
    script = tmp_path / "warpnerf"
    script.write_text("import time\ntime.sleep(60)\n")
    proc = subprocess.Popen([sys.executable, str(script)])
    try:
        import time

        for _ in range(50):  # the child's cmdline is there once it has exec'd
            if proc.pid in wait_policy.other_warpnerf_commands():
                break
            time.sleep(0.05)
        assert proc.pid in wait_policy.other_warpnerf_commands()
    finally:
        proc.kill()
        proc.wait()
    assert proc.pid not in wait_policy.other_warpnerf_commands()
