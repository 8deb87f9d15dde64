"""Soak: the 1 kHz real-time lab loop with recorder, metrics and live view for N minutes.

``ecopilot bench --soak MINUTES`` (part ``bench_soak``). On one machine, one embedded router: labsim
(the simulator stand-in, 1 kHz, per-step log) against the UDP adapter (safety supervisor), the
assistance (live generator), metrics, the recorder and the Foxglove live view, each a process of
the launcher, with the tables of ``deploy/lab/simulator.toml`` and ``deploy/lab/control.toml``.

Figures: resident memory of every service process sampled each 10 s (``/proc/<pid>/status``
VmRSS), its growth from the end of the first minute (warm-up) to the end (``soak_rss_growth_pct``,
summed over the processes, and per process); per minute the adapter's loop round trip (median of
its p50 and the largest p99 of the ``metrics/latency`` messages recorded that minute) and the late
commands at the simulator (labsim steps whose last torque is older than 2 periods) and the largest 1-minute
load average sampled (the machine is shared); messages lost,
by sequence number, in the recording (``soak_lost``, equal to the recorder's own gap count).
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]


def _rss_kb(pid: int) -> int:
    try:
        with open(f"/proc/{pid}/status") as f:
            for line in f:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1])
    except OSError:
        pass
    return 0


def _free_udp_port() -> int:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


def run_soak(minutes: float, workdir: str | Path | None = None, rate: float = 1000.0) -> dict:
    """Run the soak for ``minutes`` and return its figures (see module doc)."""
    import numpy as np
    from mcap.reader import make_reader

    from schemas import metrics_pb2

    from ..runtime.launcher import Launcher
    from ..runtime.profile import parse_profile
    from ..tomlio import read_toml
    from .multihost import _read_log

    work = Path(workdir) if workdir else Path(tempfile.mkdtemp(prefix="ecopilot-soak-"))
    work.mkdir(parents=True, exist_ok=True)
    sim_t = read_toml(REPO / "deploy/lab/simulator.toml", "profile")
    ctl_text = (REPO / "deploy/lab/control.toml").read_text()
    port = _free_udp_port()
    lines = [ctl_text[ctl_text.index("[run]"):], "\n[adapter]"]
    for k, v in sim_t["adapter"].items():
        v = f"127.0.0.1:{port}" if k == "udp_listen" else v
        if k == "channel_map":
            v = str(REPO / v)
        lines.append(f"{k} = {v!r}".replace("'", '"') if isinstance(v, str) else f"{k} = {v}")
    lines.append("\n[safety]")
    lines += [f"{k} = {v}" for k, v in sim_t["safety"].items()]
    prof_file = work / "soak.toml"
    prof_file.write_text("\n".join(lines) + "\n")
    rec_path = work / "soak.mcap"
    py = "{python}"
    svc = lambda name, cmd, **kw: {"name": name, "command": cmd, "restart": "no", **kw}  # noqa: E731
    base = [py, "-m"]
    common = ["--rig", "{rig}", "--router", "{router}"]
    data = {
        "profile": {"name": "soak", "rig": "lab", "log_dir": str(work / "logs"), "ready_timeout": 60.0,
                    "stop_timeout": 10.0},
        "router": {"embedded": True, "listen": ["tcp/127.0.0.1:0"], "lease_ms": 1000},
        "service": [
            svc("recorder", base + ["services.recorder.node"] + common + ["--path", str(rec_path)]),
            svc("liveview", base + ["services.liveview.node"] + common + ["--port", "0"], nice=10),
            svc("metrics", base + ["services.metrics.node"] + common + ["--profile", str(prof_file)], nice=10),
            svc("assistance", base + ["services.assistance.node"] + common + ["--profile", str(prof_file)]),
            svc("udp-adapter", base + ["services.adapters.node"] + common + ["--profile", str(prof_file),
                                                                              "--source", "udp"]),
        ],
    }
    la = Launcher(parse_profile(data, str(prof_file)), out=open(work / "launcher.log", "a"))
    labsim_log = work / "labsim.csv"
    labsim = None
    rss: list[tuple[float, dict[str, int]]] = []
    loads: list[tuple[float, float]] = []
    try:
        la.start()
        la.wait_ready(60)
        env = dict(os.environ, PYTHONPATH=str(REPO))
        labsim = subprocess.Popen([sys.executable, "-m", "services.labsim", "--adapter", f"127.0.0.1:{port}",
                                   "--rate", str(rate), "--map", str(REPO / "deploy/udp_channels.toml"),
                                   "--log", str(labsim_log), "--summary", str(work / "labsim.json")],
                                  cwd=work, env=env, stdout=open(work / "labsim.out", "ab"), stderr=subprocess.STDOUT)
        t0 = time.monotonic()
        end = t0 + minutes * 60.0
        while True:
            now = time.monotonic()
            rss.append((now - t0, {c.spec.name: _rss_kb(c.proc.pid) for c in la.children if c.proc}
                        | {"labsim": _rss_kb(labsim.pid)}))
            loads.append((now - t0, os.getloadavg()[0]))   # the machine is shared: say how loaded
            if now >= end or labsim.poll() is not None:
                break
            la.supervise_once()
            time.sleep(min(10.0, max(0.0, end - now)))   # the soak's sampling period, not a readiness wait
    finally:
        if labsim is not None and labsim.poll() is None:
            labsim.send_signal(signal.SIGTERM)
            try:
                labsim.wait(20)
            except subprocess.TimeoutExpired:
                labsim.kill()
        la.stop()
    # ---- figures
    out: dict = {"soak_minutes": minutes, "soak_rate_hz": rate, "soak_dir": str(work)}
    warm = [s for s in rss if s[0] >= min(60.0, minutes * 60.0 / 2)] or rss
    first, last = warm[0][1], rss[-1][1]
    names = sorted(set(first) & set(last))
    tot0, tot1 = sum(first[n] for n in names), sum(last[n] for n in names)
    out["soak_rss_growth_pct"] = 100.0 * (tot1 - tot0) / tot0 if tot0 else None
    out["soak_rss_kb"] = {n: {"start": first[n], "end": last[n]} for n in names}
    rows = _read_log(labsim_log)
    t = np.array([r["t_mono"] for r in rows])
    age = np.array([r["rx_age"] for r in rows])
    t_start = t[0] if len(t) else 0.0
    minute = ((t - t_start) // 60).astype(int) if len(t) else np.array([], int)
    late = (age > 2.0 / rate) | (age < 0)
    lat: list[tuple[int, object]] = []
    seqs: dict[str, list[int]] = {}
    gaps = -1
    with open(rec_path, "rb") as f:
        r = make_reader(f)
        for _s, ch, m in r.iter_messages():
            if ch.message_encoding != "protobuf":
                continue
            seqs.setdefault(ch.topic, []).append(m.sequence)
            if ch.topic.endswith("/metrics/latency"):
                lat.append((m.log_time, metrics_pb2.LatencyStats.FromString(m.data)))
        for md in r.iter_metadata():
            if md.name == "recorder":
                gaps = int(md.metadata.get("gaps", -1))
    per_min = []
    t0_ns = lat[0][0] if lat else 0
    for k in range(int(minute.max()) + 1 if len(minute) else 0):
        sel = minute == k
        ls = [m for lt, m in lat if (lt - t0_ns) // 60_000_000_000 == k]
        per_min.append({"minute": k, "steps": int(sel.sum()), "late_commands": int(np.sum(late & sel)),
                        "rtt_p50_ms": float(np.median([m.p50_ms for m in ls])) if ls else None,
                        "rtt_p99_ms": float(max(m.p99_ms for m in ls)) if ls else None,
                        "load_1min": max((x for tt, x in loads if k * 60 <= tt < (k + 1) * 60), default=None)})
    out["soak_per_minute"] = per_min
    out["soak_late_commands"] = int(np.sum(late))
    out["soak_steps"] = int(len(rows))
    lost = 0
    for s in seqs.values():
        s = sorted(set(s))
        lost += sum(b - a - 1 for a, b in zip(s, s[1:]) if b > a + 1)
    out["soak_lost"] = int(lost)
    out["soak_recorder_gaps"] = gaps
    p99s = [m["rtt_p99_ms"] for m in per_min if m["rtt_p99_ms"] is not None]
    out["soak_rtt_p99_ms_worst_minute"] = max(p99s) if p99s else None
    return out


def bench_soak(quick: bool = False, minutes: float | None = None) -> dict:
    """``ecopilot bench`` part: the soak for ``--soak MINUTES`` (default 1, ``--quick`` 0.5)."""
    if minutes is None:
        minutes = float(os.environ.get("ECOPILOT_BENCH_SOAK_MINUTES") or (0.5 if quick else 1.0))
    return run_soak(minutes)


def bench_multihost(quick: bool = False) -> dict:
    """``ecopilot bench`` part: the three-host namespace lab (:func:`services.bench.multihost.run_lab`)."""
    from .multihost import analyse, run_lab
    from .netlab import namespaces_permitted

    ok, why = namespaces_permitted()
    if not ok:
        raise RuntimeError(f"network namespaces not permitted here: {why}")
    work = Path(tempfile.mkdtemp(prefix="ecopilot-multihost-"))
    res = analyse(run_lab(work / "hosts", REPO), REPO)
    imp = res["impaired"]["topics"]
    return {
        "multihost_partition_torque_before_nm": res["partition_torque_before_nm"],
        "multihost_partition_zero_torque_ms": res["partition_zero_torque_ms"],
        "multihost_heal_reengage_ms": res["heal_reengage_ms"],
        "multihost_rtt_p99_ms": res.get("rtt_p99_ms"),
        "multihost_emulated_rtt_ms": res["emulated_rtt_ms"],
        "multihost_impaired_missing": int(sum(t["missing"] for t in imp.values())),
        "multihost_impaired_marked": int(sum(t["marked"] for t in imp.values())),
        "multihost_switch_frames_dropped": res["impaired"]["switch_frames_dropped"],
        "multihost_recording_partition_s": res["recording_partition_s"],
        "multihost_recording_gap_markers": len(res["recording_gap"]["markers"]),
        "multihost_recording_gap_max_silent_s": max((g["silent_s"] for g in res["recording_gap"]["markers"]), default=None),
        "multihost_reengage_max_rate_nm_s": res.get("reengage_max_rate_nm_s"),
        "multihost_ramp_rate_nm_s": res["ramp_rate_nm_s"],
        "multihost_clock_offsets_ns": {h: e["offset_ns"] for h, e in (res.get("clock") or {}).items()},
    }
