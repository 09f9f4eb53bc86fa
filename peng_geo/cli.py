"""The ``peng-geo`` command line. Each sub-command lives in ``peng_geo/commands/<name>.py`` and exposes
``register(subparsers)``; this module only wires them together and turns failures into clear exits.

Failure contract (every command gets it without doing anything; :func:`run` implements it):

* **Expected failures print one line on stderr and exit with code 2**: ``peng-geo: error: <message>``. They are
  argparse usage errors (bad or missing options, values failing a ``type=``), any ``peng_geo.errors.PengGeoError``
  (printed with :meth:`~peng_geo.errors.PengGeoError.cli_message`, so a CLI hint replaces an API hint), the
  ``solvers`` / ``matchers`` input errors (together :data:`peng_geo.errors.EXPECTED_ERRORS`), and ``OSError``\\s that
  name a file (permission denied, disk full...). None of them is a ``ValueError``, so a ``ValueError`` (numpy's,
  scipy's) is what it is, a bug: exit 1.
* **Unexpected exceptions** (bugs) print one line, ``peng-geo: internal error: <Type>: <message>``, plus the path of
  a file holding the full traceback, and exit with code 1. ``--debug`` (accepted after any sub-command too) or
  ``PENG_GEO_DEBUG=1`` prints the traceback of any failure instead. Ctrl-C exits 130 with one line.
* **A closed output pipe** (``peng-geo ... | head -1``) is not a failure: the command stops quietly, with nothing on
  stderr, and exits 141 (128 + SIGPIPE, what a Unix tool killed by SIGPIPE reports, so ``set -o pipefail`` scripts
  can tell the output was cut short; a plain pipeline's status is ``head``'s own). (``--help`` to a closed pipe
  exits 0: argparse itself ignores the error.) A BrokenPipeError from any other pipe stays an internal error.
* **Completed with failures**: exit code 3 (``EXIT_PARTIAL``) when a command finished and wrote everything that
  succeeded but some of its tasks failed (``precompute``: nodes or edges whose task failed, listed in report.json and
  retried by a rerun).

Exit codes: 0 success, 1 internal error (a bug), 2 expected failure (usage, input, another process writing the same
output: the lock of :mod:`peng_geo.locks`), 3 completed with failures, 130 interrupted, 141 output pipe closed.

How a command module should report problems:

* Validate arguments **before doing work** (so a failure leaves no partial output) with :mod:`peng_geo.cliutil`:
  ``output_file(args.out, "--out", suffixes={".json"})``, ``output_folder(args.out, "--out")``,
  ``input_file(path, "--graph")``, ``input_folder(path, "--images")``; and argparse types
  ``type=int_type(minimum=0)``, ``type=float_type(minimum=0, exclusive=True)``.
* Raise ``UsageError("{name} must be ..., got ...", argument="seed", flag="--seed")`` for other bad values: the
  message names ``seed`` in API use and ``--seed`` in CLI use.
* A library error whose fix reads differently on the command line takes ``hint=`` (API) and ``cli_hint=`` (CLI):
  ``GraphFormatError("x.jpg: no GPS", hint="pass on_bad_image='skip'", cli_hint="leave out --strict")``.
* A command that writes a folder other processes could write too takes its lock first, after validating:
  ``with peng_geo.locks.exclusive_lock(out, "the evaluation output", flag="--out"):`` (a second writer gets one
  line naming the folder and the holder's pid). One that finished with some tasks failed returns ``EXIT_PARTIAL``.
* Never ``raise SystemExit("message")`` (exit code 1, no prefix) or print tracebacks; ``--debug`` is reserved.
"""
from __future__ import annotations

import argparse
import importlib
import os
import select
import sys
import tempfile
import traceback
from collections.abc import Callable

from peng_geo import __version__
from peng_geo.cliutil import EXIT_BROKEN_PIPE, EXIT_INTERNAL, EXIT_INTERRUPTED, EXIT_PARTIAL, EXIT_USAGE
from peng_geo.errors import EXPECTED_ERRORS, PengGeoError

# Sub-command modules, in the order ``peng-geo --help`` lists them.
COMMANDS = ("demo", "precompute", "localise", "evaluate", "refine", "graph", "synth", "train_crossview")


class CliParser(argparse.ArgumentParser):
    """An ArgumentParser whose usage errors are one line (``prog: error: ...; see prog --help``, exit 2) and which
    accepts ``--debug`` at every level. Sub-parsers made with ``subparsers.add_parser`` are of this class too."""

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self.add_argument("--debug", action="store_true", default=argparse.SUPPRESS,
                          help="on failure, print the full Python traceback")

    def error(self, message: str) -> None:  # type: ignore[override]
        self.exit(EXIT_USAGE, f"{self.prog}: error: {_one_line(message)}; see `{self.prog} --help`\n")


