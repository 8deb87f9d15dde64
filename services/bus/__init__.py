"""The ecopilot bus: zenoh configuration, typed publish/subscribe on the schemas, liveliness,
the embedded router and the launcher/supervisor. The profile parser is
:mod:`services.runtime.profile`, the node scaffold (signals, health, leaving)
:mod:`services.runtime.service`.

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
- ``router``: ``python -m services.bus.router``; ``spawn_router()`` -> ``RouterProcess``.
- ``launcher``: ``Launcher``, ``up()`` (``ecopilot up``) of a profile read by
  :func:`services.runtime.profile.load_launch_profile`.
- ``probe``: a minimal alive + health service.
"""
