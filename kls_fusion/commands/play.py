"""``kls-fusion play BAG --transport dds [--rate R] [--clock [HZ]] [--loop [N]] [--topics T ...] [--remap A:=B ...]``.

Messages go out as recorded (serialized bytes, header stamps untouched) in log-time order,
paced by the log times divided by ``--rate`` (0 = as fast as possible), on reliable
publishers (best-effort subscribers match them too; ``/tf_static`` transient local, as
recorded).  ``BAG`` may be a bag of several files or a folder of several bags of one drive
(:func:`kls_fusion.io.bags.bag_paths`).  Like ``ros2 bag play``:

* ``--clock [HZ]`` publishes ``rosgraph_msgs/Clock`` on ``/clock`` at HZ (default 40) with
  the bag's log time, for nodes with ``use_sim_time``;
* ``--loop [N]`` plays the bag N times (no N: until interrupted); the log time starts over
  each time, so nodes see time jump back (the fusion node resets and aligns again);
* ``--topics`` plays only those topics (an unknown one is an error naming the bag's topics);
* ``--remap FROM:=TO`` publishes topic FROM as TO.

``--start-delay`` leaves time for DDS discovery before the first message.
"""
from __future__ import annotations

import argparse
import time
from typing import Any

from kls_fusion.errors import KlsError


def parse_remaps(items: list[str] | None) -> dict[str, str]:
    """{'from': 'to'} of ``FROM:=TO`` arguments; KlsError naming a malformed one."""
    out = {}
    for item in items or []:
        src, sep, dst = item.partition(":=")
        if not sep or not src or not dst:
            raise KlsError(f"--remap {item!r}: expected FROM:=TO (e.g. /imu/data:=/imu_raw)")
        out[src] = dst
    return out


def play_bag(bag: Any, *, rate: float = 1.0, start_delay_s: float = 1.0, topics: list[str] | None = None,
             transport: Any = None, clock_hz: float = 0.0, loops: int = 1, remap: dict[str, str] | None = None,
             stop: Any = None) -> dict[str, int]:
    """Publish ``bag``; returns messages published per (remapped) topic.

    ``loops``: times to play (0 = until ``stop()`` is true or interrupted); ``clock_hz`` > 0
    publishes /clock; ``stop``: a callable polled between messages."""
    from kls_fusion.io.bags import BagReader
    from kls_fusion.transport.base import LATCHED_QOS, QosProfile

    if transport is None:
        from kls_fusion.transport.dds_transport import DdsTransport

        tr = DdsTransport(node_name="kls_player")
    else:
        tr = transport
    remap = remap or {}
    counts: dict[str, int] = {}
    n = 0
    with BagReader(bag) as reader:
        infos = reader.topics
        names = [t for t in infos if topics is None or t in topics]
        for t in topics or []:
            if t not in infos:
                raise KlsError(f"--topics {t}: bag {bag} has no such topic; it has: {reader.topic_list()}")
        pubs = {t: tr.create_publisher(remap.get(t, t), infos[t].msgtype,
                                       LATCHED_QOS if t == "/tf_static" else QosProfile("reliable", 1000))
                for t in names}
        clock = tr.create_publisher("/clock", "rosgraph_msgs/msg/Clock", QosProfile("reliable", 10)) \
            if clock_hz > 0 else None
        time.sleep(max(start_delay_s, 0.0))
        while loops <= 0 or n < loops:
            n += 1
            t_wall0 = time.perf_counter()
            t_log0: int | None = None
            next_clock = 0.0
            for topic, t_ns, raw, _msgtype in reader.raw_messages(names):
                if stop is not None and stop():
                    return counts
                if t_log0 is None:
                    t_log0 = t_ns
                if rate > 0:
                    due = (t_ns - t_log0) / 1e9 / rate
                    wait = due - (time.perf_counter() - t_wall0)
                    if wait > 0:
                        time.sleep(wait)
                if clock is not None and time.perf_counter() >= next_clock:
                    clock.publish(_clock_msg(tr, t_ns))
                    next_clock = time.perf_counter() + 1.0 / clock_hz
                pubs[topic].publish_raw(raw)
                name = remap.get(topic, topic)
                counts[name] = counts.get(name, 0) + 1
            if loops <= 0 or n < loops:
                time.sleep(0.2)
    time.sleep(0.2)  # let reliable writers drain before the participant goes away
    if transport is None:
        tr.shutdown()
    return counts


def _clock_msg(tr: Any, t_ns: int) -> Any:
    from msg_adapters.common import time_msg

    return tr.types["rosgraph_msgs/msg/Clock"](clock=time_msg(int(t_ns), tr.types))


def run(args: argparse.Namespace) -> int:
    counts = play_bag(args.bag, rate=args.rate, start_delay_s=args.start_delay, topics=args.topics,
                      clock_hz=args.clock or 0.0, loops=args.loop, remap=parse_remaps(args.remap))
    total = sum(counts.values())
    print(f"published {total} messages: " + ", ".join(f"{t} {n}" for t, n in sorted(counts.items())))
    return 0
