"""Tuning room: automatic design search of the shared controller over a scenario matrix (``ecopilot tune``)."""
