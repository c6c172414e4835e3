"""The viewer's image cache (``uniad.service.image_cache``): byte budget, order, ownership."""

from __future__ import annotations

from uniad.service.image_cache import ImageCache


def _images(n: int) -> dict[str, bytes]:
    return {"CAM_FRONT": b"x" * n}


def test_least_recently_updated_streams_are_dropped_first() -> None:
    a, b, c = object(), object(), object()
    cache = ImageCache(limit=250)
    cache.put("a", a, _images(100))
    cache.put("b", b, _images(100))
    cache.put("a", a, _images(100))  # "a" is now the most recently updated
    assert cache.bytes == 200
    cache.put("c", c, _images(100))  # over 250: "b" goes, not "a"
    assert cache.bytes == 200
    assert cache.get("b", b) == {}
    assert cache.get("a", a) == _images(100)
    assert cache.get("c", c) == _images(100)


def test_an_entry_belongs_to_one_stream_object() -> None:
    old, new = object(), object()
    cache = ImageCache(limit=1000)
    cache.put("s", old, _images(10))
    assert cache.get("s", new) == {}  # a stream registered again under the same id
    cache.drop("s", new)  # does not drop its predecessor's entry ...
    assert cache.bytes == 10
    cache.put("s", new, _images(20))  # ... but replaces it when it caches its own
    assert cache.bytes == 20
    assert cache.get("s", old) == {}
    cache.drop("s", new)
    assert cache.bytes == 0


def test_a_frame_larger_than_the_budget_is_not_kept_and_zero_keeps_none() -> None:
    s = object()
    cache = ImageCache(limit=50)
    cache.put("s", s, _images(40))
    cache.put("s", s, _images(60))  # replaces the old entry, then does not fit
    assert (cache.bytes, cache.get("s", s)) == (0, {})
    off = ImageCache(limit=0)
    off.put("s", s, _images(1))
    assert off.bytes == 0


def test_get_returns_a_copy() -> None:
    s = object()
    cache = ImageCache(limit=100)
    cache.put("s", s, _images(5))
    cache.get("s", s).clear()
    assert cache.get("s", s) == _images(5)
