"""The processing report: report.json (numbers) and report.html (one self-contained file).

``Figures`` collects PNGs drawn with matplotlib (Agg) from the arrays a run produces (the
trajectory over the cloud; GNSS fix classes and residuals over time; position and attitude
1-sigma over time; the separation of the step-3 and step-6 trajectories against their combined
1-sigma; biases); ``render_html`` lays the report dict out as one self-contained page (PNGs
embedded as base64): the software version and commit, the QC verdict with every check, the
summary, the output coordinates (CRS, height, transformation), the calibration against its
prior (:func:`calibration_rows`: units, prior, estimate, 1-sigma, whether the run observes it),
the figures, then every other report section as tables.
"""
from __future__ import annotations

import base64
import html
import io
from collections.abc import Mapping
from typing import Any

import numpy as np

QUALITY_COLOURS = {0: "#7f7f7f", 1: "#d62728", 2: "#ff7f0e", 3: "#2ca02c"}
QUALITY_LABELS = {0: "none", 1: "single", 2: "float", 3: "fixed"}


def _pyplot():  # type: ignore[no-untyped-def]
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


class Figures:
    """Ordered PNG figures: ``figs.add(title, fig)`` takes a matplotlib figure and closes it."""

    def __init__(self) -> None:
        self.items: list[tuple[str, bytes]] = []

    def add(self, title: str, fig: Any) -> None:
        buf = io.BytesIO()
        fig.savefig(buf, format="png", dpi=90, bbox_inches="tight")
        _pyplot().close(fig)
        self.items.append((title, buf.getvalue()))

    def trajectory_topview(self, traj_en: np.ndarray, cloud_en: np.ndarray | None, cloud_t: np.ndarray | None) -> None:
        """Trajectory over a top view of the cloud coloured by time (s)."""
        plt = _pyplot()
        fig, ax = plt.subplots(figsize=(8, 7))
        if cloud_en is not None and len(cloud_en):
            sc = ax.scatter(cloud_en[:, 0], cloud_en[:, 1], c=cloud_t, s=0.2, cmap="viridis", rasterized=True)
            fig.colorbar(sc, ax=ax, label="time [s]")
        ax.plot(traj_en[:, 0], traj_en[:, 1], "r-", lw=0.8, label="trajectory (imu)")
        ax.set_aspect("equal")
        ax.set_xlabel("East [m]")
        ax.set_ylabel("North [m]")
        ax.legend(loc="upper right")
        self.add("Trajectory over the cloud (coloured by time)", fig)

    def gnss(self, t: np.ndarray, quality: np.ndarray, residual_enu: np.ndarray | None,
             t_residual: np.ndarray | None = None) -> None:
        """Fix classification over time (s), and GNSS residuals (n, 3) m when given (at ``t_residual``
        when they belong to another set of epochs, e.g. the used ones)."""
        plt = _pyplot()
        t_res = t if t_residual is None else t_residual
        rows = 1 if residual_enu is None else 2
        fig, axes = plt.subplots(rows, 1, figsize=(10, 2.5 * rows), sharex=True, squeeze=False)
        ax0 = axes[0, 0]
        for q, colour in QUALITY_COLOURS.items():
            m = quality == q
            if np.any(m):
                ax0.scatter(t[m], np.full(m.sum(), q), s=4, c=colour, label=QUALITY_LABELS[q])
        ax0.set_yticks(list(QUALITY_LABELS), list(QUALITY_LABELS.values()))
        ax0.set_title("GNSS fix classification")
        if residual_enu is not None:
            for k, name in enumerate("ENU"):
                axes[1, 0].plot(t_res, 100 * residual_enu[:, k], lw=0.6, label=name)
            axes[1, 0].set_ylabel("residual [cm]")
            axes[1, 0].legend(ncol=3)
        axes[-1, 0].set_xlabel("time [s]")
        self.add("GNSS fix status" + ("" if residual_enu is None else " and residuals"), fig)

    def series(self, title: str, t: np.ndarray, values: np.ndarray, labels: list[str], unit: str,
               sigma: np.ndarray | None = None, truth: np.ndarray | None = None) -> None:
        """Time series (n, k) with optional 1-sigma band and truth."""
        plt = _pyplot()
        values = np.atleast_2d(values.T).T
        fig, ax = plt.subplots(figsize=(10, 3.5))
        for k, label in enumerate(labels):
            (line,) = ax.plot(t, values[:, k], lw=0.8, label=label)
            if sigma is not None:
                ax.fill_between(t, values[:, k] - sigma[:, k], values[:, k] + sigma[:, k],
                                color=line.get_color(), alpha=0.2, lw=0)
            if truth is not None:
                ax.plot(t, truth[:, k], "--", color=line.get_color(), lw=0.8)
        ax.set_xlabel("time [s]")
        ax.set_ylabel(unit)
        ax.legend(ncol=len(labels))
        ax.set_title(title + (" (dashed: truth)" if truth is not None else ""))
        self.add(title, fig)


    def sigma_over_time(self, t: np.ndarray, position_sigma_m: np.ndarray, attitude_sigma_deg: np.ndarray,
                        title: str = "Trajectory 1-sigma over time") -> None:
        """Position 1-sigma (n, 3) m about E/N/U and attitude 1-sigma (n, 3) deg about E/N/U over t (s)."""
        plt = _pyplot()
        fig, (ax0, ax1) = plt.subplots(2, 1, figsize=(10, 5), sharex=True)
        for k, name in enumerate(("East", "North", "Up")):
            ax0.plot(t, 1e3 * np.asarray(position_sigma_m)[:, k], lw=0.8, label=name)
            ax1.plot(t, np.asarray(attitude_sigma_deg)[:, k], lw=0.8, label=f"about {name}")
        ax0.set_ylabel("position 1-sigma [mm]")
        ax1.set_ylabel("attitude 1-sigma [deg]")
        ax1.set_xlabel("time [s]")
        for ax in (ax0, ax1):
            ax.legend(ncol=3, fontsize=8)
            ax.grid(alpha=0.3)
        ax0.set_title(title)
        self.add(title, fig)

    def step_separation(self, t: np.ndarray, dp_m: np.ndarray, dtheta_deg: np.ndarray, sigma_p_m: np.ndarray,
                        sigma_a_deg: np.ndarray, first: str = "step 3", second: str = "step 6") -> None:
        """Difference of two steps' trajectories over t (s): position (n, 3) m and attitude (n, 3) deg
        about E/N/U, with their combined 1-sigma (n, 3) as bands."""
        plt = _pyplot()
        fig, (ax0, ax1) = plt.subplots(2, 1, figsize=(10, 5), sharex=True)
        for k, name in enumerate("ENU"):
            (line,) = ax0.plot(t, 1e3 * dp_m[:, k], lw=0.8, label=name)
            ax0.fill_between(t, -1e3 * sigma_p_m[:, k], 1e3 * sigma_p_m[:, k], color=line.get_color(), alpha=0.12,
                             lw=0)
            (line,) = ax1.plot(t, dtheta_deg[:, k], lw=0.8, label=f"about {name}")
            ax1.fill_between(t, -sigma_a_deg[:, k], sigma_a_deg[:, k], color=line.get_color(), alpha=0.12, lw=0)
        ax0.set_ylabel("position [mm]")
        ax1.set_ylabel("attitude [deg]")
        ax1.set_xlabel("time [s]")
        for ax in (ax0, ax1):
            ax.legend(ncol=3, fontsize=8)
            ax.grid(alpha=0.3)
        title = f"Separation {first} - {second} (bands: combined 1-sigma)"
        ax0.set_title(title)
        self.add(title, fig)


