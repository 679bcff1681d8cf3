"""``kls-fusion evaluate`` end to end on small synthetic files, and its bad-input messages."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from support.meshes import box_mesh

from kls_fusion.cli import main
from kls_fusion.evaluation.mesh_distance import sample_mesh_surface
from kls_fusion.evaluation.plots import distance_colors
from kls_fusion.io.clouds import CloudCRS, read_cloud, write_cloud
from kls_fusion.io.tum import write_tum
from kls_fusion.types import PoseSamples

ORIGIN = (48.1, 11.5, 520.0)
E0 = np.array([0.0, 0.0, 0.0])


def _scene() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Ground slab and a house standing on it (no bottom face); the roof (triangles 12, 13) is labelled
    non-planar clutter.  Areas: ground top 96 m^2 + roof 12 m^2 horizontal, walls 48 m^2."""
    g, gt = box_mesh([0, 0, -0.5], [12, 8, 0])
    h, ht = box_mesh([3, 5, 0], [9, 7, 3])
    V = np.concatenate([g, h])
    F = np.concatenate([gt, ht[2:] + 8])
    planar = np.ones(len(F), dtype=np.uint8)
    planar[12:14] = 0
    return V, F, planar


def _write_mesh(path: Path, V: np.ndarray, F: np.ndarray, planar: np.ndarray) -> None:
    lat, lon, h = ORIGIN
    head = (f"ply\nformat binary_little_endian 1.0\ncomment kls_crs origin_lla {lat} {lon} {h}\n"
            f"element vertex {len(V)}\nproperty double x\nproperty double y\nproperty double z\n"
            f"element face {len(F)}\nproperty list uchar int vertex_indices\nproperty uchar planar\n"
            "end_header\n")  # fmt: skip
    rec = np.zeros(len(F), dtype=[("n", "u1"), ("i", "<i4", (3,)), ("p", "u1")])
    rec["n"], rec["i"], rec["p"] = 3, F, planar
    path.write_bytes(head.encode() + V.astype("<f8").tobytes() + rec.tobytes())


