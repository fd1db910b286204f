"""One root exception for the package, one subclass per concern.

Messages say what was wrong and what to do about it, so that a command-line user or a
node's log reader never needs a traceback.
"""


class FiducialInsError(Exception):
    """Root of every error this package raises on purpose."""


class ConfigError(FiducialInsError, ValueError):
    """A configuration value (parameter, YAML key) is missing, malformed or out of range."""


class MarkerMapError(ConfigError):
    """The marker map file is malformed."""


class BagError(FiducialInsError):
    """A bag file cannot be read or written."""


class InputRejected(FiducialInsError):
    """A single input sample was rejected; the message is the reason."""
