"""positioner: software around the Hall-effect-sensing 6-DOF maglev positioner of Yu & Kim
(2010): simulation, decoding, control, a Zenoh pipeline and MCAP recordings."""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("positioner")
except PackageNotFoundError:  # running from a source tree that is not installed
    __version__ = "0.0.0+unknown"
