"""stewartctl: the operator's command-line tool.

This release has ``config check``; the daemon commands (status, engage, ...) arrive with the
daemon.
"""

from __future__ import annotations

import argparse
import json
import sys

from stewartd.errors import ConfigError


def _config_check(args: argparse.Namespace) -> int:
    from stewartd.config import load_rig
    from stewartd.summary import format_summary, rig_summary

    try:
        rig = load_rig(args.file)
    except ConfigError as err:
        if args.json:
            print(json.dumps({"ok": False, "file": err.path,
                              "errors": [{"key": k, "reason": r} for k, r in err.problems]},
                             indent=2))
        else:
            print(f"{err.path}: {len(err.problems)} problem(s)", file=sys.stderr)
            print(str(err), file=sys.stderr)
        return 1
    summary = rig_summary(rig)
    if args.json:
        print(json.dumps({"ok": True, "file": args.file, "summary": summary}, indent=2))
    else:
        print(format_summary(summary, args.file))
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="stewartctl", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    config = sub.add_parser("config", help="rig configuration files")
    config_sub = config.add_subparsers(dest="config_command", required=True, metavar="ACTION")
    check = config_sub.add_parser("check", help="validate a rig file and print its summary")
    check.add_argument("file", help="rig configuration (TOML)")
    check.add_argument("--json", action="store_true", help="machine-readable output")
    check.set_defaults(func=_config_check)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return args.func(args)


if __name__ == "__main__":
    sys.exit(main())
