"""`companion prompt X Y [W H] [--url URL] [--token T] [--profile P]`: pick the target on a running app.

Two numbers are a click point in frame pixels; four are a box (x_left, y_top, width, height).
Exit 0 when the app accepted it, 1 when it refused (the reason is printed), 2 when unreachable.
"""

from __future__ import annotations

import argparse
import sys


def add_client_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--url", default=None, help="the app's operator server (default http://127.0.0.1:8765)")
    p.add_argument("--token", default="", help="the profile's prompt.token (or env COMPANION_TOKEN)")
    p.add_argument("--profile", default=None, help="take host, port and token from this profile")


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("prompt", help="pick the target on a running app: X Y (point) or X Y W H (box), frame pixels")
    p.add_argument("coords", nargs="+", type=float, metavar="N", help="X Y, or X Y W H")
    add_client_args(p)
    p.set_defaults(func=main)


def run_client(args: argparse.Namespace, path: str, body: dict) -> int:
    from companion.config import ProfileError
    from companion.operator.client import ClientError, base_url, call

    try:
        base, ptoken = base_url(args.url, args.profile)
        status, j = call(base, path, body, token=args.token or ptoken)
    except ProfileError as e:
        print("\n".join(e.lines()), file=sys.stderr)
        return 2
    except ClientError as e:
        print(f"companion: {e}", file=sys.stderr)
        return 2
    if 200 <= status < 300 and j.get("ok"):
        print(f"accepted: {j.get('accepted')}")
        return 0
    print(f"refused ({status} {j.get('error', '?')}): {j.get('detail', '')}", file=sys.stderr)
    return 1


def main(args: argparse.Namespace) -> int:
    c = args.coords
    if len(c) == 2:
        body = {"x": c[0], "y": c[1]}
    elif len(c) == 4:
        body = {"box": list(c)}
    else:
        print("companion prompt: give X Y (a point) or X Y W H (a box)", file=sys.stderr)
        return 2
    return run_client(args, "/api/prompt", body)
