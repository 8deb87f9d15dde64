"""A whole study (``ecopilot study ...``): catalogue of recordings in DuckDB, batch
re-identification, per-participant and per-condition results, personal assistance, a report,
and a virtual study for tests and benchmarks. See ``services/study/README.md``."""
