"""Control points and surfaces read from CSV and GeoJSON in the map frame, a projected CRS and WGS84, and
matched to plane features; bad files refused with the row or feature named."""
from __future__ import annotations

import json

import numpy as np
import pytest
from pyproj import Transformer

from kls_fusion.errors import DataError
from kls_fusion.geometry.local_frame import LocalFrame
from kls_fusion.io.control import read_control
from kls_fusion.lidar.control_matching import control_residual_report, match_control_planes

FRAME = LocalFrame([48.137, 11.575, 520.0])


def _utm(enu: np.ndarray) -> np.ndarray:
    lla = FRAME.enu_to_lla(enu)
    e, n, h = Transformer.from_crs("EPSG:4979", "EPSG:25832", always_xy=True).transform(lla[:, 1], lla[:, 0], lla[:, 2])
    return np.stack([e, n, h], axis=1)


def test_csv_in_a_projected_crs_lands_in_the_map_frame(tmp_path):
    pts = np.array([[10.0, 5.0, 0.3], [-20.0, 40.0, 1.2]])
    centre, normal = np.array([30.0, -10.0, 2.0]), np.array([1.0, 0.0, 0.0])  # a facade facing east
    u = _utm(np.vstack([pts, centre, centre + normal]))
    nu = u[3] - u[2]
    f = tmp_path / "control.csv"
    f.write_text("# surveyed 2026-12\nid,kind,x,y,z,sigma,nx,ny,nz,radius\n"
                 f"GCP1,point,{u[0, 0]:.4f},{u[0, 1]:.4f},{u[0, 2]:.4f},0.005,,,,\n"
                 f"GCP2,sphere,{u[1, 0]:.4f},{u[1, 1]:.4f},{u[1, 2]:.4f},0.005,,,,\n"
                 f"F1,plane,{u[2, 0]:.4f},{u[2, 1]:.4f},{u[2, 2]:.4f},0.003,{nu[0]:.6f},{nu[1]:.6f},{nu[2]:.6f},2.0\n")
    cs = read_control(f, FRAME, crs="EPSG:25832")
    np.testing.assert_allclose(cs.points.xyz, pts, atol=2e-4)
    assert cs.points.kind == ["point", "sphere"] and len(cs) == 3
    n = cs.planes.normal[0]
    assert abs(abs(n @ normal) - 1) < 1e-6  # grid convergence removed by transforming the normal's tip
    assert abs(n @ centre - cs.planes.d[0]) < 2e-4 and cs.planes.outline[0].shape == (16, 3)


def test_geojson_polygon_in_wgs84(tmp_path):
    ring = np.array([[0.0, 0.0, 0.0], [4.0, 0.0, 0.0], [4.0, 3.0, 0.0], [0.0, 3.0, 0.0]]) + [50.0, 20.0, -1.5]
    lla = FRAME.enu_to_lla(ring)
    coords = [[float(p[1]), float(p[0]), float(p[2])] for p in lla]
    doc = {"type": "FeatureCollection", "features": [
        {"type": "Feature", "properties": {"id": "ground-1", "sigma": 0.004},
         "geometry": {"type": "Polygon", "coordinates": [coords + [coords[0]]]}},
        {"type": "Feature", "properties": {"sigma": 0.01},
         "geometry": {"type": "Point", "coordinates": coords[0]}}]}
    f = tmp_path / "control.geojson"
    f.write_text(json.dumps(doc))
    cs = read_control(f, FRAME, crs="EPSG:4979")
    np.testing.assert_allclose(cs.planes.outline[0], ring, atol=1e-6)
    np.testing.assert_allclose(cs.planes.normal[0], [0, 0, 1], atol=1e-9)
    assert cs.points.ids == ["1"] and np.allclose(cs.points.xyz[0], ring[0], atol=1e-6)
    sub = cs.select(point_ids=set(), plane_ids={"ground-1"})
    assert len(sub) == 1


