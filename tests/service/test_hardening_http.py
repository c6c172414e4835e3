"""Issue 29, HTTP side: hostile input and unauthenticated peers get a documented 4xx (never a
5xx), errors keep or properly close the connection, slow clients are disconnected, foreign
Host / Origin headers are refused, the API key covers the schema and docs pages, and every
status an operation answers is in its OpenAPI ``responses``.

Every test runs against a real uvicorn server on 127.0.0.1 (ephemeral port)."""

from __future__ import annotations

import json
import shutil
import socket
import subprocess
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest

from uniad.clients.http_client import HttpClient, calibration_json

DEEP = 50_000  # far past Python's recursion limit (1000)


def _service(nano_runtime: Any, **kw: Any) -> Any:
    from uniad.service.server import Service
    from uniad.service.settings import Settings

    settings = Settings(port=0, zenoh_enabled=False, log_level="warning", **kw)
    return Service(settings, runtime=nano_runtime).start()


@pytest.fixture()
def service_factory(nano_runtime) -> Iterator[Any]:
    started: list[Any] = []

    def make(**kw: Any) -> Any:
        svc = _service(nano_runtime, **kw)
        started.append(svc)
        return svc

    yield make
    for svc in started:
        svc.stop()


def _files(images: dict[str, bytes], meta: Any) -> list:
    files = [(c, (f"{c}.jpg", b, "image/jpeg")) for c, b in images.items()]
    return [*files, ("meta", (None, meta if isinstance(meta, str) else json.dumps(meta)))]


def _raw(port: int, request: bytes, timeout: float = 10.0) -> bytes:
    """Send ``request`` on a fresh connection and read until the server closes it."""
    with socket.create_connection(("127.0.0.1", port), timeout=timeout) as s:
        s.sendall(request)
        out = b""
        while True:
            try:
                chunk = s.recv(65536)
            except ConnectionResetError:
                return out
            if not chunk:
                return out
            out += chunk


def _head(response: bytes) -> tuple[int, dict[str, str], bytes]:
    head, _, body = response.partition(b"\r\n\r\n")
    lines = head.decode("latin-1").split("\r\n")
    headers = {}
    for line in lines[1:]:
        k, _, v = line.partition(":")
        headers[k.strip().lower()] = v.strip()
    return int(lines[0].split()[1]), headers, body


# --- finding 5: deeply nested JSON -----------------------------------------------------------


def test_deeply_nested_json_is_a_4xx_and_leaves_the_stream_untouched(
    live_service, service_scene
) -> None:
    calibration, frames = service_scene
    url = live_service.url
    deep = "[" * DEEP + "]" * DEEP
    good = calibration_json(calibration)
    with HttpClient(url, "nested") as c:
        c.register_stream(calibration)
        c.send_frame(frames[0].images, frames[0].meta)
        before = c.get_state()
        meta = json.dumps(frames[1].meta)
        for name, bad in {
            "meta is a deep list": deep,
            "deep value in meta": meta[:-1] + ', "scene": ' + deep + "}",
            "deep inline calibration": meta[:-1] + ', "cameras": {"CAM_FRONT": ' + deep + "}}",
            "deep but within the recursion limit": meta[:-1]
            + ', "scene": '
            + "[" * 900
            + "]" * 900
            + "}",
        }.items():
            r = httpx.post(f"{url}/v1/streams/nested/frames", files=_files(frames[1].images, bad))
            assert r.status_code in (400, 422), (name, r.status_code, r.text[:300])
            assert r.json()["error"]["code"] in ("bad_meta", "invalid_meta"), name
        body = json.dumps(good)[:-1] + ', "extra": ' + deep + "}"
        for name, content in {
            "deep calibration": body,
            "deep camera": '{"cameras": {"CAM_FRONT": ' + deep + "}}",
            "deep top level": deep,
        }.items():
            r = httpx.put(
                f"{url}/v1/streams/nested",
                content=content,
                headers={"content-type": "application/json"},
            )
            assert r.status_code == 422, (name, r.status_code, r.text[:300])
            err = r.json()["error"]
            assert err["code"] == "validation_error" and "nested" in err["message"], (name, err)
        assert c.get_state() == before
        assert c.send_frame(frames[1].images, frames[1].meta)["frame_index"] == 1


