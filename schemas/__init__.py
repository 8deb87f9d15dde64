"""ecopilot message schemas (proto3, package ``ecopilot.v1``).

The ``*.proto`` files are the source of truth; the generated ``*_pb2.py`` next to them are
committed and imported as ``schemas.<name>_pb2``. See ``schemas/README.md`` for the key table.
"""
