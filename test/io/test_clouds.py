"""LAS/LAZ/PLY/PCD round trips, CRS VLRs, GPS time, streaming writer, meshes."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from kls_fusion.errors import ConfigError, DataError
from kls_fusion.io.clouds import (
    LAS_SCALE,
    CloudCRS,
    CloudWriter,
    adjusted_gps_to_unix_ns,
    enu_wkt,
    is_mesh_file,
    iter_cloud_chunks,
    read_cloud,
    read_cloud_info,
    read_mesh,
    unix_ns_to_adjusted_gps,
    write_cloud,
)

ORIGIN = (48.137154, 11.576124, 519.3)
T0_NS = 1_718_000_000_123_456_789  # 2024


def _points(n: int, seed: int = 0, centre: tuple[float, float, float] = (512_345.6789, 5_401_234.5678, 301.25)):
    rng = np.random.default_rng(seed)
    return rng.uniform(-150.0, 150.0, (n, 3)) + np.asarray(centre)


@pytest.mark.parametrize("suffix", [".las", ".laz", ".ply"])
@pytest.mark.parametrize("crs", [CloudCRS(epsg=25832), CloudCRS(origin_lla=ORIGIN)], ids=["epsg", "enu"])
def test_round_trip_fields_crs_and_resolution(tmp_path: Path, suffix: str, crs: CloudCRS) -> None:
    n = 5000
    xyz = _points(n)
    t_ns = T0_NS + np.arange(n, dtype=np.int64) * 2_500  # 400 kHz
    rot = (np.arange(n) // 700).astype(np.uint32) + 65_530  # crosses the uint16 range
    intensity = np.arange(n) % 60_000
    rgb = np.random.default_rng(1).integers(0, 256, (n, 3)).astype(np.uint8)
    dist = np.linspace(-0.1, 0.1, n).astype(np.float32)
    path = tmp_path / f"c{suffix}"
    write_cloud(path, xyz, t_ns=t_ns, intensity=intensity, rotation_id=rot, rgb=rgb, crs=crs, extra={"d": dist})
    c = read_cloud(path)
    tol = 0.5 * LAS_SCALE + 1e-9 if suffix != ".ply" else 1e-9
    assert np.abs(c.xyz - xyz).max() <= tol  # 0.1 mm integers (exact float64 in PLY)
    assert np.abs(c.t_ns() - t_ns).max() <= 100  # float64 Adjusted Standard GPS Time: ~60 ns ulp
    assert np.array_equal(c.source_id, rot)
    assert np.array_equal(np.asarray(c.intensity, dtype=np.int64), intensity)
    assert np.array_equal(c.rgb >> 8, rgb.astype(np.uint16))
    assert np.array_equal(c.extra["d"], dist)
    assert c.crs is not None and c.crs.same_as(crs)


def test_las_header_info_and_point_source_id(tmp_path: Path) -> None:
    import laspy

    xyz = _points(1000)
    rot = np.arange(1000, dtype=np.uint32) + 70_000
    write_cloud(tmp_path / "a.las", xyz, rotation_id=rot, crs=CloudCRS(epsg=25832))
    info = read_cloud_info(tmp_path / "a.las")
    assert info.count == 1000 and info.crs == CloudCRS(epsg=25832)
    np.testing.assert_allclose(info.bounds, [xyz.min(axis=0), xyz.max(axis=0)], atol=LAS_SCALE)
    las = laspy.read(tmp_path / "a.las")
    assert las.header.version.minor == 4 and las.header.point_format.id == 6
    assert np.array_equal(las.point_source_id, (rot % 65536).astype(np.uint16))
    assert las.header.global_encoding.gps_time_type == laspy.header.GpsTimeType.STANDARD
    assert np.allclose(las.header.scales, LAS_SCALE)


def test_enu_wkt_is_the_map_frame() -> None:
    """The WKT2 topocentric CRS transforms geodetic coordinates exactly like LocalFrame."""
    from pyproj import CRS, Transformer

    from kls_fusion.geometry.local_frame import LocalFrame

    frame = LocalFrame(list(ORIGIN))
    rng = np.random.default_rng(3)
    enu = rng.uniform(-500, 500, (50, 3))
    lla = frame.enu_to_lla(enu)
    t = Transformer.from_crs("EPSG:4979", CRS.from_wkt(enu_wkt(ORIGIN)), always_xy=True)
    e, n, u = t.transform(lla[:, 1], lla[:, 0], lla[:, 2])
    np.testing.assert_allclose(np.column_stack([e, n, u]), enu, atol=1e-6)
    assert CloudCRS.from_pyproj(CRS.from_wkt(enu_wkt(ORIGIN))).same_as(CloudCRS(origin_lla=ORIGIN))


def test_wkt_vlr_alone_identifies_the_frame(tmp_path: Path) -> None:
    """Files from other tools carry only the WKT VLR: the origin is parsed from it."""
    import laspy

    path = tmp_path / "a.laz"
    write_cloud(path, _points(100), crs=CloudCRS(origin_lla=ORIGIN))
    las = laspy.read(path)
    for vlr in [v for v in las.header.vlrs if v.user_id == "kls_fusion"]:
        las.header.vlrs.remove(vlr)
    las.write(tmp_path / "b.laz")
    assert read_cloud_info(tmp_path / "b.laz").crs.same_as(CloudCRS(origin_lla=ORIGIN))
    assert not read_cloud_info(tmp_path / "b.laz").crs.same_as(CloudCRS(origin_lla=(48.1, 11.5, 519.3)))


def test_streaming_writer_and_chunked_reader(tmp_path: Path) -> None:
    path = tmp_path / "s.laz"
    parts = [_points(3000, seed=s) for s in range(4)]
    with CloudWriter(path, crs=CloudCRS(epsg=32632), rotation_id=True) as w:
        for k, p in enumerate(parts):
            w.write(p, gps_time=np.full(len(p), 1e8 + k), rotation_id=np.full(len(p), k))
        assert w.count == 12000
    chunks = list(iter_cloud_chunks(path, chunk=5000))
    assert [len(c) for c in chunks] == [5000, 5000, 2000]
    xyz = np.concatenate([c.xyz for c in chunks])
    assert np.abs(xyz - np.concatenate(parts)).max() <= 0.5 * LAS_SCALE + 1e-9
    rid = np.concatenate([c.source_id for c in chunks])
    assert np.array_equal(rid, np.repeat(np.arange(4), 3000))
    info = read_cloud_info(path)
    np.testing.assert_allclose(info.bounds[1], np.concatenate(parts).max(axis=0), atol=LAS_SCALE)
    only = read_cloud(path, xyz_only=True)
    assert only.gps_time is None and np.array_equal(only.xyz, xyz)


def test_writer_rejects_points_beyond_the_integer_range(tmp_path: Path) -> None:
    with pytest.raises(DataError, match="offset"):
        with CloudWriter(tmp_path / "far.las") as w:
            w.write(np.array([[0.0, 0.0, 0.0]]))
            w.write(np.array([[300_000.0, 0.0, 0.0]]))  # > 214 km from the first chunk's offset


def test_writer_schema_and_nan_checks(tmp_path: Path) -> None:
    with CloudWriter(tmp_path / "a.las", rotation_id=True) as w:
        with pytest.raises(DataError, match="rotation_id"):
            w.write(np.zeros((2, 3)))
        with pytest.raises(DataError, match="NaN"):
            w.write(np.array([[0.0, 0.0, np.nan]]), rotation_id=np.zeros(1))
    with pytest.raises(ConfigError):
        CloudCRS(epsg=25832, origin_lla=ORIGIN)


def test_empty_las_is_readable(tmp_path: Path) -> None:
    with CloudWriter(tmp_path / "e.las", crs=CloudCRS(epsg=25832)):
        pass
    c = read_cloud(tmp_path / "e.las")
    assert len(c) == 0 and c.crs == CloudCRS(epsg=25832)


def test_gps_time_conversion_known_values() -> None:
    # GPS epoch 1980-01-06 00:00:00 UTC: GPS time 0 -> adjusted -1e9
    assert unix_ns_to_adjusted_gps(np.array([315_964_800 * 10**9]))[0] == -1e9
    # 2017-01-01 00:00:00 UTC (after the 18th leap second): GPS = Unix - 315964800 + 18
    t = np.array([1_483_228_800 * 10**9])
    assert unix_ns_to_adjusted_gps(t)[0] == 1_483_228_800 - 315_964_800 + 18 - 1e9
    # one second earlier only 17 leap seconds apply
    assert unix_ns_to_adjusted_gps(t - 10**9)[0] == 1_483_228_799 - 315_964_800 + 17 - 1e9
    rng = np.random.default_rng(0)
    t_ns = rng.integers(400_000_000 * 10**9, 2_000_000_000 * 10**9, 10_000)
    assert np.abs(adjusted_gps_to_unix_ns(unix_ns_to_adjusted_gps(t_ns)) - t_ns).max() <= 200


def test_ply_written_here_is_readable_by_open3d(tmp_path: Path) -> None:
    import open3d as o3d

    xyz = _points(500, centre=(0.0, 0.0, 0.0))
    write_cloud(tmp_path / "a.ply", xyz, intensity=np.arange(500), crs=CloudCRS(origin_lla=ORIGIN))
    pc = o3d.io.read_point_cloud(str(tmp_path / "a.ply"))
    np.testing.assert_allclose(np.asarray(pc.points), xyz, atol=1e-12)


def _write_pcd(path: Path, xyz: np.ndarray, intensity: np.ndarray, mode: str) -> None:
    head = (f"# .PCD v0.7\nVERSION 0.7\nFIELDS x y z intensity\nSIZE 8 8 8 4\nTYPE F F F F\nCOUNT 1 1 1 1\n"
            f"WIDTH {len(xyz)}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {len(xyz)}\nDATA {mode}\n")  # fmt: skip
    if mode == "ascii":
        body = "".join(f"{x!r} {y!r} {z!r} {i!r}\n" for (x, y, z), i in zip(xyz.tolist(), intensity.tolist()))
        path.write_text(head + body)
    else:
        rec = np.zeros(len(xyz), dtype=[("x", "<f8"), ("y", "<f8"), ("z", "<f8"), ("intensity", "<f4")])
        rec["x"], rec["y"], rec["z"], rec["intensity"] = xyz[:, 0], xyz[:, 1], xyz[:, 2], intensity
        path.write_bytes(head.encode() + rec.tobytes())


@pytest.mark.parametrize("mode", ["ascii", "binary"])
def test_pcd_reader(tmp_path: Path, mode: str) -> None:
    xyz = _points(200)
    inten = np.arange(200, dtype=np.float32)
    _write_pcd(tmp_path / "a.pcd", xyz, inten, mode)
    c = read_cloud(tmp_path / "a.pcd")
    np.testing.assert_array_equal(c.xyz, xyz)
    np.testing.assert_array_equal(c.intensity, inten)


def _write_mesh_ply(path: Path, V: np.ndarray, F: np.ndarray, planar: np.ndarray, *, ascii: bool) -> None:
    head = (f"ply\nformat {'ascii' if ascii else 'binary_little_endian'} 1.0\ncomment kls_crs epsg 25832\n"
            f"element vertex {len(V)}\nproperty double x\nproperty double y\nproperty double z\n"
            f"element face {len(F)}\nproperty list uchar int vertex_indices\nproperty uchar planar\n"
            "end_header\n")  # fmt: skip
    if ascii:
        body = "".join(f"{a!r} {b!r} {c!r}\n" for a, b, c in V.tolist())
        body += "".join(f"3 {a} {b} {c} {int(p)}\n" for (a, b, c), p in zip(F, planar))
        path.write_text(head + body)
    else:
        rec = np.zeros(len(F), dtype=[("n", "u1"), ("i", "<i4", (3,)), ("p", "u1")])
        rec["n"], rec["i"], rec["p"] = 3, F, planar
        path.write_bytes(head.encode() + V.astype("<f8").tobytes() + rec.tobytes())


@pytest.mark.parametrize("ascii", [False, True])
def test_read_mesh_with_planar_labels(tmp_path: Path, ascii: bool) -> None:
    V = np.array([[500000.0001, 5400000.0002, 100.0], [500048.0, 5400000.0, 100.0], [500048.0, 5400000.0, 100.12]])
    V = np.vstack([V, V + [0, 1, 0]])
    F = np.array([[0, 1, 2], [3, 4, 5]])
    _write_mesh_ply(tmp_path / "m.ply", V, F, np.array([1, 0]), ascii=ascii)
    assert is_mesh_file(tmp_path / "m.ply")
    m = read_mesh(tmp_path / "m.ply")
    np.testing.assert_array_equal(m.vertices, V)  # float64 kept
    np.testing.assert_array_equal(m.triangles, F)
    np.testing.assert_array_equal(m.planar, [True, False])
    assert m.crs == CloudCRS(epsg=25832)
    write_cloud(tmp_path / "c.ply", V)
    assert not is_mesh_file(tmp_path / "c.ply")
    with pytest.raises(DataError, match="not a mesh"):
        read_mesh(tmp_path / "c.ply")


def test_bad_files(tmp_path: Path) -> None:
    with pytest.raises(DataError, match="does not exist"):
        read_cloud(tmp_path / "nope.laz")
    (tmp_path / "x.las").write_bytes(b"not a las file at all")
    with pytest.raises(DataError):
        read_cloud(tmp_path / "x.las")
    (tmp_path / "x.xyz").write_text("1 2 3\n")
    with pytest.raises(DataError, match="unknown cloud format"):
        read_cloud(tmp_path / "x.xyz")


@pytest.mark.parametrize("suffix", [".laz", ".las"])
def test_a_truncated_cloud_is_a_clear_error(tmp_path: Path, suffix: str) -> None:
    from kls_fusion.io.clouds import iter_cloud_chunks

    rng = np.random.default_rng(4)
    path = tmp_path / f"c{suffix}"
    write_cloud(path, rng.normal(size=(200_000, 3)) * 30.0, t_ns=np.arange(200_000, dtype=np.int64) * 1000 + 10**18)
    data = path.read_bytes()
    for keep in (len(data) // 3, len(data) - 1000):
        cut = tmp_path / f"cut{keep}{suffix}"
        cut.write_bytes(data[:keep])
        with pytest.raises(DataError, match="truncated"):
            for _ in iter_cloud_chunks(cut, chunk=50_000):
                pass
