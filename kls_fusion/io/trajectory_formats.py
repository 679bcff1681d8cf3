"""Trajectory exchange formats for other tools: geodetic CSV, Applanix-style SBET and its
accuracy companion (smrmsg).

Both take poses of the imu frame in the map (ENU) frame and convert them to geodetic
position and navigation angles: roll, pitch, heading of the body (x forward, y right,
z down) in the local North-East-Down frame at the point, heading clockwise from true
north (the map frame's north is corrected by the meridian convergence at each point).

SBET: little-endian records of 17 float64: GPS seconds of week, latitude (rad),
longitude (rad), ellipsoidal height (m), velocity x/y/z (m/s, the SBET wander-frame
convention with wander angle 0: x north, y east, z down), roll, pitch, platform heading
(rad), wander angle (0), body acceleration x/y/z (m/s^2: the kinematic acceleration of the imu
origin, gravity not included), body angular rate x/y/z (rad/s, relative to the map frame), body
axes x forward, y right, z down.  SBET has no week field: :func:`write_sbet` writes
``NAME_sbet.json`` beside ``NAME.sbet`` with the GPS week of every record run (a run crossing a
week boundary has two), GPS - UTC, the datum and the record layout.

Times: every output converts the project's Unix/ROS nanoseconds through the one leap-second table
of :mod:`kls_fusion.io.gps_time` (SBET and smrmsg: GPS seconds of week; CSV: GPS seconds since the
GPS epoch; LAS: Adjusted Standard GPS Time).

smrmsg (POSPac's "smoothed RMS" file beside the SBET): little-endian records of 10 float64:
GPS seconds of week, north / east / down position RMS (m), north / east / down velocity RMS
(m/s), roll / pitch / heading RMS (arc-minutes).

1-sigma of these quantities come from posterior samples of the poses
(:func:`navigation_sigma`): each sample is converted like the solution and the RMS of the
differences taken, so the angle sigmas are in exactly the conventions written.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from kls_fusion.geometry import so3
from kls_fusion.geometry.local_frame import LocalFrame
from kls_fusion.io.gps_time import leap_seconds, unix_ns_to_gps_seconds, unix_ns_to_gps_week
from kls_fusion.io.output_folder import atomic_output, write_text_atomic
from kls_fusion.types import PoseSamples

_T_NED_ENU = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
_T_FLU_FRD = np.diag([1.0, -1.0, -1.0])


def navigation_angles(poses: PoseSamples, frame: LocalFrame) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Geodetic (n,3) lat/lon deg, h; NED roll/pitch/heading (n,3) rad; meridian convergence (n,) rad."""
    lla = frame.enu_to_lla(poses.p)
    lat0, lon0 = np.radians(frame.origin_lla[:2])
    # rotation of the point's ENU frame relative to the origin's: about the local up axis by
    # the convergence gamma = (lon - lon0) sin(lat) (plus tilt, irrelevant for angles here)
    gamma = (np.radians(lla[:, 1]) - lon0) * np.sin(np.radians(lla[:, 0]))
    R_map_imu = so3.quat_to_matrix(poses.q)
    R_local_map = so3.exp(np.stack([np.zeros_like(gamma), np.zeros_like(gamma), gamma], axis=1))
    R_ned_frd = _T_NED_ENU @ R_local_map @ R_map_imu @ _T_FLU_FRD
    roll, pitch, heading = so3.matrix_to_euler_zyx(R_ned_frd)
    return lla, np.stack([roll, pitch, np.mod(heading, 2 * np.pi)], axis=1), gamma


def write_geodetic_csv(
    path: str | Path, poses: PoseSamples, frame: LocalFrame, sigma: np.ndarray | None = None
) -> None:
    """CSV: gps_time_s, lat_deg, lon_deg, h_m, roll_deg, pitch_deg, heading_deg[, 6 sigmas].

    sigma: optional (n, 6) 1-sigma of east, north, up (m) and roll, pitch, heading (deg).
    """
    lla, ang, _ = navigation_angles(poses, frame)
    cols = [unix_ns_to_gps_seconds(poses.t_ns)[:, None], lla, np.degrees(ang)]
    header = "gps_time_s,lat_deg,lon_deg,h_m,roll_deg,pitch_deg,heading_deg"
    fmt = ["%.6f", "%.10f", "%.10f", "%.4f", "%.5f", "%.5f", "%.5f"]
    if sigma is not None:
        cols.append(np.asarray(sigma, dtype=float))
        header += ",sigma_e_m,sigma_n_m,sigma_u_m,sigma_roll_deg,sigma_pitch_deg,sigma_heading_deg"
        fmt += ["%.4f"] * 3 + ["%.5f"] * 3
    table = np.hstack(cols)
    with atomic_output(path) as tmp, open(tmp, "wb") as fh:
        np.savetxt(fh, table, delimiter=",", header=header, comments="", fmt=fmt)


def navigation_sigma(poses: PoseSamples, dp: np.ndarray, dv: np.ndarray, dtheta: np.ndarray,
                     frame: LocalFrame) -> np.ndarray:
    """(m, 9) 1-sigma of east, north, up (m), velocity east, north, up (m/s) and NED roll, pitch,
    heading (deg) at the m poses, from k samples about them: dp, dv (k, m, 3) map m and m/s,
    dtheta (k, m, 3) rad about the map axes (sample rotation Exp(dtheta) R)."""
    k, m = dp.shape[:2]
    R = np.broadcast_to(so3.quat_to_matrix(poses.q), (k, m, 3, 3)).reshape(-1, 3, 3)
    moved = PoseSamples(np.tile(poses.t_ns, k), (poses.p[None] + dp).reshape(-1, 3),
                        so3.matrix_to_quat(so3.exp(dtheta.reshape(-1, 3)) @ R))
    _, ang0, _ = navigation_angles(poses, frame)
    _, ang, _ = navigation_angles(moved, frame)
    dang = np.angle(np.exp(1j * (ang.reshape(k, m, 3) - ang0[None])))

    def rms(x: np.ndarray) -> np.ndarray:
        return np.sqrt(np.mean(np.square(x), axis=0))

    return np.hstack([rms(dp), rms(dv), np.degrees(rms(dang))])


