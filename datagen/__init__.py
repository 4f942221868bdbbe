"""drpose-data: CAMERA-style synthetic scenes rendered headlessly into HDF5 shards."""
from drpose.data.format import FORMAT_VERSION  # noqa: F401  (the format's facts live in drpose.data.format)

__version__ = "0.1.0"
