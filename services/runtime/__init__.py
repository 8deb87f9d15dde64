"""Runtime room: the processes of the platform. ``profile`` (the one profile parser: launcher
tables and ``[run]``), ``service`` (the one node scaffold), ``router`` (``python -m
services.runtime.router``, ``spawn_router()``), ``launcher`` (``Launcher``, ``ecopilot up``),
``probe`` (a minimal alive + health service), ``harness`` (runs built from ``deploy/sim.toml``),
``demo`` (``ecopilot demo``) and the loop benchmarks."""
