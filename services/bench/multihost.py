"""The lab of three hosts, run as shipped in ``deploy/lab/`` on network namespaces, with faults.

:func:`run_lab` builds a :class:`~services.bench.netlab.NetLab` (simulator, control and recording
host), starts ``ecopilot up --profile deploy/lab/<host>.toml`` in each host's namespace (from a
per-host directory holding a link to ``deploy/``, as a checkout on that PC would), the simulator
stand-in ``python -m services.labsim`` on the simulator host, an observer (the probe below)
on the recording host, and, once the loop is engaged, one trial: ``ecopilot session`` on the
control host (``[session] recorder``: the recording host's recorder service writes the trial's
file there, with every host's clock offset measured at its START_TRIAL). It then runs the phases:

1. ``clean``: no impairment;
2. ``impaired``: every uplink 5 ms +- 2 ms delay and 1 % loss (:func:`NetLab.impair`);
3. ``control partition``: the control host cut off for 2 s, then healed;
4. ``recording partition``: the recording host cut off for 3 s (``recording_partition_s``), then
   healed: longer than two leases (1 s), so that each host's links to it are lost for certain and
   the recording has holes to state; the run waits, between the phases and before the trial
   ends, until the data of both other hosts is back at the recording host;

ends the trial (``q`` to the session: STOP_TRIAL, confirmed by the recording host once the file
is finished), stops everything and measures from what the processes wrote: labsim's per-step log
(the torque applied at the simulator, monotonic time, which the namespaces share), the trial's
MCAP file (read with mcap's reader; its ``clock_offsets``), the probe's round trips, and the
switch's counters. Used by ``tests/test_multihost.py`` and ``ecopilot bench`` (part
``multihost``).
"""

from __future__ import annotations

import csv
import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

from .netlab import NetLab

RIG = "lab"
PROFILES = {"sim": "simulator", "ctl": "control", "rec": "recording"}
LOOP_KEYS = ("vehicle/state", "driver/input", "assist/command", "assist/applied", "road/preview")
#: the control host is cut once the torque applied at the simulator is at least this [N m]
#: (the assistance's torque on the circuit at 200 Hz is small; above this in its bends)
CUT_TORQUE_NM = 0.15
#: the lab addresses of deploy/lab/ (README)
HOST_ADDR = {"simulator": "10.10.0.10", "control": "10.10.0.20", "recording": "10.10.0.30"}
#: the trial run_lab runs (ecopilot session on the control host, no plan: labels only)
TRIAL = {"participant": "lab01", "condition": "faults", "trial": 1}


# --------------------------------------------------------------------------------------------
# the observer process (runs on a host, prints JSON lines)
def probe_main(router: str, rig: str, echo: tuple = ()) -> int:
    """Subscribe to the rig; print ``{"seen": key}`` on the first sample of each key,
    ``{"resumed": key, "silent_s": s}`` when a loop key comes back after > 0.3 s of silence;
    answer stdin commands ``rtt N`` (N zenoh get round trips to every clock queryable, ms),
    ``received`` (samples per key each recorder wrote and flushed,
    :func:`services.recorder.replay.received_counts`) and ``clock`` (offsets of every host's clock,
    :func:`services.bus.clock.measure_offsets`)."""
    from services.bus import clock, keys
    from services.bus.config import open_session

    session = open_session(router)
    lock = threading.Lock()
    last: dict[str, float] = {}
    out_lock = threading.Lock()

    def say(obj: dict) -> None:
        with out_lock:
            sys.stdout.write(json.dumps(obj) + "\n")
            sys.stdout.flush()

    prefix = f"{keys.ROOT}/{rig}/"

    def on_sample(sample) -> None:
        k = str(sample.key_expr)[len(prefix):]
        now = time.monotonic()
        with lock:
            prev = last.get(k)
            last[k] = now
        if k in echo:
            say({"sample": k, "payload": sample.payload.to_bytes()[:80].decode(errors="replace"), "t": now})
        if prev is None:
            say({"seen": k, "t": now})
        elif k in LOOP_KEYS and now - prev > 0.3:
            say({"resumed": k, "silent_s": now - prev, "t": now})

    sub = session.declare_subscriber(keys.all_topics(rig), on_sample)
    say({"ready": True})
    for line in sys.stdin:
        words = line.split()
        if not words:
            continue
        if words[0] == "rtt":
            n = int(words[1])
            rtts: dict[str, list[float]] = {}
            for _ in range(n):
                t0 = time.perf_counter_ns()
                for reply in session.get(clock.clock_key(rig), timeout=2.0):
                    t = time.perf_counter_ns()
                    if reply.ok is not None:
                        host = json.loads(reply.ok.payload.to_bytes())["host"]
                        rtts.setdefault(host, []).append((t - t0) / 1e6)
            say({"rtt_ms": rtts})
        elif words[0] == "received":   # what the rig's recorders wrote and flushed, per key
            from services.recorder.replay import received_counts

            say({"received": received_counts(session, {rig})})
        elif words[0] == "clock":
            res = clock.measure_offsets(session, rig, rounds=8)
            say({"clock": {h: e.as_dict() for h, e in res.items()}})
        elif words[0] == "links":   # every router's sessions (peer, kind, links): zenoh's admin space
            say({"links": router_links(session)})
        elif words[0] == "quit":
            break
    sub.undeclare()
    os._exit(0)


