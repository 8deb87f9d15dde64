"""The ecopilot bus: zenoh configuration, typed publish/subscribe on the schemas, liveliness,
the embedded router and the launcher/supervisor.

Modules (``keys`` and ``profile`` import no zenoh):

- ``keys``: key expressions, one function per topic (``keys.vehicle_state(rig)``, ...), ``message_type(key)``.
- ``config``: ``open_session(router, mode="peer", listen=None, lease_ms=None, config_file=None)``,
  ``router_config``, ``peer_config``, ``client_config``, ``to_zenoh``.
- ``typed``: ``TypedPublisher(session, key, cls, sender=...)`` (sets the encoding
  ``application/protobuf;ecopilot.v1.<Type>``), ``RawPublisher``, ``TypedSubscriber(session, key, cls,
  callback=None)`` (counts ``wrong_type`` samples, not decoded), ``encoding_name``, ``encoding_of``,
  ``class_of_encoding``, ``decode``, ``non_finite_fields``. Every publisher goes through it.
- ``bench``: ``python -m services.bus.bench``, the cost of the encoding check.
- ``liveliness``: ``declare_alive``, ``AliveMonitor``, ``wait_for_services``, ``wait_matching``, ``BusTimeout``.
- ``runtime``: ``stop_event()``, ``leave(code, *closables)``, ``HealthReporter``.
- ``router``: ``python -m services.bus.router``; ``spawn_router()`` -> ``RouterProcess``.
- ``profile`` / ``launcher``: TOML profiles, ``Launcher``, ``up()`` (``ecopilot up``).
- ``probe``: a minimal alive + health service.
"""