@pytest.mark.parametrize("body, what", [
    ("id,kind,x,y\nA,point,1,2\n", "header"),
    ("id,kind,x,y,z,sigma\nA,point,1,2,3,0\n", "line 2: sigma"),
    ("id,kind,x,y,z,sigma\nA,point,1,2,x,0.1\n", "line 2: field 'z'"),
    ("id,kind,x,y,z,sigma\nA,pole,1,2,3,0.1\n", "kind"),
    ("id,kind,x,y,z,sigma\nA,point,1,2,3,0.1\nA,point,1,2,3,0.1\n", "repeated: A"),
    ("id,kind,x,y,z,sigma,nx,ny,nz,radius\nP,plane,1,2,3,0.1,0,0,0,1\n", "normal"),
])
def test_bad_csv_named(tmp_path, body, what):
    f = tmp_path / "c.csv"
    f.write_text(body)
    with pytest.raises(DataError, match=what):
        read_control(f, FRAME)


def test_bad_geojson_and_geometry_refused(tmp_path):
    f = tmp_path / "c.geojson"
    bent = [[0, 0, 0], [1, 0, 0], [1, 1, 0.5], [0, 1, 0], [0, 0, 0]]
    f.write_text(json.dumps({"type": "FeatureCollection", "features": [
        {"type": "Feature", "properties": {"sigma": 0.01}, "geometry": {"type": "Polygon", "coordinates": [bent]}}]}))
    with pytest.raises(DataError, match="feature 0: the surface's vertices lie"):
        read_control(f, FRAME)
    f.write_text("{not json")
    with pytest.raises(DataError, match="not a GeoJSON"):
        read_control(f, FRAME)
    g = tmp_path / "c.csv"
    g.write_text("id,kind,x,y,z,sigma,nx,ny,nz,radius\nP,plane,11.5,48.1,500,0.1,1,0,0,1\n")
    with pytest.raises(DataError, match="geographic"):
        read_control(g, FRAME, crs="EPSG:4979")
    with pytest.raises(DataError, match="does not exist"):
        read_control(tmp_path / "nope.csv", FRAME)


def test_features_matched_to_their_control_plane(tmp_path):
    f = tmp_path / "c.csv"
    f.write_text("id,kind,x,y,z,sigma,nx,ny,nz,radius\nwall,plane,10,0,1,0.003,1,0,0,3\n"
                 "ground,plane,0,0,0,0.003,0,0,1,5\n")
    cs = read_control(f, FRAME)
    rng = np.random.default_rng(1)
    on_wall = np.column_stack([np.full(20, 10.02), rng.uniform(-2, 2, 20), rng.uniform(-1, 3, 20)])
    on_ground = np.column_stack([rng.uniform(-3, 3, 30), rng.uniform(-3, 3, 30), np.full(30, -0.01)])
    far = np.array([[10.0, 8.0, 1.0], [0.0, 0.0, 0.5], [5.0, 0.0, 0.0]])  # outside / too far / normal wrong
    c = np.vstack([on_wall, on_ground, far])
    n = np.vstack([np.tile([1.0, 0, 0], (20, 1)), np.tile([0, 0, -1.0], (30, 1)),
                   [[1.0, 0, 0], [0, 0, 1.0], [1.0, 0, 0]]])
    m = match_control_planes(c, n, cs.planes)
    assert set(m.feature[m.plane == 0]) == set(range(20))
    assert set(m.feature[m.plane == 1]) == set(range(20, 50))
    assert not set(m.feature) & {50, 51, 52}
    rep = control_residual_report(m, cs.planes, feature_sigma=np.full(len(c), 0.004))
    assert rep["per_plane"]["wall"]["mean_m"] == pytest.approx(0.02, abs=1e-9)
    assert rep["per_plane"]["ground"]["mean_m"] == pytest.approx(-0.01, abs=1e-9)
    assert rep["per_plane"]["wall"]["normalized_rms"] == pytest.approx(0.02 / 0.005, rel=1e-6)
    assert rep["total"]["planes_matched"] == 2
