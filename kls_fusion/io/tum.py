"""TUM trajectory files: ``t x y z qx qy qz qw`` per line, t in seconds (evo's format)."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from kls_fusion.errors import DataError
from kls_fusion.io.output_folder import atomic_output
from kls_fusion.types import PoseSamples


def write_tum(path: str | Path, poses: PoseSamples) -> None:
    """Write poses; the stamp is written with nanosecond resolution.  The file is written as
    ``NAME.partial`` and renamed when complete (:func:`~kls_fusion.io.output_folder.atomic_output`)."""
    sec = poses.t_ns // 1_000_000_000
    nsec = poses.t_ns % 1_000_000_000
    with atomic_output(path) as tmp, open(tmp, "w") as fh:
        fh.write("# timestamp tx ty tz qx qy qz qw\n")
        for s, ns, p, q in zip(sec, nsec, poses.p, poses.q):
            fh.write(
                f"{s}.{ns:09d} {p[0]:.6f} {p[1]:.6f} {p[2]:.6f} {q[0]:.9f} {q[1]:.9f} {q[2]:.9f} {q[3]:.9f}\n"
            )


def read_tum(path: str | Path) -> PoseSamples:
    """Read a TUM file; stamps are parsed exactly to nanoseconds."""
    path = Path(path)
    t_ns, rows = [], []
    try:
        lines = path.read_text().splitlines()
    except OSError as exc:
        raise DataError(f"cannot read trajectory {path}: {exc.strerror}") from exc
    for i, line in enumerate(lines, 1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        parts = line.split()
        if len(parts) != 8:
            raise DataError(f"{path}:{i}: expected 8 columns 't x y z qx qy qz qw', got {len(parts)}")
        whole, _, frac = parts[0].partition(".")
        try:
            t_ns.append(int(whole) * 1_000_000_000 + int((frac + "000000000")[:9]) * (1 if not whole.startswith("-") else -1))
            rows.append([float(v) for v in parts[1:]])
        except ValueError as exc:
            raise DataError(f"{path}:{i}: not a number: {exc}") from exc
    if not rows:
        raise DataError(f"{path}: no poses")
    arr = np.asarray(rows)
    return PoseSamples(t_ns=np.asarray(t_ns, dtype=np.int64), p=arr[:, :3], q=arr[:, 3:])
