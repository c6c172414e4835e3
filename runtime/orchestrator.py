"""The torch-free runtime orchestrator: one exported model, many streams, explicit state.

Imports numpy, onnxruntime, OpenCV and the torch-free ``uniad`` package only (never torch,
not even indirectly through ``model/``). A frame runs the seven task graphs of
``uniad.graph_spec.GRAPHS`` in order through a :class:`Backend` (onnxruntime here; the torch
backend of ``export/torch_backend.py`` has the same interface and is used for parity and
benchmarks, so what is measured is what is served)::

    rt = Runtime()                                   # the bundled model, or Runtime(models_dir)
    state = rt.new_state(calibration)                # {camera: CameraCalibration | dict}
    state, result = rt.step(state, frame)            # Frame: six RGB images, pose, command, time
    blob = state.to_bytes(); state = StreamState.from_bytes(blob)

One step (docs/DESIGN.md "Task graphs"; docs/RUNTIME.md for the rules):

1. validate the frame (``FrameError`` with a code; the state passed in is never modified,
   the step works on a copy), decide a reset (requested, scene change, time gap), compute
   ``prev2curr`` and the can-bus vector from the two ego poses (``uniad.ego_motion``), resize
   and normalise the images and scale the intrinsics to the model input (``preprocess``);
2. ``bev_encoder`` with the previous BEV (zeros and ``prev_bev_valid = 0`` on a first frame);
3. ``track`` on the ego-motion compensated track slots; the lifecycle (``tracker``);
4. ``track_update`` (memory bank + QIM) over the slots; the memory bank shifts in numpy;
5. ``map``; thing queries with score < ``motion_map_score`` (the training's ``MAP_QUERY_SCORE``)
   are masked out of motion;
6. ``motion`` for the reported tracks plus the ego row; 7. ``occ``, thresholded and merged;
8. ``planner``, then the collision optimizer ``uniad.planning.optimize_plan``;
9. the result dict (ARCHITECTURE.md schema minus ``stream_id``).
"""

from __future__ import annotations

import gc
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from uniad.conventions import (
    BOX_VELOCITY,
    CAMERAS,
    CLASSES,
    COMMANDS,
    MAP_QUERY_SCORE,
    MAP_THING_CLASSES,
    RESET_MAX_GAP_S,
    BEVGrid,
    decode_boxes,
)
from uniad.ego_motion import can_bus_vector, prev2curr
from uniad.frame import Frame
from uniad.geometry import bev_cells_seen, transform
from uniad.graph_spec import GRAPHS, graph_specs, symbols, velocity_update
from uniad.planning import optimize_plan
from uniad.runtime.manifest import (
    ManifestError,
    bundled_models_dir,
    load_manifest,
    manifest_summary,
)
from uniad.runtime.preprocess import preprocess_cameras
from uniad.runtime.providers import (
    check_precision,
    default_provider,
    disabled_optimizers,
    graph_precisions,
    resolve_provider,
    session_providers,
)
from uniad.runtime.result import forecasts_json, map_json, occupancy_json, tracks_json
from uniad.runtime.stream_state import StateError, StreamState
from uniad.runtime.tracker import (
    compensate_refs,
    output_mask,
    push_memory,
    sigmoid,
    update_tracks,
)
from uniad.runtime.validation import (
    CameraCalibration,
    FrameError,
    check_command,
    check_image_sizes,
    check_images,
    check_pose,
    check_timestamp,
    decode_image,
    encoded_image_size,
    parse_calibration,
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
]


class Backend(Protocol):
    """Runs one task graph: ``run(graph, {input name: array}) -> {output name: array}``.

    Inputs and outputs are named and shaped as in ``uniad.graph_spec`` (batch 1, float32
    unless marked int64).
    """

    def run(self, graph: str, inputs: dict[str, np.ndarray]) -> dict[str, np.ndarray]: ...


#: Graphs that run beside another one with ``overlap``: ``map`` beside ``track`` and
#: ``track_update``, ``planner`` beside ``occ`` (which runs on alone after the short planner).
SIDE_BY_SIDE = ("track", "track_update", "map", "planner")


