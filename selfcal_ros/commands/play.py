"""`selfcal play BAG`: publish a bag's messages into the ROS 2 graph with their original timing, bytes unchanged."""
from __future__ import annotations

import argparse


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("play", help="publish a bag into the live ROS 2 graph (like ros2 bag play)",
                       description="Publish every message of a bag (or of --topics) with the bag's timing scaled "
                       "by --rate, sending the stored CDR bytes unchanged. QoS reliable (keep last 100); "
                       "CameraInfo topics also transient-local. Ctrl-C stops cleanly.")
    p.add_argument("bag", help="bag folder (or a .mcap / .db3 file)")
    p.add_argument("--rate", type=float, default=1.0, help="playback speed factor (default 1.0)")
    p.add_argument("--loop", action="store_true", help="start again at the end, until Ctrl-C")
    p.add_argument("--topics", nargs="+", default=None, metavar="TOPIC", help="play only these topics")
    p.add_argument("--wait-subscribers", type=int, default=0, metavar="N",
                   help="before playing, wait until N subscribers are matched on each played topic "
                   "(or on --wait-topic ones); discovery can take a few seconds (default 0: do not wait)")
    p.add_argument("--wait-topic", action="append", default=None, metavar="TOPIC",
                   help="topic that --wait-subscribers waits on (repeatable; default: all played topics)")
    p.add_argument("--wait-timeout", type=float, default=30.0, metavar="S",
                   help="give up waiting for subscribers after S seconds, with an error (default 30)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import sys

    from selfcal_ros.data.player import PlayOptions, play

    opts = PlayOptions(rate=args.rate, loop=args.loop, topics=args.topics, wait_subscribers=args.wait_subscribers,
                       wait_topics=args.wait_topic, wait_timeout=args.wait_timeout)
    sent = play(args.bag, opts)
    print(f"played {sent} messages from {args.bag}", file=sys.stderr)
    return 0
