"""``kls-fusion info BAG [--config FILE]``: topics, types, counts, rates, gaps, fix status, clock checks.

Every configured topic (``topics.*`` of the config, the defaults without ``--config``) is
checked: present, of its type, not empty, stamps in order, no long gaps (with times).
Exit code 0, also when problems are found; with ``--config``, exit 1 (BagError) after the
report when a required topic (imu, gnss, points) is missing, empty or of another type:
the bag cannot be processed with that config.  A bag that cannot be read is an error that
says whether a recorder is still writing it or it looks unfinished (then: ``kls-fusion repair``).
"""
from __future__ import annotations

import argparse
import math

from kls_fusion.errors import BagError
from kls_fusion.io.baginfo import STATUS_NAMES, BagInfo, utc
from kls_fusion.types import FAIL, PASS


def _num(value: float, fmt: str) -> str:
    return "-" if value is None or not math.isfinite(value) else format(value, fmt)


_utc = utc
_LABEL = {PASS: "ok", "warn": "warn", FAIL: "FAIL"}


def _said_by_checks(issue: str, info: BagInfo) -> bool:
    """True if ``issue`` repeats what a configured-topic check says."""
    if issue.startswith("configured ") and issue.endswith("is not in the bag"):
        return True
    return any(issue.startswith(f"{topic}: ") and ("backwards" in issue or "duplicate" in issue)
               for topic in info.roles.values())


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
    if info.checks:
        lines.append(f"configured topics ({'config ' + info.config_path if info.config_path else 'default config'}):")
        width = max(len(c.name) for c in info.checks) - len("bag.")
        lines += [f"  {_LABEL[c.status]:<4}  {c.name[len('bag.'):]:<{width}}  {c.reason}" for c in info.checks]
        lines.append("")
    others = [i for i in info.issues if not _said_by_checks(i, info)]
    bad = [c for c in info.checks if c.status != PASS]
    if others or bad:
        n_fail = sum(c.status == FAIL for c in bad)
        parts = ([f"{n_fail} configured topic(s) failed"] if n_fail else []) + (
            [f"{len(bad) - n_fail} with warnings"] if len(bad) > n_fail else []) + (
            [f"{len(others)} other problem(s)"] if others else [])
        lines.append("checks: " + ", ".join(parts))
        lines += [f"  ! {text}" for text in others]
    else:
        lines.append(
            "checks: ok (stamps monotonic, no duplicates, topic clocks agree within 1 s, configured topics present "
            "and not empty)"
        )
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    """Print the statistics of ``args.bag``; exit code 0, or 1 (BagError) with ``--config`` when a
    required configured topic fails its check (see the module docstring)."""
    from kls_fusion.config import load_config
    from kls_fusion.io.baginfo import bag_info

    config = getattr(args, "config", None)
    cfg = load_config(config) if config else None
    info = bag_info(args.bag, cfg)
    info.config_path = str(config or "")
    print(format_info(info))
    failed = [c for c in info.checks if c.status == FAIL]
    if config and failed:
        raise BagError(f"bag {args.bag} cannot be processed with config {config}: "
                       + "; ".join(c.reason for c in failed))
    return 0
