"""The project's own error types: every expected failure raises one of these."""


class AosimError(Exception):
    """Base class of every error aosim raises on purpose."""


class FrameError(AosimError):
    """A frame on the bus is malformed: bad header, wrong size, unknown dtype."""


class ManifestError(AosimError):
    """A compose manifest is invalid; the message names the file, the key and what was expected.

    Parameters
    ----------
    file : str or Path
        The manifest file (kept as ``str``).
    key : str
        The offending key, as a dotted path.
    expected : str
        What the key should have been.
    """

    def __init__(self, file: str, key: str, expected: str):
        self.file, self.key, self.expected = str(file), key, expected
        super().__init__(f"{file}: {key}: {expected}")


class ParamError(AosimError):
    """A stage parameter has the wrong type, range or units.

    ``key`` is the dotted parameter path and ``expected`` what it should have been; the message is
    ``"{key}: {expected}"``. Raise it as ``ParamError(key, expected)``; the one-argument form
    ``ParamError("key: expected ...")`` (a stage's ``validate``) is split once, here, at the first
    ": " (a message without one is all ``key``, with ``expected`` "").

    Parameters
    ----------
    key : str
        The dotted parameter path, or the whole message ``"key: expected ..."`` when ``expected``
        is None.
    expected : str, optional
        What the parameter should have been.
    """

    def __init__(self, key: str, expected: str | None = None):
        if expected is None:
            message = str(key)
            key, _, expected = message.partition(": ")
        else:
            message = f"{key}: {expected}"
        self.key, self.expected = str(key), str(expected)
        super().__init__(message)


class SequenceError(AosimError):
    """A frame was lost, duplicated or arrived out of order in lockstep."""


class BusError(AosimError):
    """The bus could not be opened or a transfer failed."""


class StaleSlotError(AosimError):
    """A zero-copy slot was overwritten before the reader finished with it."""


class ServiceFailed(AosimError):
    """A service raised or died; the message names the service and its error.

    Parameters
    ----------
    message : str
        The error message, naming the service and its error.
    service : str, optional
        The service (None when not known); kept as ``service``.
    """

    def __init__(self, message: str, service: str | None = None):
        self.service = service
        super().__init__(message)