# --- finding 6: a 500 closes the connection properly -----------------------------------------


def test_an_internal_error_is_json_and_says_connection_close(service_factory) -> None:
    svc = service_factory()

    def boom() -> None:
        raise RuntimeError("/secret/source/path.py exploded")

    svc.app.add_api_route("/boom", boom, include_in_schema=False)
    status, headers, body = _head(
        _raw(svc.port, b"GET /boom HTTP/1.1\r\nHost: 127.0.0.1\r\n\r\n")
    )  # the server closes the connection after the answer (_raw reads until then)
    assert status == 500
    assert headers.get("connection") == "close", headers
    err = json.loads(body)["error"]
    assert err["code"] == "internal_error" and "/secret" not in err["message"], err
    # a keep-alive client sees the close and reconnects: its next request succeeds
    with httpx.Client(base_url=svc.url) as client:
        assert client.get("/boom").status_code == 500
        assert client.get("/healthz").status_code == 200


def test_errors_keep_the_connection_usable(live_service) -> None:
    with socket.create_connection(("127.0.0.1", live_service.port), timeout=10) as s:
        f = s.makefile("rb")
        for _ in range(3):  # 404, 405, 422, then a good request on the same connection
            for path, method in (
                ("/nope", "GET"),
                ("/healthz", "POST"),
                ("/v1/streams/x" * 20, "GET"),
            ):
                s.sendall(f"{method} {path} HTTP/1.1\r\nHost: 127.0.0.1\r\n\r\n".encode())
                status = int(f.readline().split()[1])
                length = 0
                while (line := f.readline()) not in (b"\r\n", b""):
                    k, _, v = line.decode().partition(":")
                    assert k.lower() != "connection" or v.strip() != "close"
                    if k.lower() == "content-length":
                        length = int(v)
                f.read(length)
                assert 400 <= status < 500
        s.sendall(b"GET /healthz HTTP/1.1\r\nHost: 127.0.0.1\r\n\r\n")
        assert f.readline().split()[1] == b"200"


# --- finding 9: header and body read timeouts ------------------------------------------------


def test_slow_clients_are_disconnected(service_factory) -> None:
    svc = service_factory(header_timeout_s=1, body_timeout_s=1)
    socks = []
    try:
        for _ in range(20):  # slowloris: a request head that never ends
            s = socket.create_connection(("127.0.0.1", svc.port), timeout=10)
            s.sendall(b"GET /healthz HTTP/1.1\r\nHost: 127.0.0.1\r\nX-a: b\r\n")
            socks.append(s)
        body = socket.create_connection(("127.0.0.1", svc.port), timeout=10)  # a body that stalls
        body.sendall(
            b"PUT /v1/streams/slow HTTP/1.1\r\nHost: 127.0.0.1\r\n"
            b'Content-Type: application/json\r\nContent-Length: 1000\r\n\r\n{"cameras":'
        )
        chunked = socket.create_connection(("127.0.0.1", svc.port), timeout=10)
        chunked.sendall(
            b"PUT /v1/streams/slow HTTP/1.1\r\nHost: 127.0.0.1\r\n"
            b"Content-Type: application/json\r\nTransfer-Encoding: chunked\r\n\r\n2\r\n{}\r\n"
        )
        after = socket.create_connection(
            ("127.0.0.1", svc.port), timeout=10
        )  # keep-alive, then slow
        after.sendall(b"GET /healthz HTTP/1.1\r\nHost: 127.0.0.1\r\n\r\n")
        assert after.recv(65536).startswith(b"HTTP/1.1 200")
        after.sendall(b"GET /hea")
        for s in [*socks, body, chunked, after]:
            got = b""
            try:
                while chunk := s.recv(65536):  # raises TimeoutError if the server keeps it open
                    got += chunk
            except ConnectionResetError:
                pass
            if s in (body, chunked) and got:  # a stalled body is answered 408 before the close
                status, headers, payload = _head(got)
                assert status == 408 and headers.get("connection") == "close"
                assert json.loads(payload)["error"]["code"] == "request_timeout"
            else:
                assert got == b"", got[:200]
        assert httpx.get(f"{svc.url}/healthz").status_code == 200  # the server still serves
    finally:
        for s in socks:
            s.close()


