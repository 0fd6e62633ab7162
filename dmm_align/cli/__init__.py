"""The ``dmm-align`` command line."""
