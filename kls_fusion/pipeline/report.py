"""The processing report: report.json (numbers) and report.html (one self-contained file).

``Figures`` collects PNGs drawn with matplotlib (Agg) from the arrays a run produces;
``render_html`` lays the report dict out as tables and embeds the PNGs as base64, so the
HTML opens anywhere without other files.
"""
from __future__ import annotations

import base64
import html
import io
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

    def gnss(self, t: np.ndarray, quality: np.ndarray, residual_enu: np.ndarray | None) -> None:
        """Fix classification over time, and GNSS residuals (m) when given."""
        plt = _pyplot()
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
                axes[1, 0].plot(t, 100 * residual_enu[:, k], lw=0.6, label=name)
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
        if key in ("summary", "warnings", "timings_s", "quality", "notes"):
            continue
        parts.append(f"<h2>{html.escape(key)}</h2>")
        if isinstance(value, dict):
            parts.append(_table(_dict_rows(value), ["item", "value"]))
        else:
            parts.append(f"<p>{html.escape(_fmt(value))}</p>")
    parts.append("</body></html>")
    return "\n".join(parts)
