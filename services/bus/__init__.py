"""The ecopilot bus: zenoh configuration, typed publish/subscribe on the schemas, liveliness,
the embedded router and the launcher/supervisor.

``services.bus.keys`` (key expressions) imports no zenoh; the rest of the package does.
"""
