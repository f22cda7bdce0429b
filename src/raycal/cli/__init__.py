"""The command-line interface: a thin shell over the Python API (one file per command)."""
