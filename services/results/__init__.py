"""Result JSON under ``docs/results/`` and the README blocks generated from it (``ecopilot results``)."""