# calibration parameter -> (estimate key, sigma key, unit, factor of the estimate and its sigma to the
# unit, factor of the observability screening's sigmas (parameter units) to the unit)
CALIBRATION_UNITS: dict[str, tuple[str, str, str, float, float]] = {
    "gyro_scale": ("gyro_scale_ppm", "gyro_scale_sigma_ppm", "ppm", 1.0, 1e6),
    "accel_scale": ("accel_scale_ppm", "accel_scale_sigma_ppm", "ppm", 1.0, 1e6),
    "imu_delay": ("imu_delay_s", "imu_delay_sigma_s", "ms", 1e3, 1e3),
    "l_gnss": ("l_gnss_m", "l_gnss_sigma_m", "mm", 1e3, 1e3),
    "l_scanner": ("l_scanner_m", "l_scanner_sigma_m", "mm", 1e3, 1e3),
    "boresight": ("boresight_rpy_deg", "boresight_sigma_deg", "deg", 1.0, 180.0 / np.pi),
}
_AXIS_INDEX = {"": 0, "x": 0, "y": 1, "z": 2}


def calibration_priors(cfg: Any) -> dict[str, list[float]]:
    """Prior means of the calibration parameters in the units of :data:`CALIBRATION_UNITS`, from a Config."""
    ext, imu = cfg.extrinsics, cfg.imu
    from kls_fusion.estimation.calibration.priors import gyro_scale_prior

    gyro_scale = [1e6 * float(v) for v in gyro_scale_prior(imu.gyro)[0]]
    return {"gyro_scale": gyro_scale, "accel_scale": [0.0, 0.0, 0.0], "imu_delay": [1e3 * float(imu.delay_s)],
            "l_gnss": [1e3 * float(v) for v in ext.l_gnss], "l_scanner": [1e3 * float(v) for v in ext.l_scanner],
            "boresight": [float(v) for v in ext.boresight_rpy_deg]}


