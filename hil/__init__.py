"""``hil``: a hardware-in-the-loop bench for a road spreader's spreading-width actuator."""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("hil")
except PackageNotFoundError:  # a checkout that is not installed
    __version__ = "0+unknown"
