"""Step 6 against step 3 of the same run: each figure in both and their ratio (< 1: the planes helped).

Works on the report dicts of :func:`kls_fusion.evaluation.evaluate.evaluate_files` (cloud and
trajectory) or of a trajectory-only evaluation (``{"trajectory": summary}``); a figure enters
when both reports carry it.
"""
from __future__ import annotations

import math
from typing import Any

# (name, unit, key path in an evaluation report, scale to the unit)
FIGURES: tuple[tuple[str, str, tuple[str, ...], float], ...] = (
    ("position 3D RMSE", "mm", ("trajectory", "position_3d", "rmse"), 1e3),
    ("position east RMSE", "mm", ("trajectory", "position_east", "rmse"), 1e3),
    ("position north RMSE", "mm", ("trajectory", "position_north", "rmse"), 1e3),
    ("position up RMSE", "mm", ("trajectory", "position_up", "rmse"), 1e3),
    ("position 3D about the GNSS datum", "mm", ("trajectory", "about_gnss_datum", "position_3d_rmse_m"), 1e3),
    ("roll RMSE", "deg", ("trajectory", "roll_deg", "rmse"), 1.0),
    ("pitch RMSE", "deg", ("trajectory", "pitch_deg", "rmse"), 1.0),
    ("heading RMSE", "deg", ("trajectory", "heading_deg", "rmse"), 1.0),
    ("true surface, planar, RMSE 5/95", "mm", ("mesh", "planar_stats", "5-95", "rmse"), 1e3),
    ("Table 1 RMSE 5/95", "mm", ("accuracy", "stats", "5-95", "rmse"), 1e3),
    ("precision SD 5/95 (Table 2)", "mm", ("precision", "stats", "5-95", "sd"), 1e3),
)


def _get(report: dict[str, Any], path: tuple[str, ...]) -> float | None:
    node: Any = report
    for key in path:
        if not isinstance(node, dict) or key not in node:
            return None
        node = node[key]
    try:
        value = float(node)
    except (TypeError, ValueError):
        return None
    return value if math.isfinite(value) else None


def compare_steps(final: dict[str, Any], step3: dict[str, Any]) -> list[dict[str, Any]]:
    """Rows {figure, unit, step3, final, ratio (final / step3), better} for the figures in both reports."""
    rows = []
    for name, unit, path, scale in FIGURES:
        a, b = _get(step3, path), _get(final, path)
        if a is None or b is None:
            continue
        ratio = b / a if a > 0 else math.nan
        rows.append({"figure": name, "unit": unit, "step3": a * scale, "final": b * scale, "ratio": ratio,
                     "better": bool(b < a)})  # fmt: skip
    return rows


def format_comparison(rows: list[dict[str, Any]]) -> str:
    """Text table: figure, step 3, step 6, ratio."""
    lines = ["Step 6 (GNSS/IMU/LiDAR) against step 3 (GNSS/IMU) of the same run",
             f"{'':<40}{'step 3':>10}{'step 6':>10}{'ratio':>8}"]  # fmt: skip
    for r in rows:
        digits = 4 if r["unit"] == "deg" else 1
        lines.append(f"{r['figure'] + ' [' + r['unit'] + ']':<40}{r['step3']:>10.{digits}f}{r['final']:>10.{digits}f}"
                     f"{r['ratio']:>8.2f}{'' if r['better'] else '  (not better)'}")
    return "\n".join(lines)
