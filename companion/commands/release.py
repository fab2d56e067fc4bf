"""`companion release [--url URL] [--token T] [--profile P]`: end tracking, hand back to PX4 (HOLD)."""

from __future__ import annotations

import argparse


def register(sub: argparse._SubParsersAction) -> None:
    from companion.commands.prompt import add_client_args

    p = sub.add_parser("release", help="end tracking on a running app and hand the vehicle back to PX4 (HOLD)")
    add_client_args(p)
    p.set_defaults(func=main)


def main(args: argparse.Namespace) -> int:
    from companion.commands.prompt import run_client

    return run_client(args, "/api/release", {})
