"""Evaluation of a run's outputs against a reference: cloud accuracy / precision (paper Tables 1
and 2), true-surface distances when the reference is a mesh, and trajectory errors (the library
behind ``kls-fusion evaluate``, ``process`` and ``demo``).

The reference is a cloud (LAS/LAZ/PLY/PCD) or a triangle mesh (PLY with faces, e.g. the
simulator's ``truth/scene.ply``); ``--mesh`` adds true-surface distances to a cloud reference.

Outputs in ``out`` (if given): ``evaluation.json`` (all tables), ``cloud_distances.laz``
(the evaluated cloud, RGB from the distance colour scale, float32 extra dimensions
``distance`` (true-surface distance with a mesh, else Table 1), ``accuracy_distance``
(Table 1, with a mesh), ``precision_distance`` (Table 2); NaN = not evaluated),
``distances_top.png``, ``distances_histogram.png`` and, with ``--trajectory``/``--truth``,
``trajectory_errors.png``.
"""
from __future__ import annotations

import sys
import time
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from kls_fusion.errors import ConfigError, DataError
from kls_fusion.io import json_safe
from kls_fusion.io.output_folder import write_text_atomic


@dataclass(frozen=True, eq=False)
class TrajectoryEvaluation:
    """A trajectory against its truth: the estimate read, its errors, the summary dict (with
    ``about_gnss_datum`` when a simulator's ``gnss.npz`` lies beside the truth) and the text table."""

    estimate: Any
    errors: Any
    summary: dict[str, Any]
    text: str


def evaluate_trajectory(trajectory: str | Path, truth: str | Path) -> TrajectoryEvaluation:
    """Errors of a TUM trajectory against a truth TUM (or a simulated truth folder holding
    ``trajectory.tum``); a ``gnss.npz`` beside the truth adds the errors about the run's GNSS datum."""
    from kls_fusion.evaluation.gnss_datum import about_datum_summary, format_datum_lines, read_gnss_datum
    from kls_fusion.evaluation.trajectory_errors import format_trajectory_table, trajectory_errors
    from kls_fusion.io.tum import read_tum

    truth_path = Path(truth)
    if truth_path.is_dir():
        truth_path = truth_path / "trajectory.tum"
    est = read_tum(trajectory)
    errors = trajectory_errors(est, read_tum(truth_path))
    summary, text = errors.summary(), [format_trajectory_table(errors)]
    gnss_truth = truth_path.parent / "gnss.npz"
    if gnss_truth.exists():
        datum = read_gnss_datum(gnss_truth, int(errors.t_ns[0]), int(errors.t_ns[-1]))
        summary["about_gnss_datum"] = about_datum_summary(errors.position, datum)
        text.append(format_datum_lines(summary["about_gnss_datum"]))
    return TrajectoryEvaluation(est, errors, summary, "\n".join(text))


@dataclass(eq=False)
class PreparedReference:
    """A reference read and prepared once, for any number of clouds of the same scene
    (``process --truth`` evaluates the step-3 and the final cloud against one): the truth mesh
    and its distance structure, the reference voxel planes of Table 1 (from the reference cloud,
    or from the mesh sampled inside the first cloud's extent) and what was noted on the way."""

    path: Path
    is_mesh: bool
    mesh_path: Path | None
    crs: Any
    bounds: np.ndarray | None  # the reference cloud's extent; None for a mesh reference
    truth_mesh: Any
    mesh_dist: Any
    planes: Any
    voxel: float
    min_points: int
    max_distance: float
    notes: dict[str, Any]


