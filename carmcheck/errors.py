"""Typed exceptions and the exit codes every command shares.

Expected failures (a PnP that did not converge, a BB that was not found) are returned as values
in result models. These exceptions are for failures that stop a command: the CLI turns each into
one line on stderr and its exit code.
"""

EXIT_OK = 0
EXIT_FAIL = 1  # a QA verdict is FAIL
EXIT_USAGE = 2  # bad command line
EXIT_ERROR = 3  # input or analysis error


class CarmcheckError(Exception):
    """Base class: a failure the user can act on.

    Parameters
    ----------
    message : str
        What is wrong, in one sentence, without a trailing period.
    hint : str, optional
        What to do about it.
    """

    exit_code = EXIT_ERROR

    def __init__(self, message: str, *, hint: str | None = None) -> None:
        super().__init__(message)
        self.message = message
        self.hint = hint

    def __str__(self) -> str:
        text = self.message
        if self.hint:
            text += f"; {self.hint}"
        return " ".join(text.split())  # always one line


class InputError(CarmcheckError):
    """A file or value handed to carmcheck cannot be used (bad image, bad phantom, bad option)."""


class NotAnImageError(InputError):
    """The file is no image at all (a text file, a sidecar, a DICOMDIR, a DICOM report): a folder
    check lists it as skipped rather than as an image it could not read."""


class AnalysisError(CarmcheckError):
    """The analysis ran but cannot give a trustworthy answer (no phantom found, ambiguous match)."""


class RegistryError(CarmcheckError):
    """The registry database cannot be opened, read or written."""


class UsageError(CarmcheckError):
    """The command line asks for something impossible (exit 2)."""

    exit_code = EXIT_USAGE
