"""``ecopilot bench``: every speed and dependability figure, measured on the machine at hand."""
