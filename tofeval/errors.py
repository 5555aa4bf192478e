"""The one error type that the command line turns into a one-line message and exit code 2, and
the exceptions that mean "this file is not a readable archive"."""

from __future__ import annotations

import zipfile
import zlib

#: what reading a corrupt or foreign ``.npz`` archive with ``numpy.load`` can raise: zipfile's
#: own errors, an unknown zip version or compression method (``NotImplementedError``), an
#: "encrypted" member (``RuntimeError``), a corrupt deflate stream (``zlib.error``), a truncated
#: file (``EOFError``), a bad ``.npy`` header (``ValueError``, ``OverflowError``,
#: ``MemoryError``), a missing member (``KeyError``); the readers turn them into an
#: :class:`InputError` that names the file
UNREADABLE_ARCHIVE_ERRORS = (
    OSError, ValueError, EOFError, KeyError, OverflowError, MemoryError, RuntimeError,
    NotImplementedError, zipfile.BadZipFile, zlib.error,
)  # fmt: skip


class InputError(ValueError):
    """Bad user input: a malformed config or file, a wrong shape, NaN, a missing or unknown field.

    ``source`` names the file (or the argument) and ``field`` the key, column or array at fault, so
    that the message alone tells the user what to fix. The message is one line whatever the
    input: control characters (a newline in a TOML key, say) are shown escaped.
    """

    def __init__(self, source: object, field: str | None, message: str) -> None:
        self.source = str(source)
        self.field = field
        self.message = message
        where = self.source if field is None else f"{self.source}: {field}"
        super().__init__(_one_line(f"{where}: {message}"))

    def __reduce__(self):
        """Pickle by the three constructor arguments (``BaseException`` pickles ``args``, the one
        formatted line, which ``__init__`` cannot take): an InputError raised in a process-pool or
        Dask worker reaches the command line as itself, not as a broken pool."""
        return (type(self), (self.source, self.field, self.message), self.__dict__)


class NotConverged(InputError):
    """The input was fine but the computation did not reach its result (a registration that did
    not converge): the command line exits 3, not 2, so that a script can tell the two apart."""


class RunInterrupted(NotConverged):
    """The input was fine but the run could not finish for a reason outside it (the Dask
    scheduler went away mid-sweep): exit 3 like :class:`NotConverged`, and the runner keeps the
    finished tasks for ``--resume`` as after an interruption."""


def _one_line(text: str) -> str:
    """``text`` with every non-printable character as its Python escape (``\\n``, ``\\x1b``)."""
    if text.isprintable():
        return text
    return "".join(ch if ch.isprintable() else repr(ch)[1:-1] for ch in text)
