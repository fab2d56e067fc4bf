"""`companion profile validate FILE... | show NAME|FILE`."""

from __future__ import annotations

import argparse
import sys


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("profile", help="validate or show parameter profiles")
    psub = p.add_subparsers(dest="profile_cmd", metavar="ACTION", required=True)
    v = psub.add_parser("validate", help="exit 0 if every profile is valid, else 2 (one line per error)")
    v.add_argument("files", nargs="+", metavar="FILE", help="profile names (indoor, outdoor) or TOML files")
    v.set_defaults(func=validate)
    s = psub.add_parser("show", help="print the resolved profile (extends merged, defaults filled)")
    s.add_argument("profile", metavar="NAME|FILE")
    s.set_defaults(func=show)


def validate(args: argparse.Namespace) -> int:
    from companion.config import ProfileError, load_profile

    bad = 0
    for f in args.files:
        try:
            load_profile(f)
        except ProfileError as e:
            bad += 1
            for line in e.lines():
                print(line, file=sys.stderr)
        else:
            print(f"{f}: ok")
    return 2 if bad else 0


def show(args: argparse.Namespace) -> int:
    from companion.config import ProfileError, load_profile, profile_to_toml

    try:
        prof = load_profile(args.profile)
    except ProfileError as e:
        for line in e.lines():
            print(line, file=sys.stderr)
        return 2
    print(f"# resolved from {prof.source_path}")
    print(profile_to_toml(prof), end="")
    return 0
