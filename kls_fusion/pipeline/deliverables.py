"""What the final cloud's points carry besides their coordinates, and in which CRS they are written.

Used by the cloud step of :mod:`kls_fusion.pipeline.process` and by ``kls-fusion export``:

* :func:`output_crs_plan`: the cloud's :class:`~kls_fusion.io.clouds.CloudCRS` and CRS spec from
  ``frame.output_crs``, with the 3-D transformation checked before any point is written
  (a missing geoid grid is a ConfigError naming it);
* :func:`map_to_output`: map ENU points (n, 3) to the output CRS (geodetic through the local
  frame, then :class:`~kls_fusion.io.crs.CrsTransform`);
* :func:`point_scan_angles`: the LAS scan angle of each point from the head and mirror angles.
"""
from __future__ import annotations

from typing import Any

import numpy as np

from kls_fusion.io.clouds import CloudCRS
from kls_fusion.io.crs import check_output_crs, crs_transform


def output_crs_plan(value: Any, origin_lla: Any, key: str = "frame.output_crs") -> tuple[str, CloudCRS, dict[str, Any]]:
    """(spec, CloudCRS, report) for ``frame.output_crs`` at the map origin (lat, lon, h).

    spec '' is the map ENU frame.  The report says the CRS, the kind of height and the
    transformation PROJ applies (its accuracy).  Raises ConfigError before anything is written
    when the heights cannot be transformed."""
    spec = check_output_crs(value, key)
    origin = tuple(float(v) for v in np.asarray(origin_lla, dtype=float).reshape(3))
    if not spec:
        return "", CloudCRS(origin_lla=origin), {"crs": "map ENU", "height": "up of the topocentric map frame",
                                                 "origin_lla": list(origin)}
    transform = crs_transform(spec, origin)  # type: ignore[arg-type]
    if spec.startswith("EPSG:") and spec[5:].isdigit():
        crs = CloudCRS(epsg=int(spec[5:]))
    else:
        crs = CloudCRS(wkt=spec)
    return spec, crs, transform.report()


def check_output_crs_early(value: Any, origin_lla: Any = None) -> None:
    """Before any step runs: the output CRS is valid and its heights can be transformed (near the
    configured origin when given).  ConfigError naming the grid otherwise."""
    spec = check_output_crs(value)
    if spec:
        origin = None if not origin_lla else tuple(float(v) for v in list(origin_lla)[:3])
        crs_transform(spec, origin)  # type: ignore[arg-type]


def map_to_output(xyz_map: np.ndarray, frame: Any, spec: str) -> np.ndarray:
    """(n, 3) map ENU m -> (n, 3) in the output CRS ``spec`` ('' = unchanged)."""
    if not spec:
        return np.asarray(xyz_map, dtype=np.float64)
    origin = tuple(float(v) for v in frame.origin_lla)
    return crs_transform(spec, origin).forward(frame.enu_to_lla(xyz_map))  # type: ignore[arg-type]


def point_scan_angles(t_ns: np.ndarray, xyz_scanner: np.ndarray, mount: Any, frame_angles: Any,
                      encoder_offset_deg: float) -> np.ndarray:
    """(n,) LAS scan angle (deg) of scanner-frame points (see :mod:`kls_fusion.lidar.scan_angle`)."""
    from kls_fusion.lidar.scan_angle import head_angle_at, scan_angle_deg

    head = None if frame_angles is None or len(frame_angles) == 0 else head_angle_at(frame_angles, t_ns)
    return scan_angle_deg(xyz_scanner, mount.M_imu_scanner, head, float(np.radians(encoder_offset_deg)))
