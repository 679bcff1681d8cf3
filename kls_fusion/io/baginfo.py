"""Statistics of a bag for ``kls-fusion info``: rates, jitter, gaps, fix status, clock checks.

With a config, :func:`topic_checks` judges every configured topic (``topics.*``):
present, of the expected type, not empty, stamps in order, no gap longer than
``GAP_FACTOR`` mean intervals (pass / warn / fail :class:`~kls_fusion.types.Check`).
A bag that cannot be read and looks unfinished gets the hint to run ``kls-fusion repair``.

One streaming pass over the serialized messages.  Only headers are parsed (stamp,
PointCloud2 width*height, NavSatFix status) - no message is deserialized when its type
starts with a std_msgs/Header - and per-topic statistics are updated chunk-wise, so
memory stays bounded whatever the bag size.  Rates and gaps use the header stamps
(sensor time) when a topic has them, else the log time.  Computing lives here; printing
lives in :mod:`kls_fusion.commands.info`.
"""
from __future__ import annotations

import math
import struct
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path

import numpy as np

from kls_fusion.config import Config
from kls_fusion.errors import BagError
from kls_fusion.io.bags import BagReader
from kls_fusion.io.splits import SplitInUseError, check_not_recording, unfinished_reason
from kls_fusion.types import FAIL, PASS, WARN, Check

CLOCK_TOLERANCE_S = 1.0
GAP_FACTOR = 5.0  # a gap longer than this many mean stamp intervals is reported
N_EVENTS = 5  # backward stamps and gaps kept per topic (with their times)
# role -> (message type, required for processing, what processing does without it)
ROLE_TYPES = {
    "imu": ("sensor_msgs/msg/Imu", True, "processing needs the IMU"),
    "gnss": ("sensor_msgs/msg/NavSatFix", True, "processing needs the GNSS fixes"),
    "frame_angle": ("sensor_msgs/msg/JointState", False,
                    "processing would treat the IMU as not rotating with the scanner head"),
    "points": ("sensor_msgs/msg/PointCloud2", True, "there is no point cloud to georeference"),
}
STATUS_NAMES = {-2: "unknown", -1: "no fix", 0: "fix", 1: "SBAS", 2: "GBAS/RTK"}
_CHUNK = 65536


@dataclass
class TopicStats:
    """Per-topic figures.  Times in s unless the name says ``_ns``; NaN where undefined.

    stamp_source: 'header' (sensor stamps) or 'log'; rate_hz: (count-1)/span;
    dt_std_s: rate jitter (std of consecutive stamp differences); max_gap_s and
    max_gap_at_ns: the largest difference and the stamp where it ends; n_backwards /
    n_duplicates: header stamps that go backwards / repeat; clock_offset_*_s: header stamp
    minus log time; fix_status: NavSatFix status -> count; total_points: PointCloud2 sum of
    width*height.
    """

    name: str
    msgtype: str
    count: int = 0
    stamp_source: str = "log"
    first_ns: int = 0
    last_ns: int = 0
    rate_hz: float = math.nan
    dt_mean_s: float = math.nan
    dt_std_s: float = math.nan
    max_gap_s: float = math.nan
    max_gap_at_ns: int = 0
    n_backwards: int = 0
    n_duplicates: int = 0
    clock_offset_mean_s: float = math.nan
    clock_offset_min_s: float = math.nan
    clock_offset_max_s: float = math.nan
    fix_status: dict[int, int] | None = None
    total_points: int | None = None
    backwards: list[tuple[int, int]] = field(default_factory=list)  # first (previous, stamp) pairs going back
    gaps: list[tuple[int, int]] = field(default_factory=list)  # largest (start, end) stamp gaps, largest first
    indexed_count: int | None = None  # message count the bag's summary / metadata.yaml states

    @property
    def span_s(self) -> float:
        """Time between the earliest and the latest stamp."""
        return (self.last_ns - self.first_ns) * 1e-9 if self.count else math.nan


