"""The core runs without ROS: every module outside nodes/ and transport/ imports with rclpy blocked.

Runs in a subprocess so that blocking rclpy (``sys.modules['rclpy'] = None`` makes any
``import rclpy`` raise ImportError) cannot leak into other tests.
"""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

SCRIPT = r"""
import importlib, pkgutil, sys, traceback
for name in ("rclpy", "rclpy.node", "sensor_msgs", "sensor_msgs.msg", "rosidl_runtime_py"):
    sys.modules[name] = None
import kls_fusion, msg_adapters
skip = ("kls_fusion.nodes", "kls_fusion.transport")
names = ["kls_fusion", "msg_adapters"]
for pkg in (kls_fusion, msg_adapters):
    for info in pkgutil.walk_packages(pkg.__path__, pkg.__name__ + "."):
        if not info.name.startswith(skip) and not info.name.endswith(".__main__"):
            names.append(info.name)
failed = []
for name in names:
    try:
        importlib.import_module(name)
    except Exception:
        failed.append(name + ":\n" + traceback.format_exc(limit=3))
print(len(names), "modules")
if failed:
    print("\n".join(failed))
    sys.exit(1)
"""


def test_core_imports_without_rclpy() -> None:
    proc = subprocess.run([sys.executable, "-c", SCRIPT], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert int(proc.stdout.split()[0]) > 10  # the walk really found the package's modules
