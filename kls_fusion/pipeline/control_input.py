"""The run's ground control (config section ``control``): the control file read into the map frame,
split into control items (entered in step 6) and check items (held out, only evaluated).

``control.file``: a control file (.csv / .geojson / .json, :func:`kls_fusion.io.control.read_control`)
or a static reference scan (.las / .laz / .ply, :func:`kls_fusion.lidar.static_scan.scan_control`),
in ``control.crs``.  Check items: the ids in ``control.check_ids`` plus every ``control.check_every``-th
item in file order (points, then surfaces).  An id in ``check_ids`` the file does not hold is an error
naming the key.
"""
from __future__ import annotations

from pathlib import Path

from kls_fusion.config import Config
from kls_fusion.errors import ConfigError, DataError
from kls_fusion.estimation.steps.joint_control import ControlInput
from kls_fusion.geometry.local_frame import LocalFrame
from kls_fusion.io.control import ControlSet, read_control

SCAN_SUFFIXES = (".las", ".laz", ".ply", ".e57")


def read_control_items(cfg: Config, frame: LocalFrame) -> ControlSet:
    """All items of ``control.file`` in the map frame."""
    c = cfg.control
    path = Path(c.file)
    crs = c.crs or None
    if path.suffix.lower() in SCAN_SUFFIXES:
        from kls_fusion.lidar.static_scan import scan_control

        return scan_control(path, frame, cfg, crs=crs)
    if c.scan_pose:
        raise ConfigError(f"config key 'control.scan_pose' applies to a static scan (.las / .laz / .ply); "
                          f"control.file {path} is a control-item file")
    return read_control(path, frame, crs=crs)


def split_check(items: ControlSet, check_ids: list[str], check_every: int) -> tuple[ControlSet, ControlSet]:
    """(control, check) of ``items``: the check items are ``check_ids`` and every ``check_every``-th item."""
    ids = list(items.points.ids) + list(items.planes.ids)
    missing = sorted(set(check_ids) - set(ids))
    if missing:
        raise ConfigError(f"config key 'control.check_ids': {', '.join(missing)} not in the control file "
                          f"(its ids: {', '.join(ids[:20])}{' ...' if len(ids) > 20 else ''})")
    check = set(check_ids)
    if check_every > 0:
        check |= set(ids[check_every - 1::check_every])
    control = set(ids) - check
    if not control:
        raise ConfigError("config keys 'control.check_ids' / 'control.check_every' hold out every control item: "
                          "none is left for the adjustment")
    return items.select(control, control), items.select(check, check)


def control_input(cfg: Config, frame: LocalFrame) -> ControlInput | None:
    """The control of step 6, or None without ``control.file``."""
    c = cfg.control
    if not c.file:
        return None
    try:
        items = read_control_items(cfg, frame)
    except DataError as exc:
        raise DataError(f"control.file: {exc}") from None
    control, check = split_check(items, list(c.check_ids), int(c.check_every))
    return ControlInput(control, check, max_angle_deg=c.max_angle_deg, max_distance=c.max_distance, margin=c.margin,
                        min_features=c.min_features, sigma_floor=c.sigma_floor)
