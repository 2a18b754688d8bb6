"""Helpers for tests that use the real ROS 2 command line (``ros2 run``, ``ros2 param``, ``ros2 launch``,
``ros2 lifecycle``, ``ros2 topic``) as a user does: each command runs in a new bash that sources
``.ros-ws/setup.bash``, with the test process's venv, ROS libraries and workspace taken out of its
environment first, so it proves that the set-up script alone is enough.

``make ros-tools`` (``test/ros_tools.sh``) builds that workspace from ``../shared/ros``
(``HAPFI_ROS_TOOLS`` names another folder); :func:`ensure_ros_tools` skips the calling tests with a reason
where it is missing, and otherwise brings the workspace up to date (a second or so when nothing changed),
so the tests always run this checkout's code. The ``ros_tools`` fixture (conftest.py) calls it.

Every process gets its own ROS domain from :data:`ros_helpers.DOMAINS` (:func:`shell_env`). Long-running
commands start in their own process group and are stopped through the group (:func:`stop_group`):
``ros2 run`` does not pass a signal sent to its own pid on to the node, a terminal's Ctrl-C reaches the
whole group. CLI verbs run with ``--no-daemon`` (no daemon is left behind on a test domain).
"""

from __future__ import annotations

import os
import shlex
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path

import pytest

from .ros_helpers import ros_env

REPO = Path(__file__).resolve().parents[1]
ROS_WS = REPO / ".ros-ws"
SETUP = ROS_WS / "setup.bash"
TOOLS = Path(os.environ.get("HAPFI_ROS_TOOLS") or REPO.parent / "shared" / "ros")
VENV_BIN = Path(sys.prefix) / "bin"
#: What a shell that sourced nothing has not: the test process's venv and ROS library path (the wheels'
#: bootstrapper sets it and marks it done), a workspace sourced before.
NOT_IN_A_FRESH_SHELL = ("VIRTUAL_ENV", "PYTHONHOME", "PYTHONPATH", "LD_LIBRARY_PATH", "_ROS_WHEELS_BOOTSTRAP_COMPLETE",
                        "AMENT_PREFIX_PATH", "CMAKE_PREFIX_PATH", "COLCON_PREFIX_PATH")
#: How long a CLI verb waits for the node it talks to (discovery can take seconds on a loaded 2-core machine).
NODE_TIMEOUT_S = 20
#: ``--spin-time`` of the verbs that look for the node once (``ros2 lifecycle``): the default 0.5 s is
#: mostly too short for discovery here (measured: 0.5 to 1.5 s), so each try would fail and be rerun.
SPIN_TIME_S = 1.0


def ensure_ros_tools() -> Path:
    """``.ros-ws/setup.bash``, built or brought up to date by ``test/ros_tools.sh``; skips without the tools."""
    if not (TOOLS / "wheels").is_dir() or not (TOOLS / "src").is_dir():
        pytest.skip(f"real ROS 2 tools not found at {TOOLS} (../shared/ros: ros2cli / launch wheels and the "
                    "vision_msgs sources; set HAPFI_ROS_TOOLS to use another folder); `make ros-tools` builds them")
    result = subprocess.run(["bash", str(REPO / "test" / "ros_tools.sh")], capture_output=True, text=True,
                            timeout=900, env=dict(os.environ, HAPFI_ROS_TOOLS=str(TOOLS)))
    if result.returncode != 0:
        pytest.fail(f"test/ros_tools.sh failed ({result.returncode}):\n{result.stdout}\n{result.stderr}")
    return SETUP


def shell_env(tmp_path: Path, domain: int) -> dict[str, str]:
    """The environment of a user's fresh shell, on its own ROS domain (localhost, logs under ``tmp_path``)."""
    env = {key: value for key, value in ros_env(tmp_path, domain).items() if key not in NOT_IN_A_FRESH_SHELL}
    env["PATH"] = os.pathsep.join(entry for entry in env.get("PATH", "/usr/bin:/bin").split(os.pathsep)
                                  if entry and Path(entry) != VENV_BIN)
    return env


def sourced(args: Sequence[str | os.PathLike]) -> list[str]:
    """``bash -c 'source .ros-ws/setup.bash && exec ARGS'``."""
    return ["bash", "-c", f"source {shlex.quote(str(SETUP))} && exec {shlex.join(map(str, args))}"]


