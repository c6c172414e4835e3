"""The bytes of a stream state (``uniad.runtime.stream_state.StreamState``): the snapshot
layout, and its reader, which trusts nothing in the bytes.

Torch-free (numpy and the standard library only).

Binary format (``to_bytes``), version 3 (version 2 snapshots, which lack
``lidar_extrinsic``, are read too, as the model's default extrinsic)::

    b"UNIADSS1" | uint32 little-endian n | n bytes UTF-8 JSON header | np.savez archive

The header holds the scalars (``format``, ``version``, ``model``, ``scene``,
``last_timestamp_us``, ``next_track_id``, ``frame_index``, ``prev_bev_valid``,
``has_prev_pose``, ``has_calibration``, ``array_names``); the archive holds every array with
its dtype, one uncompressed (stored) ``.npy`` member per array. The round trip is exact.

Restoring a snapshot (``from_bytes``) trusts nothing in it (the bytes may come from anyone who
can reach the service), and reads it so that its memory and time are bounded by the snapshot's
own size before anything is allocated:

1. the JSON header (at most ``MAX_HEADER_BYTES``): exactly the keys above, each of its type
   and range (ints are ints, not bools or floats; ``last_timestamp_us`` null or in
   [0, ``MAX_TIMESTAMP_US``]; ``next_track_id`` in [1, ``MAX_COUNTER``]; ``frame_index`` in
   [0, ``MAX_COUNTER``]; flags are booleans; ``scene`` null or a string of at most
   ``MAX_SCENE_CHARS`` characters; ``model`` a string, the runtime's own when it is given),
   the pose flag, the timestamp and ``prev_bev_valid`` agreeing, ``array_names`` the arrays the
   flags imply;
2. the zip archive from its central directory, before any member is read: one end record
   without zip64 or comment, exactly the expected members (no unknown, missing or repeated
   name), each stored (no compression: nothing can inflate), not encrypted, and its declared
   size exactly that of its field's dtype and shape (with ``sym``, the model's shape symbols)
   plus the ``.npy`` header numpy writes for them (without ``sym``: at most the archive);
3. each member with a bounded read, its ``.npy`` header (at most ``MAX_NPY_HEADER`` bytes)
   parsed by numpy (``read_array_header_1_0``) and required to state the field's dtype
   (native byte order, no objects) and shape, then the bytes copied as that array (no pickle,
   no allocation the snapshot did not pay for);
4. the values a later step relies on: every float finite; ``track_mask`` 0/1; live slots with
   unique ids in [1, ``next_track_id``), free slots with id 0; labels in [0, C); missed times
   >= 0; the previous pose a rigid transform within ``MAX_GLOBAL_M``; the calibration as
   ``parse_camera`` accepts it at registration.

Anything else raises :class:`StateError` (``bad_state``) and nothing is changed.
"""

from __future__ import annotations

import io
import json
import math
import struct
import zipfile
from typing import Any

import numpy as np

from uniad.conventions import CAMERAS
from uniad.runtime.validation import MAX_GLOBAL_M, MAX_LIDAR_OFFSET_M, FrameError

STATE_MAGIC = b"UNIADSS1"
STATE_FORMAT = "uniad-stream-state"
STATE_VERSION = 3
#: Older versions ``from_bytes`` still reads: version -> the ARRAY_FIELDS it lacks (zeros).
STATE_VERSIONS_READ: dict[int, tuple[str, ...]] = {2: ("lidar_extrinsic",), 3: ()}