def write_smrmsg(path: str | Path, t_ns: np.ndarray, sigma: np.ndarray) -> None:
    """Write the SBET accuracy file: sigma (n, 9) as returned by :func:`navigation_sigma`."""
    sigma = np.asarray(sigma, dtype=float)
    rec = np.zeros((sigma.shape[0], 10))
    rec[:, 0] = unix_ns_to_gps_week(t_ns)[1]
    rec[:, 1:4] = sigma[:, [1, 0, 2]]  # north, east, down (a sigma: the sign of down is immaterial)
    rec[:, 4:7] = sigma[:, [4, 3, 5]]
    rec[:, 7:10] = sigma[:, 6:9] * 60.0  # arc-minutes
    with atomic_output(path) as tmp:
        rec.astype("<f8").tofile(tmp)


def read_smrmsg(path: str | Path) -> np.ndarray:
    """smrmsg records as an (n, 10) float64 array."""
    return _read_records(path, 10, "smrmsg")


def _read_records(path: str | Path, width: int, kind: str) -> np.ndarray:
    data = np.fromfile(path, dtype="<f8")
    if data.size % width:
        from kls_fusion.errors import DataError

        raise DataError(f"{path}: size is not a multiple of the {8 * width}-byte {kind} record")
    return data.reshape(-1, width)


def write_sbet(
    path: str | Path,
    poses: PoseSamples,
    frame: LocalFrame,
    velocity_map: np.ndarray | None = None,
    accel_body: np.ndarray | None = None,
    rate_body: np.ndarray | None = None,
) -> None:
    """Write an SBET file (see module docstring).  velocity_map (n,3) ENU; body vectors in imu (FLU) axes."""
    n = len(poses)
    lla, ang, gamma = navigation_angles(poses, frame)
    rec = np.zeros((n, 17))
    rec[:, 0] = unix_ns_to_gps_week(poses.t_ns)[1]
    rec[:, 1] = np.radians(lla[:, 0])
    rec[:, 2] = np.radians(lla[:, 1])
    rec[:, 3] = lla[:, 2]
    if velocity_map is not None:
        R_local_map = so3.exp(np.stack([np.zeros(n), np.zeros(n), gamma], axis=1))
        v_ned = np.einsum("ij,njk,nk->ni", _T_NED_ENU, R_local_map, velocity_map)
        rec[:, 4:7] = v_ned
    rec[:, 7:10] = ang
    if accel_body is not None:
        rec[:, 11:14] = np.asarray(accel_body) @ _T_FLU_FRD
    if rate_body is not None:
        rec[:, 14:17] = np.asarray(rate_body) @ _T_FLU_FRD
    with atomic_output(path) as tmp:
        rec.astype("<f8").tofile(tmp)
    write_text_atomic(sbet_info_path(path), json.dumps(sbet_info(poses.t_ns), indent=2))


SBET_FIELDS = ("gps_seconds_of_week", "latitude_rad", "longitude_rad", "ellipsoidal_height_m", "velocity_north_mps",
               "velocity_east_mps", "velocity_down_mps", "roll_rad", "pitch_rad", "heading_rad", "wander_angle_rad",
               "accel_x_mps2", "accel_y_mps2", "accel_z_mps2", "rate_x_radps", "rate_y_radps", "rate_z_radps")


def sbet_info_path(path: str | Path) -> Path:
    """``trajectory.sbet`` -> ``trajectory_sbet.json``."""
    p = Path(path)
    return p.with_name(p.stem + "_sbet.json")


def sbet_info(t_ns: np.ndarray) -> dict[str, object]:
    """The SBET's time base and layout: GPS week per run of records ``[[first_record, week], ...]``."""
    t_ns = np.asarray(t_ns, dtype=np.int64)
    week, _ = unix_ns_to_gps_week(t_ns)
    starts = np.flatnonzero(np.r_[True, np.diff(week) != 0]) if len(week) else np.zeros(0, dtype=int)
    return {
        "format": "SBET, little-endian float64 records of 17 fields",
        "fields": list(SBET_FIELDS),
        "time": "GPS seconds of week (GPS time: no leap seconds)",
        "gps_week": int(week[0]) if len(week) else None,
        "gps_weeks": [[int(i), int(week[i])] for i in starts],
        "gps_minus_utc_s": int(leap_seconds(t_ns[:1])[0]) if len(t_ns) else None,
        "datum": "WGS 84 geographic 3-D (EPSG:4979): latitude, longitude, ellipsoidal height",
        "body_axes": "x forward, y right, z down (imu frame)",
        "acceleration": "kinematic acceleration of the imu origin, gravity not included, body axes",
        "angular_rate": "body angular rate relative to the map frame, body axes",
        "velocity": "north, east, down at the point (wander angle 0)",
    }


def read_sbet(path: str | Path) -> np.ndarray:
    """SBET records as an (n, 17) float64 array."""
    return _read_records(path, 17, "SBET")
