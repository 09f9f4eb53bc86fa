"""The exception family of :mod:`peng_geo`, every class in one place. Every message says what is wrong and, where it
can, how to fix it.

``solvers`` and ``matchers`` sit below ``peng_geo`` and cannot import it; their own errors
(``solvers.SolverInputError``, ``matchers.MatcherError``, ``matchers.MatcherUnavailable``) are re-exported here so that
a user has one place to look.

None of these classes derives from :class:`ValueError` (or any other built-in error but :class:`Exception`): a handler
for our errors catches exactly our errors, and a ``ValueError`` from numpy, scipy or OpenCV stays what it is, a bug
to see, not a failed query. :data:`EXPECTED_ERRORS` is the one tuple of "expected failure" classes: the CLI turns them
into one line and exit 2, the pipeline into a failed result with a reason; anything else is unexpected (a bug).
"""
import os
from pathlib import Path

from matchers.errors import MatcherError, MatcherUnavailable
from solvers.errors import SolverInputError


class PengGeoError(Exception):
    """Base class of every error raised by peng_geo itself.

    ``hint`` (how to fix it, in terms of the Python API) is appended to the message; ``cli_hint`` replaces it when
    the error reaches the ``peng-geo`` command line, so a message names ``on_bad_image='skip'`` to a Python caller and
    ``--strict`` to a shell user. :meth:`cli_message` is what the CLI prints.
    """

    def __init__(self, message: str = "", *, hint: str | None = None, cli_hint: str | None = None) -> None:
        self.message, self.hint, self.cli_hint = message, hint, cli_hint
        super().__init__(_join(message, hint))

    def cli_message(self) -> str:
        """The message as a command-line user should read it (the CLI hint, or the API hint when there is none)."""
        return _join(self.message, self.cli_hint or self.hint) if self.message else str(self)


def _join(message: str, hint: str | None) -> str:
    return f"{message}; {hint}" if hint else message


class UsageError(PengGeoError):
    """A bad argument value or path, named as the caller knows it: the parameter (``argument``) in API use, the
    command-line flag (``flag``) in CLI use. ``message`` may use ``{name}`` where that name belongs::

        raise UsageError("{name} must be >= 0, got -1", argument="seed", flag="--seed")
        # str(exc) == "seed must be >= 0, got -1";  exc.cli_message() == "--seed must be >= 0, got -1"
    """

    def __init__(self, message: str, *, argument: str | None = None, flag: str | None = None,
                 hint: str | None = None, cli_hint: str | None = None) -> None:
        self.argument, self.flag, self.template = argument, flag, message
        super().__init__(message.replace("{name}", argument or flag or "argument"), hint=hint, cli_hint=cli_hint)

    def cli_message(self) -> str:
        text = self.template.replace("{name}", self.flag or self.argument or "argument")
        return _join(text, self.cli_hint or self.hint)


class GeoError(PengGeoError):
    """Invalid geographic input: NaN or out-of-range latitude/longitude, points far outside a local frame."""


class GraphError(PengGeoError):
    """A city graph cannot be built or queried: empty graph, unknown node, no edge where one is needed."""


class GraphFormatError(GraphError):
    """An input file (nodes.txt, links.txt, OSM XML, graph JSON) is malformed. The message names file and line."""


class ImageError(PengGeoError):
    """An image is missing, corrupt, or has an unsupported layout. The message names the file."""


class SynthError(PengGeoError):
    """The synthetic city cannot be generated or loaded: bad preset or options, an output folder holding another
    city."""


class OutsidePathError(PengGeoError):
    """An input file (graph.json, a manifest, a positions file, a training CSV) names a path outside its own folder
    (an absolute path elsewhere, or ``..`` climbing out) and outside paths are not allowed."""


class LockedError(PengGeoError):
    """The folder is being written by another live peng-geo process (``folder``; ``pid`` of the holder, or None)."""

    def __init__(self, message: str, *, folder: Path, pid: int | None, **kwargs) -> None:
        self.folder, self.pid = folder, pid
        super().__init__(message, **kwargs)


class SchedulerError(PengGeoError):
    """A dask scheduler address is malformed, unreachable, silent, or not a dask scheduler at all."""


class ConfigError(PengGeoError):
    """A pipeline option has a bad value; the message names it."""


class QueryError(PengGeoError):
    """A query is malformed (NaN heading, negative sigma, an image that is not an image)."""


class ReferenceStoreError(PengGeoError):
    """The reference store cannot be built or read: a bad option, a store made for another graph, a corrupt entry."""


class RetrievalError(PengGeoError):
    """A stage-1 back end is unknown, misconfigured, or cannot score this query (e.g. ``gnss`` without a fix)."""


class CrossViewError(PengGeoError):
    """A cross-view model, checkpoint or data set is missing, malformed or does not match what was asked for."""


class RefineError(PengGeoError):
    """The refinement cannot run: a bad option, a city without what it needs, a corrupt cache file."""


#: The expected failures: bad input, a bad option, a missing dependency, a folder another process writes. The CLI
#: prints them as one line (exit 2) and the pipeline returns them as a failed result; any other exception is a bug.
EXPECTED_ERRORS: tuple[type[Exception], ...] = (PengGeoError, SolverInputError, MatcherError, MatcherUnavailable)

STRICT_ENV = "PENG_GEO_STRICT"
"""The environment variable that makes a bug raise instead of becoming a failed result (``1``; ``0`` or unset: not):
every :class:`~peng_geo.pipeline.PEnG` built without ``strict=`` and every precompute task follow it. How the test
suite makes every pipeline and precompute raise a bug, and how a user debugging ``peng-geo evaluate``, ``localise`` or
``precompute`` gets the bug as an internal error with its traceback instead of a failed result."""


def strict_from_env() -> bool:
    """Whether :data:`STRICT_ENV` asks for strict handling of unexpected exceptions."""
    return os.environ.get(STRICT_ENV, "").strip().lower() not in ("", "0", "false", "no", "off")


__all__ = ["PengGeoError", "UsageError", "GeoError", "GraphError", "GraphFormatError", "ImageError", "SynthError",
           "OutsidePathError", "LockedError", "SchedulerError", "ConfigError", "QueryError", "ReferenceStoreError",
           "RetrievalError", "CrossViewError", "RefineError", "SolverInputError", "MatcherError",
           "MatcherUnavailable", "EXPECTED_ERRORS"]
