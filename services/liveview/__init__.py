"""Live view: the bus served to Foxglove over its WebSocket protocol (foxglove-sdk), with the
protobuf schemas of the recordings. ``bridge`` is the core (no zenoh), ``node`` the process,
``wsclient`` a minimal protocol client for tests and headless checks."""
