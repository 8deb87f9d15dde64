"""Embedded zenoh router process.

``python -m services.runtime.router --listen tcp/127.0.0.1:7447 [--connect EP ...] [--rig sim]``

Prints one ready line on stdout once listening, with the locators actually bound (a ``:0`` port
is resolved)::

    ecopilot-router ready zid=<zid> locators=tcp/127.0.0.1:7447[,...]

Stops on SIGTERM/SIGINT. With ``--rig`` it also declares ``ecopilot/<rig>/alive/router``.
"""

from __future__ import annotations

import argparse
import sys

from services.errors import EcopilotError

READY_PREFIX = "ecopilot-router ready"


def parse_ready_line(line: str) -> tuple[str, list[str]] | None:
    """Parse a router ready line into ``(zid, locators)``; None if ``line`` is not one."""
    line = line.strip()
    if not line.startswith(READY_PREFIX):
        return None
    fields = dict(part.split("=", 1) for part in line[len(READY_PREFIX):].split() if "=" in part)
    locs = [x for x in fields.get("locators", "").split(",") if x]
    return fields.get("zid", ""), locs


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m services.runtime.router", description=__doc__.splitlines()[0])
    p.add_argument("--listen", action="append", required=False,
                   help="endpoint to listen on (repeatable), e.g. tcp/127.0.0.1:7447; :0 = any free port")
    p.add_argument("--connect", action="append", default=None, help="another router to bridge to (repeatable)")
    p.add_argument("--config", default=None, help="zenoh json5 file used as the base configuration")
    p.add_argument("--lease-ms", type=int, default=None, help="transport lease [ms]")
    p.add_argument("--rig", default=None, help="declare ecopilot/<rig>/alive/router")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    from . import service as runtime
    from ..bus.config import open_session, router_config, router_locators, to_zenoh
    from ..bus.liveliness import declare_alive

    stop = runtime.stop_event()
    import zenoh

    # zenoh's own warnings and errors (links lost, reconnection failures) to stderr, the router's
    # log file under the launcher (RUST_LOG overrides the level)
    zenoh.init_log_from_env_or("warn")
    try:
        if args.config:
            import zenoh

            from ..bus.config import _endpoints

            cfg: dict = {"mode": "router", "adminspace/enabled": True}
            if args.listen:
                cfg["listen/endpoints"] = _endpoints("listen", args.listen)
            if args.connect:
                cfg["connect/endpoints"] = _endpoints("connect", args.connect)
            if args.lease_ms is not None:
                cfg["transport/link/tx/lease"] = router_config(["tcp/127.0.0.1:0"], lease_ms=args.lease_ms)[
                    "transport/link/tx/lease"]
            session = zenoh.open(to_zenoh(cfg, args.config))
        else:
            session = open_session(args.connect, mode="router", listen=args.listen or ["tcp/127.0.0.1:7447"],
                                   lease_ms=args.lease_ms)
        token = declare_alive(session, args.rig, "router") if args.rig else None
        locs = router_locators(session)
    except EcopilotError as exc:
        print(f"router: error: {exc}", file=sys.stderr, flush=True)
        return 2
    print(f"{READY_PREFIX} zid={session.zid()} locators={','.join(locs)}", flush=True)
    stop.wait()
    runtime.leave(0, *([token] if token else []), session)
    return 0  # not reached


if __name__ == "__main__":
    sys.exit(main())


class RouterProcess:
    """A router started as a child process (tests, demo): ``endpoint`` is where it listens."""

    def __init__(self, proc, zid: str, locators: list[str]) -> None:
        self.proc, self.zid, self.locators = proc, zid, locators
        self.endpoint = next((x for x in locators if "127.0.0.1" in x), locators[0])

    def stop(self, timeout: float = 5.0) -> int:
        """SIGTERM, wait up to ``timeout`` s, then SIGKILL; returns the exit code."""
        import subprocess

        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        if self.proc.stdout:
            self.proc.stdout.close()
        return self.proc.returncode

    def __enter__(self) -> "RouterProcess":
        return self

    def __exit__(self, *exc) -> None:
        self.stop()


def spawn_router(listen: str | list[str] = "tcp/127.0.0.1:0", *, connect: str | list[str] | None = None,
                 rig: str | None = None, lease_ms: int | None = None, timeout: float = 20.0,
                 stderr=None) -> RouterProcess:
    """Start ``python -m services.runtime.router`` and wait for its ready line.

    ``listen`` defaults to a free loopback port chosen by the OS (no fixed port).

    Raises
    ------
    EcopilotError
        If the router exits or prints no ready line within ``timeout`` seconds.
    """
    import subprocess
    import threading

    cmd = [sys.executable, "-m", "services.runtime.router"]
    for ep in [listen] if isinstance(listen, str) else listen:
        cmd += ["--listen", ep]
    for ep in ([connect] if isinstance(connect, str) else connect or []):
        cmd += ["--connect", ep]
    if rig:
        cmd += ["--rig", rig]
    if lease_ms is not None:
        cmd += ["--lease-ms", str(lease_ms)]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=stderr, text=True)
    result: list = []

    def read() -> None:
        assert proc.stdout is not None
        for line in proc.stdout:
            parsed = parse_ready_line(line)
            if parsed:
                result.append(parsed)
                break

    t = threading.Thread(target=read, daemon=True)
    t.start()
    t.join(timeout)
    if not result or not result[0][1]:
        proc.kill()
        proc.wait()
        raise EcopilotError(f"router {' '.join(cmd[3:])} printed no ready line within {timeout:g} s")
    return RouterProcess(proc, result[0][0], result[0][1])