@dataclass
class BagInfo:
    """Result of :func:`bag_info`: bag-level figures, per-topic stats, detected problems.

    roles: configured role ('imu', 'gnss', 'frame_angle', 'points') -> topic name;
    issues: clock problems and missing configured topics, one sentence each.
    """

    path: Path
    format: str
    start_ns: int
    end_ns: int
    message_count: int
    topics: list[TopicStats]
    roles: dict[str, str] = field(default_factory=dict)
    issues: list[str] = field(default_factory=list)
    checks: list[Check] = field(default_factory=list)  # per configured topic (see topic_checks)
    config_path: str = ""

    @property
    def duration_s(self) -> float:
        return max(self.end_ns - self.start_ns, 0) * 1e-9

    def topic(self, name: str) -> TopicStats:
        """Stats of topic ``name``; BagError listing the topics if absent."""
        for t in self.topics:
            if t.name == name:
                return t
        raise BagError(f"bag {self.path} has no topic {name}; it has: {', '.join(t.name for t in self.topics)}")


class _Accumulator:
    """Streaming per-topic statistics over (stamp, log time) pairs, vectorized per chunk."""

    def __init__(self, stats: TopicStats, header: bool) -> None:
        self.stats = stats
        self.header = header
        self.stamps: list[int] = []
        self.prefixes: list[bytes] = []  # first bytes of plain headered messages, decoded per chunk
        self.fmt = "cdr"
        self.logs: list[int] = []
        self.prev: int | None = None
        self.n = 0
        self.n_dt = 0
        self.sum_dt = 0.0
        self.sum_dt2 = 0.0
        self.first: int | None = None
        self.last: int | None = None
        self.max_gap = -1
        self.max_gap_at = 0
        self.off_sum = 0.0
        self.off_min = math.inf
        self.off_max = -math.inf
        self.gaps: list[tuple[int, int, int]] = []  # (gap, start, end) ns
        self.statuses: list[int] = []
        self.status_counts: dict[int, int] = {}
        self.points = 0

    def add(self, stamp: int, log: int) -> None:
        self.stamps.append(stamp)
        self.logs.append(log)
        if len(self.logs) >= _CHUNK:
            self.flush()

    def add_prefix(self, prefix: bytes, log: int) -> None:
        self.prefixes.append(prefix)
        self.logs.append(log)
        if len(self.logs) >= _CHUNK:
            self.flush()

    def flush(self) -> None:
        if not self.logs:
            return
        from msg_adapters.raw import stamps_from_prefixes

        if self.prefixes:
            try:
                t = stamps_from_prefixes(self.prefixes, self.fmt)
            except ValueError as exc:
                raise BagError(f"topic {self.stats.name}: {exc}") from exc
        else:
            t = np.asarray(self.stamps, dtype=np.int64)
        log = np.asarray(self.logs, dtype=np.int64)
        self.stamps, self.prefixes, self.logs = [], [], []
        seq = t if self.prev is None else np.concatenate([[self.prev], t])
        dt = np.diff(seq)
        if dt.size:
            dts = dt * 1e-9
            self.n_dt += dt.size
            self.sum_dt += float(dts.sum())
            self.sum_dt2 += float((dts * dts).sum())
            k = int(np.argmax(dt))
            if dt[k] > self.max_gap:
                self.max_gap = int(dt[k])
                self.max_gap_at = int(seq[k + 1])
            self.stats.n_backwards += int(np.count_nonzero(dt < 0))
            self.stats.n_duplicates += int(np.count_nonzero(dt == 0))
            room = N_EVENTS - len(self.stats.backwards)
            if room > 0:
                back = np.flatnonzero(dt < 0)[:room]
                self.stats.backwards += [(int(seq[k]), int(seq[k + 1])) for k in back]
            top = np.argsort(dt)[-N_EVENTS:] if dt.size > N_EVENTS else np.arange(dt.size)
            merged = self.gaps + [(int(dt[k]), int(seq[k]), int(seq[k + 1])) for k in top if dt[k] > 0]
            self.gaps = sorted(merged, reverse=True)[:N_EVENTS]
        self.prev = int(t[-1])
        lo, hi = int(t.min()), int(t.max())
        self.first = lo if self.first is None else min(self.first, lo)
        self.last = hi if self.last is None else max(self.last, hi)
        self.n += t.size
        if self.header:
            off = (t - log) * 1e-9
            self.off_sum += float(off.sum())
            self.off_min = min(self.off_min, float(off.min()))
            self.off_max = max(self.off_max, float(off.max()))
        if self.statuses:
            values, counts = np.unique(np.asarray(self.statuses), return_counts=True)
            for v, c in zip(values.tolist(), counts.tolist()):
                self.status_counts[int(v)] = self.status_counts.get(int(v), 0) + int(c)
            self.statuses = []

    def finish(self) -> TopicStats:
        self.flush()
        s = self.stats
        s.count = self.n
        s.stamp_source = "header" if self.header else "log"
        if not self.header:
            s.n_backwards = s.n_duplicates = 0  # log times are sorted by construction
            s.backwards = []
        if self.n:
            s.first_ns, s.last_ns = int(self.first or 0), int(self.last or 0)
        s.gaps = [(a, b) for _, a, b in self.gaps]
        if self.n_dt:
            mean = self.sum_dt / self.n_dt
            s.dt_mean_s = mean
            s.dt_std_s = math.sqrt(max(self.sum_dt2 / self.n_dt - mean * mean, 0.0))
            s.max_gap_s = self.max_gap * 1e-9
            s.max_gap_at_ns = self.max_gap_at
            span = (s.last_ns - s.first_ns) * 1e-9
            s.rate_hz = (self.n - 1) / span if span > 0 else math.inf
        if self.header and self.n:
            s.clock_offset_mean_s = self.off_sum / self.n
            s.clock_offset_min_s = self.off_min
            s.clock_offset_max_s = self.off_max
        if s.msgtype == "sensor_msgs/msg/NavSatFix":
            s.fix_status = dict(sorted(self.status_counts.items()))
        if s.msgtype == "sensor_msgs/msg/PointCloud2":
            s.total_points = self.points
        return s


