"""Mutual TLS and access control between the lab's hosts, with the configs as shipped.

Three network namespaces (simulator, control, recording PC), each running its router from
deploy/lab/zenoh-<host>-tls.json5 (unchanged; run from a host directory whose deploy/lab/ links the
repository's files and holds certificates made by deploy/lab/make-certs.sh). Then:
* access control: only the control host's puts on assist/command and only the simulator host's on
  driver/input and vehicle/state arrive anywhere; the same session's puts on an unrestricted key
  arrive (so a refused put is refused, not merely unrouted);
* mutual TLS: a client with a certificate of the right name from another CA, and a plain-TCP
  client, cannot connect to a router's lab endpoint; one with the lab's certificate can.
Skips with the reason where namespaces are not permitted.
"""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import threading
from pathlib import Path

import pytest

from services.bench.netlab import namespaces_permitted

REPO = Path(__file__).resolve().parents[1]
OK, WHY = namespaces_permitted()
pytestmark = [pytest.mark.skipif(not OK or shutil.which("openssl") is None,
                                reason=f"network namespaces or openssl not available here: {WHY or 'no openssl'}"), pytest.mark.realtime]
HOSTS = {"sim": "simulator", "ctl": "control", "rec": "recording"}
PY = sys.executable


class Lines:
    def __init__(self, proc):
        self.proc, self.items, self.cond = proc, [], threading.Condition()
        threading.Thread(target=self._pump, daemon=True).start()

    def _pump(self):
        for line in self.proc.stdout:
            try:
                obj = json.loads(line)
            except ValueError:
                obj = {"text": line.strip()}
            with self.cond:
                self.items.append(obj)
                self.cond.notify_all()

    def wait(self, pred, timeout):
        with self.cond:
            if not self.cond.wait_for(lambda: any(pred(o) for o in self.items), timeout):
                raise TimeoutError(f"nothing matching after {timeout} s; last lines {self.items[-5:]}")

    def payloads(self, key):
        with self.cond:
            return [o["payload"] for o in self.items if o.get("sample") == key]


def _host_dir(root: Path, name: str, certs: Path) -> Path:
    d = root / name
    lab = d / "deploy" / "lab"
    lab.mkdir(parents=True)
    for f in (REPO / "deploy" / "lab").iterdir():
        if f.suffix in (".json5", ".toml", ".sh"):
            (lab / f.name).symlink_to(f)
    (lab / "certs").symlink_to(certs)
    return d


@pytest.fixture(scope="module")
def secure_lab(tmp_path_factory):
    from services.bench.netlab import NetLab

    root = tmp_path_factory.mktemp("secure")
    certs, rogue = root / "certs", root / "rogue"
    subprocess.run([str(REPO / "deploy/lab/make-certs.sh"), str(certs)], check=True, capture_output=True)
    # the right name, the wrong CA
    subprocess.run([str(REPO / "deploy/lab/make-certs.sh"), str(rogue), "recording-pc=10.10.0.30"], check=True,
                   capture_output=True)
    env = {"PYTHONPATH": str(REPO)}
    with NetLab() as lab:
        dirs = {}
        for h, name in HOSTS.items():
            dirs[h] = _host_dir(root, name, certs)
            p = lab.spawn(h, [PY, "-m", "services.runtime.router", "--config", f"deploy/lab/zenoh-{name}-tls.json5",
                              "--rig", "lab"], cwd=dirs[h], env=env, stdout=subprocess.PIPE)
            line = p.stdout.readline()
            assert line.startswith("ecopilot-router ready"), f"{name} router: {line!r}"
            assert f"tls/{lab.addr[h]}:7447" in line
        yield lab, dirs, env, certs, rogue


def _probe(lab, host, dirs, env, echo):
    p = lab.spawn(host, [PY, "-m", "services.bench.multihost", "probe", "--router", "tcp/127.0.0.1:7447",
                         "--echo", *echo], cwd=dirs[host], env=env, stdout=subprocess.PIPE, stdin=subprocess.PIPE)
    lines = Lines(p)
    lines.wait(lambda o: o.get("ready"), 30)
    return lines


def _putter(lab, host, dirs, env, puts, *, connect="tcp/127.0.0.1:7447", mode="client", sets=(), count=150):
    argv = [PY, "-m", "services.bench.multihost", "put", "--connect", connect, "--mode", mode,
            "--count", str(count), "--period", "0.02"]
    for s in sets:
        argv += ["--set", s]
    for k, v in puts:
        argv += ["--put", f"ecopilot/lab/{k}={v}"]
    return Lines(lab.spawn(host, argv, cwd=dirs[host], env=env, stdout=subprocess.PIPE))


