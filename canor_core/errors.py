"""The errors canor_core raises for problems a user can fix (bad input, bad files).

Every one is a ``CanorError`` so a caller (the Blender add-on, a batch script) can catch
the whole family and show the message, which names the problem in plain words.
"""


class CanorError(Exception):
    """Base class of every user-facing canor_core error."""


class ConfigError(CanorError, ValueError):
    """A model configuration that cannot describe a network."""


class CheckpointError(CanorError):
    """A checkpoint file that is missing, corrupt, truncated, foreign or mismatched."""


class InputError(CanorError, ValueError):
    """A mesh, point cloud or pose that cannot be rigged or decoded."""