def utc(t_ns: int) -> str:
    """``2023-11-14 22:13:20.123 UTC`` of a time in ns since the epoch."""
    return datetime.fromtimestamp(t_ns * 1e-9, tz=timezone.utc).strftime("%Y-%m-%d %H:%M:%S.%f")[:-3] + " UTC"


def _at(t_ns: int, t0_ns: int) -> str:
    return f"{(t_ns - t0_ns) * 1e-9:.4f} s ({utc(t_ns)})"


def _backwards_text(s: TopicStats, t0_ns: int) -> str:
    first = s.backwards[0]
    return (f"{s.n_backwards} header stamps go backwards (non-monotonic), the first at {_at(first[1], t0_ns)} "
            f"after {_at(first[0], t0_ns)}")


def _issues(topics: list[TopicStats], t0_ns: int) -> list[str]:
    out = []
    for s in topics:
        if s.n_backwards:
            out.append(f"{s.name}: {_backwards_text(s, t0_ns)}")
        if s.n_duplicates:
            out.append(f"{s.name}: {s.n_duplicates} duplicate header stamps")
        if s.stamp_source == "header" and s.count and s.clock_offset_max_s - s.clock_offset_min_s > CLOCK_TOLERANCE_S:
            out.append(
                f"{s.name}: header stamp minus log time varies by "
                f"{s.clock_offset_max_s - s.clock_offset_min_s:.3f} s within the topic (clock jump?)"
            )
    timed = [s for s in topics if s.stamp_source == "header" and s.count]
    if len(timed) >= 2:
        lo = min(timed, key=lambda s: s.clock_offset_mean_s)
        hi = max(timed, key=lambda s: s.clock_offset_mean_s)
        spread = hi.clock_offset_mean_s - lo.clock_offset_mean_s
        if spread > CLOCK_TOLERANCE_S:
            out.append(
                f"topic clocks disagree: header stamp minus log time is {lo.clock_offset_mean_s:+.3f} s on "
                f"{lo.name} but {hi.clock_offset_mean_s:+.3f} s on {hi.name} (differs by {spread:.3f} s > "
                f"{CLOCK_TOLERANCE_S:g} s)"
            )
    return out


