"""drpose-data: CAMERA-style synthetic scenes rendered headlessly into HDF5 shards.

The shard format itself (name, versions, schema) is defined in drpose/data/format.py.
"""

__version__ = "0.1.0"
