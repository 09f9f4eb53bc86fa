"""The exception family of :mod:`peng_geo`. Every message says what is wrong and, where it can, how to fix it.

``solvers`` and ``matchers`` sit below ``peng_geo`` and cannot import it; their own errors
(``solvers.SolverInputError``, ``matchers.MatcherError``, ``matchers.MatcherUnavailable``) are re-exported here so that
a user has one place to look.
"""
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


class UsageError(PengGeoError, ValueError):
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


class GeoError(PengGeoError, ValueError):
    """Invalid geographic input: NaN or out-of-range latitude/longitude, points far outside a local frame."""


class GraphError(PengGeoError, ValueError):
    """A city graph cannot be built or queried: empty graph, unknown node, no edge where one is needed."""


class GraphFormatError(GraphError):
    """An input file (nodes.txt, links.txt, OSM XML, graph JSON) is malformed. The message names file and line."""


class ImageError(PengGeoError, ValueError):
    """An image is missing, corrupt, or has an unsupported layout. The message names the file."""


class SynthError(PengGeoError, ValueError):
    """The synthetic city cannot be generated or loaded: bad preset or options, an output folder holding another city."""


__all__ = ["SynthError", "UsageError", "PengGeoError", "GeoError", "GraphError", "GraphFormatError", "ImageError",
           "SolverInputError", "MatcherError", "MatcherUnavailable"]
