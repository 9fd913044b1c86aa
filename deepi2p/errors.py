"""The project's error types, and reading an error's own message.

Each is raised with one line that names the setting or the file; the command
line finds it by its type in the chain of the error that reached it
(:func:`user_error`), prints it and exits 2 (:mod:`deepi2p.cli`).
"""

from __future__ import annotations


class UserError(Exception):
    """Bad input from the user: printed as one line, exit status 2."""


class SettingError(UserError, ValueError):
    """A value a component's constructor rejects, named in ``message``; with
    the component ``owner``'s class before it (``Preprocessing: num_points
    must be positive, not 0``)."""

    def __init__(self, message: str, owner: object = None) -> None:
        super().__init__(message if owner is None else f"{type(owner).__name__}: {message}")


class WeightsUnavailableError(RuntimeError):
    """ImageNet weights that are neither in the torch hub cache nor downloadable
    (an offline machine); the message says where to put the file."""


class DatasetError(ValueError):
    """A dataset file is missing, truncated or malformed; the message names the file."""


def error_message(error: BaseException) -> str:
    """``error``'s own message. An error raised in a DataLoader worker reaches the
    main process with torch's "Caught ... in DataLoader worker process N" and the
    worker's traceback in its text; this keeps only the original message (the
    line that names the file)."""
    text = str(error)
    if "Original Traceback" not in text:
        return text
    name = type(error).__name__
    for marker in (f"{type(error).__module__}.{name}: ", f"{name}: "):
        at = text.rfind(marker)
        if at >= 0:
            return text[at + len(marker) :].strip()
    return text.strip().splitlines()[-1]


def find_cause(error: BaseException, kinds: tuple[type[BaseException], ...]) -> BaseException | None:
    """The first exception of ``kinds`` in ``error``'s chain (itself, then its
    ``__cause__`` / ``__context__``), or None. jsonargparse reports a component
    whose constructor raised as "Does not validate against any of the Union
    subtypes" with the whole config namespace; the constructor's own error is
    in the chain."""
    seen = set()
    while error is not None and id(error) not in seen:
        if isinstance(error, kinds):
            return error
        seen.add(id(error))
        error = error.__cause__ or error.__context__
    return None


def user_error(error: BaseException) -> str | None:
    """One line for an error the user's input caused: a data or set-up
    problem named with its file, or a value a component rejected (a
    :class:`SettingError`), also when jsonargparse or a DataLoader worker
    wrapped it; None for anything else (a bug, whose traceback is shown)."""
    cause = find_cause(error, (DatasetError, FileNotFoundError, FileExistsError, WeightsUnavailableError, UserError))
    return error_message(cause) if cause is not None else None
