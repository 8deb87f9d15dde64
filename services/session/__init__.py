"""Participant sessions: experiment plans and counterbalancing (pure), ``ecopilot plan`` / ``ecopilot session``."""