#: Array fields of StreamState with their dtype (shape symbols in the class docstring).
ARRAY_FIELDS: dict[str, str] = {
    "track_query": "float32",
    "track_ref": "float32",
    "track_mask": "bool",
    "track_ids": "int64",
    "track_scores": "float32",
    "track_labels": "int64",
    "track_boxes": "float32",
    "track_missed_s": "float64",
    "memory": "float32",
    "memory_mask": "float32",
    "prev_bev": "float32",
    "official_prev": "float64",
    "lidar_extrinsic": "float64",
}
#: ``official_prev``: what an official-conventions model keeps of the previous frame
#: (``uniad.official``): the can_bus position (0-2) and yaw in degrees (3) that the next
#: frame's deltas subtract (they survive a reset, as in the official model), the previous
#: interval's ego-frame velocity (4-6) and 1.0 when it is known (7). Zeros for other models.
OFFICIAL_PREV_LEN = 8
#: ``lidar_extrinsic``: the stream's own LiDAR -> ego calibration, translation (3) and w x y z
#: quaternion (4), for an official-conventions model (registration ``lidar``); all zeros: the
#: model's (manifest ``runtime.lidar2ego``).
LIDAR_EXTRINSIC_LEN = 7
#: Arrays that are not per track slot.
_NOT_PER_SLOT = ("prev_bev", "official_prev", "lidar_extrinsic")
#: Arrays a snapshot holds only with ``has_prev_pose`` / ``has_calibration``: (dtype, shape).
POSE_ARRAYS: dict[str, tuple[str, tuple[int, ...]]] = {"prev_ego2global": ("float64", (4, 4))}
CALIBRATION_ARRAYS: dict[str, tuple[str, tuple[int, ...]]] = {
    "calib_intrinsic": ("float64", (len(CAMERAS), 3, 3)),
    "calib_translation": ("float64", (len(CAMERAS), 3)),
    "calib_rotation": ("float64", (len(CAMERAS), 4)),
}
#: The keys of a snapshot's JSON header (all of them, nothing else).
HEADER_KEYS = frozenset(
    {
        "format", "version", "model", "scene", "last_timestamp_us", "next_track_id",
        "frame_index", "prev_bev_valid", "has_prev_pose", "has_calibration", "array_names",
    }
)  # fmt: skip

#: Limits of a restored snapshot (see the module docstring): the JSON header's size, a model
#: name's and a scene name's length (a frame's ``meta.scene`` has the same limit), the largest
#: timestamp (like a frame's ``meta.timestamp``), the largest ``next_track_id`` and
#: ``frame_index`` (integers that every JSON client reads exactly), an ``.npy`` member header.
MAX_HEADER_BYTES = 64 * 1024
MAX_MODEL_CHARS = 256
MAX_SCENE_CHARS = 256
MAX_TIMESTAMP_US = 2**62
MAX_COUNTER = 2**53
MAX_NPY_HEADER = 4096
_ZIP_END = struct.Struct("<4s4H2LH")  # end of central directory record
_CENTRAL_BYTES_PER_MEMBER = 512  # 46 + name + extras: numpy writes about 100


def array_specs(
    sym: dict[str, int] | None,
    has_prev_pose: bool = True,
    has_calibration: bool = True,
    version: int = STATE_VERSION,
) -> dict[str, tuple[np.dtype, tuple[int, ...] | None]]:
    """``{array name: (dtype, shape)}`` of a snapshot of ``version`` with these flags; shapes of
    the model with shape symbols ``sym`` (None: the shape of ARRAY_FIELDS is not known)."""
    shapes = array_shapes(sym) if sym is not None else {}
    lacks = STATE_VERSIONS_READ[version]
    specs: dict[str, tuple[np.dtype, tuple[int, ...] | None]] = {
        n: (np.dtype(dt), shapes.get(n)) for n, dt in ARRAY_FIELDS.items() if n not in lacks
    }
    extra = {
        **(POSE_ARRAYS if has_prev_pose else {}),
        **(CALIBRATION_ARRAYS if has_calibration else {}),
    }
    specs.update({n: (np.dtype(dt), shape) for n, (dt, shape) in extra.items()})
    return specs


