"""Zenoh access control (issue 29, finding 2) through real services on 127.0.0.1.

With ``UNIAD_ZENOH_AUTH_FILE`` (zenoh's user/password dictionary) a peer without valid
credentials gets no zenoh session with the service at all: zenoh refuses the link in its
handshake, so the peer's ``zenoh.open`` returns a session that has no peer (peer mode does not
fail the open) and every get / put / delete under the prefix goes nowhere. The generated access
control list lets the dictionary's users use the service's keys and nothing else; a
``UNIAD_ZENOH_ACL_FILE`` replaces it (here: a user who may only read statuses). Results carry
the ``request_id`` of the frame, and ``ZenohClient`` takes only the result of its own request:
a forged result on ``.../result`` (here through a zenoh router, the topology where another peer's
publication reaches the client) is ignored. With TLS and client certificates (mTLS), a peer
without a certificate signed by the configured CA gets no session.
"""

from __future__ import annotations

import json
import queue
import shutil
import subprocess
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import zenoh

from tests.fixtures.service import free_port, strip_timing
from uniad.clients.http_client import HttpClient, calibration_json
from uniad.clients.zenoh_client import ZenohClient
from uniad.wire import ClientError, decode_frame, dumps_json, zenoh_config

USERS = {"car-1": "pw-car-1-long", "viewer": "pw-viewer-long"}
API_KEY = "test-key-29"


def _start(nano_runtime: Any, **settings: Any) -> Any:
    from uniad.service.server import Service
    from uniad.service.settings import Settings

    conf = Settings(port=0, max_concurrent_streams=2, log_level="warning", **settings)
    return Service(conf, runtime=nano_runtime).start()


