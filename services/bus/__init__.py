"""The ecopilot bus (transport only): zenoh configuration, typed publish/subscribe on the schemas,
liveliness. It imports nothing of the other rooms. The processes built on it (the profile parser,
the node scaffold, the embedded router, the launcher and ``ecopilot up``) are in
:mod:`services.runtime`.

Modules (``keys`` imports no zenoh):

- ``keys``: key expressions, one function per topic (``keys.vehicle_state(rig)``, ...), ``message_type(key)``.
- ``config``: ``open_session(router, mode="peer", listen=None, lease_ms=None, config_file=None)``,
  ``router_config``, ``peer_config``, ``client_config``, ``to_zenoh``.
- ``typed``: ``TypedPublisher(session, key, cls, sender=...)`` (sets the encoding
  ``application/protobuf;ecopilot.v1.<Type>``), ``RawPublisher``, ``TypedSubscriber(session, key, cls,
  callback=None)`` (counts ``wrong_type`` samples, not decoded), ``encoding_name``, ``encoding_of``,
  ``class_of_encoding``, ``decode``, ``non_finite_fields``. Every publisher goes through it.
- ``bench``: ``python -m services.bus.bench``, the cost of the encoding check.
- ``liveliness``: ``declare_alive``, ``AliveMonitor``, ``wait_for_services``, ``wait_matching``, ``BusTimeout``.
"""
