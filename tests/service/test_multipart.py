"""service.multipart: the frames endpoint's body parser, checked against Starlette's form parser
(python-multipart) on the same bodies, and on the malformed bodies it must refuse."""

from __future__ import annotations

import asyncio
import random

import httpx
import pytest
from starlette.datastructures import Headers, UploadFile
from starlette.formparsers import MultiPartParser

from uniad.service.multipart import MultipartError, boundary_of, parse_multipart


def _body(files: list) -> tuple[bytes, str]:
    req = httpx.Request("POST", "http://127.0.0.1/x", files=files)
    return req.read(), req.headers["content-type"]


def _starlette(body: bytes, ctype: str) -> list[tuple[str, str | None, bytes]]:
    async def run() -> list[tuple[str, str | None, bytes]]:
        async def stream():
            for i in range(0, len(body), 4096):
                yield body[i : i + 4096]

        form = await MultiPartParser(Headers({"content-type": ctype}), stream()).parse()
        out = []
        for k, v in form.multi_items():
            if isinstance(v, UploadFile):
                out.append((k, v.filename, await v.read()))
            else:
                out.append((k, None, v.encode()))
        await form.close()
        return out

    return asyncio.run(run())


def test_same_parts_as_starlettes_parser_on_random_binary_bodies() -> None:
    rng = random.Random(0)
    for trial in range(30):
        files = []
        for i in range(rng.randint(1, 8)):
            n = rng.choice([0, 1, 2, 100, 5000, 70000])
            data = bytes(rng.getrandbits(8) for _ in range(n))
            if trial % 3 == 0 and n > 10:  # bytes that look like line breaks and dashes
                data = data[:5] + b"\r\n--\r\n\r\n" + data[5:]
            if rng.random() < 0.3:
                files.append((f"field {i}", (None, data.hex())))
            else:
                files.append((f"CAM_{i}", (f"img {i}.jpg", data, "image/jpeg")))
        body, ctype = _body(files)
        ours = [(p.name, p.filename, p.data) for p in parse_multipart(body, boundary_of(ctype))]
        assert ours == _starlette(body, ctype), trial


def test_content_type_filename_quoting_preamble_and_epilogue() -> None:
    b = b"XyZ"
    body = (
        b"preamble\r\n--XyZ\r\n"
        b'Content-Disposition: form-data; name="a \\"b\\""; filename="f; g.png"\r\n'
        b"Content-Type: image/png\r\n\r\nDATA\r\n--XyZ  \r\n"
        b"content-disposition: FORM-DATA; name=meta\r\n\r\n{}\r\n--XyZ--\r\nepilogue"
    )
    p = parse_multipart(body, b)
    assert [(x.name, x.filename, x.content_type, x.data) for x in p] == [
        ('a "b"', "f; g.png", "image/png", b"DATA"),
        ("meta", None, None, b"{}"),
    ]
    assert boundary_of('multipart/form-data; charset=utf-8; boundary="XyZ"') == b"XyZ"


@pytest.mark.parametrize(
    "body, why",
    [
        (b"no boundary here", "does not contain"),
        (b'--B\r\nContent-Disposition: form-data; name="a"\r\n\r\ndata', "ends inside"),
        (b"--B\r\nContent-Disposition: form-data; name=a", "headers do not end"),
        (b"--B\r\nContent-Type: text/plain\r\n\r\nx\r\n--B--", "Content-Disposition"),
        (b"--B\r\nContent-Disposition: form-data\r\n\r\nx\r\n--B--", "no name"),
        (b"--Bjunk\r\n", "line break"),
        (b"--B\r\nbroken header\r\n\r\nx\r\n--B--", "malformed part header"),
    ],
)
def test_malformed_bodies_are_refused_with_a_reason(body: bytes, why: str) -> None:
    with pytest.raises(MultipartError, match=why):
        parse_multipart(body, b"B")


def test_limits_and_content_types() -> None:
    part = b'--B\r\nContent-Disposition: form-data; name="a"\r\n\r\nx\r\n'
    assert len(parse_multipart(part * 3 + b"--B--", b"B", max_parts=3)) == 3
    with pytest.raises(MultipartError, match="more than 3 parts"):
        parse_multipart(part * 4 + b"--B--", b"B", max_parts=3)
    for bad in ("application/json", "multipart/form-data", "multipart/form-data; boundary="):
        with pytest.raises(MultipartError):
            boundary_of(bad)
