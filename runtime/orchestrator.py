"""The torch-free runtime orchestrator: one exported model, many streams, explicit state.

Imports numpy, onnxruntime, OpenCV and the core ``uniad`` modules only (never torch). A frame
runs the seven task graphs of ``uniad.graph_spec.GRAPHS`` in order through a
:class:`~uniad.runtime.backend.Backend` (onnxruntime here; the torch backend of
``uniad.export.torch_backend`` has the same interface and is used for parity and benchmarks,
so what is measured is what is served)::

    rt = Runtime()                                   # the bundled model, or Runtime(models_dir)
    state = rt.new_state(calibration)                # {camera: CameraCalibration | dict}
    state, result = rt.step(state, frame)            # uniad.frame.Frame: images, pose, command
    blob = state.to_bytes(); state = StreamState.from_bytes(blob)

``step`` reads as its stages (docs/DESIGN.md "Task graphs"; docs/RUNTIME.md for the rules):

1. ``prepare``: validate the frame (``FrameError`` with a code; the state passed in is never
   modified, the step works on a copy), decide a reset (requested, scene change, time gap),
   ``prev2curr`` and the can-bus vector from the two ego poses (``uniad.ego_motion``), the
   images resized and normalised and the intrinsics scaled to the model input
   (``preprocess``), the track reference points compensated for the ego motion;
2. ``_encode_bev``: the ``bev_encoder`` graph with the previous BEV (zeros and
   ``prev_bev_valid = 0`` on a first frame); ``map`` starts beside tracking (``overlap``);
3. ``_track``: the ``track`` graph, the lifecycle (``tracker``), ``track_update`` (memory
   bank + QIM), the memory bank shifted in numpy;
4. the heads (``uniad.runtime.heads.project_heads``): the agents that get a motion /
   occupancy row, the map decode (thing queries below ``motion_map_score`` are masked out of
   motion), ``motion`` for the agents plus the ego row, ``planner`` (beside ``occ`` with
   ``overlap``) and ``occ``, thresholded and merged, the collision optimizer
   (``uniad.planning.optimize_plan``) on the raw plan;
5. ``_advance``: the state for the next frame; 6. the result dict
   (``uniad.runtime.heads.project_result``: docs/ARCHITECTURE.md schema minus ``stream_id``).

An official-conventions model (``uniad.official``) runs the same sequence; where it differs,
the stages call ``uniad.runtime.official_step`` (can_bus, lifecycle, result in the ego frame)
and ``uniad.runtime.official_heads.official_heads`` (step 4).
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Mapping
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from uniad.conventions import (
    BOX_VELOCITY,
    BEVGrid,
    decode_boxes,
)
from uniad.ego_motion import can_bus_vector, prev2curr
from uniad.frame import Frame
from uniad.geometry import transform
from uniad.graph_spec import graph_specs, official, symbols, velocity_update
from uniad.official import LIDAR2EGO_ROTATION, LIDAR2EGO_TRANSLATION, lidar2ego_matrix
from uniad.runtime.backend import (
    Backend,
    OnnxBackend,
    RunGraph,
    SubmitGraph,
    freeze_heap,
    overlap_threads,
)
from uniad.runtime.decode import Tracked
from uniad.runtime.heads import project_heads, project_result
from uniad.runtime.manifest import (
    ManifestError,
    RuntimeSettings,
    bundled_models_dir,
    config_differences,
    load_manifest,
    manifest_summary,
)
from uniad.runtime.official_heads import official_heads
from uniad.runtime.official_step import official_can_bus, official_result, official_track
from uniad.runtime.preprocess import CellsSeenCheck, preprocess_cameras, preprocess_official
from uniad.runtime.providers import default_provider, resolve_provider
from uniad.runtime.stream_state import StateError, StreamState, reset_reason
from uniad.runtime.tracker import compensate_refs, push_memory, sigmoid, update_tracks
from uniad.runtime.validation import (
    CameraCalibration,
    FrameError,
    check_can_signals,
    check_command,
    check_image_sizes,
    check_images,
    check_pose,
    check_timestamp,
    decode_image,
    encoded_image_size,
    parse_calibration,
    parse_lidar,
)

__all__ = [
    "Backend",
    "CameraCalibration",
    "Frame",
    "FrameError",
    "ManifestError",
    "OnnxBackend",
    "Runtime",
    "StateError",
    "StreamState",
    "decode_image",
    "encoded_image_size",
    "freeze_heap",
]

Trace = dict[str, dict[str, dict[str, np.ndarray]]]
Timing = dict[str, float]
F32 = np.float32


@dataclass
class Prepared:
    """A validated frame and the copy of the stream's state that the step updates.

    ``images`` (1, N, 3, Hi, Wi) float32 normalised; ``ego2img`` (1, N, 4, 4) for the model
    input size; ``prev2curr`` (4, 4) previous ego frame -> current one (identity on a first
    frame); ``can_bus`` (18,); ``dt`` seconds since the previous frame (0 on a first frame);
    ``command`` the index into ``COMMANDS``; ``ego2global`` (4, 4).
    """

    state: StreamState
    timestamp_us: int
    command: int
    ego2global: np.ndarray
    dt: float
    prev2curr: np.ndarray
    can_bus: np.ndarray
    images: np.ndarray
    ego2img: np.ndarray
    reset_reason: str | None
    scene: str | None
    bev_shift: np.ndarray | None = None  # official: (4,) uniad.official.bev_alignment


class Runtime:
    """Serves one exported model (see the module docstring).

    ``models_dir``: an export directory with ``manifest.json`` (None: ``$UNIAD_MODELS`` or the
    bundled ``models/uniad-nano``). ``threads``: onnxruntime intra-op threads per session.
    ``backend``: run the graphs elsewhere (e.g. ``uniad.export.torch_backend.TorchBackend``); the
    manifest still defines the model. ``provider`` / ``precision``: onnxruntime's execution
    provider ("auto" = openvino where installed, else cpu) and the graphs' precision ("auto" =
    the export's per-graph choice where it applies, else fp32; ``uniad.runtime.providers``).
    ``verify_files``: check every graph's sha256 on load. ``memory_arena``: see OnnxBackend.
    ``overlap``: run the graphs that do not depend on each other at the same time on a second
    thread (``map`` beside ``track`` + ``track_update``, ``planner`` beside ``occ``); the
    results are the same either way, only the wall time differs (timing_ms then holds each
    graph's own wall time, and the graphs' sum exceeds ``total``). None (the default): overlap
    on the cpu provider and with a given backend, not on openvino (OpenVINO sessions side by
    side slowed each other down: nano 49.6-53.9 ms overlapped against 47.6-51.1 ms one after
    another, build machine, 2 threads). ``graph_threads``: per-graph
    intra-op threads that override ``threads`` (OnnxBackend); by default, with ``overlap``,
    ``threads`` > 1 and a manifest whose ``runtime.overlap_split_threads`` is true (small,
    overhead-bound graphs: nano), the graphs that run side by side share the threads
    (``overlap_threads``).
    Raises :class:`ManifestError` for a directory that cannot be served.
    """

    def __init__(
        self,
        models_dir: str | Path | None = None,
        threads: int | None = None,
        backend: Backend | None = None,
        provider: str | None = None,
        verify_files: bool = True,
        memory_arena: bool = True,
        overlap: bool | None = None,
        graph_threads: Mapping[str, int] | None = None,
        precision: str = "auto",
    ) -> None:
        if backend is None:
            resolve_provider(provider)  # a bad name fails before the manifest is read
        self._side: ThreadPoolExecutor | None = None
        self._side_lock = threading.Lock()
        self.models_dir = Path(models_dir) if models_dir is not None else bundled_models_dir()
        self.manifest = load_manifest(self.models_dir, verify_files=verify_files)
        if backend is None:
            provider = default_provider(self.manifest, provider)
        if overlap is None:
            overlap = backend is not None or provider == "cpu"
        self.overlap = bool(overlap)
        self.config: dict[str, Any] = self.manifest["config"]
        self.sym = symbols(self.config)
        self.specs = graph_specs(self.config)
        self.grid = BEVGrid.from_dict(self.manifest["grid"])
        self.z_range = (
            float(self.config["bev"]["z_range"][0]),
            float(self.config["bev"]["z_range"][1]),
        )
        self.velocity_update = velocity_update(self.config["track"])
        #: official UniAD conventions (uniad.official): LiDAR frame, caffe BGR images, padding
        self.official = official(self.config)
        self.lidar2ego = lidar2ego_matrix(*self.settings_lidar2ego())
        rz = self.config.get("image_resize_hw")
        self.resize_hw = tuple(int(v) for v in rz) if rz else tuple(self.config["image_size_hw"])
        self.model_name = str(self.manifest["model"]["name"])
        self.model_version = str(self.manifest["model"]["version"])
        #: the manifest's runtime block (thresholds, offsets, optimizer), parsed once
        self.settings = RuntimeSettings.from_manifest(self.manifest)
        if backend is None:
            if (
                self.settings.overlap_split_threads
                and graph_threads is None
                and self.overlap
                and threads
                and threads > 1
            ):
                graph_threads = overlap_threads(threads)
            backend = OnnxBackend(
                self.models_dir,
                self.manifest,
                threads,
                provider,
                memory_arena,
                graph_threads,
                precision,
            )
        else:
            cfg = getattr(backend, "config", None)
            diff = [] if cfg is None else config_differences(cfg, self.config)
            if diff:
                raise ManifestError(
                    f"the backend's model config ({cfg.get('name')!r}) differs from the manifest's "
                    f"({self.config.get('name')!r}) in {self.models_dir} at "
                    f"{', '.join(diff[:6])}; build both from the same checkpoint"
                )
        self.backend: Backend = backend
        self._cells_seen = CellsSeenCheck(self.config, self.grid, (self.sym["Hi"], self.sym["Wi"]))

    # --- streams -----------------------------------------------------------------------------
    def summary(self) -> dict[str, Any]:
        """Manifest summary (``GET /v1/models``) and how this runtime runs it (``runtime``:
        execution provider, precision, whether graphs overlap; provider None for a custom
        backend)."""
        out = manifest_summary(self.manifest)
        out["runtime"] = {
            "provider": getattr(self.backend, "provider", None),
            "precision": getattr(self.backend, "precision", None),
            "graph_precision": getattr(self.backend, "graph_precision", None),
            "overlap": self.overlap,
        }
        return out

    def new_state(
        self, calibration: Mapping[str, Any] | None = None, lidar: Mapping[str, Any] | None = None
    ) -> StreamState:
        """A fresh stream; ``calibration`` maps the six cameras to CameraCalibration / dicts;
        ``lidar``: the stream's own LIDAR_TOP calibration ``{"translation", "rotation"}``
        (official-conventions models; default the model's ``runtime.lidar2ego``).

        Without a calibration, every frame must carry one inline (else ``missing_calibration``).
        Raises ``FrameError`` (``bad_calibration``, ``missing_camera``...) for a bad rig.
        """
        cal = parse_calibration(calibration) if calibration is not None else None
        state = StreamState.empty(self.model_name, self.sym, cal)
        if lidar is not None:
            state.lidar_extrinsic[:] = parse_lidar(lidar)
        return state

    def lidar2ego_of(self, state: StreamState) -> np.ndarray:
        """(4, 4) LiDAR -> ego of a stream: its own calibration, else the model's."""
        le = state.lidar_extrinsic
        return lidar2ego_matrix(le[:3], le[3:]) if le.any() else self.lidar2ego

    def load_state(self, blob: bytes) -> StreamState:
        """``StreamState.from_bytes`` plus the check that it fits this model (``bad_state``).

        The model's name and shape symbols go to ``from_bytes``, so a snapshot of another model
        (or a crafted one) is refused from its header and zip directory, before its arrays are
        read (``uniad.runtime.snapshot``, module docstring)."""
        state = StreamState.from_bytes(blob, sym=self.sym, model=self.model_name)
        state.check(self.model_name, self.sym)
        return state

    # --- one frame ---------------------------------------------------------------------------
    def step(
        self,
        state: StreamState,
        frame: Frame,
        include_map: bool = False,
        include_occupancy: bool = True,
        trace: Trace | None = None,
        stages_ms: Mapping[str, float] | None = None,
        queue_ms: float | None = None,
    ) -> tuple[StreamState, dict[str, Any]]:
        """Run one frame; returns the new state and the result dict (``state`` is untouched).

        ``include_map`` / ``include_occupancy`` only choose what the result carries (map and
        occupancy are always computed: motion and the planner need them); the omitted key is
        None. ``trace``, if given, receives ``{graph: {"inputs": ..., "outputs": ...}}`` and the
        runtime's own stages in the same form: ``prepare`` (the graphs' first inputs at full
        precision) and, for an official model, ``tracker`` (the official lifecycle's outputs)
        and ``official_heads`` (``OfficialHeads.trace``: the official key names).
        ``stages_ms``: the caller's own work on this frame before the step (the service's
        ``decode``), reported in ``timing_ms`` and counted into ``total``; ``queue_ms``: how
        long the frame waited before its work began, reported as ``queue`` (not in ``total``).
        Raises :class:`FrameError` for an invalid frame and :class:`StateError` for a state of
        another model.
        """
        t_start = time.perf_counter()
        timing: Timing = {}
        p = self.prepare(state, frame)
        timing["preprocess"] = _ms(t_start)
        if trace is not None:  # what the graphs' inputs were made from, at full precision
            trace["prepare"] = {
                "inputs": {},
                "outputs": {
                    "can_bus": np.array(p.can_bus, np.float64),
                    ("lidar2img" if self.official else "ego2img"): np.array(p.ego2img[0]),
                    "command": np.array(p.command, np.int64),
                    "prev2curr": np.array(p.prev2curr),
                    **({"bev_shift": np.array(p.bev_shift)} if p.bev_shift is not None else {}),
                },
            }
        bev = self._encode_bev(p, timing, trace)
        map_job = self._submit("map", {"bev": bev}, timing, trace)  # beside tracking (overlap)
        tracked = self._track(p, bev, timing, trace)
        if self.official:
            return self._step_official(
                p, bev, tracked, map_job(), timing, trace, include_map, include_occupancy,
                t_start, stages_ms, queue_ms,
            )  # fmt: skip
        heads = project_heads(
            *self._bound(timing, trace), bev, tracked, p.state, map_job, p.command, self.sym,
            self.settings, self.grid, timing,
        )  # fmt: skip
        frame_index = self._advance(p, bev)
        t0 = time.perf_counter()
        result = project_result(
            self._result_header(p, frame_index, timing), heads, p.state, self.grid,
            self.settings, p.command, include_map, include_occupancy,
        )  # fmt: skip
        timing["postprocess"] = _ms(t0)
        _finish_timing(timing, t_start, stages_ms, queue_ms)
        return p.state, result

    def _step_official(
        self,
        p: Prepared,
        bev: np.ndarray,
        tracked: Tracked,
        map_outputs: dict[str, np.ndarray],
        timing: Timing,
        trace: Trace | None,
        include_map: bool,
        include_occupancy: bool,
        t_start: float,
        stages_ms: Mapping[str, float] | None,
        queue_ms: float | None,
    ) -> tuple[StreamState, dict[str, Any]]:
        """An official model after tracking: the official heads (``runtime.official_heads``),
        then the result in the ego frame."""
        heads = official_heads(
            *self._bound(timing, trace), bev, tracked, p.state, map_outputs, p.command, self.sym["Na"], timing,
        )  # fmt: skip
        if trace is not None:
            trace["official_heads"] = {"inputs": {}, "outputs": heads.trace()}
        frame_index = self._advance(p, bev)
        t0 = time.perf_counter()
        new = p.state
        result = official_result(
            self._result_header(p, frame_index, timing), heads, new, self.lidar2ego_of(new),
            self.grid, p.command, include_map, include_occupancy,
        )  # fmt: skip
        timing["postprocess"] = _ms(t0)
        _finish_timing(timing, t_start, stages_ms, queue_ms)
        return new, result

    # --- the stages ---------------------------------------------------------------------------
    def prepare(self, state: StreamState, frame: Frame) -> Prepared:
        """Validate ``frame`` against ``state`` and make the graphs' first inputs.

        Nothing is modified before every check has passed: the state is copied (and reset
        where the frame starts the stream over) only then.
        """
        if not isinstance(state, StreamState):
            raise StateError(f"state must be a StreamState, got {type(state).__name__}")
        state.check(self.model_name, self.sym)
        check_images(frame.images)
        sent_hw = check_image_sizes(frame.image_sizes, frame.images)
        ts = check_timestamp(frame.timestamp_us)
        cmd = check_command(frame.command)
        pos, quat = check_pose(frame.ego_translation, frame.ego_rotation)
        if frame.scene is not None and not isinstance(frame.scene, str):
            raise FrameError("bad_scene", f"scene must be a string or null, got {frame.scene!r}")
        signals = check_can_signals(frame.can_signals)
        calib = parse_calibration(frame.calibration) if frame.calibration is not None else None
        calib = calib or state.calibration
        if calib is None:
            raise FrameError(
                "missing_calibration",
                "the stream has no calibration; register one (PUT /v1/streams/{id}) or send "
                "'cameras' with the frame",
            )
        reason = reset_reason(state, ts, bool(frame.reset), frame.scene)
        ego2global = transform(pos.tolist(), quat.tolist())
        net_hw = (self.sym["Hi"], self.sym["Wi"])
        l2e = self.lidar2ego_of(state)
        if self.official:
            imgs, e2i = preprocess_official(
                frame.images, calib, l2e, self.resize_hw, net_hw, sent_hw
            )
        else:
            imgs, e2i = preprocess_cameras(frame.images, calib, net_hw, sent_hw)
        self._cells_seen.check(e2i[0])

        new = state.copy()
        if reason is not None:
            new.reset_temporal()
        new.calibration = calib
        prev_pose = new.prev_ego2global
        dt = 0.0 if prev_pose is None else (ts - int(new.last_timestamp_us or 0)) / 1e6
        p2c = np.eye(4) if prev_pose is None else prev2curr(prev_pose, ego2global)
        shift = None
        if self.official:
            can, shift = official_can_bus(
                new, ego2global, pos, quat, dt, signals, self.grid, (self.sym["H"], self.sym["W"])
            )
            # the official model's track references live in the LiDAR frame
            p2c = np.linalg.inv(l2e) @ p2c @ l2e
        else:
            can = can_bus_vector(prev_pose, ego2global, dt)
        if prev_pose is not None and new.track_mask.any():
            m = new.track_mask
            vel = new.track_boxes[m, BOX_VELOCITY] if self.velocity_update else None
            new.track_ref[m] = compensate_refs(
                new.track_ref[m], p2c, self.grid, self.z_range, vel, dt
            )
        return Prepared(
            new, ts, cmd, ego2global, dt, p2c, can, imgs, e2i, reason, frame.scene, shift
        )

    def settings_lidar2ego(self) -> tuple[list[float], list[float]]:
        """The model's LiDAR extrinsic (translation, w x y z rotation): the manifest's
        ``runtime.lidar2ego``, else the nuScenes LIDAR_TOP calibration."""
        block = self.manifest.get("runtime", {}).get("lidar2ego") or {}
        t = block.get("translation", LIDAR2EGO_TRANSLATION)
        q = block.get("rotation", LIDAR2EGO_ROTATION)
        return [float(v) for v in t], [float(v) for v in q]

    def _encode_bev(self, p: Prepared, timing: Timing, trace: Trace | None) -> np.ndarray:
        """The ``bev_encoder`` graph -> B (1, H*W, D)."""
        inputs = {
            "images": p.images,
            "ego2img": p.ego2img,
            "prev_bev": p.state.prev_bev[None],
            "prev_bev_valid": np.array([1.0 if p.state.prev_bev_valid else 0.0], F32),
            "prev2curr": p.prev2curr[None].astype(F32),
            "can_bus": p.can_bus[None].astype(F32),
        }
        if self.official:
            inputs["lidar2img"] = inputs.pop("ego2img").astype(F32)
            inputs["bev_shift"] = np.asarray(p.bev_shift, F32)[None]
            del inputs["prev2curr"]
            fetch = None if trace is not None else ["bev"]
            return self._run("bev_encoder", inputs, timing, trace, fetch)["bev"]
        return self._run("bev_encoder", inputs, timing, trace)["bev"]

    def _track(self, p: Prepared, bev: np.ndarray, timing: Timing, trace: Trace | None) -> Tracked:
        """TrackFormer on the state's slots, the lifecycle, then the memory bank and QIM
        (``track_update``); updates the slots of ``p.state``."""
        new = p.state
        tr = self._run(
            "track",
            {
                "bev": bev,
                "track_query": new.track_query[None],
                "track_ref": new.track_ref[None],
                "track_mask": new.track_mask[None].astype(F32),
            },
            timing,
            trace,
        )
        if self.official:
            run, _ = self._bound(timing, trace)
            return official_track(new, tr, self.sym["Nd"], run, timing, trace)
        t0 = time.perf_counter()
        probs = sigmoid(tr["cls_logits"][0] + self.settings.track_logit_offset)  # (Nq, C)
        scores = probs.max(axis=1).astype(F32)
        labels = probs.argmax(axis=1).astype(np.int64)
        boxes = decode_boxes(tr["box_code"][0])  # (Nq, 9)
        src = update_tracks(new, scores, labels, boxes, self.sym["Nd"], p.dt)
        live = new.track_mask
        safe = np.where(live, src, 0)
        qf = np.where(live[:, None], tr["query_feat"][0][safe], 0.0).astype(F32)
        qp = np.where(live[:, None], tr["query_pos"][0][safe], 0.0).astype(F32)
        new.track_ref = np.where(live[:, None], tr["ref_points"][0][safe], 0.0).astype(F32)
        timing["lifecycle"] = _ms(t0)

        tu = self._run(
            "track_update",
            {
                "query_feat": qf[None],
                "query_pos": qp[None],
                "track_mask": live[None].astype(F32),
                "memory": new.memory[None],
                "memory_mask": new.memory_mask[None],
            },
            timing,
            trace,
        )
        push_memory(new, tu["memory_entry"][0])
        new.track_query = np.where(live[:, None], tu["next_track_query"][0], 0.0).astype(F32)
        sdc_box = decode_boxes(tr["sdc_box_code"][0])  # (1, 9)
        return Tracked(tr["sdc_query"], sdc_box, tu["agent_queries"][0])

    def _advance(self, p: Prepared, bev: np.ndarray) -> int:
        """The state for the next frame (previous BEV, pose, time, scene); returns this
        frame's index."""
        new = p.state
        new.prev_bev = np.ascontiguousarray(bev[0], dtype=F32)
        new.prev_bev_valid = True
        new.prev_ego2global = p.ego2global
        new.last_timestamp_us = p.timestamp_us
        if p.scene is not None:
            new.scene = p.scene
        frame_index = new.frame_index
        new.frame_index += 1
        return int(frame_index)

    # --- helpers -----------------------------------------------------------------------------
    def _result_header(self, p: Prepared, frame_index: int, timing: Timing) -> dict[str, Any]:
        """The result's keys before ``tracks`` (docs/ARCHITECTURE.md), for every model."""
        return {
            "frame_index": frame_index,
            "timestamp": int(p.timestamp_us),
            "model": {"name": self.model_name, "version": self.model_version},
            "reset": p.reset_reason is not None,
            "reset_reason": p.reset_reason,
            "timing_ms": timing,
        }

    def _bound(self, timing: Timing, trace: Trace | None) -> tuple[RunGraph, SubmitGraph]:
        """``_run`` and ``_submit`` bound to one step's ``timing`` and ``trace``."""
        return (
            lambda g, inputs: self._run(g, inputs, timing, trace),
            lambda g, inputs: self._submit(g, inputs, timing, trace),
        )

    def _submit(
        self,
        graph: str,
        inputs: dict[str, np.ndarray],
        timing: dict[str, float],
        trace: dict[str, dict[str, dict[str, np.ndarray]]] | None,
    ) -> Callable[[], dict[str, np.ndarray]]:
        """Start ``graph`` on the side thread (``overlap``) -> a call that returns its outputs.

        Without overlap the graph runs when the returned call is made, so the order of the
        work is the sequential one.
        """
        if not self.overlap:
            return lambda: self._run(graph, inputs, timing, trace)
        with self._side_lock:
            if self._side is None:
                self._side = ThreadPoolExecutor(max_workers=1, thread_name_prefix="uniad-graph")
            fut = self._side.submit(self._run, graph, inputs, timing, trace)
        return fut.result

    def close(self) -> None:
        """Stop the side thread (``overlap``); the runtime starts a new one if used again."""
        with self._side_lock:
            if self._side is not None:
                self._side.shutdown(wait=True)
                self._side = None

    def _run(
        self,
        graph: str,
        inputs: dict[str, np.ndarray],
        timing: dict[str, float],
        trace: dict[str, dict[str, dict[str, np.ndarray]]] | None,
        fetch: list[str] | None = None,
    ) -> dict[str, np.ndarray]:
        """One graph; ``fetch``: only these outputs, where the backend can (``OnnxBackend``)."""
        t0 = time.perf_counter()
        if fetch is not None and isinstance(self.backend, OnnxBackend):
            out = self.backend.run(graph, inputs, fetch)
        else:
            out = self.backend.run(graph, inputs)
        timing[graph] = _ms(t0)
        if trace is not None:
            trace[graph] = {
                "inputs": {k: np.array(v, copy=True) for k, v in inputs.items()},
                "outputs": {k: np.array(v, copy=True) for k, v in out.items()},
            }
        return out


def _finish_timing(
    timing: Timing, t_start: float, stages_ms: Mapping[str, float] | None, queue_ms: float | None
) -> None:
    """``total`` (the step plus the caller's ``stages_ms``) and ``queue`` into ``timing``."""
    timing["total"] = _ms(t_start)
    if stages_ms:
        timing.update({k: round(float(v), 3) for k, v in stages_ms.items()})
        timing["total"] = round(timing["total"] + sum(float(v) for v in stages_ms.values()), 3)
    if queue_ms is not None:
        timing["queue"] = round(float(queue_ms), 3)


def _ms(t0: float) -> float:
    return round((time.perf_counter() - t0) * 1000.0, 3)