def array_shapes(sym: dict[str, int]) -> dict[str, tuple[int, ...]]:
    """The shape of each of ARRAY_FIELDS for a model with shape symbols ``sym``."""
    nt, d, mem, hw = sym["Nt"], sym["D"], sym["L"], sym["H"] * sym["W"]
    return {
        "track_query": (nt, 2 * d),
        "track_ref": (nt, 3),
        "track_mask": (nt,),
        "track_ids": (nt,),
        "track_scores": (nt,),
        "track_labels": (nt,),
        "track_boxes": (nt, 9),
        "track_missed_s": (nt,),
        "memory": (nt, mem, d),
        "memory_mask": (nt, mem),
        "prev_bev": (hw, d),
        "official_prev": (OFFICIAL_PREV_LEN,),
        "lidar_extrinsic": (LIDAR_EXTRINSIC_LEN,),
    }


class StateError(FrameError):
    """A state blob or object that does not fit this runtime (code ``bad_state``)."""

    def __init__(self, message: str) -> None:
        super().__init__("bad_state", message)


def write_snapshot(header: dict[str, Any], arrays: dict[str, np.ndarray]) -> bytes:
    """The bytes of a snapshot: ``header`` (the scalars of HEADER_KEYS but ``format``,
    ``version`` and ``array_names``, which are added here) and ``arrays`` (name -> array)."""
    full = {**header, "format": STATE_FORMAT, "version": STATE_VERSION}
    full["array_names"] = sorted(arrays)
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    head = json.dumps(full, sort_keys=True).encode("utf-8")
    return STATE_MAGIC + struct.pack("<I", len(head)) + head + buf.getvalue()


def read_snapshot(
    blob: bytes, sym: dict[str, int] | None = None, model: str | None = None
) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
    """``(header, arrays)`` of a snapshot, checked in the four steps of the module docstring;
    raises :class:`StateError` at the first thing wrong. ``sym``: the model's shape symbols
    (None: the shapes the archive states, still bounded by its size); ``model``: the model
    name the snapshot must carry (None: not checked). Arrays an older version lacks are
    zeros."""
    blob = bytes(blob)
    if len(blob) < 12 or blob[:8] != STATE_MAGIC:
        raise StateError(
            "not a stream state snapshot (bad magic); send the bytes that GET .../state returned"
        )
    (n,) = struct.unpack("<I", blob[8:12])
    if n > MAX_HEADER_BYTES or 12 + n > len(blob):
        raise StateError(
            f"stream state header of {n} bytes is longer than the snapshot or the "
            f"{MAX_HEADER_BYTES} bytes allowed; the snapshot is truncated or not one of "
            "this service"
        )
    try:
        header = json.loads(blob[12 : 12 + n].decode("utf-8"))
    except (UnicodeDecodeError, ValueError, RecursionError) as e:
        raise StateError(f"stream state header is not valid JSON: {e}") from None
    flags = _check_header(header)
    version = header["version"]
    if model is not None and header["model"] != model:
        raise StateError(
            f"the state was made by model {header['model']!r}, this runtime serves "
            f"{model!r}; start a new stream (or restore a snapshot made by the same model)"
        )
    specs = array_specs(sym, *flags, version=version)
    arrays = _read_arrays(blob[12 + n :], specs)
    shapes = array_shapes(sym) if sym is not None else {}
    for name in STATE_VERSIONS_READ[version]:  # fields an older version lacks: zeros
        arrays[name] = np.zeros(
            shapes.get(name, (LIDAR_EXTRINSIC_LEN,)), np.dtype(ARRAY_FIELDS[name])
        )
    _check_values(header, arrays, sym)
    return header, arrays


# --- restore checks (module docstring, steps 1-4) -------------------------------------------------
def _is_int(v: Any) -> bool:
    return type(v) is int  # JSON ints only: not bools, not floats


def _text(v: Any, what: str, limit: int, nullable: bool) -> None:
    if v is None and nullable:
        return
    if not isinstance(v, str) or len(v) > limit or (not nullable and not v):
        kind = "null or a string" if nullable else "a non-empty string"
        raise StateError(f"snapshot {what} must be {kind} of at most {limit} characters")
    try:
        v.encode("utf-8")
    except UnicodeEncodeError:
        raise StateError(f"snapshot {what} is not valid Unicode (lone surrogates)") from None


