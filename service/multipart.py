"""A multipart/form-data parser for whole, size-limited request bodies (RFC 7578 / RFC 2046).

The frames endpoint receives six camera images (about 1 MB for 1600 x 900 JPEGs) in one body.
Starlette's streaming form parser (python-multipart) took about 10 ms for such a body on the
build machine, as much as decoding the six images; this parser finds the boundaries with
``bytes.find`` over the body already read (bounded by ``UNIAD_MAX_BODY_BYTES``) and takes well
under a millisecond. It keeps what the endpoint needs: each part's name, its filename (a part
with a filename is a file part, one without is a text field), its content type and its bytes.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

_CRLF = b"\r\n"
# one parameter of a header value: name="quoted \" string" | name=token
_PARAM = re.compile(r';\s*([A-Za-z0-9_\-*]+)\s*=\s*("(?:[^"\\]|\\.)*"|[^;]*)')


class MultipartError(ValueError):
    """The body or its content type is not valid multipart/form-data (the message says why)."""


@dataclass(frozen=True)
class Part:
    """One part of a form: ``name``, ``filename`` (None for a text field), ``content_type``
    (None when the part has no Content-Type header) and its ``data``."""

    name: str
    filename: str | None
    content_type: str | None
    data: bytes


def _params(value: str) -> dict[str, str]:
    out = {}
    for m in _PARAM.finditer(value):
        v = m.group(2).strip()
        if len(v) >= 2 and v[0] == v[-1] == '"':
            v = re.sub(r"\\(.)", r"\1", v[1:-1])
        out[m.group(1).lower()] = v
    return out


def boundary_of(content_type: str) -> bytes:
    """The boundary of a ``multipart/form-data; boundary=...`` content type."""
    if not content_type.lower().startswith("multipart/form-data"):
        raise MultipartError(f"content type {content_type!r} is not multipart/form-data")
    b = _params(content_type).get("boundary", "")
    if not b or len(b) > 200:
        raise MultipartError("the content type has no (valid) boundary parameter")
    try:
        return b.encode("ascii")
    except UnicodeEncodeError:
        raise MultipartError("the multipart boundary is not ASCII") from None


def _part(headers: bytes, data: bytes) -> Part:
    fields: dict[str, str] = {}
    for line in headers.split(_CRLF):
        if not line:
            continue
        key, sep, value = line.partition(b":")
        if not sep:
            raise MultipartError(f"malformed part header {line[:60]!r}")
        fields[key.strip().decode("latin-1").lower()] = value.strip().decode("utf-8", "replace")
    disposition = fields.get("content-disposition", "")
    if not disposition.lower().startswith("form-data"):
        raise MultipartError("a part lacks its 'Content-Disposition: form-data' header")
    params = _params(disposition)
    if "name" not in params:
        raise MultipartError("a part's Content-Disposition has no name")
    return Part(params["name"], params.get("filename"), fields.get("content-type"), data)


def parse_multipart(body: bytes, boundary: bytes, max_parts: int = 16) -> list[Part]:
    """The parts of ``body`` in order; raises :class:`MultipartError` if it is malformed or
    has more than ``max_parts`` parts. Preamble and epilogue are ignored."""
    delim = b"--" + boundary
    pos = body.find(delim)
    if pos < 0:
        raise MultipartError("the body does not contain its boundary")
    parts: list[Part] = []
    pos += len(delim)
    while True:
        if body.startswith(b"--", pos):  # the close delimiter
            return parts
        while body[pos : pos + 1] in (b" ", b"\t"):  # transport padding (RFC 2046)
            pos += 1
        if not body.startswith(_CRLF, pos):
            raise MultipartError("a boundary is not followed by a line break")
        pos += 2
        if body.startswith(_CRLF, pos):  # a part without headers
            headers, start = b"", pos + 2
        else:
            end = body.find(_CRLF + _CRLF, pos)
            if end < 0:
                raise MultipartError("a part's headers do not end")
            headers, start = body[pos:end], end + 4
        nxt = body.find(_CRLF + delim, start)
        if nxt < 0:
            raise MultipartError("the body ends inside a part (no closing boundary)")
        if len(parts) >= max_parts:
            raise MultipartError(f"more than {max_parts} parts")
        parts.append(_part(headers, body[start:nxt]))
        pos = nxt + 2 + len(delim)
