"""``kls-fusion repair BAG``: the command line of :mod:`kls_fusion.io.repair`."""
from __future__ import annotations

import argparse
from pathlib import Path

from kls_fusion.io.repair import repair_bag


def run(args: argparse.Namespace) -> int:
    rep = repair_bag(args.bag)
    if not rep["repaired"]:
        print(f"{rep['bag']}: {rep['reason']}; nothing to do")
        return 0
    topics = rep["topics"]
    assert isinstance(topics, dict)
    print(f"repaired {rep['bag']}: {rep['messages']} messages from {rep['chunks']} chunks ("
          + ", ".join(f"{t} {n}" for t, n in topics.items()) + ")")
    bad = rep["bad_chunks"]
    assert isinstance(bad, list)
    for f, off, why in bad:
        print(f"dropped a corrupt chunk of {Path(f).name} at byte {off}: {why}")
    if rep["unknown_channel_messages"]:
        print(f"dropped {rep['unknown_channel_messages']} messages whose topic record was lost")
    if rep["skipped_topics"]:
        print(f"skipped topics with message types unknown to ROS 2 Jazzy: {rep['skipped_topics']}")
    stopped = [s for s in rep["stopped"] if s not in ("complete", "end of file")]  # type: ignore[attr-defined]
    if stopped:
        print(f"reading stopped: {'; '.join(stopped)}")
    original = Path(str(rep["original"]))
    if original.is_dir():
        print(f"the unfinished original is kept as {original}")
    elif original.is_file():
        print(f"the original file {original} is unchanged")
    return 0