def freeze_heap() -> int:
    """Collect garbage, then move every object alive now into the cyclic collector's permanent
    generation (``gc.freeze``); returns how many. Called once the models are loaded (``uniad
    serve``) and after the benchmark's warm-up (both backends): a full collection walks every
    tracked object, and with the runtime's ~110 000 of them it paused a frame by 20 ms (measured
    on nano: one such pause in 80 frames, the p99 57 ms against a p50 of 43; frozen: 0.1 ms,
    p99 46). Objects made later are collected as usual; frozen ones are still freed by
    reference counting."""
    gc.collect()
    gc.freeze()
    return gc.get_freeze_count()


def overlap_threads(threads: int) -> dict[str, int]:
    """Per-graph intra-op threads for the overlapped runtime: half of ``threads`` for each of
    the graphs that run side by side, so two of them do not oversubscribe the cores.

    Measured on the build machine (nano graphs, 2 threads, scratch script): ``track`` beside
    ``map`` took 11.1 ms at one thread each against 15.7 ms at two each (20.2 one after the
    other); ``occ`` beside ``planner`` 24.4 ms either way.
    """
    half = max(1, threads // 2)
    return {g: half for g in SIDE_BY_SIDE}


class OnnxBackend:
    """One onnxruntime ``InferenceSession`` per graph of an exported model directory.

    ``threads`` sets the intra-op thread count of every session (None: onnxruntime's default,
    all cores), ``graph_threads`` overrides it per graph (``{"map": 1}``); ``provider`` the
    execution provider (``service.providers``: "auto", "cpu", "openvino") and ``precision``
    ("auto": each graph at the export's ``runtime.graph_precision`` where it applies, else fp32;
    "fp32"; or "bf16" with openvino; ``service.providers.graph_precisions``).
    ``memory_arena=False`` turns off onnxruntime's CPU arena and memory pattern: the peak memory
    is then the graph's true peak (the arena can round a large request up to the next power of
    two), at about 5 % more latency on nano; meant for the large configs.
    """

    name = "onnxruntime"

    def __init__(
        self,
        models_dir: str | Path,
        manifest: dict[str, Any],
        threads: int | None = None,
        provider: str | None = None,
        memory_arena: bool = True,
        graph_threads: Mapping[str, int] | None = None,
        precision: str = "auto",
    ) -> None:
        import onnxruntime as ort

        self.provider = default_provider(manifest, provider)
        self.precision = check_precision(self.provider, precision)
        #: what each graph runs at ("auto": the manifest's choice where it applies)
        self.graph_precision = graph_precisions(manifest, self.provider, self.precision, GRAPHS)
        self.models_dir = Path(models_dir)
        self.sessions: dict[str, Any] = {}
        self.output_names: dict[str, list[str]] = {}
        self.input_names: dict[str, list[str]] = {}
        self.input_dtypes: dict[str, dict[str, np.dtype]] = {}
        opts = ort.SessionOptions()
        opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        opts.inter_op_num_threads = 1
        opts.log_severity_level = 3
        opts.enable_cpu_mem_arena = memory_arena
        opts.enable_mem_pattern = memory_arena
        # Seven sessions run one after another; spinning worker threads of the session that
        # just finished would steal the cores from the next one (measured: 2 threads were
        # slower than 1 with spinning on), so idle workers sleep instead.
        opts.add_session_config_entry("session.intra_op.allow_spinning", "0")
        if threads is not None and threads < 1:
            raise ValueError(f"threads must be >= 1, got {threads}")
        unknown = sorted(set(graph_threads or {}) - set(GRAPHS))
        if unknown:
            raise ValueError(f"graph_threads names unknown graphs {unknown}; graphs: {GRAPHS}")
        self.graph_threads: dict[str, int | None] = {}
        for name in GRAPHS:
            g = manifest["graphs"][name]
            path = self.models_dir / g["file"]
            n = (graph_threads or {}).get(name, threads)
            if n is not None and n < 1:
                raise ValueError(f"graph_threads[{name!r}] must be >= 1, got {n}")
            self.graph_threads[name] = n
            opts.intra_op_num_threads = int(n) if n is not None else 0  # 0: onnxruntime's default
            try:
                sess = ort.InferenceSession(
                    str(path),
                    sess_options=opts,
                    providers=session_providers(self.provider, n, self.graph_precision[name]),
                    disabled_optimizers=disabled_optimizers(manifest),
                )
            except Exception as e:  # noqa: BLE001 - onnxruntime raises several types
                raise ManifestError(
                    f"onnxruntime ({self.provider} provider) cannot load graph {name!r} from "
                    f"{path}: {e}"
                ) from None
            ins = [i.name for i in sess.get_inputs()]
            outs = [o.name for o in sess.get_outputs()]
            want_in = [e["name"] for e in g["inputs"]]
            want_out = [e["name"] for e in g["outputs"]]
            if sorted(ins) != sorted(want_in) or outs != want_out:
                raise ManifestError(
                    f"{path}: the ONNX graph has inputs {ins} / outputs {outs}, the manifest says "
                    f"{want_in} / {want_out}; re-export the model"
                )
            self.sessions[name] = sess
            self.input_names[name] = ins
            self.output_names[name] = outs
            self.input_dtypes[name] = {e["name"]: np.dtype(e["dtype"]) for e in g["inputs"]}

    def run(self, graph: str, inputs: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        dtypes = self.input_dtypes[graph]
        feeds = {n: np.asarray(inputs[n], dtype=dtypes[n]) for n in self.input_names[graph]}
        outs = self.sessions[graph].run(self.output_names[graph], feeds)
        return dict(zip(self.output_names[graph], outs, strict=True))


def _select_agents(out: np.ndarray, scores: np.ndarray, na: int) -> np.ndarray:
    """Slots (ascending) that get a motion / occupancy row: reported tracks, top-``na`` by score."""
    slots = np.flatnonzero(out)
    if len(slots) > na:
        order = np.argsort(-scores[slots], kind="stable")[:na]
        slots = np.sort(slots[order])
    return slots


def _softmax(x: np.ndarray, axis: int = -1) -> np.ndarray:
    z = np.asarray(x, dtype=np.float64)
    z = z - z.max(axis=axis, keepdims=True)
    e = np.exp(z)
    return e / e.sum(axis=axis, keepdims=True)


class Runtime:
    """Serves one exported model (see the module docstring).

    ``models_dir``: an export directory with ``manifest.json`` (None: ``$UNIAD_MODELS`` or the
    bundled ``models/uniad-nano``). ``threads``: onnxruntime intra-op threads per session.
    ``backend``: run the graphs elsewhere (e.g. ``export.torch_backend.TorchBackend``); the
    manifest still defines the model. ``provider`` / ``precision``: onnxruntime's execution
    provider ("auto" = openvino where installed, else cpu) and the graphs' precision ("auto" =
    the export's per-graph choice where it applies, else fp32; ``service.providers``).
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
        self._seen_ok: set[bytes] = set()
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
        self.model_name = str(self.manifest["model"]["name"])
        self.model_version = str(self.manifest["model"]["version"])
        rt = self.manifest.get("runtime", {})
        # which map queries the result's map keeps (calibrated) and which motion attends (the
        # value the model was trained with): two settings, so calibrating the map output does
        # not change the forecasts
        # per thing class (MAP_THING_CLASSES order): a number for every class or {class: number}
        self.map_query_scores = per_thing_class(
            rt.get("map_query_score", MAP_QUERY_SCORE), "map_query_score", probability=False
        )
        self.motion_map_score = float(rt.get("motion_map_score", MAP_QUERY_SCORE))
        # (Nq, C): logit offsets of the detection-query rows, then the track-slot rows, applied
        # before the lifecycle reads the scores (scripts/calibrate_tracks.py); zero by default
        self.track_logit_offset = track_logit_offset(rt, self.sym["Nd"], self.sym["Nt"])
        # (T_o, 1, 1): one threshold per occupancy step (scripts/calibrate_occ.py)
        occ_thr = occ_thresholds(rt, self.config, int(self.config["occ"]["steps"]))
        self.occ_logit_threshold = np.array([_logit(p) for p in occ_thr], np.float32)[:, None, None]
        # map mask probabilities above which a cell belongs to a thing / the stuff class
        # (manifest "runtime"; scripts/calibrate_map.py picks them on training-seed scenes)
        self.map_mask_logits = np.array(
            [
                _logit(p)
                for p in per_thing_class(rt.get("map_mask_threshold", 0.5), "map_mask_threshold")
            ],
            np.float32,
        )
        self.map_stuff_logit = _logit(float(rt.get("map_stuff_threshold", 0.5)))
        self.optimizer_cfg: dict[str, Any] = dict(self.config.get("optimizer", {}))
        if backend is None:
            split = bool(rt.get("overlap_split_threads", False))  # written by the exporter
            if split and graph_threads is None and self.overlap and threads and threads > 1:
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

    def new_state(self, calibration: Mapping[str, Any] | None = None) -> StreamState:
        """A fresh stream; ``calibration`` maps the six cameras to CameraCalibration / dicts.

        Without a calibration, every frame must carry one inline (else ``missing_calibration``).
        Raises ``FrameError`` (``bad_calibration``, ``missing_camera``...) for a bad rig.
        """
        cal = parse_calibration(calibration) if calibration is not None else None
        return StreamState.empty(self.model_name, self.sym, cal)

    def load_state(self, blob: bytes) -> StreamState:
        """``StreamState.from_bytes`` plus the check that it fits this model (``bad_state``)."""
        state = StreamState.from_bytes(blob)
        state.check(self.model_name, self.sym)
        return state

    # --- one frame ---------------------------------------------------------------------------
    def step(
        self,
        state: StreamState,
        frame: Frame,
        include_map: bool = False,
        include_occupancy: bool = True,
        trace: dict[str, dict[str, dict[str, np.ndarray]]] | None = None,
    ) -> tuple[StreamState, dict[str, Any]]:
        """Run one frame; returns the new state and the result dict (``state`` is untouched).

        ``include_map`` / ``include_occupancy`` only choose what the result carries (map and
        occupancy are always computed: motion and the planner need them); the omitted key is
        None. ``trace``, if given, receives ``{graph: {"inputs": ..., "outputs": ...}}``.
        Raises :class:`FrameError` for an invalid frame and :class:`StateError` for a state of
        another model.
        """
        t_start = time.perf_counter()
        timing: dict[str, float] = {}
        if not isinstance(state, StreamState):
            raise StateError(f"state must be a StreamState, got {type(state).__name__}")
        state.check(self.model_name, self.sym)

        # --- validation (nothing is modified before this block has passed) -------------------
        check_images(frame.images)
        sent_hw = check_image_sizes(frame.image_sizes, frame.images)
        ts = check_timestamp(frame.timestamp_us)
        cmd = check_command(frame.command)
        pos, quat = check_pose(frame.ego_translation, frame.ego_rotation)
        if frame.scene is not None and not isinstance(frame.scene, str):
            raise FrameError("bad_scene", f"scene must be a string or null, got {frame.scene!r}")
        calib = parse_calibration(frame.calibration) if frame.calibration is not None else None
        calib = calib or state.calibration
        if calib is None:
            raise FrameError(
                "missing_calibration",
                "the stream has no calibration; register one (PUT /v1/streams/{id}) or send "
                "'cameras' with the frame",
            )
        reset_reason = self._reset_reason(state, frame, ts)
        ego2global = transform(pos.tolist(), quat.tolist())

        new = state.copy()
        if reset_reason is not None:
            new.reset_temporal()
        new.calibration = calib
        prev_pose = new.prev_ego2global
        first = prev_pose is None
        dt = 0.0 if prev_pose is None else (ts - int(new.last_timestamp_us or 0)) / 1e6
        p2c = np.eye(4) if prev_pose is None else prev2curr(prev_pose, ego2global)
        can = can_bus_vector(prev_pose, ego2global, dt)
        size_hw = (self.sym["Hi"], self.sym["Wi"])
        imgs, e2i = preprocess_cameras(frame.images, calib, size_hw, sent_hw)
        self._check_cells_seen(e2i[0])
        if not first and new.track_mask.any():
            m = new.track_mask
            vel = new.track_boxes[m, BOX_VELOCITY] if self.velocity_update else None
            new.track_ref[m] = compensate_refs(
                new.track_ref[m], p2c, self.grid, self.z_range, vel, dt
            )
        timing["preprocess"] = _ms(t_start)

        f32 = np.float32
        bev = self._run(
            "bev_encoder",
            {
                "images": imgs,
                "ego2img": e2i,
                "prev_bev": new.prev_bev[None],
                "prev_bev_valid": np.array([1.0 if new.prev_bev_valid else 0.0], f32),
                "prev2curr": p2c[None].astype(f32),
                "can_bus": can[None].astype(f32),
            },
            timing,
            trace,
        )["bev"]

        # --- map (beside tracking when overlapping) ----------------------------------------------
        map_job = self._submit("map", {"bev": bev}, timing, trace)

        # --- tracking ---------------------------------------------------------------------------
        tr = self._run(
            "track",
            {
                "bev": bev,
                "track_query": new.track_query[None],
                "track_ref": new.track_ref[None],
                "track_mask": new.track_mask[None].astype(f32),
            },
            timing,
            trace,
        )
        t0 = time.perf_counter()
        probs = sigmoid(tr["cls_logits"][0] + self.track_logit_offset)  # (Nq, C)
        scores = probs.max(axis=1).astype(np.float32)
        labels = probs.argmax(axis=1).astype(np.int64)
        boxes = decode_boxes(tr["box_code"][0])  # (Nq, 9)
        src = update_tracks(new, scores, labels, boxes, self.sym["Nd"], dt)
        live = new.track_mask
        safe = np.where(live, src, 0)
        qf = np.where(live[:, None], tr["query_feat"][0][safe], 0.0).astype(f32)
        qp = np.where(live[:, None], tr["query_pos"][0][safe], 0.0).astype(f32)
        new.track_ref = np.where(live[:, None], tr["ref_points"][0][safe], 0.0).astype(f32)
        timing["lifecycle"] = _ms(t0)

        tu = self._run(
            "track_update",
            {
                "query_feat": qf[None],
                "query_pos": qp[None],
                "track_mask": live[None].astype(f32),
                "memory": new.memory[None],
                "memory_mask": new.memory_mask[None],
            },
            timing,
            trace,
        )
        push_memory(new, tu["memory_entry"][0])
        new.track_query = np.where(live[:, None], tu["next_track_query"][0], 0.0).astype(f32)

        # --- agents: the reported tracks -------------------------------------------------------
        na = self.sym["Na"]
        out = output_mask(new)
        out_slots = np.flatnonzero(out)
        out_slots = out_slots[np.argsort(new.track_ids[out_slots], kind="stable")]  # by id
        agent_slots = _select_agents(out, new.track_scores, na)
        n_ag = len(agent_slots)
        agent_q = np.zeros((na, self.sym["D"]), f32)
        agent_q[:n_ag] = tu["agent_queries"][0][agent_slots]
        agent_boxes = np.zeros((na, 9), f32)
        agent_boxes[:n_ag] = new.track_boxes[agent_slots]
        agent_labels = np.zeros((na,), np.int64)
        agent_labels[:n_ag] = new.track_labels[agent_slots]
        agent_mask = np.zeros((na,), f32)
        agent_mask[:n_ag] = 1.0
        sdc_box = decode_boxes(tr["sdc_box_code"][0])  # (1, 9)

        # --- map ------------------------------------------------------------------------------
        mp = map_job()
        map_probs = sigmoid(mp["map_cls_logits"][0])  # (M, MC)
        map_scores = map_probs.max(axis=1)
        map_labels = map_probs.argmax(axis=1)
        map_keep = map_scores >= self.map_query_scores[map_labels]
        map_attend = map_scores >= self.motion_map_score

        # --- motion, occupancy, planning --------------------------------------------------------
        mo = self._run(
            "motion",
            {
                "bev": bev,
                "agent_queries": agent_q[None],
                "agent_boxes": agent_boxes[None],
                "agent_labels": agent_labels[None],
                "agent_mask": agent_mask[None],
                "sdc_query": tr["sdc_query"],
                "sdc_box": sdc_box[None].astype(f32),
                "map_queries": mp["map_queries"],
                "map_boxes": mp["map_boxes"],
                "map_mask": map_attend[None].astype(f32),
            },
            timing,
            trace,
        )
        plan_job = self._submit(
            "planner",
            {
                "bev": bev,
                "sdc_query": tr["sdc_query"],
                "sdc_motion_queries": np.ascontiguousarray(mo["motion_queries"][:, na]),
                "command": np.array([cmd], np.int64),
            },
            timing,
            trace,
        )
        oc = self._run(
            "occ",
            {
                "bev": bev,
                "agent_queries": agent_q[None],
                "motion_queries": np.ascontiguousarray(mo["motion_queries"][:, :na]),
                "agent_boxes": agent_boxes[None],
                "agent_mask": agent_mask[None],
            },
            timing,
            trace,
        )
        t0 = time.perf_counter()
        occ_logits = oc["occ_logits"][0][:n_ag]  # (n_ag, To, H, W)
        occupancy = (occ_logits > self.occ_logit_threshold).any(axis=0)  # (To, H, W) bool
        timing["occ_merge"] = _ms(t0)

        pl = plan_job()
        t0 = time.perf_counter()
        plan_raw = pl["plan"][0].astype(np.float64)  # (Tp, 2)
        plan = self._optimize(plan_raw, occupancy)
        timing["optimizer"] = _ms(t0)

        # --- state for the next frame ------------------------------------------------------------
        new.prev_bev = np.ascontiguousarray(bev[0], dtype=f32)
        new.prev_bev_valid = True
        new.prev_ego2global = ego2global
        new.last_timestamp_us = ts
        if frame.scene is not None:
            new.scene = frame.scene
        frame_index = new.frame_index
        new.frame_index += 1

        # --- result ------------------------------------------------------------------------------
        t0 = time.perf_counter()
        traj = mo["traj"][0]  # (Na + 1, K, T, 5)
        mode_probs = _softmax(mo["traj_logits"][0])  # (Na + 1, K)
        ids = new.track_ids[agent_slots]
        by_id = np.argsort(ids, kind="stable")
        result: dict[str, Any] = {
            "frame_index": int(frame_index),
            "timestamp": int(ts),
            "model": {"name": self.model_name, "version": self.model_version},
            "reset": reset_reason is not None,
            "reset_reason": reset_reason,
            "timing_ms": timing,
            "tracks": tracks_json(
                new.track_ids[out_slots],
                new.track_labels[out_slots],
                new.track_scores[out_slots],
                new.track_boxes[out_slots],
            ),
            "forecasts": forecasts_json(
                ids[by_id], traj[:n_ag, :, :, :2][by_id], mode_probs[:n_ag][by_id]
            ),
            "occupancy": occupancy_json(occupancy, self.grid) if include_occupancy else None,
            "map": self._map_result(mp, map_keep, map_labels, map_scores) if include_map else None,
            "plan": {
                "command": COMMANDS[cmd],
                "trajectory": plan.tolist(),
                "trajectory_raw": plan_raw.tolist(),
            },
        }
        timing["postprocess"] = _ms(t0)
        timing["total"] = _ms(t_start)
        return new, result

    # --- helpers -----------------------------------------------------------------------------
    @staticmethod
    def _reset_reason(state: StreamState, frame: Frame, ts: int) -> str | None:
        """Why this frame starts the stream over (None: it continues); raises on time going back."""
        if bool(frame.reset):
            return "requested"
        if state.last_timestamp_us is None:
            return None  # a first frame: nothing to forget
        if frame.scene is not None and state.scene is not None and frame.scene != state.scene:
            return "scene_change"
        if ts <= state.last_timestamp_us:
            raise FrameError(
                "non_monotonic_timestamp",
                f"timestamp {ts} is not after the stream's last one ({state.last_timestamp_us}); "
                "send frames in time order, or set reset=true to start the stream over",
            )
        if (ts - state.last_timestamp_us) / 1e6 > RESET_MAX_GAP_S:
            return "time_gap"
        return None

    def _check_cells_seen(self, e2i: np.ndarray) -> None:
        """``bad_calibration`` if a camera sees more BEV cells than the exported graph computes.

        The spatial cross-attention of a model with ``bev.sca_max_queries`` = K computes K BEV
        queries per camera (the ones it sees); a rig whose camera sees more would lose some.
        Checked once per distinct projection (cached).
        """
        k = int(self.config["bev"].get("sca_max_queries", 0) or 0)
        if k <= 0:
            return
        key = e2i.tobytes()
        if key in self._seen_ok:
            return
        bev = self.config["bev"]
        counts = bev_cells_seen(
            e2i,
            self.grid,
            (float(bev["z_range"][0]), float(bev["z_range"][1])),
            int(bev["num_points_in_pillar"]),
            (self.sym["Hi"], self.sym["Wi"]),
        )
        over = [(CAMERAS[i], int(c)) for i, c in enumerate(counts) if c > k]
        if over:
            raise FrameError(
                "bad_calibration",
                "with this calibration "
                + ", ".join(f"{cam} sees {c} BEV cells" for cam, c in over)
                + f", more than the {k} per camera the model computes (bev.sca_max_queries); "
                "check the intrinsics and extrinsics, or re-export with a larger sca_max_queries",
            )
        if len(self._seen_ok) > 64:
            self._seen_ok.clear()
        self._seen_ok.add(key)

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
    ) -> dict[str, np.ndarray]:
        t0 = time.perf_counter()
        out = self.backend.run(graph, inputs)
        timing[graph] = _ms(t0)
        if trace is not None:
            trace[graph] = {
                "inputs": {k: np.array(v, copy=True) for k, v in inputs.items()},
                "outputs": {k: np.array(v, copy=True) for k, v in out.items()},
            }
        return out

    def _optimize(self, plan_raw: np.ndarray, occupancy: np.ndarray) -> np.ndarray:
        """The collision optimizer (paper Eq. 9) on the merged occupancy (To, H, W)."""
        c = self.optimizer_cfg
        kwargs = {
            k: c[k]
            for k in ("lambda_coord", "lambda_obs", "sigma", "radius_m", "iterations")
            if k in c
        }
        return np.asarray(optimize_plan(plan_raw, occupancy, self.grid, **kwargs), dtype=np.float64)

    def _map_result(
        self,
        mp: dict[str, np.ndarray],
        keep: np.ndarray,
        labels: np.ndarray,
        scores: np.ndarray,
    ) -> dict[str, Any]:
        cut = self.map_mask_logits[labels[keep]][:, None, None]
        things = mp["map_thing_masks"][0][keep] > cut
        stuff = mp["map_stuff_masks"][0] > self.map_stuff_logit
        return map_json(
            things, labels[keep], scores[keep], mp["map_boxes"][0][keep], stuff, self.grid
        )


def per_thing_class(value: Any, key: str, probability: bool = True) -> np.ndarray:
    """A manifest ``runtime`` threshold as one float per ``MAP_THING_CLASSES`` entry.

    ``value`` is a number (every thing class) or an object with one number per class name.
    """
    return per_class(value, key, MAP_THING_CLASSES, probability=probability)


def per_class(
    value: Any,
    key: str,
    classes: Sequence[str],
    probability: bool = True,
    default: float | None = None,
) -> np.ndarray:
    """A manifest ``runtime`` value as one float32 per entry of ``classes``.

    ``value`` is a number (every class) or an object with a number per class name: every
    class when ``default`` is None, else the classes it leaves out take ``default``.
    """
    names = list(classes)
    if isinstance(value, Mapping):
        unknown = sorted(set(value) - set(names))
        missing = [c for c in names if c not in value] if default is None else []
        if unknown or missing:
            what = "name every class of" if default is None else "name classes of"
            raise ManifestError(
                f"runtime.{key} must {what} {names}; unknown {unknown}, missing {missing}"
            )
        values = [value.get(c, default) for c in names]
    else:
        values = [value] * len(names)
    try:
        out = np.array([float(v) for v in values], np.float32)
    except (TypeError, ValueError):
        raise ManifestError(
            f"runtime.{key} must be a number or {{class: number}}, got {value!r}"
        ) from None
    if not np.isfinite(out).all():
        raise ManifestError(f"runtime.{key} must be finite numbers, got {value!r}")
    if probability and not ((out > 0) & (out < 1)).all():
        raise ManifestError(f"a mask threshold must be a probability in (0, 1), got {value!r}")
    return out


#: The two query kinds of ``runtime.track_logit_offset``: detection queries (candidates for a
#: new track), then the track slots (live tracks); the track graph's candidates in that order.
TRACK_OFFSET_KINDS = ("detection", "track")


def track_logit_offset(runtime: Mapping[str, Any], num_det: int, num_slots: int) -> np.ndarray:
    """The manifest's ``runtime.track_logit_offset`` as (Nd + Nt, C) float32, added to the
    track graph's ``cls_logits`` before the sigmoid (a per-class score calibration,
    ``scripts/calibrate_tracks.py``).

    The value is ``{"detection": X, "track": X}`` (either may be left out: 0), each X a number
    for every class or ``{class: number}`` (classes left out: 0); without it, no offset.
    """
    value = runtime.get("track_logit_offset", {})
    if not isinstance(value, Mapping) or set(value) - set(TRACK_OFFSET_KINDS):
        raise ManifestError(
            "runtime.track_logit_offset must be an object with the keys "
            f"{list(TRACK_OFFSET_KINDS)} (each a number or {{class: number}}), got {value!r}"
        )
    det, trk = (
        per_class(
            value.get(k, 0.0), f"track_logit_offset.{k}", CLASSES, probability=False, default=0.0
        )
        for k in TRACK_OFFSET_KINDS
    )
    return np.concatenate([np.tile(det, (num_det, 1)), np.tile(trk, (num_slots, 1))])


def occ_thresholds(
    runtime: Mapping[str, Any], config: Mapping[str, Any], steps: int
) -> list[float]:
    """The manifest's ``runtime.occ_threshold`` as one probability per occupancy step.

    It is one number for every step or a list of ``steps`` numbers (now first); without it,
    the config's ``occ.mask_threshold``.
    """
    value = runtime.get("occ_threshold", config["occ"]["mask_threshold"])
    values = list(value) if isinstance(value, (list, tuple)) else [value] * steps
    if len(values) != steps:
        raise ManifestError(
            f"runtime.occ_threshold must be one number or {steps} (one per occupancy step), "
            f"got {len(values)}: {value!r}"
        )
    try:
        out = [float(v) for v in values]
    except (TypeError, ValueError):
        raise ManifestError(
            f"runtime.occ_threshold must be a number or a list of numbers, got {value!r}"
        ) from None
    if not all(0.0 < v < 1.0 for v in out):
        raise ManifestError(f"runtime.occ_threshold must be probabilities in (0, 1), got {value!r}")
    return out


def _logit(p: float) -> float:
    if not 0.0 < p < 1.0:
        raise ManifestError(f"a mask threshold must be a probability in (0, 1), got {p}")
    return float(np.log(p / (1.0 - p)))


def _ms(t0: float) -> float:
    return round((time.perf_counter() - t0) * 1000.0, 3)


def config_differences(a: Mapping[str, Any], b: Mapping[str, Any], prefix: str = "") -> list[str]:
    """Dotted keys whose values differ between two config dicts.

    A key only one side has is not a difference (a field added to the config after the other
    side was written keeps its default, which the exporter of that side used as well).
    """
    out: list[str] = []
    for k in sorted(set(a) & set(b)):
        va, vb = a[k], b[k]
        if isinstance(va, Mapping) and isinstance(vb, Mapping):
            out += config_differences(va, vb, f"{prefix}{k}.")
        elif _canon(va) != _canon(vb):
            out.append(f"{prefix}{k} ({_canon(va)!r} vs {_canon(vb)!r})")
    return out


def _canon(d: Any) -> Any:
    """Config dicts compare equal whether they went through JSON (lists) or not (tuples)."""
    if isinstance(d, Mapping):
        return {k: _canon(v) for k, v in d.items()}
    if isinstance(d, list | tuple):
        return [_canon(v) for v in d]
    return d
