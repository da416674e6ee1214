"""Exceptions that carry a message meant for the user.

Library code raises these; only the CLI (:mod:`fovden.cli`) turns them into one line on
standard error and a non-zero exit status. A message says what is wrong, where (file,
channel, frame) and, where it helps, what to do.
"""


class FovdenError(Exception):
    """Base class of every error whose message is meant for a user (exit status 2)."""


class SequenceError(FovdenError):
    """A sequence on disk does not follow ``docs/sequence-format.md`` (names file/frame/channel)."""


class CheckpointError(FovdenError):
    """A weights file cannot be loaded into this version of the network."""


class RenderError(FovdenError):
    """A scene cannot be built or rendered."""
