"""`runtime.transport: tcp` + `runtime.curve_keys` in the config reach the process-mode runtime:
a whole run works over CURVE-secured tcp on loopback, and a caller without the keys is refused."""

import json
import subprocess
import sys

import msgpack
import pytest
from support import ROOT, SMOKE

from fedhub import cli, config

CALL = msgpack.packb({"v": 1, "kind": "call", "id": 1, "method": "spec", "args": [],
                      "kwargs": {}})


def test_fedhub_up_over_tcp_with_curve_keys_and_a_keyless_caller_is_refused(tmp_path):
    # Prepare: keys, and a run that dumps the actors' endpoints when round 1 is dispatched and
    # tries the same call without and with the client keys against one of them.
    keys = tmp_path / "keys"
    assert cli.main(["keys", str(keys)]) == 0
    run_dir = tmp_path / "run"
    probe = tmp_path / "probe.json"
    script = (
        "import json, sys, msgpack, zmq\n"
        "from fedhub import config\nfrom fedhub.job import driver as run, prepare\n"
        f"cfg = config.load({str(SMOKE)!r}, ['run.rounds=2', 'runtime.transport=tcp',\n"
        f"                  'runtime.curve_keys={keys}'])\n"
        "def on_dispatch(t, system, topo):\n"
        "    if t != 1: return\n"
        "    rows = system.actors()\n"
        "    from fedhub.runtime.keys import load_keys\n"
        f"    k = load_keys({str(keys)!r})\n"
        "    addr = next(r['address'] for r in rows if r['name'] == 'explorer-c0-0')\n"
        "    ctx = zmq.Context(); out = {'rows': rows}\n"
        "    for label, curve, wait in (('keyless', None, 1500),\n"
        "            ('keyed', (k.client_public, k.client_secret, k.server_public), 20000)):\n"
        "        s = ctx.socket(zmq.DEALER); s.linger = 0\n"
        "        if curve: s.curve_publickey, s.curve_secretkey, s.curve_serverkey = curve\n"
        f"        s.connect(addr); s.send({CALL!r})\n"
        "        out[label] = bool(s.poll(wait))\n"
        "    ctx.destroy(0)\n"
        f"    open({str(probe)!r}, 'w').write(json.dumps(out))\n"
        f"prepare.new_run_dir(cfg, {str(run_dir)!r})\n"
        f"s = run.train(cfg, {str(run_dir)!r}, on_dispatch=on_dispatch)\n"
        "sys.exit(0 if s['rounds'] == 2 else 3)\n")
    # Execute (in a subprocess: one process-mode supervisor per process)
    p = subprocess.run([sys.executable, "-c", script], cwd=ROOT, capture_output=True, text=True,
                       timeout=240)
    # Assert: the run finished, every actor served on tcp://127.0.0.1, the keyless call went
    # unanswered (refused by CURVE) while the same call with the client keys was answered.
    assert p.returncode == 0, p.stderr[-3000:]
    got = json.loads(probe.read_text())
    assert got["rows"] and all(r["address"].startswith("tcp://127.0.0.1:") for r in got["rows"])
    assert got["keyless"] is False and got["keyed"] is True
    events = [json.loads(x) for x in (run_dir / "events.jsonl").read_text().splitlines()]
    assert any(e["kind"] == "run_finished" for e in events)


def test_transport_fields_are_checked():
    cfg = config.load(SMOKE, ["runtime.transport=tcp", "runtime.host=127.0.0.1"])
    assert (cfg.runtime.transport, cfg.runtime.host, cfg.runtime.curve_keys) == \
        ("tcp", "127.0.0.1", None)
    with pytest.raises(config.ConfigError, match="runtime.curve_keys"):
        config.load(SMOKE, ["runtime.curve_keys=/some/keys"])  # CURVE needs tcp
    with pytest.raises(config.ConfigError, match="runtime.transport"):
        config.load(SMOKE, ["runtime.transport=udp"])


def test_a_keys_folder_without_keys_is_refused_before_the_run_dir_is_made(tmp_path, capsys):
    from fedhub import cli

    # Execute
    rc = cli.main(["up", "smoke", "--no-tui", "--run-dir", str(tmp_path / "run"), "--set",
                   "runtime.transport=tcp", "--set", f"runtime.curve_keys={tmp_path / 'nokeys'}"])
    # Assert: a config error naming the field and `fedhub keys`; nothing created
    err = capsys.readouterr().err
    assert rc == 2 and "runtime.curve_keys" in err and "fedhub keys" in err, err
    assert not (tmp_path / "run").exists()
