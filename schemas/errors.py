"""Domain exceptions: the CLI turns these into one clear line on stderr (no traceback)."""


class PickcellError(Exception):
    """A user-facing error: bad input, bad config, a device that cannot be reached."""


class ConfigError(PickcellError):
    """The cell configuration file is missing, malformed or invalid."""


class CameraError(PickcellError):
    """A frame source cannot be opened or read."""


class ImageError(PickcellError):
    """An image file cannot be read or decoded."""


class ArmError(PickcellError):
    """The arm or its controller refused, failed or cannot be reached."""


class BusError(PickcellError):
    """The Zenoh session cannot be opened or a key expression is invalid."""