def prepare_reference(
    reference: str | Path,
    cloud: str | Path,
    *,
    voxel: float = 0.25,
    min_points: int = 16,
    max_distance: float = 0.25,
    mesh: str | Path | None = None,
    viewpoints: np.ndarray | None = None,
) -> PreparedReference:
    """Read ``reference`` (a cloud, or a mesh) and ``mesh`` (a truth mesh beside a reference
    cloud) once, checked against ``cloud`` (CRS, overlap); ``viewpoints`` orient the planes.

    A mesh reference is sampled at 4 * min_points / voxel^2 points/m^2 inside the cloud's
    extent (halving the density until it fits 30 M points) as a noise-free reference cloud
    for the paper's Table 1."""
    from kls_fusion.evaluation.cloud_accuracy import build_voxel_planes
    from kls_fusion.evaluation.mesh_distance import MeshDistance, sample_mesh_surface
    from kls_fusion.io.clouds import is_mesh_file, read_cloud_info, read_mesh

    cloud, reference = Path(cloud), Path(reference)
    t0 = time.perf_counter()
    info = _cloud_info(cloud)
    is_mesh = is_mesh_file(reference)
    if is_mesh and mesh is not None:
        raise ConfigError("--mesh is for a reference cloud; the reference is already a mesh")
    mesh_path = reference if is_mesh else (None if mesh is None else Path(mesh))
    truth_mesh = mesh_dist = bounds = planes = None
    crs = None
    if mesh_path is not None:
        truth_mesh = read_mesh(mesh_path)
        crs = truth_mesh.crs
    if not is_mesh:
        ref_info = read_cloud_info(reference)
        if ref_info.count == 0:
            raise DataError(f"{reference}: the reference cloud has no points")
        crs, bounds = ref_info.crs, ref_info.bounds
    ref = PreparedReference(reference, is_mesh, mesh_path, crs, bounds, truth_mesh, None, None, voxel, min_points,
                            max_distance, {})  # fmt: skip
    _check_reference(info, cloud, ref)
    if truth_mesh is not None:
        mesh_dist = MeshDistance(truth_mesh.vertices, truth_mesh.triangles, planar=truth_mesh.planar,
                                 max_distance=max_distance)  # fmt: skip
    if is_mesh:
        assert truth_mesh is not None
        # the paper's method against the mesh sampled like a dense, noise-free TLS reference
        extent = info.bounds + np.array([[-1.0], [1.0]]) * (max_distance + voxel)
        density = 4.0 * min_points / voxel**2
        samples = None
        while samples is None and density >= 1.5 * min_points / voxel**2:
            try:
                samples = sample_mesh_surface(truth_mesh.vertices, truth_mesh.triangles, density, bounds=extent,
                                              max_points=30_000_000)  # fmt: skip
            except DataError:
                density /= 2.0
        if samples is not None and len(samples):
            try:
                planes = build_voxel_planes(samples, voxel=voxel, min_points=min_points, viewpoints=viewpoints)
                ref.notes["reference_sampling_density"] = density
            except DataError as exc:
                ref.notes["accuracy_note"] = f"sampled mesh gave no reference planes ({exc})"
            del samples
        else:
            ref.notes["accuracy_note"] = "mesh too large to sample as a reference cloud; Table 1 from the mesh only"
    else:
        planes = build_voxel_planes(reference, voxel=voxel, min_points=min_points, viewpoints=viewpoints)
    ref.mesh_dist, ref.planes = mesh_dist, planes
    what = [f"{len(planes)} voxel planes" if planes is not None else "no voxel planes"]
    what += [f"mesh {mesh_path.name} ({len(truth_mesh.triangles)} triangles)"] if truth_mesh is not None else []
    print(f"[evaluate] reference {reference.name} prepared: {', '.join(what)}, {time.perf_counter() - t0:.1f} s",
          file=sys.stderr, flush=True)
    return ref


