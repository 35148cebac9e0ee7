"""Sub-commands of the `tableside` CLI, one module per subsystem.

Each module defines `register(subparsers)` adding its commands; each command's handler
takes the parsed `args` and returns an exit code. Handlers raise `CliError` for a user's
mistake (bad file, bad value): the CLI prints it on stderr and exits non-zero.
"""
import json
import math
import sys


class CliError(Exception):
    """A mistake the user can fix; printed on stderr without a traceback."""

    def __init__(self, message: str, code: int = 2):
        super().__init__(message)
        self.code = code


def _json_safe(obj):
    """NaN and ±Infinity (a figure with nothing to measure) as null: JSON has no token for them."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: _json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_json_safe(v) for v in obj]
    return obj


def emit(obj, as_json: bool, text: str | None = None) -> None:
    """Print a result: JSON with --json, else a short human line (or the JSON)."""
    if as_json or text is None:
        json.dump(_json_safe(obj), sys.stdout, indent=None, separators=(",", ":"), allow_nan=False)
        sys.stdout.write("\n")
    else:
        print(text)
