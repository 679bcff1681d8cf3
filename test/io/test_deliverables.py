"""Survey deliverables read back with independent readers: the LAS header and records against the
LAS 1.4 specification (raw bytes and laspy), CRS and heights (pyproj), times (the GPS epoch by
hand), SBET and smrmsg (numpy)."""
from __future__ import annotations

import json
import struct
from pathlib import Path

import laspy
import numpy as np
import pytest
from pyproj import CRS, Transformer

from kls_fusion.config import config_from_dict
from kls_fusion.errors import ConfigError
from kls_fusion.geometry import so3
from kls_fusion.geometry.local_frame import LocalFrame
from kls_fusion.io.clouds import CloudWriter, read_cloud, read_cloud_info
from kls_fusion.io.crs import CrsTransform, check_output_crs, normalize_spec, target_crs
from kls_fusion.io.gps_time import unix_ns_to_adjusted_gps
from kls_fusion.io.trajectory_formats import read_sbet, sbet_info_path, write_geodetic_csv, write_sbet
from kls_fusion.lidar.scan_angle import scan_angle_deg
from kls_fusion.pipeline.deliverables import map_to_output, output_crs_plan
from kls_fusion.types import FrameAngles, PoseSamples

ORIGIN = (48.137154, 11.576124, 519.3)  # Munich
FRAME = LocalFrame(list(ORIGIN))
GPS_EPOCH_UNIX = 315_964_800