def calibration_rows(calibration: dict[str, Any], priors: dict[str, list[float]]) -> list[dict[str, Any]]:
    """One row per calibration component: parameter, unit, prior mean and 1-sigma, estimate and its
    1-sigma, (estimate - prior) / prior 1-sigma, sigma ratio and whether the run observes it.

    ``calibration``: a step's ``to_report()["calibration"]`` (with ``observability.parameters``);
    ``priors``: :func:`calibration_priors`.  Parameters the screening does not list (fixed ones) are
    left out."""
    screening = (calibration.get("observability") or {}).get("parameters") or []
    rows: list[dict[str, Any]] = []
    for e in screening:
        name, axis = str(e.get("parameter")), str(e.get("axis") or "")
        if name not in CALIBRATION_UNITS:
            continue
        key, skey, unit, f_est, f_obs = CALIBRATION_UNITS[name]
        j = _AXIS_INDEX.get(axis, 0)
        est = np.atleast_1d(np.asarray(calibration.get(key, np.nan), dtype=float))
        sig = calibration.get(skey)
        sig = np.atleast_1d(np.asarray(np.nan if sig is None else sig, dtype=float))
        prior = priors.get(name, [np.nan] * 3)
        p_mean = float(prior[j] if j < len(prior) else np.nan)
        p_sigma = float(e.get("sigma_prior", np.nan)) * f_obs
        value = float(est[j] if j < len(est) else np.nan) * f_est
        rows.append({"parameter": name + (f".{axis}" if axis else ""), "unit": unit, "prior": p_mean,
                     "prior_sigma": p_sigma, "estimate": value,
                     "sigma": float(sig[j] if j < len(sig) else np.nan) * f_est,
                     "change_in_prior_sigmas": (value - p_mean) / p_sigma if p_sigma > 0 else float("nan"),
                     "sigma_ratio": float(e.get("sigma_ratio", np.nan)), "observable": bool(e.get("observable"))})
    return rows


def _calibration_html(rows: list[dict[str, Any]]) -> str:
    head = ["parameter", "unit", "prior", "prior 1-sigma", "estimate", "1-sigma", "(estimate - prior) / prior sigma",
            "posterior / prior sigma", "observable"]
    body = [[r["parameter"], r["unit"], f"{r['prior']:.4g}", f"{r['prior_sigma']:.4g}", f"{r['estimate']:.4g}",
             f"{r['sigma']:.3g}", f"{r['change_in_prior_sigmas']:+.2f}", f"{r['sigma_ratio']:.2f}",
             "yes" if r["observable"] else "no (held at the prior)"] for r in rows]
    return ("<h2>Calibration against its prior</h2><p>Components whose posterior 1-sigma is not well below the "
            "prior's are not observable from this run and are held at the prior.</p>" + _table(body, head))


