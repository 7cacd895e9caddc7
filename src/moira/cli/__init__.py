"""The ``moira`` command line."""
