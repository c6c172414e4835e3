"""JSON from untrusted peers: parsed with a nesting limit, every parser failure one exception.

``json.loads`` recurses once per nesting level and raises ``RecursionError`` (not a
``ValueError``) past the interpreter's recursion limit, so ``[[[[...`` became a 500. Here
:func:`loads` turns that, bad UTF-8 and any syntax error into :class:`JSONError` (a
``json.JSONDecodeError``, so FastAPI answers its ``json_invalid`` 422), and refuses documents
nested deeper than :data:`MAX_DEPTH` (the service's largest document, a calibration, is 4 levels
deep). The parse itself is bounded: the C scanner stops at the recursion limit, and the input is
bounded by the body limit. HTTP (frames' ``meta``, ``PUT /v1/streams/{id}``) and zenoh share it.
"""

from __future__ import annotations

import json
from typing import Any

#: Deepest nesting of objects and arrays accepted (the service's documents are at most 4 deep).
MAX_DEPTH = 32


class JSONError(json.JSONDecodeError):
    """The input is not a JSON document this service accepts; ``msg`` says why."""

    def __init__(self, msg: str, doc: str = "", pos: int = 0) -> None:
        super().__init__(msg, doc, pos)


def _too_deep(max_depth: int) -> JSONError:
    return JSONError(
        f"JSON nested deeper than {max_depth} levels of objects and arrays; "
        "the service's documents are at most 4 levels deep"
    )


def depth(obj: Any) -> int:
    """Nesting depth of a parsed document (a scalar: 0, ``[]``: 1, ``[[1]]``: 2); iterative."""
    deepest = 0
    stack = [(obj, 1)]
    while stack:
        node, level = stack.pop()
        if isinstance(node, dict):
            children: Any = node.values()
        elif isinstance(node, list):
            children = node
        else:
            continue
        deepest = max(deepest, level)
        stack.extend((child, level + 1) for child in children)
    return deepest


def loads(raw: bytes | bytearray | str, max_depth: int = MAX_DEPTH) -> Any:
    """``json.loads`` that raises only :class:`JSONError`: bad syntax, bad UTF-8, or nesting
    deeper than ``max_depth``."""
    try:
        obj = json.loads(raw)
    except RecursionError:
        raise _too_deep(max_depth) from None
    except json.JSONDecodeError as e:
        raise JSONError(e.msg, e.doc, e.pos) from None
    except (ValueError, TypeError) as e:  # UnicodeDecodeError, a BOM-less UTF-16 guess, ...
        raise JSONError(f"not UTF-8 JSON text ({e})") from None
    if depth(obj) > max_depth:
        raise _too_deep(max_depth)
    return obj