def _coordinates_html(cloud: dict[str, Any]) -> str:
    rows = []
    for name, info in cloud.items():
        if not isinstance(info, dict):
            continue
        coords = info.get("coordinates") or {}
        rows.append([name, info.get("points"), coords.get("crs", info.get("crs")), coords.get("name", ""),
                     coords.get("height", ""), coords.get("transformation", ""), coords.get("accuracy_m", "")])
    if not rows:
        return ""
    return "<h2>Output coordinates</h2>" + _table(rows, ["file", "points", "CRS", "name", "height", "transformation",
                                                          "accuracy [m]"])


def _table(rows: list[list[Any]], header: list[str]) -> str:
    head = "".join(f"<th>{html.escape(str(h))}</th>" for h in header)
    body = "".join("<tr>" + "".join(f"<td>{html.escape(_fmt(c))}</td>" for c in r) + "</tr>" for r in rows)
    return f"<table><thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>"


def _fmt(v: Any) -> str:
    if isinstance(v, float):
        return f"{v:.6g}"
    return str(v)


def _dict_rows(d: dict[str, Any], prefix: str = "") -> list[list[Any]]:
    rows: list[list[Any]] = []
    for k, v in d.items():
        if isinstance(v, dict):
            rows += _dict_rows(v, f"{prefix}{k}.")
        elif isinstance(v, (list, tuple)) and len(v) > 12:
            rows.append([prefix + k, f"[{len(v)} values]"])
        else:
            rows.append([prefix + k, v])
    return rows


def _entries(section: object) -> list[tuple[str, Mapping[str, object]]]:
    if not isinstance(section, Mapping):
        return []
    return [(str(k), v) for k, v in section.items() if isinstance(v, Mapping)]


def _mm(v: Mapping[str, object], key: str) -> float | str:
    x = v.get(key)
    return round(1e3 * float(x), 2) if isinstance(x, (int, float)) and v.get("features") else ""


def _control_html(control: Mapping[str, object]) -> str:
    """Ground control: one row per control / check surface (features, mean and RMS distance, survey offset,
    status) and the totals (estimation/steps/joint_control.py)."""
    rows: list[list[object]] = []
    for role, key in (("control", "control_surfaces"), ("check", "check_surfaces"), ("point", "control_points")):
        for pid, v in _entries(control.get(key)):
            rows.append([pid, role, v.get("status", ""), v.get("features", 0), _mm(v, "mean_m"), _mm(v, "rms_m"),
                         _mm(v, "survey_offset_m"), v.get("reason", "")])
    total = control.get("total")
    out = "<h2>Ground control</h2>" + _table(rows, ["item", "role", "status", "features", "mean [mm]", "RMS [mm]",
                                                    "survey offset [mm]", "note"])
    return out + (_table(_dict_rows(dict(total)), ["total", "value"]) if isinstance(total, Mapping) else "")


QUALITY_WORDS = {"pass": "PASS: every quality check passed", "warn": "WARN: usable, with the warnings below",
                 "fail": "FAIL: quality control failed; the results are not trustworthy"}


def _quality_html(quality: dict[str, Any]) -> str:
    """The verdict as a coloured banner, the key figures, and every check (failed first) with its reason."""
    status = str(quality.get("status", "pass"))
    counts = quality.get("counts", {})
    parts = ["<h2>Quality</h2>",
             f"<p class='verdict q-{html.escape(status)}'>{html.escape(QUALITY_WORDS.get(status, status))} "
             f"({counts.get('fail', 0)} fail, {counts.get('warn', 0)} warn, {counts.get('pass', 0)} pass)</p>"]
    figures = quality.get("figures", {})
    if figures:
        parts.append(_table([[k, v] for k, v in figures.items()], ["figure", "value"]))
    rows = []
    for c in quality.get("checks", []):
        st = html.escape(str(c.get("status", "")))
        rows.append(f"<tr><td class='{st}'>{st}</td><td>{html.escape(str(c.get('check', '')))}</td>"
                    f"<td>{html.escape(str(c.get('reason', '')))}</td></tr>")
    if rows:
        parts.append("<table><thead><tr><th>status</th><th>check</th><th>reason</th></tr></thead><tbody>"
                     + "".join(rows) + "</tbody></table>")
    return "\n".join(parts)


