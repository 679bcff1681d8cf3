"""``kls-fusion play BAG --transport dds [--rate R]``: publish a bag's topics on the wire.

Messages go out as recorded (serialized bytes, header stamps untouched) in log-time order,
paced by the log times divided by ``--rate`` (0 = as fast as possible), on reliable
publishers (best-effort subscribers match them too).  ``--start-delay`` leaves time for
DDS discovery before the first message.
"""
from __future__ import annotations

import argparse
import time


def play_bag(bag: str, *, rate: float = 1.0, start_delay_s: float = 1.0, topics: list[str] | None = None,
             transport: object | None = None) -> dict[str, int]:
    """Publish ``bag``; returns messages published per topic."""
    from kls_fusion.io.bags import BagReader
    from kls_fusion.transport.base import QosProfile
    from kls_fusion.transport.dds_transport import DdsTransport

    tr = transport if transport is not None else DdsTransport()
    counts: dict[str, int] = {}
    with BagReader(bag) as reader:
        infos = reader.topics
        names = [t for t in infos if topics is None or t in topics]
        pubs = {t: tr.create_publisher(t, infos[t].msgtype, QosProfile("reliable", 1000)) for t in names}  # type: ignore[attr-defined]
        time.sleep(max(start_delay_s, 0.0))
        t_wall0 = time.perf_counter()
        t_log0: int | None = None
        for topic, t_ns, raw, _msgtype in reader.raw_messages(names):
            if t_log0 is None:
                t_log0 = t_ns
            if rate > 0:
                due = (t_ns - t_log0) / 1e9 / rate
                wait = due - (time.perf_counter() - t_wall0)
                if wait > 0:
                    time.sleep(wait)
            pubs[topic].publish_raw(raw)
            counts[topic] = counts.get(topic, 0) + 1
    time.sleep(0.2)  # let reliable writers drain before the participant goes away
    if transport is None:
        tr.shutdown()  # type: ignore[attr-defined]
    return counts


def run(args: argparse.Namespace) -> int:
    counts = play_bag(args.bag, rate=args.rate, start_delay_s=args.start_delay)
    total = sum(counts.values())
    print(f"published {total} messages: " + ", ".join(f"{t} {n}" for t, n in sorted(counts.items())))
    return 0