def router_links(session) -> dict:
    """Each reachable router's transports, from zenoh's admin space (``@/<zid>/router``).

    Returns
    -------
    dict : router zid -> {"locators": [...], "sessions": [{"peer", "whatami", "links"}, ...]}; a
    router missing from it did not answer within 2 s.
    """
    out: dict = {}
    for reply in session.get("@/*/router", timeout=2.0):
        if reply.ok is None:
            continue
        try:
            d = json.loads(reply.ok.payload.to_bytes())
        except ValueError:
            continue
        out[d.get("zid", str(reply.ok.key_expr))] = {
            "locators": d.get("locators"),
            "sessions": [{"peer": x.get("peer"), "whatami": x.get("whatami"),
                          "links": [f"{ln.get('src')}->{ln.get('dst')}" for ln in x.get("links", [])]}
                         for x in d.get("sessions", [])]}
    return out


# --------------------------------------------------------------------------------------------
class _Lines:
    """JSON lines of a child's stdout, collected by a thread; wait for one matching a predicate."""

    def __init__(self, proc: subprocess.Popen) -> None:
        self.proc = proc
        self.items: list[dict] = []
        self.cond = threading.Condition()
        threading.Thread(target=self._pump, daemon=True).start()

    def _pump(self) -> None:
        for line in self.proc.stdout:
            try:
                obj = json.loads(line)
            except ValueError:
                continue
            with self.cond:
                self.items.append(obj)
                self.cond.notify_all()

    def wait(self, pred, timeout: float, start: int = 0) -> dict:
        with self.cond:
            ok = self.cond.wait_for(lambda: any(pred(o) for o in self.items[start:]), timeout)
            if not ok:
                raise TimeoutError(f"no line matching within {timeout:g} s; got {self.items[-5:]}")
            return next(o for o in self.items[start:] if pred(o))

    def send(self, line: str) -> int:
        with self.cond:
            n = len(self.items)
        self.proc.stdin.write(line + "\n")
        self.proc.stdin.flush()
        return n


def _direct_link(links: dict, a: str, b: str) -> bool:
    """True if the router listening on address ``a`` has a session with the router on ``b``
    (``links``: :func:`router_links`; routers told apart by the addresses of their locators)."""
    zid_of = {}
    for zid, r in links.items():
        for loc in r.get("locators") or []:
            for addr in (a, b):
                if f"/{addr}:" in str(loc):
                    zid_of[addr] = zid
    za, zb = zid_of.get(a), zid_of.get(b)
    return za is not None and zb is not None and any(
        x.get("peer") == zb and x.get("whatami") == "router" for x in links[za]["sessions"])


def _wait_direct_link(lines: "_Lines", a: str, b: str, timeout: float) -> dict:
    """Ask the probe for the routers' links until ``a`` has its own link to ``b`` again."""
    deadline = time.monotonic() + timeout
    links: dict = {}
    while time.monotonic() < deadline:
        n = lines.send("links")
        links = lines.wait(lambda o: "links" in o, 10.0, start=n)["links"]
        if _direct_link(links, a, b):
            return links
        time.sleep(0.2)
    raise TimeoutError(f"no direct link {a} -> {b} within {timeout:g} s: {links}")


def _count_in_file(path: Path, text: str) -> int:
    try:
        return path.read_text(errors="replace").count(text)
    except OSError:
        return 0


def _wait_file_line(path: Path, text: str, timeout: float, proc: subprocess.Popen | None = None) -> None:
    """Wait until ``text`` appears in the file ``path`` (a ready line written by another process)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if path.is_file() and text in path.read_text(errors="replace"):
            return
        if proc is not None and proc.poll() is not None:
            raise RuntimeError(f"{path.name}: process exited with {proc.returncode} before {text!r}:\n"
                               + path.read_text(errors="replace")[-3000:])
        time.sleep(0.05)
    raise TimeoutError(f"{path}: no {text!r} within {timeout:g} s:\n" + (path.read_text(errors="replace")[-3000:]
                                                                           if path.is_file() else "(no file)"))


def _tail(path: Path, n: int = 4000) -> str:
    return path.read_text(errors="replace")[-n:] if path.is_file() else "(no file)"


def _keep_failure(workdir: Path, exc: BaseException, lines: "_Lines", sess) -> Path:
    """Write what explains a failed wait to ``workdir/failure.json`` and return its path: the
    probe's last lines, every router's links as the recording host's probe sees them (zenoh's admin
    space), the tails of every host's ``up.log``, labsim's output and the session's log."""
    diag: dict = {"error": str(exc), "t_mono": time.monotonic(), "probe_lines": lines.items[-60:]}
    if lines.proc.poll() is None:
        try:
            n = lines.send("links")
            diag["links"] = lines.wait(lambda o: "links" in o, 10.0, start=n)["links"]
        except (TimeoutError, OSError) as e:
            diag["links"] = f"no answer: {e}"
    for prof in PROFILES.values():
        diag[f"{prof}_up_log"] = _tail(workdir / prof / "up.log")
        diag[f"{prof}_router_log"] = _tail(workdir / prof / "out" / "logs" / "router.log", 8000)
    diag["labsim_out"] = _tail(workdir / "simulator" / "labsim.out")
    diag["session_log"] = _tail(workdir / "control" / "session.log")
    diag["session_rc"] = None if sess is None else sess.poll()
    path = workdir / "failure.json"
    path.write_text(json.dumps(diag, indent=1, default=str))
    return path