def topic_checks(info: BagInfo) -> list[Check]:
    """A check per configured topic (``info.roles``): present, of its type, not empty, stamps in order, no
    long gaps.  Times in the reasons: seconds from the bag's first log time and UTC.

    fail: a required topic (imu, gnss, points) is missing, empty or of another type; warn: the encoder
    topic is missing or empty, stamps go backwards or repeat, gaps longer than GAP_FACTOR mean intervals.
    """
    checks = []
    names = {t.name: t for t in info.topics}
    t0 = info.start_ns
    for role, topic in info.roles.items():
        msgtype, required, without = ROLE_TYPES[role]
        name = f"bag.{role}"
        bad = FAIL if required else WARN
        s = names.get(topic)
        if s is None:
            checks.append(Check(name, bad, f"configured topic topics.{role} = {topic} is not in the bag; {without}",
                                0.0))
            continue
        if s.msgtype != msgtype:
            checks.append(Check(name, FAIL, f"topic {topic} (topics.{role}) has type {s.msgtype or 'mixed'}, "
                                f"expected {msgtype}"))
            continue
        if s.count == 0:
            checks.append(Check(name, bad, f"topic {topic} (topics.{role}) has no messages; {without}", 0.0))
            continue
        problems = []
        if s.n_backwards:
            problems.append(_backwards_text(s, t0))
        if s.n_duplicates:
            problems.append(f"{s.n_duplicates} duplicate stamps")
        if math.isfinite(s.dt_mean_s) and s.dt_mean_s > 0:
            limit = GAP_FACTOR * s.dt_mean_s
            long = [(a, b) for a, b in s.gaps if (b - a) * 1e-9 > limit]
            if long:
                listed = ", ".join(f"{(b - a) * 1e-9:.3f} s from {_at(a, t0)}" for a, b in long)
                more = " (the longest listed)" if len(long) == N_EVENTS else ""
                problems.append(f"gaps longer than {GAP_FACTOR:g} x the mean interval {s.dt_mean_s * 1e3:.1f} ms: "
                                f"{listed}{more}")
        if s.indexed_count is not None and s.indexed_count != s.count:
            problems.append(f"the bag's index says {s.indexed_count} messages but {s.count} were read")
        rate = f", {s.rate_hz:.2f} Hz" if math.isfinite(s.rate_hz) else ""
        head = f"topic {topic}: {s.count} messages{rate}"
        if problems:
            checks.append(Check(name, WARN, f"{head}; " + "; ".join(problems), float(s.count)))
        else:
            gap = f", largest gap {s.max_gap_s:.3f} s" if math.isfinite(s.max_gap_s) else ""
            checks.append(Check(name, PASS, f"{head}, stamps in order{gap}", float(s.count)))
    return checks


def _hint(path: Path, exc: BagError) -> BagError:
    """``exc`` with what to do when the bag is being recorded or looks unfinished."""
    try:
        check_not_recording(path, f"{exc}")
    except SplitInUseError as busy:
        return busy
    why = unfinished_reason(path)
    text = str(exc).rstrip(". ")
    if why is not None:
        return BagError(f"{text}. The bag looks unfinished: {why}; 'kls-fusion repair {path}' recovers its "
                        "complete chunks into a readable bag")
    mcap = path.suffix == ".mcap" if path.is_file() else any(path.glob("*.mcap"))
    if mcap or "truncated or corrupt" in text:
        return BagError(f"{text}. 'kls-fusion repair {path}' recovers the intact chunks into a readable bag")
    return exc


