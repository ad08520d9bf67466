"""``python -m session serve|token ...``: the same commands as ``lattice serve|token``."""

import argparse
import sys

from session.cli import add_serve, add_token


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m session")
    sub = parser.add_subparsers(dest="command", required=True)
    add_serve(sub.add_parser("serve", help="run the session server"))
    add_token(sub.add_parser("token", help="print a join link"))
    args = parser.parse_args(argv)
    return int(args.func(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
