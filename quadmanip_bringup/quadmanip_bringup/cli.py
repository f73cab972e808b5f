"""The `quadmanip` command line (everything after the environment bootstrap of ./quadmanip)."""
from __future__ import annotations

import argparse
import sys


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="quadmanip")
    sub = parser.add_subparsers(dest="command", required=True)
    from . import run_cmd
    run_cmd.add_parser(sub)
    bag = sub.add_parser("bag", help="bag tools")
    bag_sub = bag.add_subparsers(dest="bag_command", required=True)
    repair_p = bag_sub.add_parser("repair", help="rebuild metadata.yaml from the .mcap files "
                                  "(and rebuild a cut-off .mcap), e.g. after the recorder was killed")
    repair_p.add_argument("directory")
    repair_p.add_argument("--discard-damaged", action="store_true",
                          help="do not keep the original of a rebuilt file as <name>.damaged")
    info_p = bag_sub.add_parser("info", help="topics, types and counts of a bag")
    info_p.add_argument("directory")
    args = parser.parse_args(argv)
    if args.command == "bag":
        return bag_command(args)
    if getattr(args, "func", None) is not None:
        return args.func(args)
    print(f"quadmanip {args.command}: not implemented yet", file=sys.stderr)
    return 2


def bag_command(args: argparse.Namespace) -> int:
    from .bagfile import BagError, BagReader, repair

    try:
        if args.bag_command == "repair":
            report = repair(args.directory, keep_damaged=not args.discard_damaged)
            for problem in report.problems:
                print(f"rebuilt {problem}")
            for topic, count in report.topic_counts.items():
                print(f"{count:>10}  {topic}")
            print(f"{report.message_count:>10}  messages; metadata.yaml written")
            return 0
        with BagReader(args.directory) as reader:
            seconds = reader.duration_ns / 1e9
            print(f"bag {reader.directory}: {reader.message_count} messages, {seconds:.3f} s")
            for name, topic in reader.topics.items():
                print(f"{topic.message_count:>10}  {name}  [{topic.type_name}]")
        return 0
    except BagError as exc:
        print(f"quadmanip bag {args.bag_command}: {exc}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
