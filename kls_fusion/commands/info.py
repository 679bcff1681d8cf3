"""``kls-fusion info BAG [--config FILE]``: topics, types, counts, rates, gaps, fix status, clock checks."""
from __future__ import annotations

import argparse
import math
from datetime import datetime, timezone

from kls_fusion.io.baginfo import STATUS_NAMES, BagInfo


def _num(value: float, fmt: str) -> str:
    return "-" if value is None or not math.isfinite(value) else format(value, fmt)


def _utc(t_ns: int) -> str:
    return datetime.fromtimestamp(t_ns * 1e-9, tz=timezone.utc).strftime("%Y-%m-%d %H:%M:%S.%f")[:-3] + " UTC"


def format_info(info: BagInfo) -> str:
    """The text ``kls-fusion info`` prints."""
    role_of = {topic: role for role, topic in info.roles.items()}
    lines = [
        f"bag:       {info.path}",
        f"format:    {'rosbag2 (CDR)' if info.format == 'cdr' else 'ROS 1'}",
        f"messages:  {info.message_count}",
        f"duration:  {info.duration_s:.3f} s"
        + (f"  ({_utc(info.start_ns)} .. {_utc(info.end_ns)})" if info.message_count else ""),
        "",
    ]
    header = ("topic", "type", "count", "rate Hz", "jitter ms", "span s", "max gap s", "stamps")
    rows = []
    for t in info.topics:
        role = role_of.get(t.name)
        rows.append(
            (
                t.name + (f" [{role}]" if role else ""),
                t.msgtype or "(mixed)",
                str(t.count),
                _num(t.rate_hz, ".2f"),
                _num(t.dt_std_s * 1e3, ".3f"),
                _num(t.span_s, ".3f"),
                _num(t.max_gap_s, ".3f"),
                t.stamp_source,
            )
        )
    widths = [max(len(r[i]) for r in [header, *rows]) for i in range(len(header))]
    right = {2, 3, 4, 5, 6}

    def fmt_row(r: tuple[str, ...]) -> str:
        return "  ".join(c.rjust(w) if i in right else c.ljust(w) for i, (c, w) in enumerate(zip(r, widths))).rstrip()

    lines.append(fmt_row(header))
    lines += [fmt_row(r) for r in rows]
    extra = []
    for t in info.topics:
        if t.fix_status is not None:
            parts = [f"{STATUS_NAMES.get(k, str(k))} {v}" for k, v in sorted(t.fix_status.items(), reverse=True)]
            extra.append(f"{t.name}: fix status: {', '.join(parts) or 'none'}")
        if t.total_points is not None:
            per = t.total_points / t.count if t.count else 0.0
            extra.append(f"{t.name}: {t.total_points} points in total ({per:.0f} per cloud)")
        if t.stamp_source == "header" and t.count:
            extra.append(
                f"{t.name}: header stamp - log time {t.clock_offset_mean_s * 1e3:+.3f} ms "
                f"(min {t.clock_offset_min_s * 1e3:+.3f}, max {t.clock_offset_max_s * 1e3:+.3f})"
            )
        if t.count > 1 and math.isfinite(t.max_gap_s) and t.max_gap_s > 0:
            if math.isfinite(t.dt_mean_s) and t.max_gap_s > 5 * t.dt_mean_s:
                extra.append(f"{t.name}: largest gap {t.max_gap_s:.3f} s ending at {_utc(t.max_gap_at_ns)}")
    if extra:
        lines += ["", *extra]
    lines.append("")
    if info.issues:
        lines.append(f"checks: {len(info.issues)} problem(s)")
        lines += [f"  ! {text}" for text in info.issues]
    else:
        lines.append(
            "checks: ok (stamps monotonic, no duplicates, topic clocks agree within 1 s, IMU and GNSS topics present)"
        )
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    """Print the statistics of ``args.bag``; exit code 0 (problems are reported, not fatal)."""
    from kls_fusion.config import load_config
    from kls_fusion.io.baginfo import bag_info

    cfg = load_config(args.config) if getattr(args, "config", None) else None
    print(format_info(bag_info(args.bag, cfg)))
    return 0
