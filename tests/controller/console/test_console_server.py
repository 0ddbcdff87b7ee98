"""The console's server without a browser: its security rule, its API against a real service
(ServiceCore behind a real OperatorServer, lockstep), the status fields it relies on, and
the decimation of long traces."""

from __future__ import annotations

import asyncio
import json

import numpy as np
import pytest

from controller.console import cli as C
from controller.console import library as L


# -- security ----------------------------------------------------------------------------------
@pytest.mark.parametrize("host, loopback", [("127.0.0.1", True), ("127.0.0.2", True), ("::1", True),
                                            ("localhost", True), ("0.0.0.0", False), ("::", False),
                                            ("192.168.1.20", False), ("console.lab", False)])
def test_only_loopback_literals_count_as_local(host, loopback):
    assert C.is_loopback(host) is loopback


def test_non_loopback_needs_token_and_curve():
    C.check_security("127.0.0.1", None, None, None)
    with pytest.raises(C.ConsoleConfigError, match="operator token.*and CURVE keys"):
        C.check_security("0.0.0.0", None, None, None)
    with pytest.raises(C.ConsoleConfigError, match="CURVE keys") as exc:
        C.check_security("0.0.0.0", "x" * 32, "console.key_secret", None)
    assert "operator token" not in str(exc.value)
    C.check_security("0.0.0.0", "x" * 32, "console.key_secret", "server.key")