def render_html(report: dict[str, Any], figures: Figures) -> str:
    """One self-contained HTML page: summary, tables of every report section, embedded figures."""
    parts = [
        "<!DOCTYPE html><html><head><meta charset='utf-8'><title>kls_fusion report</title><style>",
        "body{font-family:sans-serif;margin:2em;max-width:1100px;color:#222}"
        "table{border-collapse:collapse;margin:0.5em 0 1.5em}td,th{border:1px solid #ccc;padding:3px 8px;"
        "font-size:13px;text-align:left}th{background:#eee}h2{border-bottom:2px solid #2a6;margin-top:1.5em}"
        "img{max-width:100%;border:1px solid #ddd}.warn{color:#a40}.note{color:#246}"
        ".verdict{padding:0.6em 1em;font-size:18px;font-weight:bold;color:#fff;border-radius:4px}"
        ".q-pass{background:#2a7}.q-warn{background:#d80}.q-fail{background:#c22}"
        "td.pass{color:#186}td.warn{color:#a60;font-weight:bold}td.fail{color:#c22;font-weight:bold}",
        "</style></head><body><h1>kls_fusion processing report</h1>",
    ]
    run = report.get("run") or {}
    bag = run.get("bag") or (report.get("inputs") or {}).get("bag", "")
    facts = [("software", report.get("software", "")), ("bag", bag), ("status", run.get("status", "")),
             ("started", run.get("started", "")), ("finished", run.get("finished", ""))]
    parts.append("<p class='meta'>" + "<br>".join(f"<b>{html.escape(k)}</b>: {html.escape(str(v))}"
                                                   for k, v in facts if v) + "</p>")
    quality = report.get("quality")
    if quality:
        parts.append(_quality_html(quality))
    for note in report.get("notes", []):
        parts.append(f"<p class='note'>{html.escape(str(note))}</p>")
    summary = report.get("summary", {})
    if summary:
        parts.append("<h2>Summary</h2>" + _table(_dict_rows(summary), ["item", "value"]))
    for w in report.get("warnings", []):
        parts.append(f"<p class='warn'>&#9888; {html.escape(str(w))}</p>")
    if isinstance(report.get("cloud"), dict):
        parts.append(_coordinates_html(report["cloud"]))
    if report.get("calibration_vs_prior"):
        parts.append(_calibration_html(report["calibration_vs_prior"]))
    if isinstance(report.get("control"), dict):
        parts.append(_control_html(report["control"]))
    if figures.items:
        parts.append("<h2>Figures</h2>")
    for title, png in figures.items:
        b64 = base64.b64encode(png).decode()
        parts.append(f"<h3>{html.escape(title)}</h3><img alt='{html.escape(title)}' src='data:image/png;base64,{b64}'>")
    if "timings_s" in report:
        reused = set(report.get("reused_steps", []))
        rows = [[k, "reused (--resume)" if k in reused else v] for k, v in report["timings_s"].items()]
        parts.append("<h2>Step timings</h2>" + _table(rows, ["step", "seconds"]))
    for key, value in report.items():
        if key in ("summary", "warnings", "timings_s", "quality", "notes", "software", "calibration_vs_prior",
                   "control"):
            continue
        parts.append(f"<h2>{html.escape(key)}</h2>")
        if isinstance(value, dict):
            parts.append(_table(_dict_rows(value), ["item", "value"]))
        else:
            parts.append(f"<p>{html.escape(_fmt(value))}</p>")
    parts.append("</body></html>")
    return "\n".join(parts)
