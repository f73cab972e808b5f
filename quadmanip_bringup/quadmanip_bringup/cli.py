"""The `quadmanip` command line (everything after the environment bootstrap of ./quadmanip)."""
from __future__ import annotations

import argparse
import sys


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="quadmanip")
    sub = parser.add_subparsers(dest="command", required=True)
    sub.add_parser("run", help="fly a scenario and record it")
    args = parser.parse_args(argv)
    print(f"quadmanip {args.command}: not implemented yet", file=sys.stderr)
    return 2


if __name__ == "__main__":
    sys.exit(main())
