"""drpose pipeline stages and the ``drpose-pipeline`` command line."""
