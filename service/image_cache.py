"""The viewer's image cache: each stream's last frame's encoded images, within one byte budget.

The engine (``uniad.service.engine``) keeps the six encoded images of every stream's last
accepted frame for the viewer's camera endpoint. All streams together hold at most ``limit``
bytes: beyond it the images of the streams updated least recently are dropped (their results
stay); a frame larger than the whole budget is not kept; a limit of 0 keeps none.

An entry is keyed by stream id and belongs to one stream object (``owner``): a stream that was
deleted and registered again under the same id does not see, or drop, its predecessor's images.
Not thread-safe on its own: the engine calls it under its lock.
"""

from __future__ import annotations

from collections import OrderedDict


class ImageCache:
    """``{stream id: (owner, images, bytes)}``, least recently updated first."""

    def __init__(self, limit: int) -> None:
        self.limit = int(limit)
        self._entries: OrderedDict[str, tuple[object, dict[str, bytes], int]] = OrderedDict()
        self._bytes = 0

    @property
    def bytes(self) -> int:
        """Bytes of encoded images held now (all streams)."""
        return self._bytes

    def put(self, key: str, owner: object, images: dict[str, bytes]) -> None:
        """Keep ``images`` as stream ``key``'s last frame's (replacing any entry of that id),
        then drop the least recently updated entries until the cache fits its limit."""
        self._pop(key)
        size = sum(len(b) for b in images.values())
        if size > self.limit:
            return
        self._entries[key] = (owner, dict(images), size)
        self._bytes += size
        while self._bytes > self.limit:
            _, (_, _, old) = self._entries.popitem(last=False)
            self._bytes -= old

    def get(self, key: str, owner: object) -> dict[str, bytes]:
        """The last-frame images of stream ``key`` held for ``owner`` ({} if none)."""
        entry = self._entries.get(key)
        return dict(entry[1]) if entry is not None and entry[0] is owner else {}

    def drop(self, key: str, owner: object) -> None:
        """Forget stream ``key``'s images if they are ``owner``'s."""
        entry = self._entries.get(key)
        if entry is not None and entry[0] is owner:
            self._pop(key)

    def _pop(self, key: str) -> None:
        entry = self._entries.pop(key, None)
        if entry is not None:
            self._bytes -= entry[2]
