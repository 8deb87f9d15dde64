"""labsim: a simulator stand-in that really drives, on the UDP path (see README.md)."""
