"""The command lines (``python -m mfdgeo.cli.<name>``, or the ``mfdgeo-<name>``
console scripts): each parses its options and makes one call into the library."""