def _check_header(h: Any) -> tuple[bool, bool]:
    """Step 1: every header field's type and range; -> (has_prev_pose, has_calibration)."""
    if not isinstance(h, dict):
        raise StateError(f"stream state header must be a JSON object, got {type(h).__name__}")
    if (
        h.get("format") != STATE_FORMAT
        or not _is_int(h.get("version"))
        or h["version"] not in STATE_VERSIONS_READ
    ):
        raise StateError(
            f"unsupported stream state format {h.get('format')!r} version "
            f"{h.get('version')!r}; this runtime reads {STATE_FORMAT} versions "
            f"{sorted(STATE_VERSIONS_READ)}"
        )
    missing, unknown = sorted(HEADER_KEYS - h.keys()), sorted(h.keys() - HEADER_KEYS)
    if missing or unknown:
        raise StateError(
            f"stream state header has missing key(s) {missing} and unknown key(s) "
            f"{[k[:40] for k in unknown[:5]]}; send the bytes of GET .../state unchanged"
        )
    _text(h["model"], "model", MAX_MODEL_CHARS, nullable=False)
    _text(h["scene"], "scene", MAX_SCENE_CHARS, nullable=True)
    ts = h["last_timestamp_us"]
    if ts is not None and not (_is_int(ts) and 0 <= ts <= MAX_TIMESTAMP_US):
        raise StateError(
            f"snapshot last_timestamp_us must be null or an integer in [0, {MAX_TIMESTAMP_US}] "
            f"(microseconds), got {_short(ts)}"
        )
    for key, lo in (("next_track_id", 1), ("frame_index", 0)):
        v = h[key]
        if not (_is_int(v) and lo <= v <= MAX_COUNTER):
            raise StateError(
                f"snapshot {key} must be an integer in [{lo}, {MAX_COUNTER}], got {_short(v)}"
            )
    for key in ("prev_bev_valid", "has_prev_pose", "has_calibration"):
        if type(h[key]) is not bool:
            raise StateError(f"snapshot {key} must be true or false, got {_short(h[key])}")
    if not (h["has_prev_pose"] == (ts is not None) == h["prev_bev_valid"]):
        raise StateError(
            "snapshot has_prev_pose, prev_bev_valid and last_timestamp_us disagree (a stream "
            "has all three after its first frame and none before it)"
        )
    names = sorted(array_specs(None, h["has_prev_pose"], h["has_calibration"], h["version"]))
    if h["array_names"] != names:
        raise StateError(
            f"snapshot array_names must be {names} for its has_prev_pose / has_calibration "
            "flags; the snapshot is truncated or edited"
        )
    return h["has_prev_pose"], h["has_calibration"]


def _short(v: Any) -> str:
    r = repr(v)
    return r if len(r) <= 40 else r[:37] + "..."


def _read_arrays(
    archive: bytes, specs: dict[str, tuple[np.dtype, tuple[int, ...] | None]]
) -> dict[str, np.ndarray]:
    """Steps 2 and 3: the archive's members, checked before each is read, read bounded."""
    if len(archive) < _ZIP_END.size:
        raise StateError("stream state arrays are missing; the snapshot is truncated")
    sig, disk, cd_disk, n_disk, n_total, cd_size, cd_offset, comment = _ZIP_END.unpack(
        archive[-_ZIP_END.size :]
    )
    end = len(archive) - _ZIP_END.size
    if (
        sig != b"PK\x05\x06"
        or comment
        or disk
        or cd_disk
        or n_disk != n_total
        or n_total != len(specs)
        or cd_size > len(specs) * _CENTRAL_BYTES_PER_MEMBER
        or cd_offset + cd_size != end
        or archive[end - 20 : end - 16] == b"PK\x06\x07"  # a zip64 locator: numpy writes none
    ):
        raise StateError(
            f"stream state arrays are not the archive of {len(specs)} arrays this service "
            "writes (end record, member count or directory size); the snapshot is truncated "
            "or edited"
        )
    out: dict[str, np.ndarray] = {}
    try:
        with zipfile.ZipFile(io.BytesIO(archive)) as zf:
            infos = zf.infolist()
            names = [i.filename for i in infos]
            want = {f"{n}.npy": n for n in specs}
            unknown = sorted(set(names) - set(want))
            missing = sorted(set(want) - set(names))
            if unknown or missing or len(set(names)) != len(names):
                raise StateError(
                    f"stream state archive has unknown member(s) {[u[:40] for u in unknown[:5]]}, "
                    f"missing member(s) {missing} or repeated ones; expected exactly "
                    f"{sorted(want)}"
                )
            for info in infos:
                name = want[info.filename]
                dtype, shape = specs[name]
                _check_member(info, name, dtype, shape, len(archive))
                with zf.open(info) as f:
                    data = f.read(info.file_size + 1)
                if len(data) != info.file_size:
                    raise StateError(f"stream state array {name} is truncated")
                out[name] = _npy_array(data, name, dtype, shape)
    except StateError:
        raise
    except Exception as e:  # noqa: BLE001 - any archive failure (zipfile, CRC) is a bad snapshot
        raise StateError(f"stream state arrays are unreadable: {type(e).__name__}: {e}") from None
    return out