def build_parser() -> argparse.ArgumentParser:
    parser = CliParser(prog="peng-geo", description="Pose-Enhanced Geo-Localisation: city graphs, "
                       "synthetic cities, matching and pose estimation.")
    parser.add_argument("--version", action="version", version=f"peng-geo {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name in COMMANDS:
        importlib.import_module(f"peng_geo.commands.{name}").register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    try:
        try:
            args = build_parser().parse_args(argv)
        except SystemExit:
            sys.stdout.flush()     # --help's text: a closed pipe must surface here, not at interpreter exit
            raise
    except BrokenPipeError:
        return _broken_pipe()
    debug = bool(getattr(args, "debug", False)) or os.environ.get("PENG_GEO_DEBUG", "") not in ("", "0")
    return run(args.func, args, debug=debug)


def run(func: Callable[[argparse.Namespace], int | None], args: argparse.Namespace, *, debug: bool = False) -> int:
    """Call one command under the failure contract of this module's docstring; returns the exit code."""
    try:
        code = int(func(args) or 0)
        sys.stdout.flush()         # buffered output to a closed pipe fails here, inside the contract
        return code
    except BrokenPipeError as exc:  # before OSError: the reader of stdout left (| head), nothing went wrong...
        if not _stdout_closed():    # ...unless the pipe was another one (a worker's, a socket): a real failure
            return _internal_failure(exc, debug)
        return _broken_pipe()
    except KeyboardInterrupt:
        print("peng-geo: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
    except EXPECTED_ERRORS as exc:
        return _expected_failure(exc, exc.cli_message() if isinstance(exc, PengGeoError) else str(exc), debug)
    except OSError as exc:
        if exc.filename is None:
            return _internal_failure(exc, debug)
        return _expected_failure(exc, _os_error_text(exc), debug)
    except Exception as exc:  # a bug: keep the traceback, show one line
        return _internal_failure(exc, debug)


def _stdout_closed() -> bool:
    """True when stdout is a pipe or socket whose reader has gone (poll reports an error on it)."""
    try:
        fd = sys.stdout.fileno()
    except (OSError, ValueError, AttributeError):   # stdout replaced by an object without a descriptor: not it
        return False
    if not hasattr(select, "poll"):                  # no poll (Windows): assume the closed pipe was stdout
        return True
    poller = select.poll()
    poller.register(fd, select.POLLOUT)
    return any(ev & (select.POLLERR | select.POLLHUP) for _, ev in poller.poll(0))


def _broken_pipe() -> int:
    """The reader of stdout went away. Point stdout at /dev/null so that the interpreter's final flush of what is
    still buffered cannot raise again ("Exception ignored ... BrokenPipeError", exit 120), as the Python docs advise
    (library/signal, "Note on SIGPIPE"); nothing is printed: the user closed the pipe on purpose."""
    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        os.close(devnull)
    except (OSError, ValueError):   # stdout without a file descriptor (replaced by a test harness): nothing to do
        pass
    return EXIT_BROKEN_PIPE


def _expected_failure(exc: BaseException, text: str, debug: bool) -> int:
    if debug:
        traceback.print_exception(exc, file=sys.stderr)
    print(f"peng-geo: error: {_one_line(text)}", file=sys.stderr)
    return EXIT_USAGE


def _internal_failure(exc: BaseException, debug: bool) -> int:
    summary = _one_line(f"{type(exc).__name__}: {exc}")
    if debug:
        traceback.print_exception(exc, file=sys.stderr)
        print(f"peng-geo: internal error: {summary}", file=sys.stderr)
        return EXIT_INTERNAL
    where = _save_traceback(exc)
    print(f"peng-geo: internal error: {summary} (a bug: please report it; full traceback in {where}, or rerun "
          "with --debug)", file=sys.stderr)
    return EXIT_INTERNAL


def _os_error_text(exc: OSError) -> str:
    names = " -> ".join(str(n) for n in (exc.filename, exc.filename2) if n is not None)
    return f"{names}: {exc.strerror or exc}"


def _save_traceback(exc: BaseException) -> str:
    """Write the traceback to a new file under ``$PENG_GEO_TRACEBACK_DIR`` (default: the temp folder)."""
    text = "".join(traceback.format_exception(exc))
    try:
        folder = os.environ.get("PENG_GEO_TRACEBACK_DIR") or tempfile.gettempdir()
        fd, path = tempfile.mkstemp(prefix="peng-geo-traceback-", suffix=".txt", dir=folder)
        with os.fdopen(fd, "w", encoding="utf-8") as fh:
            fh.write(f"peng-geo {__version__}\n{' '.join(sys.argv)}\n{text}")
        return path
    except OSError:
        return "nowhere (the temp folder is not writable)"


def _one_line(text: str) -> str:
    return " ".join(str(text).split())


if __name__ == "__main__":
    sys.exit(main())
