"""The `tableside` command. Sub-commands live in `backend.commands.<subsystem>`."""
from __future__ import annotations

import os

# One BLAS thread per process, set before numpy loads OpenBLAS: every matrix here is small (digit
# templates, 3x3 to 9x9 filters), and a thread pool per product on a shared 2-core robot computer
# made the digit reader ~30x slower (31 ms instead of 1 ms a sign, measured with the pipelines,
# the web server and OpenCV competing for the cores). The parallelism is across robots and
# devices, in threads. A value the user exported still wins.
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse
import importlib
import importlib.util
import logging
import sys

from backend.commands import CliError

# One module per subsystem; each defines register(subparsers).
COMMAND_MODULES = [
    "backend.commands.service",   # serve, migrate, user, backup
    "backend.commands.vision",    # sign, sheet, detect, locate, disparity, calibrate
    "backend.commands.devices",   # tag-write, record
    "backend.commands.engine",    # replay, evaluate, simulate
]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="tableside", description=__doc__)
    parser.add_argument("-v", "--verbose", action="store_true", help="log debug messages")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    for name in COMMAND_MODULES:
        if importlib.util.find_spec(name) is None:
            continue  # a subsystem not built yet; its commands simply do not exist
        importlib.import_module(name).register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.INFO,
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
        stream=sys.stderr,
    )
    try:
        return int(args.func(args) or 0)
    except CliError as exc:
        print(f"tableside {args.command}: error: {exc}", file=sys.stderr)
        return exc.code
    except OSError as exc:
        # A path the user gave is a directory, not writable, on a full disk...: one line they
        # can act on, not a traceback (which -v still shows).
        logging.getLogger("tableside").debug("%s failed", args.command, exc_info=True)
        where = f": {exc.filename}" if getattr(exc, "filename", None) else ""
        print(f"tableside {args.command}: error: {exc.strerror or exc}{where}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