def _check_member(
    info: zipfile.ZipInfo, name: str, dtype: np.dtype, shape: tuple[int, ...] | None, total: int
) -> None:
    if info.compress_type != zipfile.ZIP_STORED or info.flag_bits & 0x1:
        raise StateError(
            f"stream state array {name} is compressed or encrypted (zip method "
            f"{info.compress_type}); snapshots store their arrays uncompressed, as "
            "GET .../state returns them"
        )
    if info.file_size != info.compress_size or info.file_size > total:
        raise StateError(
            f"stream state array {name} declares {info.file_size} bytes but stores "
            f"{info.compress_size} (of a {total}-byte archive); the snapshot is edited"
        )
    if shape is not None:
        nbytes = math.prod(shape) * dtype.itemsize
        if info.file_size - nbytes not in _npy_header_sizes(dtype, shape):
            raise StateError(
                f"stream state array {name} declares {info.file_size} bytes; the model's "
                f"{dtype} {shape} is {nbytes} bytes plus its .npy header; the snapshot is of "
                "another model or edited"
            )


def _npy_header_sizes(dtype: np.dtype, shape: tuple[int, ...]) -> set[int]:
    """The sizes of the .npy header numpy writes for this dtype and shape (C or Fortran order)."""
    sizes = set()
    for fortran in (False, True):
        buf = io.BytesIO()
        d = {"descr": np.lib.format.dtype_to_descr(dtype), "fortran_order": fortran, "shape": shape}
        np.lib.format.write_array_header_1_0(buf, d)
        sizes.add(len(buf.getvalue()))
    return sizes


def _npy_array(
    data: bytes, name: str, dtype: np.dtype, shape: tuple[int, ...] | None
) -> np.ndarray:
    fmt = np.lib.format
    bio = io.BytesIO(data)
    try:
        version = fmt.read_magic(bio)
        read = {(1, 0): fmt.read_array_header_1_0, (2, 0): fmt.read_array_header_2_0}[version]
        got_shape, fortran, got_dtype = read(bio, max_header_size=MAX_NPY_HEADER)
    except (ValueError, KeyError, SyntaxError, TypeError, RecursionError, MemoryError):
        raise StateError(f"stream state array {name} is not an .npy array") from None
    if got_dtype != dtype or got_dtype.hasobject:
        raise StateError(f"state field {name} has dtype {got_dtype.str}, expected {dtype.str}")
    if shape is not None and got_shape != shape:
        raise StateError(f"state field {name} has shape {got_shape}, the model needs {shape}")
    offset = bio.tell()
    count = math.prod(got_shape)
    if offset + count * dtype.itemsize != len(data):
        raise StateError(
            f"stream state array {name} holds {len(data) - offset} data bytes, its header "
            f"{got_dtype} {got_shape} needs {count * dtype.itemsize}"
        )
    flat = np.frombuffer(data, dtype=dtype, count=count, offset=offset)
    if fortran:
        return flat.reshape(got_shape[::-1]).T.copy()
    return flat.reshape(got_shape).copy()