@pytest.fixture(scope="module")
def data(tmp_path_factory: pytest.TempPathFactory) -> Path:
    d = tmp_path_factory.mktemp("evaluate")
    V, F, planar = _scene()
    _write_mesh(d / "scene.ply", V, F, planar)
    rng = np.random.default_rng(0)
    bounds = np.array([[0.0, 0.0, -0.1], [12.0, 8.0, 4.0]])
    ref = sample_mesh_surface(V, F, 1200.0, bounds=bounds, seed=1)
    ref += rng.normal(0, 0.001, ref.shape)
    crs = CloudCRS(origin_lla=ORIGIN)
    write_cloud(d / "ref.laz", ref, crs=crs)
    ev = sample_mesh_surface(V, F, 300.0, bounds=bounds, seed=2)
    ev[:, 2] += 0.01 + rng.normal(0, 0.003, len(ev))  # everything 1 cm high
    write_cloud(d / "cloud.laz", ev, crs=crs, rotation_id=np.arange(len(ev)) // 1000)
    write_cloud(d / "cloud_utm.laz", ev, crs=CloudCRS(epsg=25832))
    write_cloud(d / "far.laz", ev + [1000.0, 0.0, 0.0], crs=crs)
    nan = ev.copy()
    nan[::97] = np.nan
    write_cloud(d / "nan.ply", nan, crs=crs)
    t = 1_718_000_000_000_000_000 + np.arange(0, 2000, dtype=np.int64) * 5_000_000
    p = np.column_stack([np.linspace(1, 11, len(t)), np.full(len(t), 3.0), np.full(len(t), 2.0)])
    q = np.tile([0.0, 0.0, 0.0, 1.0], (len(t), 1))
    write_tum(d / "truth.tum", PoseSamples(t, p, q))
    write_tum(d / "est.tum", PoseSamples(t[::5], p[::5] + [0.0, 0.004, -0.003], q[::5]))
    return d


def test_evaluate_against_reference_cloud(data: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "out"
    rc = main(["evaluate", "--cloud", str(data / "cloud.laz"), "--reference", str(data / "ref.laz"),
               "--trajectory", str(data / "est.tum"), "--truth", str(data / "truth.tum"), "--out", str(out)])  # fmt: skip
    assert rc == 0
    text = capsys.readouterr().out
    assert "Table 1" in text and "Table 2" in text and "Trajectory errors" in text
    rep = json.loads((out / "evaluation.json").read_text())
    acc = rep["accuracy"]["stats"]
    # horizontal surfaces are 1 cm high, walls unaffected: mean ~ 1 cm * 108 / 160 m^2
    assert 0.0055 < acc["5-95"]["mean"] < 0.008
    assert acc["all"]["n"] <= rep["accuracy"]["n_points"]
    assert rep["precision"]["stats"]["5-95"]["sd"] < 0.004
    assert rep["trajectory"]["position_3d"]["rmse"] == pytest.approx(0.005, abs=1e-5)
    for name in ("cloud_distances.laz", "distances_top.png", "distances_histogram.png", "trajectory_errors.png"):
        assert (out / name).stat().st_size > 0
    coloured = read_cloud(out / "cloud_distances.laz")
    assert coloured.crs.same_as(CloudCRS(origin_lla=ORIGIN))
    n = rep["accuracy"]["n_points"]
    assert len(coloured) == n and {"distance", "precision_distance"} <= set(coloured.extra)
    d = coloured.extra["distance"]
    np.testing.assert_array_equal(coloured.rgb, distance_colors(d))
    assert np.nanmean(d) == pytest.approx(rep["accuracy"]["stats"]["all"]["mean"], abs=1e-6)


def test_a_simulator_gnss_truth_beside_the_truth_adds_the_errors_about_its_datum(data: Path, tmp_path: Path) -> None:
    from kls_fusion.evaluation.evaluate import evaluate_files

    truth_dir = tmp_path / "truth"
    truth_dir.mkdir()
    (truth_dir / "trajectory.tum").write_bytes((data / "truth.tum").read_bytes())
    t = 1_718_000_000_000_000_000 + np.arange(0, 70, dtype=np.int64) * 142_857_143
    n = len(t)
    np.savez(truth_dir / "gnss.npz", t_ns=t, antenna_enu=np.zeros((n, 3)),
             error_enu=np.tile([0.0, 0.004, -0.003], (n, 1)), sigma=np.full((n, 3), 0.02),
             floating=np.zeros(n, bool), published=np.ones(n, bool))
    rep = evaluate_files(data / "cloud.laz", data / "ref.laz", trajectory=data / "est.tum",
                         truth=truth_dir / "trajectory.tum")  # fmt: skip
    datum = rep["trajectory"]["about_gnss_datum"]
    # the estimate is off by exactly the GNSS's common error: nothing beyond the data's floor
    np.testing.assert_allclose(datum["offset_enu_m"], [0.0, 0.004, -0.003], atol=1e-12)
    assert datum["position_3d_rmse_m"] < 1e-9 and rep["trajectory"]["position_3d"]["rmse"] == pytest.approx(0.005)
    assert "GNSS datum" in rep["text"]


def test_evaluate_against_mesh_reports_true_surface_distances(data: Path, tmp_path: Path,
                                                              capsys: pytest.CaptureFixture[str]) -> None:  # fmt: skip
    out = tmp_path / "out"
    assert main(["evaluate", "--cloud", str(data / "cloud.laz"), "--reference", str(data / "scene.ply"),
                 "--out", str(out)]) == 0  # fmt: skip
    text = capsys.readouterr().out
    assert "True-surface distances" in text and "planar surfaces only" in text and "Table 1" in text
    rep = json.loads((out / "evaluation.json").read_text())
    mesh = rep["mesh"]
    assert mesh["n_slivers"] >= 0 and mesh["n_triangles"] == 22
    # the house roof is 'clutter': fewer points in the planar subset
    assert mesh["planar_stats"]["all"]["n"] < mesh["stats"]["all"]["n"]
    # the roof and the ground's top get +1 cm, walls 0: mean between, same as Table 1 vs the sampled mesh
    assert 0.0055 < mesh["stats"]["5-95"]["mean"] < 0.008
    assert rep["accuracy"]["stats"]["5-95"]["mean"] == pytest.approx(mesh["stats"]["5-95"]["mean"], abs=1.5e-3)


def test_reference_cloud_plus_truth_mesh(data: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from kls_fusion.evaluation.evaluate import evaluate_files

    rep = evaluate_files(data / "cloud.laz", data / "ref.laz", mesh=data / "scene.ply")
    assert rep["inputs"]["reference_kind"] == "cloud" and rep["inputs"]["mesh"].endswith("scene.ply")
    # Table 1 against the noisy TLS-like reference and the exact truth agree on the offset
    assert rep["accuracy"]["stats"]["5-95"]["mean"] == pytest.approx(rep["mesh"]["stats"]["5-95"]["mean"], abs=1.5e-3)
    assert main(["evaluate", "--cloud", str(data / "cloud.laz"), "--reference", str(data / "scene.ply"),
                 "--mesh", str(data / "scene.ply")]) == 1  # fmt: skip
    assert "already a mesh" in capsys.readouterr().err


@pytest.mark.parametrize("reference", ["ref.laz", pytest.param("scene.ply", marks=pytest.mark.slow)])
def test_a_prepared_reference_evaluates_a_second_cloud_like_a_fresh_read(data: Path, tmp_path: Path,
                                                                         reference: str) -> None:  # fmt: skip
    from kls_fusion.errors import ConfigError, DataError
    from kls_fusion.evaluation.evaluate import evaluate_files, prepare_reference

    mesh = data / "scene.ply" if reference == "ref.laz" else None
    ev = read_cloud(data / "cloud.laz").xyz
    write_cloud(tmp_path / "second.laz", ev + [0.0, 0.0, 0.02], crs=CloudCRS(origin_lla=ORIGIN))
    ref = prepare_reference(data / reference, data / "cloud.laz", mesh=mesh)
    for cloud in (data / "cloud.laz", tmp_path / "second.laz"):
        fresh = evaluate_files(cloud, data / reference, mesh=mesh)
        again = evaluate_files(cloud, ref)
        for table in ("accuracy", "mesh", "precision"):
            if table in fresh:
                assert again[table]["stats"] == fresh[table]["stats"], (cloud.name, table)
        assert again["inputs"] == fresh["inputs"]
    # the second cloud is 2 cm higher on the horizontal surfaces (108 of 160 m^2)
    second = evaluate_files(tmp_path / "second.laz", ref)
    first = evaluate_files(data / "cloud.laz", ref)
    key = "mesh" if "mesh" in first else "accuracy"
    shift = second[key]["stats"]["5-95"]["mean"] - first[key]["stats"]["5-95"]["mean"]
    assert shift == pytest.approx(0.02 * 108 / 160, abs=3e-3)
    with pytest.raises(ConfigError, match="voxel 0.25"):
        evaluate_files(data / "cloud.laz", ref, voxel=0.5)
    with pytest.raises(ConfigError, match="holds its mesh"):
        evaluate_files(data / "cloud.laz", ref, mesh=data / "scene.ply")
    with pytest.raises(DataError, match="does not overlap"):
        evaluate_files(data / "far.laz", ref)


def test_nan_points_are_reported(data: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["evaluate", "--cloud", str(data / "nan.ply"), "--reference", str(data / "ref.laz")]) == 0
    assert "NaN points dropped" in capsys.readouterr().out


@pytest.mark.parametrize(
    ("cloud", "reference", "message"),
    [
        ("cloud_utm.laz", "ref.laz", "EPSG:25832 but reference"),
        ("far.laz", "ref.laz", "does not overlap"),
        ("cloud.laz", "missing.laz", "does not exist"),
    ],
)
def test_bad_inputs_exit_1_with_a_message(data: Path, capsys: pytest.CaptureFixture[str], cloud: str,
                                          reference: str, message: str) -> None:  # fmt: skip
    rc = main(["evaluate", "--cloud", str(data / cloud), "--reference", str(data / reference)])
    assert rc == 1
    assert message in capsys.readouterr().err.replace("\n", " ")


def test_bad_options(data: Path, capsys: pytest.CaptureFixture[str]) -> None:
    base = ["evaluate", "--cloud", str(data / "cloud.laz"), "--reference", str(data / "ref.laz")]
    assert main([*base, "--min-points", "2"]) == 1
    assert main([*base, "--trajectory", str(data / "est.tum")]) == 1
    assert main([*base, "--min-points", "100000"]) == 1  # no voxel that full
    err = capsys.readouterr().err.replace("\n", " ")
    assert "--min-points must be >= 3" in err and "--trajectory and --truth go together" in err
    assert "none of its" in err


def test_distance_colours_scale() -> None:
    rgb = distance_colors(np.array([-0.055, 0.0, 0.055, np.nan, 1.0]))
    blue, mid, red, grey, clipped = rgb.astype(int)
    assert blue[2] > blue[0] and red[0] > red[2]  # blue end, red end
    assert grey[0] == grey[1] == grey[2]
    assert np.array_equal(clipped, red)
