"""`selfcal demo`: the README's main job on the embedded default."""
from __future__ import annotations

import argparse


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("demo", help="run the main job on the embedded default")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    # Until the node issue lands: a smoke run of the node that prints its configuration and exits.
    from selfcal_ros.node import main as node_main

    return node_main(["recalibrator", "--print-config"])