# --- finding 10: Host allow-list and cross-origin refusal ------------------------------------


def test_foreign_host_headers_are_refused(live_service, service_factory) -> None:
    url, port = live_service.url, live_service.port
    for host in ("evil.example", f"evil.example:{port}", "127.0.0.1.evil.example", "[::2]"):
        r = httpx.get(f"{url}/v1/streams", headers={"Host": host})
        assert r.status_code == 400, (host, r.text)
        err = r.json()["error"]
        assert err["code"] == "bad_host" and "UNIAD_ALLOWED_HOSTS" in err["message"]
    for host in (f"localhost:{port}", f"127.0.0.1:{port}", "LOCALHOST", f"[::1]:{port}"):
        assert httpx.get(f"{url}/v1/streams", headers={"Host": host}).status_code == 200, host
    svc = service_factory(allowed_hosts=["uniad.example", "*.fleet.example"])
    for host, status in (
        ("uniad.example", 200),
        ("car7.fleet.example", 200),
        ("127.0.0.1", 400),
        ("evil.example", 400),
    ):
        assert httpx.get(f"{svc.url}/healthz", headers={"Host": host}).status_code == status, host


def test_cross_origin_unsafe_requests_are_refused(
    live_service, service_scene, service_factory
) -> None:
    calibration, frames = service_scene
    url = live_service.url
    evil = {"Origin": "http://evil.example"}
    with HttpClient(url, "csrf") as c:
        c.register_stream(calibration)
        c.send_frame(frames[0].images, frames[0].meta)
        before = c.get_state()
        fr = frames[1]
        for origin in ("http://evil.example", "null", f"http://localhost:{live_service.port + 1}"):
            r = httpx.post(
                f"{url}/v1/streams/csrf/frames",
                files=_files(fr.images, fr.meta),
                headers={"Origin": origin},
            )
            assert r.status_code == 403, (origin, r.text)
            err = r.json()["error"]
            assert err["code"] == "cross_origin" and "UNIAD_ALLOWED_ORIGINS" in err["message"]
        body = calibration_json(calibration)
        assert httpx.put(f"{url}/v1/streams/csrf", json=body, headers=evil).status_code == 403
        assert (
            httpx.put(f"{url}/v1/streams/csrf/state", content=before, headers=evil).status_code
            == 403
        )
        assert httpx.delete(f"{url}/v1/streams/csrf", headers=evil).status_code == 403
        assert httpx.put(f"{url}/v1/streams/csrf-new", json=body, headers=evil).status_code == 403
        assert httpx.get(f"{url}/v1/streams/csrf-new").status_code == 404
        assert c.get_state() == before and c.status()["frames_processed"] == 1
        assert httpx.get(f"{url}/v1/streams/csrf", headers=evil).status_code == 200  # safe method
        same = {"Origin": url}  # the page's own origin (the viewer) is fine
        r = httpx.post(
            f"{url}/v1/streams/csrf/frames", files=_files(fr.images, fr.meta), headers=same
        )
        assert r.status_code == 200 and r.json()["frame_index"] == 1
    svc = service_factory(allowed_origins=["https://console.example"])
    ok = httpx.put(
        f"{svc.url}/v1/streams/o",
        json=body,
        headers={"Origin": "https://console.example"},
    )
    assert ok.status_code == 201, ok.text
    assert httpx.delete(f"{svc.url}/v1/streams/o", headers=evil).status_code == 403