@pytest.fixture(scope="module")
def auth_file(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("zenoh-auth") / "users.txt"
    path.write_text("".join(f"{u}:{p}\n" for u, p in USERS.items()))
    return path


@pytest.fixture(scope="module")
def auth_service(nano_runtime: Any, auth_file: Path) -> Iterator[Any]:
    """The service with the HTTP key and zenoh user/password authentication (generated ACL)."""
    svc = _start(
        nano_runtime,
        zenoh_listen=[f"tcp/127.0.0.1:{free_port()}"],
        zenoh_auth_file=auth_file,
        api_key=API_KEY,
    )
    try:
        yield svc
    finally:
        svc.stop()


def _ep(svc: Any) -> str:
    return svc.settings.zenoh_listen[0]


def _raw(ep: str, user: str | None = None, password: str | None = None) -> Any:
    return zenoh.open(zenoh_config(connect=[ep], user=user, password=password))


def _replies(session: Any, key: str, payload: bytes | None = None) -> list[Any]:
    kwargs: dict[str, Any] = {"timeout": 5.0}
    if payload is not None:
        kwargs["payload"] = payload
    return list(session.get(key, **kwargs))


@pytest.mark.parametrize("mode", ["infer", "pubsub"])
def test_an_authenticated_peer_registers_a_stream_and_gets_results(
    auth_service, service_scene, reference_results, mode: str
) -> None:
    calibration, frames = service_scene
    sid = f"auth-{mode}"
    with ZenohClient(_ep(auth_service), sid, mode=mode, user="car-1", password=USERS["car-1"]) as c:
        assert c.register_stream(calibration)["created"] is True
        results = [c.send_frame(fr.images, fr.meta) for fr in frames[:2]]
        mine = c.send_frame(frames[2].images, {**frames[2].meta, "request_id": "my-frame-2"})
        assert c.status()["frames_processed"] == 3
    assert all(isinstance(r["request_id"], str) and r["request_id"] for r in results)
    assert results[0]["request_id"] != results[1]["request_id"]  # one per frame
    assert mine["request_id"] == "my-frame-2"
    assert [strip_timing(r) for r in [*results, mine]] == [
        strip_timing(r) for r in reference_results[:3]
    ]


@pytest.mark.parametrize("password", [None, "wrong-password"])
def test_a_peer_without_valid_credentials_gets_no_session(
    auth_service, service_scene, password: str | None
) -> None:
    """What zenoh does: the link is refused in the handshake; the peer's session opens (peer
    mode) but has no peer, so nothing it sends reaches the service and no query is answered."""
    calibration, frames = service_scene
    ep = _ep(auth_service)
    with HttpClient(auth_service.url, "http-owned", api_key=API_KEY) as h:
        h.register_stream(calibration)
        h.send_frame(frames[0].images, frames[0].meta)
        before = h.get_state()

        good = _raw(ep, "car-1", USERS["car-1"])
        bad = _raw(ep, "car-1" if password else None, password)
        try:
            assert list(good.info.peers_zid()) != []  # the control: same config, valid login
            assert list(bad.info.peers_zid()) == []
            assert _replies(bad, "uniad/http-owned/status") == []
            assert _replies(bad, "uniad/http-owned/state") == []  # no snapshot for it
            bad.delete("uniad/http-owned/calibration")
            bad.put("uniad/evil/calibration", dumps_json(calibration_json(calibration)))
            # the authenticated session's queries come after the bad one's puts had their
            # chance: the stream is still there, unchanged, and 'evil' was not registered
            status = json.loads(_replies(good, "uniad/http-owned/status")[0].ok.payload.to_bytes())
            assert status["frames_processed"] == 1
            (evil,) = _replies(good, "uniad/evil/status")
            assert json.loads(evil.err.payload.to_bytes())["error"]["code"] == "unknown_stream"
        finally:
            good.close()
            bad.close()
        assert h.get_state() == before
        assert h.status()["frames_processed"] == 1

    with pytest.raises(ClientError) as e:
        ZenohClient(
            ep, "x", user="car-1" if password else None, password=password, connect_timeout_s=1.0
        )
    assert e.value.code == "unreachable" and "credentials" in e.value.message


def test_an_acl_file_limits_what_an_authenticated_user_may_do(
    nano_runtime, auth_file: Path, tmp_path: Path, service_scene
) -> None:
    """``UNIAD_ZENOH_ACL_FILE``: car-1 may do everything under the prefix, viewer may only ask
    for statuses; what the ACL denies zenoh drops (no reply, no effect)."""
    calibration, frames = service_scene
    acl = {
        "enabled": True,
        "default_permission": "deny",
        "rules": [
            {
                "id": "use",
                "permission": "allow",
                "messages": [
                    "put",
                    "delete",
                    "query",
                    "reply",
                    "declare_subscriber",
                    "declare_queryable",
                ],
                "key_exprs": ["uniad/**"],
            },
            {
                "id": "read-status",
                "permission": "allow",
                "messages": ["query", "reply", "declare_queryable"],
                "key_exprs": ["uniad/*/status"],
            },
        ],
        "subjects": [
            {"id": "cars", "usernames": ["car-1"]},
            {"id": "viewers", "usernames": ["viewer"]},
        ],
        "policies": [
            {"rules": ["use"], "subjects": ["cars"]},
            {"rules": ["read-status"], "subjects": ["viewers"]},
        ],
    }
    acl_file = tmp_path / "acl.json5"
    acl_file.write_text(json.dumps(acl))
    svc = _start(
        nano_runtime,
        zenoh_listen=[f"tcp/127.0.0.1:{free_port()}"],
        zenoh_auth_file=auth_file,
        zenoh_acl_file=acl_file,
    )
    try:
        ep = _ep(svc)
        with ZenohClient(ep, "acl", user="car-1", password=USERS["car-1"]) as car:
            car.register_stream(calibration)
            car.send_frame(frames[0].images, frames[0].meta)
            with ZenohClient(ep, "acl", user="viewer", password=USERS["viewer"]) as viewer:
                assert viewer.status()["frames_processed"] == 1  # allowed
                with pytest.raises(ClientError) as e:  # denied: the query is not delivered
                    viewer.timeout_s = 2.0
                    viewer.get_state()
                assert e.value.code == "timeout"
                viewer.session.delete("uniad/acl/calibration")  # denied: dropped
                viewer.session.put("uniad/acl/frame", b"whatever")
            assert car.status()["frames_processed"] == 1  # the viewer changed nothing
            assert car.send_frame(frames[1].images, frames[1].meta)["frame_index"] == 1
    finally:
        svc.stop()


def _router(listen: str, connect: str) -> Any:
    conf = zenoh_config(listen=[listen], connect=[connect])
    conf.insert_json5("mode", '"router"')
    return zenoh.open(conf)


def test_a_spoofed_result_is_not_taken_by_the_client(
    live_service, service_scene, reference_results
) -> None:
    """Another zenoh session publishes forged results on the stream's result key (through a
    router, which forwards its clients' publications; a peer-mode service forwards nothing
    between its peers): the pubsub client takes only the result that carries its request id,
    the one the service published."""
    calibration, frames = service_scene
    router_ep = f"tcp/127.0.0.1:{free_port()}"
    router = _router(router_ep, live_service.settings.zenoh_listen[0])
    spoofer = zenoh.open(zenoh_config(connect=[router_ep], mode="client"))
    witness: queue.Queue = queue.Queue()

    def forge(sample: Any) -> None:  # answer each frame at once, before the service can
        _, meta = decode_frame(sample.payload.to_bytes())
        for rid in (None, "guessed-id"):
            forged = {
                "stream_id": "spoof",
                "request_id": rid,
                "timestamp": meta["timestamp"],
                "frame_index": 999,
                "tracks": [],
                "forged": True,
            }
            spoofer.put("uniad/spoof/result", dumps_json(forged))

    subs = [
        spoofer.declare_subscriber("uniad/spoof/frame", forge),
        spoofer.declare_subscriber(
            "uniad/spoof/result", lambda s: witness.put(json.loads(s.payload.to_bytes()))
        ),
    ]
    try:
        with ZenohClient(router_ep, "spoof", mode="pubsub", session_mode="client") as c:
            c.register_stream(calibration)
            got = [c.send_frame(fr.images, fr.meta) for fr in frames[:2]]
        seen = []
        while not witness.empty():
            seen.append(witness.get())
        assert sum(1 for r in seen if r.get("forged")) == 4  # the forgeries were delivered
        assert not any(r.get("forged") for r in got)
        assert [strip_timing(r) for r in got] == [strip_timing(r) for r in reference_results[:2]]
    finally:
        for s in subs:
            s.undeclare()
        spoofer.close()
        router.close()


def test_settings_refuse_an_http_key_with_an_open_unauthenticated_zenoh_port(tmp_path) -> None:
    """``UNIAD_API_KEY`` with zenoh listening beyond loopback and no zenoh authentication would
    leave every stream open over zenoh: refused at start-up, with what to set. An ACL file alone
    authenticates nobody (it may allow by default), so it does not count."""
    from pydantic import ValidationError

    from uniad.service.settings import Settings

    with pytest.raises(ValidationError) as e:
        Settings(api_key="k", zenoh_listen=["tcp/0.0.0.0:7447"])
    assert "UNIAD_ZENOH_AUTH_FILE" in str(e.value)
    Settings(api_key="k", zenoh_listen=["tcp/127.0.0.1:7447"])  # loopback: as before
    Settings(api_key="k", zenoh_listen=["tcp/0.0.0.0:7447"], zenoh_allow_unauthenticated=True)
    Settings(api_key="k", zenoh_enabled=False, zenoh_listen=["tcp/0.0.0.0:7447"])
    acl = tmp_path / "acl.json5"
    acl.write_text(
        '{"enabled": true, "default_permission": "allow", "rules": [], "subjects": [], "policies": []}'
    )
    with pytest.raises(ValidationError):
        Settings(api_key="k", zenoh_listen=["tcp/0.0.0.0:7447"], zenoh_acl_file=acl)


def _certs(tmp: Path) -> Path:
    """A CA and two certificates it signs (CN=uniad-service, CN=car-1) made with openssl."""

    def run(*args: str) -> None:
        subprocess.run(["openssl", *args], cwd=tmp, check=True, capture_output=True)

    run(
        "req",
        "-x509",
        "-newkey",
        "rsa:2048",
        "-nodes",
        "-keyout",
        "ca.key",
        "-out",
        "ca.pem",
        "-days",
        "2",
        "-subj",
        "/CN=uniad-test-ca",
    )
    (tmp / "san.cnf").write_text("subjectAltName=IP:127.0.0.1,DNS:localhost\n")
    for name in ("uniad-service", "car-1"):
        run(
            "req",
            "-newkey",
            "rsa:2048",
            "-nodes",
            "-keyout",
            f"{name}.key",
            "-out",
            f"{name}.csr",
            "-subj",
            f"/CN={name}",
        )
        run(
            "x509",
            "-req",
            "-in",
            f"{name}.csr",
            "-CA",
            "ca.pem",
            "-CAkey",
            "ca.key",
            "-CAcreateserial",
            "-out",
            f"{name}.pem",
            "-days",
            "2",
            "-extfile",
            "san.cnf",
        )
    return tmp


@pytest.mark.skipif(shutil.which("openssl") is None, reason="needs the openssl command")
def test_tls_with_client_certificates(nano_runtime, tmp_path: Path, service_scene) -> None:
    calibration, frames = service_scene
    d = _certs(tmp_path)
    svc = _start(
        nano_runtime,
        zenoh_listen=[f"tls/127.0.0.1:{free_port()}"],
        zenoh_tls_root_ca=d / "ca.pem",
        zenoh_tls_cert=d / "uniad-service.pem",
        zenoh_tls_key=d / "uniad-service.key",
    )
    try:
        ep = _ep(svc)
        with ZenohClient(
            ep, "tls", tls_root_ca=d / "ca.pem", tls_cert=d / "car-1.pem", tls_key=d / "car-1.key"
        ) as c:
            c.register_stream(calibration)
            assert c.send_frame(frames[0].images, frames[0].meta)["frame_index"] == 0
        with pytest.raises(ClientError) as e:  # no client certificate: no session
            ZenohClient(ep, "tls", tls_root_ca=d / "ca.pem", connect_timeout_s=1.0)
        assert e.value.code == "unreachable"
    finally:
        svc.stop()


def test_replay_and_serve_cli_take_the_zenoh_credentials(
    auth_service, small_world, tmp_path: Path, monkeypatch, capsys
) -> None:
    """``uniad replay --zenoh EP --zenoh-user U`` with ``$UNIAD_ZENOH_PASSWORD`` logs in;
    without a login the replay reports the refused link. ``uniad serve`` takes the flags."""
    import argparse

    from uniad.cli import main
    from uniad.dataset import NuScenesDataset
    from uniad.service.cli import register, settings_from_args

    scene = NuScenesDataset(small_world).scene_names()[0]
    args = ["replay", "--data", str(small_world), "--scene", scene, "--zenoh", _ep(auth_service),
            "--max-frames", "1", "--no-render"]  # fmt: skip
    monkeypatch.setenv("UNIAD_ZENOH_PASSWORD", USERS["car-1"])
    monkeypatch.delenv("UNIAD_ZENOH_USER", raising=False)
    out = tmp_path / "ok"
    assert main([*args, "--out", str(out), "--zenoh-user", "car-1", "--stream-id", "cli"]) == 0
    assert json.loads((out / "results.jsonl").read_text())["frame_index"] == 0
    monkeypatch.delenv("UNIAD_ZENOH_PASSWORD")
    capsys.readouterr()
    assert main([*args, "--out", str(tmp_path / "no"), "--stream-id", "cli-no"]) == 1
    assert "credentials" in capsys.readouterr().err

    parser = argparse.ArgumentParser()
    register(parser.add_subparsers())
    monkeypatch.setenv("UNIAD_ZENOH_PASSWORD", "svc-secret")
    ns = parser.parse_args(["serve", "--zenoh-auth-file", str(auth_service.settings.zenoh_auth_file),
                            "--zenoh-user", "svc", "--zenoh-listen", "tcp/0.0.0.0:7447"])  # fmt: skip
    s = settings_from_args(ns)
    assert s.zenoh_authenticated and s.zenoh_user == "svc"
    assert s.zenoh_password.get_secret_value() == "svc-secret"
