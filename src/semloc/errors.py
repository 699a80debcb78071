"""The base of every error semloc raises for bad input (a file, a field, a model).

The CLI prints these as one clear line and exits non-zero instead of showing a traceback; any other
exception is a bug and keeps its traceback.
"""


class SemlocError(Exception):
    """Bad input or an unusable resource; the message names the file or field."""


class MissingEntryError(SemlocError, KeyError):
    """A name (image, pair) is not in the file that should hold it; the message names the file."""

    def __str__(self) -> str:  # KeyError quotes its message; show it plainly
        return str(self.args[0]) if self.args else ""


class Interrupted(BaseException):
    """SIGTERM (or SIGINT) reached a semloc command: it stops like a KeyboardInterrupt (finished
    work is kept, files being written are dropped) and the CLI exits with ``128 + signum``."""

    def __init__(self, signum: int):
        self.signum = signum
        super().__init__(f"interrupted by signal {signum}")