def bag_info(path: str | Path, cfg: Config | None = None) -> BagInfo:
    """Statistics of every topic of the bag at ``path`` (see :class:`TopicStats`).

    ``cfg`` (default: the default config) names the IMU/GNSS/encoder/points topics: a
    missing IMU or GNSS topic is reported in ``issues`` (not raised: info describes any bag);
    ``checks`` judges every configured topic (:func:`topic_checks`).  A bag that cannot be read
    raises BagError, which says so when a recorder is writing it or it looks unfinished (and
    then suggests ``kls-fusion repair``).
    """
    try:
        return _bag_info(Path(path), cfg)
    except SplitInUseError:
        raise
    except BagError as exc:
        raise _hint(Path(path), exc) from exc


def _bag_info(path: Path, cfg: Config | None) -> BagInfo:
    from msg_adapters.raw import STAMP_PREFIX, cloud_size, navsat_status

    cfg = cfg if cfg is not None else Config()
    roles = {
        "imu": cfg.topics.imu,
        "gnss": cfg.topics.gnss,
        "frame_angle": cfg.topics.frame_angle,
        "points": cfg.topics.points,
    }
    with BagReader(path) as reader:
        fmt = reader.format
        accs: dict[str, _Accumulator] = {}
        for name, tinfo in reader.topics.items():
            accs[name] = _Accumulator(TopicStats(name=name, msgtype=tinfo.msgtype), reader.has_header(tinfo.msgtype))
            accs[name].fmt = fmt
        for topic, log_ns, raw, msgtype in reader.raw_messages(None):
            acc = accs[topic]
            if not acc.header:
                acc.add(log_ns, log_ns)
                continue
            if msgtype not in ("sensor_msgs/msg/PointCloud2", "sensor_msgs/msg/NavSatFix"):
                acc.add_prefix(raw[:STAMP_PREFIX], log_ns)  # stamps decoded per chunk, vectorized
                continue
            try:
                if msgtype == "sensor_msgs/msg/PointCloud2":
                    stamp, npts = cloud_size(raw, fmt)
                    acc.points += npts
                else:
                    stamp, status = navsat_status(raw, fmt)
                    acc.statuses.append(status)
            except (ValueError, struct.error) as exc:
                raise BagError(
                    f"bag {reader.path}: topic {topic}: cannot read the header of a {msgtype} at log time "
                    f"{log_ns}: {exc}"
                ) from exc
            acc.add(stamp, log_ns)
        topics = [a.finish() for a in accs.values()]
        for t in topics:
            t.indexed_count = reader.topics[t.name].count
        info = BagInfo(
            path=Path(path),
            format=fmt,
            start_ns=reader.start_ns if reader.message_count else 0,
            end_ns=reader.end_ns if reader.message_count else 0,
            message_count=sum(t.count for t in topics),
            topics=topics,
            roles=roles,
        )
    info.issues = _issues(topics, info.start_ns)
    wrong = [t for t in topics if t.indexed_count is not None and t.indexed_count != t.count]
    if wrong:
        info.issues.append(
            f"the bag's index (metadata.yaml / MCAP summary) says {sum(t.indexed_count or 0 for t in wrong)} messages "
            f"on {', '.join(t.name for t in wrong)} but {sum(t.count for t in wrong)} were read: it describes other "
            f"data; 'kls-fusion repair {path}' rewrites the bag from what its file holds")
    names = {t.name for t in topics}
    for role in ("imu", "gnss"):
        if roles[role] not in names:
            info.issues.append(f"configured {role} topic {roles[role]} is not in the bag")
    info.checks = topic_checks(info)
    return info