def test_acl_only_the_owner_host_may_put_its_topics(secure_lab):
    lab, dirs, env, _certs, _rogue = secure_lab
    at_sim = _probe(lab, "sim", dirs, env, ["assist/command", "driver/input", "vehicle/state", "metrics/live"])
    at_ctl = _probe(lab, "ctl", dirs, env, ["driver/input", "vehicle/state", "metrics/live"])
    n = 150
    put = {
        "ctl": _putter(lab, "ctl", dirs, env, [("assist/command", "ctl"), ("driver/input", "ctl"),
                                               ("metrics/live", "ctl")], count=n),
        "rec": _putter(lab, "rec", dirs, env, [("assist/command", "rec"), ("vehicle/state", "rec"),
                                               ("driver/input", "rec"), ("metrics/live", "rec")], count=n),
        "sim": _putter(lab, "sim", dirs, env, [("driver/input", "sim"), ("vehicle/state", "sim"),
                                               ("assist/command", "sim"), ("metrics/live", "sim")], count=n),
    }
    for p in put.values():
        p.wait(lambda o: "done" in o or "error" in o, 60)
        assert any("done" in o for o in p.items), p.items
    # each session's last unrestricted put arrived at both probes, so everything before it did too
    for probe in (at_sim, at_ctl):
        for h in put:
            probe.wait(lambda o, h=h: o.get("sample") == "metrics/live" and o["payload"] == f"{h}-{n - 1}", 30)

    def senders(probe, key):
        return {p.split("-")[0] for p in probe.payloads(key)}

    assert senders(at_sim, "assist/command") == {"ctl"}         # rec (remote) and sim (local) refused
    assert senders(at_sim, "driver/input") == {"sim"}           # ctl and rec refused
    assert senders(at_sim, "vehicle/state") == {"sim"}
    assert senders(at_ctl, "driver/input") == {"sim"}           # ctl's own (local) refused too
    assert senders(at_ctl, "vehicle/state") == {"sim"}
    assert len(at_sim.payloads("assist/command")) == n          # nothing allowed was lost


def test_mutual_tls_refuses_a_foreign_certificate_and_plain_tcp(secure_lab):
    lab, dirs, env, certs, rogue = secure_lab

    def tls(d: Path, name: str) -> list[str]:
        return [f'transport/link/tls/root_ca_certificate="{d / "ca.pem"}"',
                f'transport/link/tls/connect_certificate="{d / (name + ".pem")}"',
                f'transport/link/tls/connect_private_key="{d / (name + ".key")}"',
                "transport/link/tls/enable_mtls=true"]

    at_sim = _probe(lab, "sim", dirs, env, ["metrics/live"])
    ep = f"tls/{lab.addr['sim']}:7447"
    good = _putter(lab, "rec", dirs, env, [("metrics/live", "good")], connect=ep, mode="client",
                   sets=tls(certs, "recording-pc"), count=20)
    bad = _putter(lab, "rec", dirs, env, [("metrics/live", "bad")], connect=ep, mode="client",
                  sets=tls(rogue, "recording-pc"), count=20)
    plain = _putter(lab, "rec", dirs, env, [("metrics/live", "plain")], connect=f"tcp/{lab.addr['sim']}:7447",
                    mode="client", count=20)
    for p in (good, bad, plain):
        p.wait(lambda o: "done" in o or "error" in o, 60)
    assert any("done" in o for o in good.items), good.items
    assert any("error" in o for o in bad.items), f"a certificate of another CA was accepted: {bad.items}"
    assert any("error" in o for o in plain.items), f"plain tcp was accepted on the lab network: {plain.items}"
    at_sim.wait(lambda o: o.get("payload") == "good-19", 30)
    assert not [p for p in at_sim.payloads("metrics/live") if not p.startswith("good")]


def test_up_tls_runs_each_host_profile_on_its_tested_tls_config(tmp_path, monkeypatch):
    """``ecopilot up --profile deploy/lab/<host>.toml --tls``: the router takes the host's
    ``zenoh-<host>-tls.json5`` (the config the tests above run) and listens for the other PCs on
    ``tls/<address>:7447`` as that config does; without certificates it is a one-line error naming
    the missing file and make-certs.sh, before anything starts."""
    import zenoh

    from services.errors import InputError
    from services.runtime.profile import load_launch_profile, with_tls

    d = _host_dir(tmp_path, "host", tmp_path / "certs")
    monkeypatch.chdir(d)
    for name in HOSTS.values():
        prof = load_launch_profile(f"deploy/lab/{name}.toml")
        with pytest.raises(InputError, match=r"--tls: .*certs/ca\.pem.* does not exist.*make-certs\.sh"):
            with_tls(prof)
    subprocess.run([str(REPO / "deploy/lab/make-certs.sh"), str(tmp_path / "certs")], check=True, capture_output=True)
    for name in HOSTS.values():
        prof = load_launch_profile(f"deploy/lab/{name}.toml")
        tls = with_tls(prof)
        assert tls.router.config == f"deploy/lab/zenoh-{name}-tls.json5"
        cfg = json.loads(zenoh.Config.from_file(tls.router.config).get_json("listen/endpoints"))
        assert sorted(tls.router.listen) == sorted(cfg) and any(e.startswith("tls/") for e in cfg)
        assert "tcp/127.0.0.1:7447" in tls.router.listen       # this host's services stay on loopback
    with pytest.raises(InputError, match=r"--tls: .*\[router\] config"):
        with_tls(load_launch_profile(REPO / "deploy/sim.toml"))
