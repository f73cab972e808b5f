"""The `quadmanip` command line (everything after the environment bootstrap of ./quadmanip)."""
from __future__ import annotations

import argparse
import sys


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="quadmanip")
    sub = parser.add_subparsers(dest="command", required=True)
    from . import run_cmd
    run_cmd.add_parser(sub)
    from . import bench
    bench.add_parser(sub)
    from . import rtstudy
    rtstudy.add_parser(sub)
    bag = sub.add_parser("bag", help="bag tools")
    bag_sub = bag.add_subparsers(dest="bag_command", required=True)
    repair_p = bag_sub.add_parser("repair", help="rebuild metadata.yaml from the .mcap files "
                                  "(and rebuild a cut-off .mcap), e.g. after the recorder was killed")
    repair_p.add_argument("directory")
    repair_p.add_argument("--discard-damaged", action="store_true",
                          help="do not keep the original of a rebuilt file as <name>.damaged")
    info_p = bag_sub.add_parser("info", help="topics, types and counts of a bag")
    info_p.add_argument("directory")
    add_report_parser(sub)
    add_export_parser(sub)
    from .replay import add_replay_parser  # dispatched through args.func
    add_replay_parser(sub)
    from .replay import add_compare_parser  # dispatched through args.func
    add_compare_parser(sub)
    args = parser.parse_args(argv)
    import signal
    # SIGTERM as SIGINT: an exception, so that every finally clause runs and a command that started
    # node processes (bench, the runner under it) stops them instead of leaving them orphaned.
    # `run` installs its own handlers for its duration.
    previous = signal.signal(signal.SIGTERM, run_cmd.raise_on_sigterm)
    try:
        return _dispatch(args)
    except KeyboardInterrupt as exc:
        term = isinstance(exc, run_cmd.Terminated)
        print(f"\nquadmanip {args.command}: interrupted by {'SIGTERM' if term else 'SIGINT'}; "
              "the processes it started were stopped", file=sys.stderr)
        return 143 if term else 130
    finally:
        signal.signal(signal.SIGTERM, previous)


def _dispatch(args: argparse.Namespace) -> int:
    if args.command == "bag":
        return bag_command(args)
    if args.command == "report":
        return report_command(args)
    if args.command == "export":
        return export_command(args)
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


def _fail(command: str, exc: BaseException) -> int:
    """One line on stderr, exit status 2."""
    print(f"quadmanip {command}: {exc}", file=sys.stderr)
    return 2


def add_report_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("report", help="write the report of a recorded bag (metrics, summary, figures)",
                       description="Write BAG/report/ (or --out): metrics.json, summary.md with the "
                       "paper's numbers beside ours, and the PNG figures (docs/report.md).")
    p.add_argument("bag", metavar="BAG", help="the bag directory (rosbag2, MCAP storage)")
    p.add_argument("--out", metavar="DIR", help="output directory (default: BAG/report)")


def report_command(args: argparse.Namespace) -> int:
    from .bagfile import BagError
    from .report import write_report

    try:
        metrics = write_report(args.bag, args.out)
    except (BagError, OSError) as exc:
        return _fail("report", exc)
    out = args.out or f"{args.bag.rstrip('/')}/report"
    verdict = metrics["verdict"]
    print(f"report written to {out}: contact-wrench bounds {verdict['contact_wrench_bounds']}, "
          f"tracking recovered after the step: {verdict['tracking_recovered']}")
    return 0


def add_export_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("export", help="export bag topics to CSV or Parquet",
                       description="One file per topic; array fields flattened to columns "
                       "(chi_e_0..5), header.stamp as t [s].")
    p.add_argument("bag", metavar="BAG", help="the bag directory")
    p.add_argument("--format", required=True, choices=("csv", "parquet"), help="output format")
    p.add_argument("topics", metavar="TOPIC", nargs="+", help="topics to export, e.g. /quadmanip/sim/measurement")
    p.add_argument("--out", metavar="DIR", help="output directory (default: BAG/export)")


def export_command(args: argparse.Namespace) -> int:
    from .bagfile import BagError
    from .export import export

    try:
        paths = export(args.bag, args.format, args.topics, args.out)
    except (BagError, OSError) as exc:
        return _fail("export", exc)
    for path in paths:
        print(path)
    return 0


if __name__ == "__main__":
    sys.exit(main())