def viewpoints_of(trajectory: Any) -> np.ndarray:
    """Up to 20,000 positions of a trajectory (PoseSamples), towards which the planes are oriented."""
    return trajectory.p[:: max(1, len(trajectory) // 20_000)]


def _counted(chunks: Iterable[Any], label: str, total: int) -> Iterator[Any]:
    """The chunks of a pass over a cloud, with a progress bar (rate, ETA) on stderr."""
    from kls_fusion.io.progress import Progress

    with Progress(label, total=max(total, 1), unit="pts") as bar:
        for chunk in chunks:
            yield chunk
            bar.update(len(chunk))


def _cloud_info(cloud: Path) -> Any:
    from kls_fusion.io.clouds import read_cloud_info

    info = read_cloud_info(cloud)
    if info.count == 0:
        raise DataError(f"{cloud}: the cloud has no points")
    return info


def _check_reference(info: Any, cloud: Path, ref: PreparedReference) -> None:
    """DataError if the cloud and the reference (or its truth mesh) differ in CRS or do not overlap."""
    margin = ref.max_distance + ref.voxel
    if ref.truth_mesh is not None:
        v = ref.truth_mesh.vertices
        _check_pair(info, cloud, ref.truth_mesh.crs, np.array([v.min(axis=0), v.max(axis=0)]), ref.mesh_path, margin)
    if not ref.is_mesh:
        _check_pair(info, cloud, ref.crs, ref.bounds, ref.path, margin)


def evaluate_files(
    cloud: str | Path,
    reference: str | Path | PreparedReference,
    *,
    voxel: float = 0.25,
    min_points: int = 16,
    max_distance: float = 0.25,
    mesh: str | Path | None = None,
    trajectory: str | Path | None = None,
    truth: str | Path | None = None,
    out: str | Path | None = None,
) -> dict[str, Any]:
    """Evaluate a cloud file against a reference cloud or mesh file; returns the report dict
    (also written to ``out/evaluation.json``) with the text tables under ``'text'``.
    ``mesh``: a truth mesh for true-surface distances besides a reference cloud.  ``trajectory``
    / ``truth``: TUM files; a simulator's ``gnss.npz`` beside the truth adds the position errors
    about the run's GNSS datum (:mod:`kls_fusion.evaluation.gnss_datum`).

    ``reference`` is read by :func:`prepare_reference` (its planes oriented towards the
    trajectory), or is a :class:`PreparedReference` of the same voxel, min_points and
    max_distance for a second cloud of the same scene.  The cloud is read twice: pass 1 gives
    the Table 1 and mesh distances and accumulates the cloud's own voxel moments; pass 2 the
    Table 2 distances and the coloured copy.
    """
    from kls_fusion.evaluation.cloud_accuracy import (
        PlaneAccumulator,
        finish_evaluation,
        format_accuracy_table,
        format_precision_table,
        iter_points,
        plane_distances,
    )
    from kls_fusion.evaluation.mesh_distance import finish_mesh_evaluation, mesh_distances

    cloud = Path(cloud)
    info = _cloud_info(cloud)
    viewpoints = None
    traj_eval = None
    if trajectory is not None and truth is not None:
        traj_eval = evaluate_trajectory(trajectory, truth)
        viewpoints = viewpoints_of(traj_eval.estimate)
    if isinstance(reference, PreparedReference):
        ref = reference
        if (ref.voxel, ref.min_points, ref.max_distance) != (voxel, min_points, max_distance):
            raise ConfigError(f"the prepared reference {ref.path} is for voxel {ref.voxel}, min_points "
                              f"{ref.min_points}, max_distance {ref.max_distance}; got {voxel}, {min_points}, "
                              f"{max_distance}")  # fmt: skip
        if mesh is not None:
            raise ConfigError("a prepared reference holds its mesh already; pass mesh to prepare_reference")
        _check_reference(info, cloud, ref)
    else:
        ref = prepare_reference(reference, cloud, voxel=voxel, min_points=min_points, max_distance=max_distance,
                                mesh=mesh, viewpoints=viewpoints)  # fmt: skip
    ref_is_mesh, mesh_dist, ref_planes = ref.is_mesh, ref.mesh_dist, ref.planes

    report: dict[str, Any] = {
        "inputs": {"cloud": str(cloud), "reference": str(ref.path),
                   "reference_kind": "mesh" if ref_is_mesh else "cloud",
                   "mesh": None if ref.mesh_path is None else str(ref.mesh_path),
                   "voxel": voxel, "min_points": min_points, "max_distance": max_distance,
                   "cloud_crs": info.crs.describe() if info.crs else None,
                   "reference_crs": ref.crs.describe() if ref.crs else None},  # fmt: skip
        **ref.notes,
    }
    text: list[str] = []

    # pass 1 over the cloud: Table 1 and mesh distances, accumulate the cloud's own voxel moments
    own = PlaneAccumulator(voxel)
    acc_parts: list[np.ndarray] = []
    mesh_parts: list[np.ndarray] = []
    planar_parts: list[np.ndarray] = []
    n_points = n_nan = 0
    for xyz in _counted(iter_points(cloud), "evaluate 1/2", info.count):
        n_points += len(xyz)
        n_nan += int(np.count_nonzero(~np.all(np.isfinite(xyz), axis=1)))
        own.add(xyz)
        if ref_planes is not None:
            acc_parts.append(plane_distances(ref_planes, xyz, max_distance=max_distance)[0].astype(np.float32))
        if mesh_dist is not None:
            d, planar = mesh_distances(mesh_dist, xyz, max_distance=max_distance)
            mesh_parts.append(d.astype(np.float32))
            if planar is not None:
                planar_parts.append(planar)
    accuracy = None
    if ref_planes is not None:
        accuracy = finish_evaluation(
            "accuracy", np.concatenate(acc_parts), n_points, n_nan, max_distance=max_distance,
            n_planes=len(ref_planes), voxel=voxel, min_points=min_points, bounds=ref_planes.bounds,
            what="sampled mesh planes" if ref_is_mesh else "reference planes",
            extra={"reference_points": ref_planes.n_points, "reference_nan": ref_planes.n_nan},
        )  # fmt: skip
    mesh_eval = None
    if mesh_dist is not None:
        mesh_eval = finish_mesh_evaluation(mesh_dist, np.concatenate(mesh_parts),
                                           np.concatenate(planar_parts) if planar_parts else None,
                                           n_points, n_nan, max_distance)  # fmt: skip
    own_planes = own.finish(min_points, viewpoints=viewpoints, what="evaluated")
    primary = mesh_eval if mesh_eval is not None else accuracy
    assert primary is not None

    # pass 2: Table 2 distances, and the coloured copy of the cloud
    out_dir = None if out is None else Path(out)
    if out_dir is not None:
        out_dir.mkdir(parents=True, exist_ok=True)
        prec_dist, plot_xyz, plot_d = _precision_and_copy(cloud, out_dir / "cloud_distances.laz", own_planes,
                                                          max_distance, primary, accuracy, mesh_eval, info.crs)
    else:
        prec_dist = np.concatenate([plane_distances(own_planes, xyz, max_distance=max_distance)[0].astype(np.float32)
                                    for xyz in _counted(iter_points(cloud), "evaluate 2/2", info.count)])  # fmt: skip
    precision = finish_evaluation(
        "precision", prec_dist, n_points, n_nan, max_distance=max_distance, n_planes=len(own_planes), voxel=voxel,
        min_points=min_points, bounds=own_planes.bounds, what="own planes",
    )  # fmt: skip

    if accuracy is not None:
        title = "Table 1: accuracy vs reference voxel planes" + (" (mesh sampled)" if ref_is_mesh else "")
        text.append(format_accuracy_table(accuracy, title=title))
        report["accuracy"] = accuracy.to_dict()
    if mesh_eval is not None:
        text.append(format_accuracy_table(mesh_eval, title="True-surface distances (exact, to the mesh)"))
        if mesh_eval.extra.get("planar_stats"):
            text.append(_format_planar(mesh_eval.extra["planar_stats"]))
        report["mesh"] = mesh_eval.to_dict()
    text.append(format_precision_table(precision))
    report["precision"] = precision.to_dict()
    if traj_eval is not None:
        text.append(traj_eval.text)
        report["trajectory"] = traj_eval.summary
    report["text"] = "\n\n".join(text)

    if out_dir is not None:
        from kls_fusion.evaluation import plots

        plots.plot_distance_top_view(out_dir / "distances_top.png", plot_xyz, plot_d,
                                     title=f"{primary.method} distance")  # fmt: skip
        hist = {"accuracy (Table 1)": accuracy.distances} if accuracy is not None else {}
        hist["precision (Table 2)"] = precision.distances
        if mesh_eval is not None:
            hist["true surface (mesh)"] = mesh_eval.distances
        plots.plot_distance_histogram(out_dir / "distances_histogram.png", hist)
        if traj_eval is not None:
            plots.plot_trajectory_errors(out_dir / "trajectory_errors.png", traj_eval.errors)
        written = {p.name for p in out_dir.iterdir() if p.name in EVALUATE_OUTPUTS}
        report["outputs"] = sorted(written | {"evaluation.json"})
        write_text_atomic(out_dir / "evaluation.json", json_safe.dumps(report, indent=2))
    return report


def _check_pair(info: Any, cloud: Path, crs: Any, bounds: np.ndarray, other: Path, margin: float) -> None:
    """DataError if the cloud and a reference/mesh have different known CRSs or disjoint extents."""
    if info.crs is not None and crs is not None and not info.crs.same_as(crs):
        raise DataError(
            f"cloud {cloud} is in {info.crs.describe()} but reference {other} is in {crs.describe()}; "
            "write both in the same CRS"
        )
    if np.all(np.isfinite(info.bounds)) and not (
        np.all(info.bounds[0] - margin <= bounds[1]) and np.all(bounds[0] - margin <= info.bounds[1])
    ):
        raise DataError(
            f"cloud {cloud} (extent {np.round(info.bounds, 2).tolist()}) does not overlap reference {other} "
            f"(extent {np.round(bounds, 2).tolist()}); check CRS and offsets"
        )


def _format_planar(stats: dict[str, dict[str, float]]) -> str:
    lines = ["True-surface distances, points on planar surfaces only",
             f"{'subset':<10}{'n':>12}{'MIN mm':>10}{'RMSE mm':>10}{'MAX mm':>10}{'SD mm':>10}"]  # fmt: skip
    for name, st in stats.items():
        lines.append(f"{name:<10}{st['n']:>12d}{st['min'] * 1e3:>10.1f}{st['rmse'] * 1e3:>10.1f}"
                     f"{st['max'] * 1e3:>10.1f}{st['sd'] * 1e3:>10.1f}")  # fmt: skip
    return "\n".join(lines)


def _precision_and_copy(cloud: Path, path: Path, own_planes: Any, max_distance: float, primary: Any,
                        accuracy: Any, mesh_eval: Any, crs: Any, max_plot: int = 400_000
                        ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:  # fmt: skip
    """One pass: precision distances (n,) float32 and a copy of the cloud coloured by the primary
    distances, with float32 extra dimensions; returns (precision, plot xyz, plot distances)."""
    from kls_fusion.evaluation.cloud_accuracy import plane_distances
    from kls_fusion.evaluation.plots import distance_colors
    from kls_fusion.io.clouds import CloudWriter, iter_cloud_chunks

    dims = {"distance": primary.distances}
    if mesh_eval is not None and accuracy is not None:
        dims["accuracy_distance"] = accuracy.distances
    step = max(1, len(primary.distances) // max_plot)
    prec, plot_xyz, plot_d = [], [], []
    start = 0
    writer = None
    try:
        for part in _counted(iter_cloud_chunks(cloud), "evaluate 2/2", len(primary.distances)):
            n = len(part)
            sl = slice(start, start + n)
            d_prec = plane_distances(own_planes, part.xyz, max_distance=max_distance)[0].astype(np.float32)
            prec.append(d_prec)
            if writer is None:
                writer = CloudWriter(path, crs=crs, rgb=True, rotation_id=part.source_id is not None,
                                     extra_dims={k: np.float32 for k in [*dims, "precision_distance"]})  # fmt: skip
            finite = np.all(np.isfinite(part.xyz), axis=1)
            f = np.flatnonzero(finite)
            writer.write(
                part.xyz[f],
                gps_time=None if part.gps_time is None else part.gps_time[f],
                intensity=None if part.intensity is None else part.intensity[f],
                rotation_id=None if part.source_id is None else part.source_id[f],
                rgb=distance_colors(primary.distances[sl][f]),
                extra={**{k: v[sl][f] for k, v in dims.items()}, "precision_distance": d_prec[f]},
            )
            pick = (np.arange(start, start + n) % step == 0) & finite
            plot_xyz.append(part.xyz[pick])
            plot_d.append(primary.distances[sl][pick])
            start += n
    except BaseException:
        if writer is not None:
            writer.abort()  # no half-written cloud_distances.laz
        raise
    if writer is not None:
        writer.close()
    return np.concatenate(prec), np.concatenate(plot_xyz), np.concatenate(plot_d)


EVALUATE_OUTPUTS = ("evaluation.json", "cloud_distances.laz", "distances_top.png", "distances_histogram.png",
                    "trajectory_errors.png")