# --- finding 11: chunked bodies over the limit are 413 ---------------------------------------


def test_chunked_bodies_over_the_limit_are_413(service_factory, service_scene) -> None:
    calibration, _ = service_scene
    svc = service_factory(max_body_bytes=4096)

    def chunks() -> Iterator[bytes]:  # no Content-Length: counted while it arrives
        yield b'{"cameras": {"CAM_FRONT": "'
        for _ in range(20):
            yield b"x" * 1000
        yield b'"}}'

    for path in ("/v1/streams/big", "/v1/streams/big/state"):
        ctype = "application/json" if path.endswith("big") else "application/octet-stream"
        r = httpx.put(f"{svc.url}{path}", content=chunks(), headers={"content-type": ctype})
        assert r.status_code == 413, (path, r.text)
        assert r.json()["error"]["code"] == "payload_too_large"
    assert httpx.get(f"{svc.url}/v1/streams/big").status_code == 404
    assert (
        httpx.put(f"{svc.url}/v1/streams/big", json=calibration_json(calibration)).status_code
        == 201
    )


# --- finding 13: the key covers the schema and docs; the viewer takes no key from the URL -----

DOC_PAGES = ("/openapi.json", "/docs", "/redoc", "/docs/oauth2-redirect")


def test_api_key_covers_the_schema_and_docs_pages(live_service, service_factory) -> None:
    svc = service_factory(api_key="s3cret")
    for path in DOC_PAGES:
        r = httpx.get(svc.url + path)
        assert r.status_code == 401 and r.json()["error"]["code"] == "unauthorized", path
        assert httpx.get(svc.url + path, headers={"X-API-Key": "s3cret"}).status_code == 200, path
    assert "paths" in httpx.get(f"{svc.url}/openapi.json", headers={"X-API-Key": "s3cret"}).json()
    for path in DOC_PAGES:  # without a key (the default) they stay open
        assert httpx.get(live_service.url + path).status_code == 200, path


CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")


@pytest.mark.skipif(CHROMIUM is None, reason="chromium is not installed (apt-get install chromium)")
def test_viewer_takes_no_key_from_the_url(service_factory, service_scene, tmp_path: Path) -> None:
    from tests.service.test_viewer import FLAGS

    calibration, frames = service_scene
    svc = service_factory(api_key="s3cret")
    with HttpClient(svc.url, "v", api_key="s3cret") as c:
        c.register_stream(calibration)
        c.send_frame(frames[0].images, frames[0].meta)
    js = httpx.get(f"{svc.url}/viewer/viewer.js").text
    assert "localStorage" not in js  # the key is not kept beyond the tab
    cmd = [
        CHROMIUM, *FLAGS, f"--user-data-dir={tmp_path / 'profile'}",
        "--virtual-time-budget=8000", "--dump-dom", f"{svc.url}/viewer?stream=v&key=s3cret",
    ]  # fmt: skip
    dom = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    assert dom.returncode == 0, dom.stderr[-2000:]
    assert 'data-rendered="' not in dom.stdout, dom.stdout[:3000]
    assert "unauthorized" in dom.stdout, dom.stdout[:3000]


# --- finding 14: the schema documents what the server answers --------------------------------


def test_405_lists_every_method_of_the_path(live_service) -> None:
    url = live_service.url
    for path, allowed in (
        ("/v1/streams/x", {"GET", "PUT", "DELETE"}),
        ("/v1/streams/x/state", {"GET", "PUT"}),
        ("/v1/streams/x/frames", {"POST"}),
        ("/v1/streams", {"GET"}),
        ("/healthz", {"GET"}),
    ):
        r = httpx.request("PATCH", url + path)
        assert r.status_code == 405 and r.json()["error"]["code"] == "method_not_allowed"
        got = {m.strip() for m in r.headers["allow"].split(",")}
        assert got - {"HEAD"} == allowed, (path, r.headers["allow"])