def run_sourced(args: Sequence[str | os.PathLike], env: dict[str, str], timeout: float = 60,
                cwd: Path = REPO) -> subprocess.CompletedProcess:
    """Run ``args`` after sourcing the workspace; stdout and stderr together in ``.stdout``."""
    return subprocess.run(sourced(args), env=env, cwd=cwd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                          text=True, timeout=timeout)


def start_sourced(args: Sequence[str | os.PathLike], env: dict[str, str], log: Path,
                  cwd: Path = REPO) -> subprocess.Popen:
    """Start ``args`` after sourcing the workspace, in its own process group, output appended to ``log``."""
    with log.open("a") as out:
        return subprocess.Popen(sourced(args), env=env, cwd=cwd, stdout=out, stderr=subprocess.STDOUT,
                                start_new_session=True)


def stop_group(process: subprocess.Popen, signum: int = signal.SIGINT, timeout: float = 30) -> int:
    """Signal the process group of ``process`` (as Ctrl-C does) and wait for its exit code; SIGKILL and
    raise if it does not exit within ``timeout``."""
    if process.poll() is not None:
        return process.returncode
    os.killpg(process.pid, signum)
    try:
        return process.wait(timeout=timeout)
    except subprocess.TimeoutExpired:
        os.killpg(process.pid, signal.SIGKILL)
        process.wait()
        raise AssertionError(f"process group {process.pid} did not exit within {timeout} s of signal {signum}") \
            from None


def session_processes(session: int) -> list[int]:
    """The processes still alive in session ``session`` (a :func:`start_sourced` process's pid is its session id)."""
    alive = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                if os.getsid(int(entry.name)) == session:
                    alive.append(int(entry.name))
            except ProcessLookupError:
                continue
    return alive


def installed_share(env: dict[str, str]) -> Path:
    """``ros2 pkg prefix --share hapfi_ros``: the installed share folder (config/planner.yaml, launch/, ...)."""
    result = run_sourced(["ros2", "pkg", "prefix", "--share", "hapfi_ros"], env)
    assert result.returncode == 0, result.stdout
    return Path(result.stdout.strip())


def ros2_until(args: Sequence[str], env: dict[str, str], done: Callable[[subprocess.CompletedProcess], bool],
               timeout: float = NODE_TIMEOUT_S, what: str = "") -> subprocess.CompletedProcess:
    """Rerun ``ros2 ARGS`` until ``done(result)`` (for verbs that find no node before discovery has run)."""
    end = time.monotonic() + timeout
    while True:
        result = run_sourced(["ros2", *args], env, timeout=max(timeout, 30))
        if done(result):
            return result
        if time.monotonic() > end:
            raise AssertionError(f"ros2 {shlex.join(args)}: {what or 'not done'} within {timeout} s; last "
                                 f"output ({result.returncode}):\n{result.stdout}")
        time.sleep(0.5)


def lifecycle_get(env: dict[str, str], node: str = "/hapfi_planner", timeout: float = NODE_TIMEOUT_S) -> str:
    """The lifecycle state of ``node`` from ``ros2 lifecycle get`` (``unconfigured``, ``inactive``, ``active``,
    ``finalized``), once the node has been discovered."""
    result = ros2_until(["lifecycle", "get", "--no-daemon", "--spin-time", str(SPIN_TIME_S), node], env,
                        lambda r: r.returncode == 0 and "Node not found" not in r.stdout, timeout,
                        f"state of {node}")
    return result.stdout.split()[0]


def lifecycle_set(env: dict[str, str], transition: str, node: str = "/hapfi_planner",
                  timeout: float = NODE_TIMEOUT_S) -> subprocess.CompletedProcess:
    """``ros2 lifecycle set NODE TRANSITION`` (configure, activate, deactivate, cleanup, shutdown), once the
    node has been discovered. Returns the result: ``returncode == 0`` and ``Transitioning successful`` when
    the node took the transition, else nonzero with ``Transitioning failed`` (or the reason) in ``stdout``."""
    return ros2_until(["lifecycle", "set", "--no-daemon", "--spin-time", str(SPIN_TIME_S), node, transition], env,
                      lambda r: "Node not found" not in r.stdout, timeout, f"{node} found")