def _enu_points(n: int = 2000, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return np.column_stack([rng.uniform(-300, 300, n), rng.uniform(-300, 300, n), rng.uniform(-5, 40, n)])


def _geoid_grid(path: Path, undulation: float) -> Path:
    """A GTX geoid grid (big-endian header: lat0, lon0, dlat, dlon deg, rows, cols; float32 values)
    covering lat 40..60, lon 0..20 with a constant undulation."""
    rows = cols = 11
    head = struct.pack(">4d2i", 40.0, 0.0, 2.0, 2.0, rows, cols)
    path.write_bytes(head + np.full(rows * cols, undulation, ">f4").tobytes())
    return path


def _write(path: Path, xyz: np.ndarray, crs, **kw) -> None:
    t_ns = 1_700_000_000 * 10**9 + np.arange(len(xyz), dtype=np.int64) * 1_000_000
    with CloudWriter(path, crs=crs, rotation_id=True, reflectance=True) as w:
        w.write(xyz, t_ns=t_ns, intensity=kw.get("reflectance", np.linspace(-20.0, 5.0, len(xyz))),
                rotation_id=np.arange(len(xyz)) // 100, scan_angle_deg=kw.get("scan_angle", np.zeros(len(xyz))))


# ------------------------------------------------------------------ CRS values


def test_output_crs_accepts_codes_and_crs_strings() -> None:
    assert normalize_spec(0) == "" and normalize_spec("map") == ""
    assert normalize_spec(25832) == "EPSG:25832" and normalize_spec("25832") == "EPSG:25832"
    wkt = CRS.from_epsg(25832).to_wkt()
    projjson = CRS.from_epsg(25832).to_json()
    for value in (25832, "EPSG:25832", "EPSG:25832+7837", wkt, projjson):
        assert check_output_crs(value)
    assert config_from_dict({"frame": {"output_crs": "EPSG:25832+7837"}}).frame.output_crs == "EPSG:25832+7837"
    assert target_crs("EPSG:25832").axis_info[2].name == "Ellipsoidal height"  # the 3-D form
    with pytest.raises(ConfigError, match="output_crs.*EPSG:4979.*not a projected CRS"):
        config_from_dict({"frame": {"output_crs": "EPSG:4979"}})
    with pytest.raises(ConfigError, match="not a coordinate reference system"):
        check_output_crs("no such CRS")
    with pytest.raises(ConfigError, match="expected an integer or a string"):
        config_from_dict({"frame": {"output_crs": 2.5}})


def test_output_crs_is_not_in_the_step_fingerprints(tmp_path: Path) -> None:
    from kls_fusion.pipeline.workspace import Workspace, config_digests

    bag = tmp_path / "bag.mcap"
    bag.write_bytes(b"x")
    a = config_from_dict({"frame": {"output_crs": 0}})
    b = config_from_dict({"frame": {"output_crs": "EPSG:25832+7837"}})
    assert config_digests(a) == config_digests(b)
    fp = [Workspace(tmp_path / f"o{i}", bag, c, False).fingerprint("kalman", ("frame",)) for i, c in enumerate((a, b))]
    assert fp[0] == fp[1]
    c = config_from_dict({"frame": {"origin_lla": [48.0, 11.0, 500.0]}})
    assert Workspace(tmp_path / "o3", bag, c, False).fingerprint("kalman", ("frame",)) != fp[0]


# ------------------------------------------------------------------ heights


def test_projected_crs_is_written_in_3d_with_ellipsoidal_heights(tmp_path: Path) -> None:
    spec, crs, info = output_crs_plan(25832, ORIGIN)
    assert info["height"] == "ellipsoidal height"
    enu = _enu_points()
    xyz = map_to_output(enu, FRAME, spec)
    _write(tmp_path / "c.laz", xyz, crs)
    las = laspy.read(tmp_path / "c.laz")
    wkt_vlr = las.header.vlrs.get("WktCoordinateSystemVlr")[0]
    assert wkt_vlr.string.startswith("COMPD_CS[") and "VERT_DATUM[\"Ellipsoid\",2002]" in wkt_vlr.string  # WKT1
    parsed = CRS.from_wkt(wkt_vlr.string)
    assert parsed.is_projected and parsed.axis_info[2].name == "Ellipsoidal height" and parsed == target_crs(spec)
    # independent: geodetic through pyproj alone, UTM 32N of ETRS89 in 2-D; the height is the ellipsoidal one
    lla = Transformer.from_crs("EPSG:4978", "EPSG:4979", always_xy=True).transform(
        *(enu @ FRAME._R + FRAME._x0).T)
    e, n = Transformer.from_crs("EPSG:4326", "EPSG:25832", always_xy=True).transform(lla[0], lla[1])
    got = np.column_stack([las.x, las.y, las.z])
    assert np.abs(got - np.column_stack([e, n, lla[2]])).max() < 2e-4  # 0.1 mm LAS resolution
    assert read_cloud_info(tmp_path / "c.laz").crs.epsg == 25832


def test_compound_crs_gets_gravity_related_heights_from_the_geoid_grid(tmp_path: Path) -> None:
    grid = _geoid_grid(tmp_path / "geoid47.gtx", 47.0)
    spec = f"+proj=utm +zone=32 +ellps=GRS80 +units=m +geoidgrids={grid} +vunits=m +type=crs"
    spec, crs, info = output_crs_plan(spec, ORIGIN)
    assert "ellipsoidal" not in info["height"]
    enu = _enu_points(500)
    lla = FRAME.enu_to_lla(enu)
    _write(tmp_path / "c.las", map_to_output(enu, FRAME, spec), crs)
    las = laspy.read(tmp_path / "c.las")
    # known truth: H = h - N with N = 47 m everywhere
    assert np.abs(np.asarray(las.z) - (lla[:, 2] - 47.0)).max() < 2e-4
    parsed = las.header.parse_crs()
    assert parsed.is_compound and parsed.sub_crs_list[1].is_vertical
    back = CrsTransform(spec, ORIGIN).inverse(np.column_stack([las.x, las.y, las.z]))
    assert np.abs(back[:, 2] - lla[:, 2]).max() < 2e-4


def test_missing_geoid_grid_is_refused_with_the_grid_and_how_to_install_it(tmp_path: Path) -> None:
    from pyproj.transformer import TransformerGroup

    group = TransformerGroup("EPSG:4979", "EPSG:25832+7837")
    if group.best_available:
        pytest.skip("the DHHN2016 grid is installed here")
    with pytest.raises(ConfigError, match=r"de_bkg_gcg2016\.tif.*not installed.*projsync --file de_bkg_gcg2016\.tif"):
        output_crs_plan("EPSG:25832+7837", ORIGIN)
    with pytest.raises(ConfigError, match="needs the grid"):
        CrsTransform(f"EPSG:25832+{7837}")
    # a missing file named in a PROJ string: the same refusal
    with pytest.raises(ConfigError, match="missing.gtx"):
        CrsTransform(f"+proj=utm +zone=32 +ellps=GRS80 +geoidgrids={tmp_path / 'missing.gtx'} +vunits=m +type=crs")


def test_ballpark_only_heights_are_refused() -> None:
    # EPSG:5555 (ETRS89 / UTM 32N + DHHN92): PROJ has no geoid model for DHHN92, only a ballpark
    # transformation that passes ellipsoidal heights through (about 47 m wrong near Munich)
    with pytest.raises(ConfigError, match="DHHN92 height.*ballpark"):
        output_crs_plan(5555, ORIGIN)


def test_process_refuses_a_missing_grid_before_writing(tmp_path: Path) -> None:
    from pyproj.transformer import TransformerGroup

    from kls_fusion.cli import main

    if TransformerGroup("EPSG:4979", "EPSG:25832+7837").best_available:
        pytest.skip("the DHHN2016 grid is installed here")
    cfg = tmp_path / "c.yaml"
    cfg.write_text("kls_fusion:\n  ros__parameters:\n    frame: {output_crs: 'EPSG:25832+7837'}\n")
    bag = tmp_path / "bag"
    bag.mkdir()
    assert main(["process", str(bag), "--config", str(cfg), "--out", str(tmp_path / "out")]) == 1
    assert not (tmp_path / "out").exists()


def test_map_frame_is_wkt1_local_cs_with_the_exact_wkt2_beside_it(tmp_path: Path) -> None:
    spec, crs, _ = output_crs_plan(0, ORIGIN)
    enu = _enu_points(300)
    _write(tmp_path / "m.laz", enu, crs)
    las = laspy.read(tmp_path / "m.laz")
    wkt = las.header.vlrs.get("WktCoordinateSystemVlr")[0].string
    assert wkt.startswith("LOCAL_CS[") and CRS.from_wkt(wkt).type_name == "Engineering CRS"
    meta = json.loads(bytes(next(v for v in las.header.vlrs if v.user_id == "kls_fusion").record_data))
    assert meta["frame"] == "map_enu" and np.allclose(meta["origin_lla"], ORIGIN)
    lon, lat, h = Transformer.from_crs(meta["wkt2"], "EPSG:4979", always_xy=True).transform(las.x, las.y, las.z)
    assert np.abs(np.column_stack([lat, lon, h]) - FRAME.enu_to_lla(enu))[:, 2].max() < 2e-4
    assert read_cloud(tmp_path / "m.laz").crs.same_as(crs)


# ------------------------------------------------------------------ LAS 1.4 records


def test_las_header_and_records_meet_las_1_4(tmp_path: Path) -> None:
    n = 1000
    enu = _enu_points(n)
    refl = np.random.default_rng(1).permutation(np.linspace(-25.0, 8.0, n)).astype(np.float32)
    angles = np.linspace(-179.0, 179.0, n)
    t_ns = 1_700_000_000 * 10**9 + np.arange(n, dtype=np.int64) * 1_000_000
    spec, crs, _ = output_crs_plan(25832, ORIGIN)
    xyz = map_to_output(enu, FRAME, spec)
    path = tmp_path / "spec.las"
    with CloudWriter(path, crs=crs, rotation_id=True, reflectance=True) as w:
        w.write(xyz[:600], t_ns=t_ns[:600], intensity=refl[:600], rotation_id=np.zeros(600), scan_angle_deg=angles[:600])
        w.write(xyz[600:], t_ns=t_ns[600:], intensity=refl[600:], rotation_id=np.ones(400), scan_angle_deg=angles[600:],
                return_number=np.full(400, 2), number_of_returns=np.full(400, 3))
    raw = path.read_bytes()
    # public header block (LAS 1.4 R15, table 3), read with struct
    assert raw[:4] == b"LASF"
    global_encoding = struct.unpack_from("<H", raw, 6)[0]
    assert global_encoding & 1 and global_encoding & 16  # adjusted standard GPS time, WKT CRS
    assert not global_encoding & (2 | 4 | 8)  # no waveform packets
    assert raw[24:26] == b"\x01\x04"
    system_id, software = raw[26:58], raw[58:90]
    assert system_id.rstrip(b"\0") and software.rstrip(b"\0").startswith(b"kls_fusion")
    day, year = struct.unpack_from("<HH", raw, 90)
    assert 1 <= day <= 366 and year >= 2024
    header_size, offset_to_points, n_vlrs = struct.unpack_from("<HIL", raw, 94)
    assert header_size == 375
    fmt, rec_len, legacy_count = struct.unpack_from("<BHI", raw, 104)
    assert fmt == 6 and rec_len == 30 + 4 + 4  # format 6 + rotation_id (uint32) + reflectance (float32)
    assert legacy_count == 0 and struct.unpack_from("<5I", raw, 111) == (0,) * 5  # legacy fields 0 for format 6
    scale = struct.unpack_from("<3d", raw, 131)
    offset = struct.unpack_from("<3d", raw, 155)
    max_x, min_x, max_y, min_y, max_z, min_z = struct.unpack_from("<6d", raw, 179)
    count = struct.unpack_from("<Q", raw, 247)[0]
    by_return = struct.unpack_from("<15Q", raw, 255)
    assert count == n and by_return[0] == 600 and by_return[1] == 400 and sum(by_return) == n
    assert np.allclose(scale, 1e-4) and np.allclose(offset, np.round(offset))
    assert min_x <= xyz[:, 0].min() + 1e-4 and max_x >= xyz[:, 0].max() - 1e-4
    assert min_y <= xyz[:, 1].min() + 1e-4 and max_y >= xyz[:, 1].max() - 1e-4
    assert min_z <= xyz[:, 2].min() + 1e-4 and max_z >= xyz[:, 2].max() - 1e-4
    assert offset_to_points == len(raw) - n * rec_len
    # VLRs: extra bytes (LASF_Spec 4), OGC WKT (LASF_Projection 2112), the kls_fusion CRS record
    pos, ids = header_size, []
    for _ in range(n_vlrs):
        user = raw[pos + 2:pos + 18].rstrip(b"\0").decode()
        record, length = struct.unpack_from("<HH", raw, pos + 18)
        ids.append((user, record))
        pos += 54 + length
    assert ("LASF_Spec", 4) in ids and ("LASF_Projection", 2112) in ids and ("kls_fusion", 1) in ids
    assert pos == offset_to_points
    # point records (table 13), through laspy
    las = laspy.read(path)
    rn, nr = np.asarray(las.return_number), np.asarray(las.number_of_returns)
    assert np.all((1 <= rn) & (rn <= nr) & (nr <= 15))
    assert np.all(rn[:600] == 1) and np.all(nr[:600] == 1) and np.all(rn[600:] == 2) and np.all(nr[600:] == 3)
    assert np.all(np.asarray(las.classification) == 0) and not np.any(np.asarray(las.synthetic))
    sa = np.asarray(las.scan_angle)
    assert np.all(np.abs(sa) <= 30000) and np.abs(sa * 0.006 - angles).max() <= 0.003 + 1e-9
    assert np.array_equal(np.asarray(las.reflectance), refl)  # kept exactly as float32
    lo, hi = json.loads(bytes(next(v for v in las.header.vlrs if v.user_id == "kls_fusion").record_data))[
        "intensity_from_reflectance"].values()
    scaled = np.round(65535 * np.clip((refl.astype(np.float64) - lo) / (hi - lo), 0, 1))
    assert np.array_equal(np.asarray(las.intensity), scaled)
    # the first chunk's range widened by 10 % of its span each side
    first = refl[:600].astype(np.float64)
    span = first.max() - first.min()
    assert np.isclose(lo, first.min() - 0.1 * span) and np.isclose(hi, first.max() + 0.1 * span)
    # GPS time: Adjusted Standard GPS Time = Unix + GPS-UTC (18 s in 2023) - GPS epoch - 1e9
    expect = (t_ns / 1e9) - GPS_EPOCH_UNIX + 18 - 1e9
    assert np.abs(np.asarray(las.gps_time) - expect).max() < 1e-6
    assert np.array_equal(np.asarray(las.point_source_id)[600:], np.ones(400))


def test_scan_angle_from_head_and_mirror_angles() -> None:
    M = np.eye(3)
    down, right, left, up = [0, 0, -1.0], [0, -1.0, 0], [0, 1.0, 0], [0, 0, 1.0]
    got = scan_angle_deg(np.array([down, right, left, up]), M)
    assert np.allclose(got[:3], [0.0, 90.0, -90.0]) and np.isclose(abs(got[3]), 180.0)
    # the head turned by 90 deg: imu +x is then base +y (left); imu +y is base -x, so a beam in the
    # imu y-z plane points aft and down, without a sideways component: 0
    head = np.full(2, np.pi / 2)
    got = scan_angle_deg(np.array([[1.0, 0, 0], [0, 0.5, -0.5]]), M, head)
    assert np.isclose(got[0], -90.0) and np.isclose(got[1], 0.0, atol=1e-9)
    # a 30 deg elevation below the horizon to the right, head at 0: 60 deg from down
    e = np.radians(30.0)
    assert np.isclose(scan_angle_deg(np.array([[0, -np.cos(e), -np.sin(e)]]), M)[0], 60.0)
    from kls_fusion.lidar.scan_angle import head_angle_at

    fa = FrameAngles(np.array([0, 10**9], np.int64), np.array([np.pi - 0.1, -np.pi + 0.1]))  # wraps at pi
    assert np.isclose(head_angle_at(fa, np.array([5 * 10**8]))[0], np.pi)


# ------------------------------------------------------------------ one time base, SBET


def _circle(t_ns: np.ndarray, radius: float = 50.0, speed: float = 10.0) -> tuple[PoseSamples, np.ndarray, np.ndarray,
                                                                                     np.ndarray]:
    """Counter-clockwise circle in map ENU with the imu x axis along the track: poses, velocity,
    acceleration (map) and body angular rate (imu axes)."""
    s = (t_ns - t_ns[0]) * 1e-9
    w = speed / radius
    ang = w * s
    p = np.column_stack([radius * np.cos(ang), radius * np.sin(ang), np.zeros_like(s)])
    v = np.column_stack([-speed * np.sin(ang), speed * np.cos(ang), np.zeros_like(s)])
    a = np.column_stack([-speed * w * np.cos(ang), -speed * w * np.sin(ang), np.zeros_like(s)])
    yaw = ang + np.pi / 2
    R = so3.euler_zyx_to_matrix(np.zeros_like(s), np.zeros_like(s), yaw)
    omega = np.tile([0.0, 0.0, w], (len(s), 1))
    return PoseSamples(t_ns, p, so3.matrix_to_quat(R)), v, a, omega


@pytest.mark.parametrize("unix_s, leap", [(1_451_606_400 + 86_400 * 100, 17), (1_700_000_000, 18)])
def test_sbet_csv_and_las_share_one_time_base(tmp_path: Path, unix_s: int, leap: int) -> None:
    t_ns = unix_s * 10**9 + np.arange(200, dtype=np.int64) * 10_000_000
    poses, v, a, omega = _circle(t_ns)
    R = so3.quat_to_matrix(poses.q)
    accel_body = np.einsum("nji,nj->ni", R, a)
    write_sbet(tmp_path / "t.sbet", poses, FRAME, velocity_map=v, accel_body=accel_body, rate_body=omega)
    write_geodetic_csv(tmp_path / "t.csv", poses, FRAME)
    rec = np.fromfile(tmp_path / "t.sbet", dtype="<f8").reshape(-1, 17)  # numpy alone
    assert np.array_equal(rec, read_sbet(tmp_path / "t.sbet"))
    info = json.loads(sbet_info_path(tmp_path / "t.sbet").read_text())
    gps = t_ns / 1e9 - GPS_EPOCH_UNIX + leap  # by hand
    week = int(gps[0] // 604_800)
    assert info["gps_week"] == week and info["gps_minus_utc_s"] == leap and info["gps_weeks"] == [[0, week]]
    assert np.abs(rec[:, 0] - (gps - week * 604_800)).max() < 1e-6
    csv = np.loadtxt(tmp_path / "t.csv", delimiter=",", skiprows=1)
    assert np.abs(csv[:, 0] - gps).max() < 1e-5
    assert np.abs(unix_ns_to_adjusted_gps(t_ns) - (gps - 1e9)).max() < 1e-6  # LAS
    # body acceleration (FRD): the centripetal v^2 / r towards the centre, on the left of a
    # counter-clockwise track = -y in FRD; angular rate about down = -w (turning left)
    assert np.allclose(rec[:, 11:14], [[0.0, -2.0, 0.0]], atol=1e-9)
    assert np.allclose(rec[:, 14:17], [[0.0, 0.0, -0.2]], atol=1e-12)
    # velocity north / east / down from the track at the point; heading from true north
    assert np.allclose(np.hypot(rec[:, 4], rec[:, 5]), 10.0, atol=1e-3) and np.allclose(rec[:, 6], 0, atol=1e-3)
    heading = np.degrees(np.arctan2(rec[:, 5], rec[:, 4])) % 360
    assert np.abs(((np.degrees(rec[:, 9]) - heading + 180) % 360) - 180).max() < 0.05


def test_sbet_week_rollover_is_recorded(tmp_path: Path) -> None:
    gps_week_start = 2300 * 604_800 + GPS_EPOCH_UNIX - 18  # Unix s of the start of GPS week 2300
    t_ns = (gps_week_start - 1) * 10**9 + np.arange(4, dtype=np.int64) * 500_000_000
    poses, *_ = _circle(t_ns)
    write_sbet(tmp_path / "w.sbet", poses, FRAME)
    info = json.loads(sbet_info_path(tmp_path / "w.sbet").read_text())
    assert info["gps_weeks"] == [[0, 2299], [2, 2300]]
    sow = read_sbet(tmp_path / "w.sbet")[:, 0]
    assert np.allclose(sow, [604_799.0, 604_799.5, 0.0, 0.5])


# ------------------------------------------------------------------ COPC


def test_copc_octree_has_one_point_per_cell_and_no_empty_parents() -> None:
    from kls_fusion.io.copc import CELLS, MAX_DEPTH, octree_levels

    xyz = _enu_points(20_000, seed=4)
    lo, hi = xyz.min(axis=0), xyz.max(axis=0)
    edge = float(np.max(hi - lo)) + 1e-3
    cube_min = 0.5 * (lo + hi) - 0.5 * edge
    depth, node = octree_levels(xyz, cube_min, edge)
    assert depth.min() == 0 and np.all(depth >= 0)
    keys = {(int(d), *map(int, k)) for d, k in zip(depth, node)}
    for d, x, y, z in keys:
        if d:
            assert (d - 1, x // 2, y // 2, z // 2) in keys
    for d in range(min(int(depth.max()), MAX_DEPTH - 1) + 1):
        at = depth == d
        g = np.floor((xyz[at] - cube_min) / edge * CELLS * 2**d).astype(np.int64)
        assert len(np.unique(g, axis=0)) == int(at.sum())  # one point per cell below the deepest level


def test_copc_file_reads_back_with_laspy(tmp_path: Path) -> None:
    pytest.importorskip("copclib")
    from kls_fusion.io.copc import write_copc

    spec, crs, _ = output_crs_plan(25832, ORIGIN)
    enu = _enu_points(5000, seed=2)
    refl = np.random.default_rng(3).normal(-10, 4, len(enu)).astype(np.float32)
    _write(tmp_path / "in.laz", enu, output_crs_plan(0, ORIGIN)[1], reflectance=refl)
    from kls_fusion.io.clouds import _las_wkt

    n = write_copc(tmp_path / "in.laz", tmp_path / "out.copc.laz", lambda x: map_to_output(x, FRAME, spec),
                   _las_wkt(crs), {"crs": spec})
    assert n == len(enu)
    with laspy.CopcReader.open(tmp_path / "out.copc.laz") as r:
        assert r.header.point_count == n
        everything = r.query()
        assert len(everything) == n and 0 < len(r.query(level=0)) < n
    las = laspy.read(tmp_path / "out.copc.laz")
    src = laspy.read(tmp_path / "in.laz")
    o, s = np.argsort(np.asarray(las.gps_time)), np.argsort(np.asarray(src.gps_time))
    expect = map_to_output(np.column_stack([src.x, src.y, src.z])[s], FRAME, spec)
    assert np.abs(np.column_stack([las.x, las.y, las.z])[o] - expect).max() < 2e-4
    for name in ("reflectance", "rotation_id", "intensity", "scan_angle", "return_number"):
        assert np.array_equal(np.asarray(las[name])[o], np.asarray(src[name])[s]), name
    assert las.header.parse_crs().to_2d() == CRS.from_epsg(25832)
    assert las.header.number_of_points_by_return[0] == n
    meta = json.loads(bytes(next(v for v in las.header.vlrs if v.user_id == "kls_fusion").record_data))
    assert meta == {"crs": spec}
