"""drpose-data: CAMERA-style synthetic scenes rendered headlessly into HDF5 shards."""
__version__ = "0.1.0"
FORMAT_VERSION = 1
