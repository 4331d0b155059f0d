"""stewartd: the control daemon.

This release validates a rig and prints its summary (``--check``); the control loop, the safety
supervisor and the command socket arrive with the daemon issue. Without ``--check`` it says so
and exits with status 2 rather than pretend to run.
"""

from __future__ import annotations

import argparse
import sys

from stewartd.errors import ConfigError


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="stewartd", description="Stewart-platform control daemon")
    parser.add_argument("--config", required=True, help="rig configuration (TOML)")
    parser.add_argument("--backend", default="sil", help="HAL backend (default: sil)")
    parser.add_argument("--check", action="store_true",
                        help="validate the configuration, print the rig summary and exit")
    args = parser.parse_args(argv)

    from stewartd.config import load_rig
    from stewartd.summary import format_summary, rig_summary

    try:
        rig = load_rig(args.config)
    except ConfigError as err:
        print(str(err), file=sys.stderr)
        return 1
    print(format_summary(rig_summary(rig), args.config))
    if args.check:
        return 0
    print("stewartd: the control loop is not part of this release yet; only --check runs",
          file=sys.stderr)
    return 2


if __name__ == "__main__":
    sys.exit(main())
