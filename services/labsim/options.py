"""The options of labsim (``ecopilot labsim``, ``python -m services.labsim``), apart from the
simulator so that building the ``ecopilot`` command line imports no numerical code (the labsim
core pulls in scipy and python-control: 2.6 s on every ``ecopilot`` call before)."""

from __future__ import annotations

import argparse


def add_arguments(p: argparse.ArgumentParser) -> None:
    """Add labsim's options to the parser ``p`` (rates in Hz, times in s, torques in N m)."""
    p.add_argument("--adapter", required=True, help="host:port of the ecopilot UDP adapter")
    p.add_argument("--listen", default="127.0.0.1:0", help="host:port to bind (default any free port)")
    p.add_argument("--map", default="deploy/udp_channels.toml", help="channel map (the adapter's)")
    p.add_argument("--track", default="circuit", help="built-in track name or CSV file")
    p.add_argument("--speed", type=float, default=18.0, help="speed [m/s]")
    p.add_argument("--rate", type=float, default=1000.0, help="simulator steps per second, 100 to 1000")
    p.add_argument("--participant", default=None, help="participant TOML (deploy/participants/P01.toml)")
    p.add_argument("--delay", default="exact", choices=("exact", "pade"), help="driver visual delay form")
    p.add_argument("--duration", type=float, default=0.0, help="simulated seconds to run (0: until stopped)")
    p.add_argument("--torque-timeout", type=float, default=0.05,
                   help="no torque datagram for this long [s]: apply 0 (default 0.05)")
    p.add_argument("--max-torque", type=float, default=5.0, help="simulator's bound on the applied torque [N m]")
    p.add_argument("--reset-after", type=float, default=0.0, help="restart the lap every S simulated seconds")
    p.add_argument("--log", default=None,
                   help="CSV log, one row per step: seq, t_sim [s], t_mono (step end, monotonic) [s], "
                        "assist_torque (applied, after watchdog and bound) [N m], assist_received (last "
                        "received) [N m], rx_age (since it arrived; -1: none yet) [s], driver_torque [N m], "
                        "y_cg [m], curvature [1/m], s [m], late (1: sent more than half a period after its deadline)")
    p.add_argument("--summary", default=None, help="write the final summary JSON here")
    p.add_argument("--status-every", type=float, default=10.0,
                   help="print a status line every S wall seconds (0: never)")