def test_every_answered_status_is_documented(live_service, service_scene) -> None:
    calibration, frames = service_scene
    url = live_service.url
    schema = httpx.get(f"{url}/openapi.json").json()
    with HttpClient(url, "doc") as c:
        c.register_stream(calibration)
    fr = frames[0]
    evil = {"Origin": "http://evil.example"}
    cases: list[tuple[str, str, dict]] = [
        ("PUT", "/v1/streams/{stream_id}", {"content": b"\xff\xfe{", "headers": {"content-type": "application/json"}}),
        ("PUT", "/v1/streams/{stream_id}", {"content": b"cameras", "headers": {"content-type": "text/plain"}}),
        ("PUT", "/v1/streams/{stream_id}", {"content": b"{}", "headers": {"content-type": "application/json"}}),
        ("PUT", "/v1/streams/{stream_id}", {"json": calibration_json(calibration), "headers": evil}),
        ("POST", "/v1/streams/{stream_id}/frames", {"content": b"x", "headers": {"content-type": "text/plain"}}),
        ("POST", "/v1/streams/{stream_id}/frames", {"files": _files(fr.images, "{")}),
        ("POST", "/v1/streams/{stream_id}/frames", {"files": _files(fr.images, {"timestamp": -1})}),
        ("POST", "/v1/streams/{stream_id}/frames", {"files": _files(fr.images, fr.meta), "headers": evil}),
        ("PUT", "/v1/streams/{stream_id}/state", {"content": b"garbage"}),
        ("PUT", "/v1/streams/{stream_id}/state", {"content": b"x", "headers": evil}),
        ("DELETE", "/v1/streams/{stream_id}", {"headers": evil}),
        ("GET", "/v1/streams/{stream_id}", {"headers": {"Host": "evil.example"}}),
        ("GET", "/v1/streams/{stream_id}/bev.png", {"params": {"size": 1}}),
        ("GET", "/v1/streams/{stream_id}/cameras/{camera}", {}),
    ]  # fmt: skip
    for method, template, kw in cases:
        path = template.replace("{stream_id}", "doc").replace("{camera}", "CAM_TOP")
        r = httpx.request(method, url + path, **kw)
        documented = schema["paths"][template][method.lower()]["responses"]
        assert 400 <= r.status_code < 500, (method, path, r.status_code, r.text[:200])
        assert str(r.status_code) in documented, (method, template, r.status_code, r.text[:200])


def test_a_bug_inside_a_frame_job_is_a_500_without_internals(
    live_service, service_scene, monkeypatch
) -> None:
    """An exception the runtime did not expect (a bug) answers JSON 500 ``internal_error``
    naming no exception text or path, with ``Connection: close``; the next request works."""
    calibration, frames = service_scene
    rt = live_service.engine.runtime

    def broken(*args, **kwargs):
        raise RuntimeError("secret detail /srv/uniad/runtime.py")

    with httpx.Client(base_url=live_service.url, timeout=60) as c:
        c.put("/v1/streams/bug", json={"cameras": calibration}).raise_for_status()
        monkeypatch.setattr(rt, "step", broken)
        f = frames[0]
        files = [(cam, (f"{cam}.jpg", f.images[cam], "image/jpeg")) for cam in f.images]
        files.append(("meta", (None, json.dumps(f.meta))))
        r = c.post("/v1/streams/bug/frames", files=files)
        monkeypatch.undo()
        assert r.status_code == 500 and r.json()["error"]["code"] == "internal_error"
        assert "secret" not in r.text and "RuntimeError" not in r.text
        assert r.headers.get("connection") == "close"
        assert c.get("/v1/streams/bug").status_code == 200
        c.delete("/v1/streams/bug")
