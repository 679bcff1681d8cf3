"""The nodes and the player as command-line processes on one machine: a DDS domain on loopback only,
``python -m kls_fusion ...`` spawned with its output in a log file, and stopped as Ctrl-C stops it.

Used by the DDS end-to-end tests and the soak benchmark (bench/bench_soak.py).
"""
from __future__ import annotations

import os
import random
import signal
import subprocess
import sys
from collections.abc import Mapping
from pathlib import Path

# Cyclone DDS on 127.0.0.1 without multicast: processes of one machine find each other, nothing else does
LOOPBACK_CYCLONEDDS = (
    "<CycloneDDS><Domain id='any'><General><Interfaces><NetworkInterface address='127.0.0.1'/></Interfaces>"
    "<AllowMulticast>false</AllowMulticast></General><Discovery><ParticipantIndex>auto</ParticipantIndex>"
    "<MaxAutoParticipantIndex>60</MaxAutoParticipantIndex><Peers><Peer address='127.0.0.1'/></Peers>"
    "</Discovery></Domain></CycloneDDS>"
)


def loopback_env(pythonpath: Path | str | None = None, base: Mapping[str, str] | None = None) -> dict[str, str]:
    """A copy of ``base`` (default the process environment) with the loopback DDS configuration, a random
    ROS_DOMAIN_ID in 100..230 (other runs on the machine keep apart) and ``pythonpath`` in front of PYTHONPATH."""
    env = dict(os.environ if base is None else base)
    env["CYCLONEDDS_URI"] = LOOPBACK_CYCLONEDDS
    env["ROS_DOMAIN_ID"] = str(random.randint(100, 230))
    if pythonpath is not None:
        env["PYTHONPATH"] = str(pythonpath) + os.pathsep + env.get("PYTHONPATH", "")
    return env


def spawn_cli(args: list[str], env: Mapping[str, str], log: Path, cwd: Path | str | None = None) -> subprocess.Popen[bytes]:
    """``python -m kls_fusion *args`` in ``cwd`` with ``env``; stdout and stderr into the file ``log``."""
    with open(log, "wb") as out:
        return subprocess.Popen([sys.executable, "-m", "kls_fusion", *args], env=dict(env),
                                cwd=None if cwd is None else str(cwd), stdout=out, stderr=subprocess.STDOUT)


def stop(proc: subprocess.Popen[bytes], sig: int = signal.SIGINT, timeout: float = 20.0) -> int:
    """Send ``sig`` (default SIGINT, as Ctrl-C) to a running process and wait up to ``timeout`` s: its exit
    status, or -999 when it had to be killed."""
    if proc.poll() is None:
        proc.send_signal(sig)
    try:
        return proc.wait(timeout=timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()
        return -999
