"""Exceptions raised by trackon, with the command line's messages."""


class TrackonError(Exception):
    """Base class of every error trackon raises."""


class InputError(TrackonError, ValueError):
    """Bad input: an argument, an array (dtype, shape, size change
    mid-stream, non-finite query) or a malformed file's contents."""


class FileError(TrackonError, OSError):
    """A file or directory that cannot be opened, read or written."""