def _read_log(path: Path) -> list[dict]:
    with open(path, newline="") as f:
        return [{k: float(v) for k, v in row.items()} for row in csv.DictReader(f)]


def _wait_log(path: Path, pred, timeout: float) -> dict:
    """Wait until a row of labsim's log (flushed every 0.1 s) satisfies ``pred``."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if path.is_file():
            try:
                rows = _read_log(path)
            except (ValueError, KeyError):
                rows = []   # a row being written
            for r in rows:
                if pred(r):
                    return r
        time.sleep(0.05)
    raise TimeoutError(f"{path}: no step matching within {timeout:g} s")


def run_lab(workdir: str | Path, repo: str | Path, *, rate: float = 200.0, clean_s: float = 2.0,
            impaired_s: float = 4.0, partition_s: float = 2.0, recording_partition_s: float = 3.0,
            delay_ms: float = 5.0, jitter_ms: float = 2.0,
            loss: float = 0.01, seed: int = 1, say=None) -> dict:
    """Run the three-host lab through its phases; returns the raw observations (see :func:`analyse`).

    Parameters
    ----------
    workdir : a new directory for the hosts' checkouts, logs and files.
    repo : the repository root (its ``deploy/`` is linked into each host directory).
    rate : simulator rate [Hz]; durations in s (``partition_s``: the control host's cut,
        ``recording_partition_s``: the recording host's); ``delay_ms``, ``jitter_ms`` per uplink;
        ``loss`` in [0, 1].
    """
    say = say or (lambda s: None)
    workdir, repo = Path(workdir), Path(repo).resolve()
    env = {"PYTHONPATH": str(repo)}
    py = sys.executable
    obs: dict = {"rate": rate, "delay_ms": delay_ms, "jitter_ms": jitter_ms, "loss": loss,
                 "partition_s": partition_s, "recording_partition_s": recording_partition_s, "phases": {}}
    profiles = {prof: f"deploy/lab/{prof}.toml" for prof in PROFILES.values()}
    with NetLab(seed=seed) as lab:
        ups = {}
        for h, prof in PROFILES.items():
            d = workdir / prof
            d.mkdir(parents=True)
            (d / "deploy").symlink_to(repo / "deploy")
            profiles[prof] = _rate_profile(repo, d, prof, rate)
            ups[h] = lab.spawn(h, [py, "-m", "services.cli", "up", "--profile", profiles[prof]],
                               cwd=d, log=d / "up.log", env=env)
        for h, prof in PROFILES.items():
            _wait_file_line(workdir / prof / "up.log", "services up on rig", 150.0, ups[h])
        say("three hosts up")
        sim_dir = workdir / "simulator"
        labsim_log = sim_dir / "labsim.csv"
        labsim = lab.spawn("sim", [py, "-m", "services.labsim", "--adapter", "127.0.0.1:8192", "--rate", str(rate),
                                   "--track", "circuit", "--log", str(labsim_log),
                                   "--summary", str(sim_dir / "labsim.json")],
                           cwd=sim_dir, log=sim_dir / "labsim.out", env=env)
        probe = lab.spawn("rec", [py, "-m", "services.bench.multihost", "probe", "--router", "tcp/127.0.0.1:7447",
                                  "--rig", RIG], cwd=workdir / "recording", env=env, stdout=subprocess.PIPE,
                          stdin=subprocess.PIPE)
        lines = _Lines(probe)
        try:
            lines.wait(lambda o: o.get("ready"), 30.0)
            lines.wait(lambda o: o.get("seen") == "assist/applied", 60.0)
            # the loop goes round (the adapter applies the assistance's commands) with no trial yet:
            # the assistance rests at 0 N m (--rest-between-trials), checked on labsim's log
            _wait_log(labsim_log, lambda r: r["t_mono"] > time.monotonic() - 60.0 and r["rx_age"] >= 0.0, 30.0)
            obs["before_trial"] = (0.0, time.monotonic())
            say("loop running, no trial")
            # the trial: a session on the control host, recorded by the recording host's recorder
            ctl_dir = workdir / "control"
            session_log = ctl_dir / "session.log"
            sess = lab.spawn("ctl", [py, "-m", "services.cli", "session", "--participant", TRIAL["participant"],
                                     "--condition", TRIAL["condition"], "--trial", str(TRIAL["trial"]),
                                     "--profile", profiles["control"], "--duration", "600", "--operator", "bench",
                                     "--summary-wait", "0"], cwd=ctl_dir, log=session_log, env=env, stdin=subprocess.PIPE)
            _wait_file_line(session_log, "recorder service 'recorder')", 90.0, sess)   # START_TRIAL confirmed, file named
            obs["session_started"] = time.monotonic()
            say("trial started")
            # engaged: the torque applied at the simulator is not zero (the whole loop goes round)
            _wait_log(labsim_log, lambda r: abs(r["assist_torque"]) > 1e-6, 60.0)
            say("loop engaged")
            t = time.monotonic()
            time.sleep(clean_s)   # the phase's length (what is measured is in the logs), not a readiness wait
            obs["phases"]["clean"] = (t, time.monotonic())
            t = time.monotonic()
            for h in lab.hosts:
                lab.impair(h, delay_ms, jitter_ms, loss)
            time.sleep(impaired_s / 2)
            n = lines.send("rtt 50")
            obs["rtt_impaired_ms"] = lines.wait(lambda o: "rtt_ms" in o, 30.0, start=n)["rtt_ms"]
            time.sleep(max(0.0, impaired_s - (time.monotonic() - t)))
            for h in lab.hosts:
                lab.impair(h, 0.0, 0.0, 0.0)
            obs["phases"]["impaired"] = (t, time.monotonic())
            obs["switch_impaired"] = lab.stats()
            say("impaired phase done")
            # control host partition, cut while the assistance applies a torque: a fade from
            # (almost) zero would prove only the watchdog (the fade from 2 N m: test_adapters_node)
            _wait_log(labsim_log, lambda r: r["t_mono"] > obs["phases"]["impaired"][1]
                      and abs(r["assist_torque"]) >= CUT_TORQUE_NM, 60.0)
            n = len(lines.items)
            t_cut = lab.partition("ctl")
            time.sleep(partition_s)
            t_heal = lab.heal("ctl")
            obs["phases"]["control_partition"] = (t_cut, t_heal)
            _wait_log(labsim_log, lambda r: r["t_mono"] > t_heal and abs(r["assist_torque"]) > 1e-6, 30.0)
            say("control host healed, torque back")
            # and its data at the recording host again (the control-to-recording link may come back
            # later than the control-to-simulator one): else the next cut merges with this one
            lines.wait(lambda o: o.get("resumed") == "assist/command" and o["t"] > t_heal, 30.0, start=n)
            say("control host's data back at the recording host")
            # and the control host's own link to the simulator host: until it is back the loop goes
            # through the recording host, whose cut would then cut the loop too
            t = time.monotonic()
            _wait_direct_link(lines, HOST_ADDR["control"], HOST_ADDR["simulator"], 30.0)
            obs["control_sim_link_back_s"] = time.monotonic() - t_heal
            say(f"control-simulator link back {obs['control_sim_link_back_s']:.2f} s after the heal "
                f"(waited {time.monotonic() - t:.2f} s)")
            # recording host partition
            n = len(lines.items)
            t_cut = lab.partition("rec")
            time.sleep(recording_partition_s)
            t_heal = lab.heal("rec")
            obs["phases"]["recording_partition"] = (t_cut, t_heal)
            for topic in ("vehicle/state", "assist/command"):   # both hosts' data back before the trial ends
                lines.wait(lambda o, k=topic: o.get("resumed") == k and o["t"] > t_heal, 30.0, start=n)
            say("recording host healed, data back")
            # and the session has the recorder back (else the trial ends with it unreachable: invalid)
            lost_text, back_text = "on host recording unreachable (its liveliness", "on host recording back after"
            deadline = time.monotonic() + 30.0
            while (_count_in_file(session_log, back_text) < _count_in_file(session_log, lost_text)
                   and time.monotonic() < deadline):
                time.sleep(0.1)
            say("the session has the recorder back")
            sess.stdin.write(b"q\n")   # the operator ends the trial
            sess.stdin.flush()
            try:
                sess.wait(60)
            except subprocess.TimeoutExpired:
                pass
            obs["session_rc"] = sess.returncode
            obs["session_log"] = session_log.read_text(errors="replace")
        except (TimeoutError, RuntimeError) as exc:   # keep what explains it, then fail
            where = _keep_failure(workdir, exc, lines, sess if "sess" in locals() else None)
            raise type(exc)(f"{exc} (diagnostics: {where})") from exc
        obs["probe_lines"] = list(lines.items)
        obs["switch"] = lab.stats()
        # stop: the simulator, then each host (the recorder finishes its file)
        labsim.send_signal(signal.SIGTERM)
        labsim.wait(20)
        for h in ("sim", "ctl", "rec"):
            os.killpg(ups[h].pid, signal.SIGINT)
        for h in ("sim", "ctl", "rec"):
            try:
                ups[h].wait(30)
            except subprocess.TimeoutExpired:
                os.killpg(ups[h].pid, signal.SIGKILL)
    obs["mono_to_wall_ns"] = time.time_ns() - time.monotonic_ns()
    obs["labsim_log"] = str(labsim_log)
    obs["labsim_summary"] = json.loads((sim_dir / "labsim.json").read_text()) if (sim_dir / "labsim.json").is_file() else None
    recs = sorted((workdir / "recording" / "recordings").rglob("*.mcap"))
    obs["recordings"] = [str(r) for r in recs]
    obs["recording"] = str(recs[-1]) if recs else None
    obs["workdir"] = str(workdir)
    return obs


#: the rate deploy/lab/ is written for [Hz]
SHIPPED_RATE = 1000.0


def _rate_profile(repo: Path, host_dir: Path, prof: str, rate: float) -> str:
    """The host's profile as shipped, for a simulator at ``rate`` Hz: at the shipped rate the file
    itself; else a copy in ``host_dir`` with only the step (control: ``[run] dt``), the adapter's
    rate and its assistance timeout (3 command periods at least, as deploy/lab.toml advises)
    changed, the way a lab sets them for its simulator."""
    shipped = f"deploy/lab/{prof}.toml"
    if rate == SHIPPED_RATE or prof == "recording":
        return shipped
    text = (repo / shipped).read_text()
    swaps = {"control": [("dt = 0.001 ", f"dt = {1.0 / rate!r} ")],
             "simulator": [("rate = 1000.0 ", f"rate = {rate!r} "),
                           ("assist_timeout = 0.020 ", f"assist_timeout = {max(0.020, round(4.0 / rate, 3))!r} ")]}[prof]
    for old, new in swaps:
        if old not in text:
            raise RuntimeError(f"{shipped}: no {old.strip()!r} to set for {rate:g} Hz")
        text = text.replace(old, new, 1)
    (host_dir / f"{prof}-{rate:g}hz.toml").write_text(text)
    return f"{prof}-{rate:g}hz.toml"


def run_lockstep(workdir: str | Path, repo: str | Path, run=None, *, delay_ms: float = 5.0, jitter_ms: float = 2.0,
                 loss: float = 0.01, seed: int = 1, timeout: float = 120.0) -> dict:
    """The lockstep loop across the three hosts, every uplink impaired.

    Routers from ``deploy/lab/zenoh-<host>.json5`` as shipped; the vehicle on the simulator host,
    driver and assistance on the control host, the recorder on the recording host. Returns
    ``{"recording": path, "run": RunProfile, "wall_s": s}`` once the recorder has written the
    vehicle's STOP_TRIAL (the whole run is in the file).
    """
    from services.runtime.profile import RunProfile

    workdir, repo = Path(workdir), Path(repo).resolve()
    run = run or RunProfile(rig=RIG, duration=3.0, law="shared", torque_cap=0.04, torque_slew=0.5, remnant_rms=0.3,
                            seed=7, delay="exact", wait_for=("driver", "assistance", "recorder"))
    env = {"PYTHONPATH": str(repo)}
    py = sys.executable
    with NetLab(seed=seed) as lab:
        dirs = {}
        for h, prof in PROFILES.items():
            d = dirs[h] = workdir / prof
            d.mkdir(parents=True)
            (d / "deploy").symlink_to(repo / "deploy")
            (d / "run.toml").write_text(run.to_toml())
            p = lab.spawn(h, [py, "-m", "services.runtime.router", "--config", f"deploy/lab/zenoh-{prof}.json5",
                              "--rig", RIG], cwd=d, log=d / "router.log", env=env)
            _wait_file_line(d / "router.log", "ecopilot-router ready", 30.0, p)
        for h in lab.hosts:
            lab.impair(h, delay_ms, jitter_ms, loss)
        rec_path = dirs["rec"] / "lockstep.mcap"
        node = [py, "-m", "{mod}", "--rig", RIG, "--router", "tcp/127.0.0.1:7447"]
        rec = lab.spawn("rec", [a.replace("{mod}", "services.recorder.node") for a in node]
                        + ["--path", str(rec_path), "--flush-ms", "20"], cwd=dirs["rec"], log=dirs["rec"] / "recorder.log",
                        env=env)
        _wait_file_line(dirs["rec"] / "recorder.log", "ecopilot-recorder ready", 30.0, rec)
        procs = {}
        for h, svc in (("ctl", "assistance"), ("ctl", "driver"), ("sim", "vehicle")):
            procs[svc] = lab.spawn(h, [a.replace("{mod}", f"services.{svc}.node") for a in node]
                                   + ["--profile", "run.toml"], cwd=dirs[h], log=dirs[h] / f"{svc}.log", env=env)
        t0 = time.monotonic()
        _wait_file_line(dirs["rec"] / "recorder.log", "command=STOP_TRIAL", timeout, rec)
        wall = time.monotonic() - t0
        # the STOP_TRIAL comes from the vehicle (simulator host); the last step's driver input and
        # assistance command come from the control host by another route and may arrive after it
        # (1 run in 34 lost the last driver input that way): stop the recorder only once it says
        # it has written every step of every loop topic (its received queryable, asked from the
        # recording host)
        probe = lab.spawn("rec", [py, "-m", "services.bench.multihost", "probe", "--router", "tcp/127.0.0.1:7447",
                                  "--rig", RIG], cwd=dirs["rec"], env=env, stdout=subprocess.PIPE,
                          stdin=subprocess.PIPE)
        lines = _Lines(probe)
        lines.wait(lambda o: o.get("ready"), 30.0)
        need = {f"{RIG}/{k}" for k in ("vehicle/state", "driver/input", "assist/command", "assist/applied")}
        deadline = time.monotonic() + 30.0
        while True:
            got = lines.wait(lambda o: "received" in o, 30.0, start=lines.send("received"))["received"]
            counts = {k.split("/", 1)[1]: v for per in got.values() for k, v in per.items()}
            short = {k: counts.get(k, 0) for k in need if counts.get(k, 0) < run.steps()}
            if not short:
                break
            if time.monotonic() > deadline:
                raise TimeoutError(f"the recorder has not written every step ({run.steps()}) within 30 s: {short}")
            time.sleep(0.05)
        lines.send("quit")
        probe.wait(10)
        for p in list(procs.values()) + [rec]:
            p.send_signal(signal.SIGTERM)
        for p in list(procs.values()) + [rec]:
            try:
                p.wait(20)
            except subprocess.TimeoutExpired:
                p.kill()
        switch = lab.stats()
    return {"recording": str(rec_path), "run": run, "wall_s": wall, "switch": switch,
            "recorder_exit": rec.returncode}


def _safety_config(repo: Path):
    from services.adapters.safety import SafetyConfig
    from services.tomlio import read_toml

    return SafetyConfig.from_mapping(read_toml(repo / "deploy" / "lab" / "simulator.toml", "profile")["safety"])


def analyse(obs: dict, repo: str | Path) -> dict:
    """Figures of a :func:`run_lab` run (times in ms unless named otherwise).

    Returns
    -------
    dict with, among others: ``partition_zero_torque_ms`` (control host cut -> torque applied at
    the simulator 0 and staying 0 until the heal), ``heal_reengage_ms`` (heal -> first non-zero
    torque), ``reengage_max_rate_nm_s`` (steepest rise over the first 0.3 s after it, against the
    supervisor's ``ramp_rate``), ``impaired``: per loop topic the messages missing in the recording
    (by sequence number) against those the recording counted and marked, the switch's dropped
    frames; ``recording_gap``: the gap markers of the recording-host partition; ``rtt_p99_ms``
    (round trip of the adapter's latency probe under impairment, the emulated delay subtracted);
    ``clock``: the hosts' offsets to the recording host at trial start.
    """
    import numpy as np
    from mcap.reader import make_reader

    from schemas import assist_pb2, metrics_pb2, session_pb2

    cfg = _safety_config(Path(repo))
    rows = _read_log(Path(obs["labsim_log"]))
    t = np.array([r["t_mono"] for r in rows])
    tq = np.array([r["assist_torque"] for r in rows])
    res: dict = {"steps": len(rows), "labsim": obs.get("labsim_summary"), "ramp_rate_nm_s": cfg.ramp_rate,
                 "torque_cap_nm": cfg.torque_cap}
    # --- before the first trial: the loop ran, the assistance rested at exactly 0 N m
    b0, b1 = obs.get("before_trial", (0.0, 0.0))
    before = (t >= b0) & (t < b1)
    res["before_trial_steps"] = int(np.sum(before))
    res["before_trial_max_torque_nm"] = float(np.max(np.abs(tq[before]), initial=0.0))
    # --- control host partition: torque at the simulator
    cut, heal = obs["phases"]["control_partition"]
    inside = (t >= cut) & (t < heal)
    nz = np.nonzero(inside & (np.abs(tq) > 0.0))[0]
    last_nz = t[nz[-1]] if len(nz) else cut
    zero_after = t[(t > last_nz) & inside]
    res["partition_zero_torque_ms"] = float((zero_after[0] - cut) * 1e3) if len(zero_after) else None
    res["partition_torque_before_nm"] = float(np.max(np.abs(tq[(t >= cut - 0.1) & (t < cut)]), initial=0.0))
    res["partition_max_torque_after_cut_nm"] = float(np.max(np.abs(tq[inside]), initial=0.0))
    after = np.nonzero((t >= heal) & (np.abs(tq) > 0.0))[0]
    if len(after):
        k0 = after[0]
        t_eng = t[k0]
        res["heal_reengage_ms"] = float((t_eng - heal) * 1e3)
        res["reengage_first_torque_nm"] = float(abs(tq[k0]))
        # the simulator sees the torque only when a reply arrives: the supervisor ran for the time
        # between the arrival of the last zero and of this first torque (rx_age: age of the reply
        # at the step), longer than one period when a loaded machine delays the simulator's steps
        age = np.array([r["rx_age"] for r in rows])
        if k0 > 0:
            res["reengage_first_window_s"] = float((t[k0] - age[k0]) - (t[k0 - 1] - age[k0 - 1]))
    else:
        res["heal_reengage_ms"] = None
    # --- recording: sequence holes against the recorder's counts and markers
    to_wall = obs["mono_to_wall_ns"]
    seqs: dict[str, list[tuple[int, int]]] = {}
    markers: list[dict] = []
    silences: list[dict] = []
    meta: dict = {}
    latency: list[tuple[int, object]] = []
    applied: list[tuple[int, float]] = []
    control: list[tuple[int, str, object]] = []
    log_span = [None, None]
    with open(obs["recording"], "rb") as f:
        r = make_reader(f)
        for _sch, ch, m in r.iter_messages():
            log_span[0] = m.log_time if log_span[0] is None else min(log_span[0], m.log_time)
            log_span[1] = m.log_time if log_span[1] is None else max(log_span[1], m.log_time)
            if ch.topic.endswith("/recorder/gap"):
                markers.append(json.loads(m.data))
            elif ch.topic.endswith("/recorder/silence"):
                silences.append(json.loads(m.data))
            elif ch.message_encoding == "protobuf":
                seqs.setdefault(ch.topic, []).append((m.sequence, m.log_time))
                if ch.topic.endswith("/session/control"):
                    control.append((m.log_time, ch.topic, session_pb2.SessionControl.FromString(m.data)))
                if ch.topic.endswith("/metrics/latency"):
                    latency.append((m.log_time, metrics_pb2.LatencyStats.FromString(m.data)))
                elif ch.topic.endswith("/assist/applied"):
                    applied.append((m.publish_time, assist_pb2.AssistApplied.FromString(m.data).torque))
        meta = {md.name: dict(md.metadata) for md in r.iter_metadata()}

    def holes(topic: str, lo_ns: int, hi_ns: int) -> int:
        s = sorted(seqs.get(topic, []))
        return int(sum(b[0] - a[0] - 1 for a, b in zip(s, s[1:]) if b[0] > a[0] + 1 and lo_ns <= b[1] < hi_ns))

    def silence(topic: str, lo_ns: int, hi_ns: int) -> float:
        lt = sorted(t for _s, t in seqs.get(topic, []) if lo_ns <= t < hi_ns)
        return float(max((b - a for a, b in zip(lt, lt[1:])), default=0) / 1e9)

    def marked(topic: str, lo_ns: int, hi_ns: int) -> int:
        return int(sum(g["missing"] for g in markers if g["topic"] == topic and lo_ns <= g["first_log_ns_after"] < hi_ns))

    i0, i1 = obs["phases"]["impaired"]
    lo, hi = int(i0 * 1e9) + to_wall, int(i1 * 1e9) + to_wall + int(2e9)   # late arrivals of the phase
    res["impaired"] = {
        "seconds": i1 - i0,
        "switch_frames_dropped": int(sum(p["dropped_loss"] for p in obs["switch_impaired"].values())),
        "switch_frames_in": int(sum(p["frames_in"] for p in obs["switch_impaired"].values())),
        "labsim_steps": int(np.sum((t >= i0) & (t < i1))),
        "topics": {k.split("/", 2)[2]: {"messages": int(sum(1 for _s, lt in seqs[k] if lo <= lt < hi)),
                                        "missing": holes(k, lo, hi), "marked": marked(k, lo, hi)}
                   for k in sorted(seqs) if k.split("/", 2)[2] in LOOP_KEYS},
    }
    rc, rh = obs["phases"]["recording_partition"]
    lo, hi = int(rc * 1e9) + to_wall, int(rh * 1e9) + to_wall + int(30e9)
    res["recording_partition_s"] = float(obs.get("recording_partition_s", obs["partition_s"]))
    res["recording_gap"] = {
        "markers": [g for g in markers if lo <= g["first_log_ns_after"] < hi and g["topic"].split("/", 2)[2] in LOOP_KEYS],
        "missing": {k.split("/", 2)[2]: holes(k, lo, hi) for k in seqs if k.split("/", 2)[2] in LOOP_KEYS},
        # streams silent from the cut to the end of the trial (the trial ended before their link was back)
        "silences": [g for g in silences if lo - int(1e9) <= g["last_log_ns"] < hi
                     and g["topic"].split("/", 2)[2] in LOOP_KEYS],
        # longest pause in receive time per topic around the cut: a link that rode the cut out
        # (TCP retransmitted, nothing lost, no marker) shows the cut here, delivered late
        "silence_s": {k.split("/", 2)[2]: silence(k, lo - int(1e9), hi) for k in seqs if k.split("/", 2)[2] in LOOP_KEYS},
    }
    # the ramp, on the supervisor's own output (assist/applied, stamped on the adapter's clock, free
    # of the simulator's step jitter): steepest rise of |T| from the first non-zero torque after the
    # heal, over at least 5 ms, during the first 0.3 s
    if res.get("heal_reengage_ms") is not None and applied:
        ap = sorted(applied)
        ts = np.array([a[0] for a in ap], dtype=np.int64)
        ta = np.abs(np.array([a[1] for a in ap]))
        heal_w = int(heal * 1e9) + to_wall
        k = np.nonzero((ts >= heal_w) & (ta > 0.0))[0]
        if len(k):
            k0 = k[0]
            win = (ts >= ts[k0]) & (ts <= ts[k0] + int(0.3e9))
            dt_s = (ts[win] - ts[k0]) / 1e9
            keep = dt_s >= 0.005
            rates = (ta[win][keep] - ta[k0]) / dt_s[keep]
            res["reengage_max_rate_nm_s"] = float(np.max(rates, initial=0.0))
            res["reengage_applied_first_nm"] = float(ta[k0])
            res["reengage_torque_after_0p3s_nm"] = float(ta[win][-1])
    # --- the trial: START..STOP in the recording host's file, clock offsets at its start
    C = session_pb2.SessionControl
    from services.bus.clock import estimates_of_metadata

    clk = meta.get("clock_offsets", {})
    res["clock"] = {h: {k: v for k, v in e.as_dict().items() if k != "host"}
                    for h, e in estimates_of_metadata(clk).items() if e is not None}
    res["trial"] = {
        "path": obs["recording"], "recordings": obs.get("recordings"), "session_rc": obs.get("session_rc"),
        "session_log": obs.get("session_log", ""), "session_meta": meta.get("session", {}),
        "clock_meta": clk, "commands": [C.Command.Name(m.command) for _t, _k, m in control if m.command != C.NOTE],
        "start_log_ns": next((t for t, _k, m in control if m.command == C.START_TRIAL), None),
        "stop_log_ns": next((t for t, _k, m in reversed(control) if m.command == C.STOP_TRIAL), None),
        "first_log_ns": log_span[0], "last_log_ns": log_span[1], "stopped_by": meta.get("recorder", {}).get("stopped_by"),
    }
    total_holes = sum(holes(k, 0, 1 << 62) for k in seqs)
    rec = meta.get("recorder", {})
    res["recording"] = {"total_missing_by_seq": total_holes, "recorder_gaps": int(rec.get("gaps", -1)),
                        "gap_markers": int(rec.get("gap_markers", -1)), "markers_missing_sum": int(sum(g["missing"] for g in markers)),
                        "messages": int(rec.get("messages", -1))}
    # --- round trip under impairment: the adapter's probe (simulator -> assistance -> simulator)
    i0w, i1w = int(i0 * 1e9) + to_wall, int(i1 * 1e9) + to_wall
    lat = [m for lt, m in latency if i0w + int(2e9) <= lt <= i1w + int(0.5e9)]
    if lat:
        m = lat[-1]
        res["rtt_p99_raw_ms"] = float(m.p99_ms) if hasattr(m, "p99_ms") else None
    res["emulated_rtt_ms"] = 2.0 * obs["delay_ms"]
    if res.get("rtt_p99_raw_ms") is not None:
        res["rtt_p99_ms"] = res["rtt_p99_raw_ms"] - res["emulated_rtt_ms"]
    rq = obs.get("rtt_impaired_ms") or {}
    res["query_rtt_p99_ms"] = {h: float(np.percentile(v, 99)) - res["emulated_rtt_ms"] for h, v in rq.items()
                               if h != "recording" and v}
    return res


def put_main(connect: str, mode: str, overrides: list[str], puts: list[str], period: float, count: int) -> int:
    """Open a session (``mode``, connected to ``connect``, json5 ``KEY=VALUE`` overrides) and put
    ``KEY=PAYLOAD`` pairs round-robin, ``count`` rounds every ``period`` s; prints ``{"opened": true}``
    once the session is open (or ``{"error": ...}``) and ``{"done": n}`` at the end."""
    import zenoh

    from services.bus.config import config_dict, to_zenoh

    cfg = config_dict(mode, connect=connect, gossip=False)
    conf = to_zenoh(cfg)
    for item in overrides:
        k, v = item.split("=", 1)
        conf.insert_json5(k, v)
    try:
        session = zenoh.open(conf)
    except Exception as exc:   # refused (e.g. a certificate the lab CA did not sign)
        print(json.dumps({"error": str(exc)[:300]}), flush=True)
        os._exit(1)
    print(json.dumps({"opened": True}), flush=True)
    pairs = [p.split("=", 1) for p in puts]
    n = 0
    for i in range(count):
        for k, v in pairs:
            session.put(k, f"{v}-{i}".encode())
            n += 1
        time.sleep(period)
    print(json.dumps({"done": n}), flush=True)
    os._exit(0)


def main(argv: list[str] | None = None) -> int:
    import argparse

    p = argparse.ArgumentParser(prog="python -m services.bench.multihost")
    sub = p.add_subparsers(dest="cmd", required=True)
    pr = sub.add_parser("probe")
    pr.add_argument("--router", required=True)
    pr.add_argument("--rig", default=RIG)
    pr.add_argument("--echo", nargs="*", default=[], help="key suffixes whose every sample is printed")
    pu = sub.add_parser("put")
    pu.add_argument("--connect", required=True)
    pu.add_argument("--mode", default="peer", choices=("peer", "client"))
    pu.add_argument("--set", action="append", default=[], help="json5 override KEY=VALUE")
    pu.add_argument("--put", action="append", default=[], help="KEY=PAYLOAD (repeatable)")
    pu.add_argument("--period", type=float, default=0.02)
    pu.add_argument("--count", type=int, default=100)
    args = p.parse_args(argv)
    if args.cmd == "probe":
        return probe_main(args.router, args.rig, tuple(args.echo))
    if args.cmd == "put":
        return put_main(args.connect, args.mode, args.set, args.put, args.period, args.count)
    return 2


if __name__ == "__main__":
    sys.exit(main())