def _check_values(
    header: dict[str, Any], arrays: dict[str, np.ndarray], sym: dict[str, int] | None
) -> None:
    """Step 4: the values a later step relies on."""
    for name, arr in arrays.items():
        if arr.dtype.kind == "f" and not np.isfinite(arr).all():
            raise StateError(f"state field {name} contains NaN or infinity")
    shapes = {n: arrays[n].shape for n in ARRAY_FIELDS}
    nt = shapes["track_mask"]
    per_slot = [n for n in ARRAY_FIELDS if n not in _NOT_PER_SLOT]
    if len(nt) != 1 or any(shapes[n][:1] != nt for n in per_slot):
        raise StateError(f"state track fields disagree on the number of slots: {shapes}")
    mask_bytes = arrays["track_mask"].view(np.uint8)
    if (mask_bytes > 1).any():
        raise StateError("state field track_mask must hold only 0 and 1 (false / true)")
    live = arrays["track_mask"]
    ids = arrays["track_ids"]
    nxt = header["next_track_id"]
    if (ids[~live] != 0).any():
        raise StateError("state field track_ids: free slots (track_mask false) must have id 0")
    live_ids = ids[live]
    if ((live_ids < 1) | (live_ids >= nxt)).any() or len(np.unique(live_ids)) != len(live_ids):
        raise StateError(
            f"state field track_ids: live slots need distinct ids in [1, next_track_id={nxt})"
        )
    labels = arrays["track_labels"]
    n_classes = sym["C"] if sym is not None else np.iinfo(np.int64).max
    if ((labels < 0) | (labels >= n_classes)).any():
        raise StateError(f"state field track_labels must be class indices in [0, {n_classes})")
    if (arrays["track_missed_s"] < 0).any():
        raise StateError("state field track_missed_s must be >= 0 (seconds)")
    if "prev_ego2global" in arrays:
        _check_pose(arrays["prev_ego2global"])
    op = arrays["official_prev"]
    if op.shape != (OFFICIAL_PREV_LEN,) or op[7] not in (0.0, 1.0):
        raise StateError(
            f"state field official_prev must be {OFFICIAL_PREV_LEN} numbers ending in 0 or 1"
        )
    if (np.abs(op[:3]) > MAX_GLOBAL_M).any() or abs(op[3]) > 360.0 or (np.abs(op[4:7]) > 1e4).any():
        raise StateError(
            f"state field official_prev: position beyond {MAX_GLOBAL_M:g} m, yaw beyond 360 "
            "degrees or velocity beyond 1e4 m/s"
        )
    le = arrays["lidar_extrinsic"]
    if le.shape != (LIDAR_EXTRINSIC_LEN,) or (
        le.any()
        and (np.abs(le[:3]).max() > MAX_LIDAR_OFFSET_M or abs(np.linalg.norm(le[3:]) - 1) > 1e-6)
    ):
        raise StateError(
            f"state field lidar_extrinsic must be {LIDAR_EXTRINSIC_LEN} zeros or a translation "
            f"within {MAX_LIDAR_OFFSET_M:g} m and a unit w x y z quaternion"
        )


def _check_pose(m: np.ndarray) -> None:
    r = m[:3, :3]
    rigid = (
        np.array_equal(m[3], [0.0, 0.0, 0.0, 1.0])
        and np.allclose(r.T @ r, np.eye(3), atol=1e-6)
        and abs(float(np.linalg.det(r)) - 1.0) < 1e-6
    )
    if not rigid:
        raise StateError(
            "state field prev_ego2global must be a rigid transform (rotation, translation)"
        )
    if (np.abs(m[:3, 3]) > MAX_GLOBAL_M).any():
        raise StateError(f"state field prev_ego2global: position beyond {MAX_GLOBAL_M:g} m")
