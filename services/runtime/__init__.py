"""Runtime room: the processes of the platform. ``profile`` (the one profile parser: launcher
tables and ``[run]``), ``service`` (the one node scaffold), ``router`` (``python -m
services.runtime.router``, ``spawn_router()``), ``launcher`` (``Launcher``, ``ecopilot up``),
``probe`` (a minimal alive + health service), ``harness`` (runs built from ``deploy/sim.toml``).
What runs the whole platform sits above the nodes: ``services.demo`` (``ecopilot demo``) and
``services.bench.loop`` (the loop benchmarks)."""
