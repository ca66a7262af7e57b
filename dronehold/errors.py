"""The project's error types. Every module raises one of these for bad input, so a
caller can catch `DroneholdError` and report a clear message instead of a traceback."""


class DroneholdError(Exception):
    """Base of every error dronehold raises on purpose."""


class ConfigError(DroneholdError):
    """A configuration file is unreadable or holds a bad key or value."""


class MessageError(DroneholdError):
    """Bytes that do not decode into a valid message of the schema."""


class ProtocolError(DroneholdError):
    """Bytes from (or for) the drone that break the AR.Drone 2 protocol."""