def test_console_refuses_to_listen_beyond_loopback_in_one_line(capsys, monkeypatch):
    from controller.cli import main

    monkeypatch.delenv(C.TOKEN_ENV, raising=False)
    assert main(["console", "--listen", "0.0.0.0:8080"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "refusing to listen on 0.0.0.0" in err
    assert main(["console", "--listen", "8080"]) == 2
    assert "expected HOST:PORT" in capsys.readouterr().err


def test_short_token_is_refused(tmp_path):
    f = tmp_path / "token"
    f.write_text("short\n")
    with pytest.raises(C.ConsoleConfigError, match="at least 16"):
        C.read_token(str(f))


# -- library -----------------------------------------------------------------------------------
def test_decimate_keeps_every_peak():
    rng = np.random.default_rng(1)
    t = np.arange(100_000) * 1e-3
    y = rng.standard_normal(t.size)
    y[31_337] = 9.0
    y[77_001] = -8.0
    tt, yy = L.decimate(t, y, 1000)
    assert len(tt) <= 1000 and np.all(np.diff(tt) >= 0)
    assert max(yy) == 9.0 and min(yy) == -8.0
    assert tt[yy.index(9.0)] == pytest.approx(31.337)


@pytest.mark.parametrize("name", ["../etc/passwd.h5", "a/b.h5", "x.txt", ""])
def test_run_names_never_leave_the_recording_dir(tmp_path, name):
    with pytest.raises(L.LibraryError):
        L.run_path(tmp_path, name)


# -- the API against a real service ----------------------------------------------------------------
TOKEN = "t0ken-for-the-console-tests"


async def _api(server_endpoints, body):
    from aiohttp import ClientSession
    from aiohttp.test_utils import TestServer

    from controller.console.bridge import ServiceBridge
    from controller.console.server import Console

    bridge = ServiceBridge(*server_endpoints, timeout_s=5.0)
    console = Console(bridge, token=TOKEN)
    async with TestServer(console.app, host="127.0.0.1") as srv:
        async with ClientSession(base_url=str(srv.make_url(""))) as http:
            for _ in range(200):                 # the first status snapshot
                if bridge.snapshot:
                    break
                await asyncio.sleep(0.05)
            return await body(http, bridge)


def test_api_commands_tokens_and_refusals(operator_service):
    client, core = operator_service({"loop": {"clock": "lockstep"}})
    endpoints = (core_endpoint(client), client_telemetry(core))
    auth = {"X-Operator-Token": TOKEN, "X-Shaketable": "1"}

    async def body(http, bridge):
        out = {}
        out["no_token"] = (await http.get("/api/runs")).status
        out["wrong_token"] = (await http.get("/api/runs", headers={"X-Operator-Token": "nope" * 5})).status
        r = await http.post("/api/command", json={"cmd": "arm"}, headers={"X-Operator-Token": TOKEN})
        out["no_header"] = r.status
        out["state_after_refused_post"] = core.state.value
        r = await http.post("/api/command", json={"cmd": "start"}, headers=auth)
        out["start_unloaded"] = await r.json()
        out["direct_start"] = client.call("start")      # the same command from an independent client
        r = await http.post("/api/command", json={"cmd": "load", "args": {"record": "nacc1", "scale": 0.25}},
                            headers=auth)
        out["load"] = await r.json()
        r = await http.post("/api/command", json={"cmd": "arm"}, headers=auth)
        out["arm"] = await r.json()
        r = await http.post("/api/command", json={"cmd": "load", "args": {"scale": "big"}}, headers=auth)
        out["bad_args"] = await r.json()
        r = await http.get("/api/preview", params={"record": "nacc1", "scale": "10", "mass_kg": "0"}, headers=auth)
        out["preview"] = await r.json()
        out["traversal"] = (await http.get("/api/runs/..%2Fx.h5/report", headers=auth)).status
        out["cookie"] = (await http.get(f"/?token={TOKEN}", allow_redirects=False)).status
        async with http.ws_connect("/ws", headers={"X-Operator-Token": TOKEN}) as ws:
            # Lockstep time is frozen outside a run, so no telemetry flows: the hello and the
            # once-a-second status snapshot are what a page sees here.
            for _ in range(20):
                msg = json.loads((await ws.receive(timeout=10)).data)
                out[msg["kind"]] = msg
                if "hello" in out and out.get("status", {}).get("data", {}).get("state") == "ARMED":
                    break
        return out

    out = asyncio.run(_api(endpoints, body))
    assert out["no_token"] == 401 and out["wrong_token"] == 401
    assert out["no_header"] == 403 and out["state_after_refused_post"] == "IDLE"
    # The refusal reaches the page exactly as the service gave it.
    direct = out["direct_start"]
    assert out["start_unloaded"]["ok"] is False
    assert out["start_unloaded"]["error"] == {"code": direct.error_code, "message": direct.error_message}
    assert out["load"]["ok"] and out["load"]["result"]["record"] == "nacc1"
    assert out["arm"]["ok"] and out["arm"]["state"] == "ARMED" and core.state.value == "ARMED"
    assert out["bad_args"] == {"ok": False, "state": None,
                               "error": {"code": "bad_args", "message": out["bad_args"]["error"]["message"]}}
    assert "scale" in out["bad_args"]["error"]["message"]
    # Preview: the same verdict as the motion library the service's load uses.
    from controller import motion
    from drivers.rig import load_rig

    ref = motion.check_feasibility(motion.prepare(motion.resolve("nacc1"), 1000, scale=10.0),
                                   load_rig(), 0.0, raise_if_infeasible=False)
    p = out["preview"]
    assert p["feasible"] is False and p["max_scale"] == pytest.approx(ref.max_scale)
    assert [c["ok"] for c in p["checks"]] == [c.ok for c in ref.checks]
    assert out["traversal"] == 404
    assert out["cookie"] == 302
    assert out["hello"]["link"]["up"] is True and out["hello"]["status"]["state"] in ("IDLE", "ARMED")
    assert out["status"]["data"]["state"] == "ARMED"
    assert out["status"]["data"]["loaded"]["record"] == "nacc1"


def core_endpoint(client) -> str:
    return client.endpoint


def client_telemetry(core) -> str:
    return core.on_telemetry.__self__.telemetry_endpoint


def test_status_carries_valve_mode_limits_and_paths(operator_service):
    from drivers.rig import load_rig

    client, core = operator_service({"loop": {"clock": "lockstep"}})
    s = client.check("status")
    assert s["valve_mode"] == "disabled"            # IDLE: valve disabled
    assert s["hydraulics"] == {"output": "on", "off_output": False}
    table = load_rig().table
    assert s["ratings"] == {"stroke_m": table.stroke_m, "velocity_limit_m_s": table.velocity_limit_m_s,
                            "force_limit_n": table.force_limit_n}
    assert s["limits"]["command_limit_v"] == pytest.approx(10.0)
    client.check("load", record="nacc1", scale=0.25, mass_kg=5000.0)
    client.check("arm")
    s = client.check("status")
    assert s["valve_mode"] == "hold"                # ARMED: the valve is enabled at HOLD
    limits = client.check("get_params")["safety_limits"]
    for k in ("stroke_m", "velocity_limit_m_s", "accel_limit_m_s2", "force_limit_n", "valve_saturation_v"):
        assert s["limits"][k] == limits[k]
    assert s["paths"]["recording_dir"].endswith("runs0")


def _watch(bridge, until, timeout_s: float = 10.0) -> None:
    import time

    published = []
    loop = asyncio.new_event_loop()
    bridge.start(loop, published.append)
    try:
        deadline = time.monotonic() + timeout_s
        while not until(bridge) and time.monotonic() < deadline:
            loop.run_until_complete(asyncio.sleep(0.05))
    finally:
        bridge.close()
        loop.close()


def test_bridge_reaches_a_curve_service_only_with_keys(operator_service, tmp_path):
    from controller.console.bridge import ServiceBridge
    from controller.service import keys

    server_pub, server_sec = keys.generate(tmp_path / "server", "server")
    _, console_sec = keys.generate(tmp_path / "allowed", "console")
    any_port = "tcp://127.0.0.1:*"
    client, core = operator_service({"loop": {"clock": "lockstep"}, "operator": {
        "command_endpoint": any_port, "telemetry_endpoint": any_port,
        "curve_secret_key_path": str(server_sec), "curve_authorized_dir": str(tmp_path / "allowed")}})
    endpoints = (core.on_telemetry.__self__.command_endpoint, client_telemetry(core))

    with_keys = ServiceBridge(*endpoints, curve_secret_key_path=str(console_sec),
                              curve_server_key=str(server_pub), timeout_s=2.0)
    _watch(with_keys, lambda b: b.snapshot is not None)
    assert with_keys.snapshot["state"] == "IDLE" and with_keys.link["up"] is True

    without = ServiceBridge(*endpoints, timeout_s=0.5)
    _watch(without, lambda b: "handshake" in b.link["message"] or "unreachable" in b.link["message"])
    assert without.snapshot is None and without.link["up"] is False
    assert "handshake" in without.link["message"] or "no reply" in without.link["message"]
