"""ONNX vs PyTorch parity: per task graph and end to end through the same orchestrator.

The model is the seeded random-init nano of ``nano_export`` (tests/fixtures/models.py) with its
detection class bias calibrated so that about 10 % of the detection queries pass the birth
score on the example inputs: without that a random model (focal prior 0.01) never creates a
track and the tracking parity would be vacuous. The test asserts that tracks do exist.

Tolerances (stated): per graph, the max abs difference of every output is
<= 1e-4 * max(1, max |torch output|); end to end, the same track ids on every frame, box
centres, forecasts and plans within 1e-3 m, occupancy equal on >= 99.9 % of the cells.
"""

from __future__ import annotations

from collections import Counter

import numpy as np
import onnxruntime as ort
import pytest
import torch

from tests.fixtures.models import scene_frames
from uniad.export.parity import compare_runs
from uniad.export.torch_backend import TorchBackend
from uniad.graph_spec import GRAPHS
from uniad.runtime.orchestrator import Runtime
from uniad.runtime.providers import PROVIDERS, available_providers, session_providers

GRAPH_RTOL = 1e-4
METRES_TOL = 1e-3
OCC_MIN_EQUAL = 0.999
SCENE_FRAMES = 10


@pytest.fixture(scope="module")
def torch_backend(nano_export) -> TorchBackend:
    return TorchBackend.from_checkpoint(nano_export[1])


@pytest.mark.parametrize("provider", list(PROVIDERS))
@pytest.mark.parametrize("graph", GRAPHS)
def test_graph_parity_on_example_inputs(
    nano_export, torch_backend: TorchBackend, graph: str, provider: str
) -> None:
    """Each exported graph matches its model/graphs.py module on the same fixed inputs, on
    every execution provider this onnxruntime build offers."""
    if provider not in available_providers():
        pytest.skip(f"onnxruntime here has no {provider} provider")
    from uniad.model.config import nano
    from uniad.model.graphs import example_inputs

    models_dir, _ = nano_export
    spec = torch_backend.specs[graph]
    args = example_inputs(nano(), graph, seed=1)
    feeds = {n: a.numpy() for (n, _, _), a in zip(spec["inputs"], args, strict=True)}
    sess = ort.InferenceSession(
        str(models_dir / f"{graph}.onnx"), providers=session_providers(provider, 1)
    )
    onnx_out = dict(zip([o.name for o in sess.get_outputs()], sess.run(None, feeds), strict=True))
    torch_out = torch_backend.run(graph, feeds)
    assert list(onnx_out) == [n for n, _, _ in spec["outputs"]]
    for name, ref in torch_out.items():
        got = onnx_out[name]
        assert got.shape == ref.shape and got.dtype == ref.dtype, name
        assert np.all(np.isfinite(got)), f"{graph}.{name} has non-finite values"
        tol = GRAPH_RTOL * max(1.0, float(np.abs(ref).max()))
        diff = float(np.abs(got.astype(np.float64) - ref).max())
        assert diff <= tol, f"{graph}.{name}: max abs diff {diff:.3g} > {tol:.3g}"


@pytest.mark.parametrize("provider", list(PROVIDERS))
def test_end_to_end_parity_on_a_small_world_scene(
    nano_export, torch_backend, small_world, provider: str
) -> None:
    if provider not in available_providers():
        pytest.skip(f"onnxruntime here has no {provider} provider")
    models_dir, _ = nano_export
    frames, calib = scene_frames(small_world, SCENE_FRAMES)
    assert len(frames) == SCENE_FRAMES
    # one thread each: robust on a loaded machine
    onnx_rt = Runtime(models_dir, threads=1, provider=provider, precision="fp32")
    assert onnx_rt.backend.provider == provider
    torch_rt = Runtime(models_dir, backend=torch_backend)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        report = compare_runs(onnx_rt, torch_rt, frames, calib)
    finally:
        torch.set_num_threads(threads)
    s = report["summary"]
    frames_of_id = Counter(t["id"] for r in report["results_onnx"] for t in r["tracks"])
    # non-vacuous: tracks exist, several ids are born and some live on across frames
    assert sum(s["tracks_per_frame"]) > SCENE_FRAMES, s["tracks_per_frame"]
    assert len(frames_of_id) >= 5 and max(frames_of_id.values()) >= 3, frames_of_id
    for i, p in enumerate(report["per_frame"]):
        assert p["same_track_ids"], f"frame {i}: track ids differ"
        assert p["center_max_m"] <= METRES_TOL, (i, p)
        assert p["forecast_max_m"] <= METRES_TOL, (i, p)
        assert p["plan_max_m"] <= METRES_TOL and p["plan_raw_max_m"] <= METRES_TOL, (i, p)
        assert p["occupancy_equal_fraction"] >= OCC_MIN_EQUAL, (i, p)
    for graph, outs in report["per_graph"].items():
        for name, e in outs.items():
            tol = GRAPH_RTOL * max(1.0, e["max_abs_ref"])
            assert e["max_abs_diff"] <= tol, f"{graph}.{name} on scene inputs: {e}"
    assert set(report["per_graph"]) == set(GRAPHS)


def test_runtime_rejects_a_backend_of_another_config(nano_export) -> None:
    from uniad.model.config import tiny

    class Other:
        config = tiny().to_dict()

        def run(self, graph, inputs):  # pragma: no cover - never reached
            raise AssertionError

    from uniad.runtime.manifest import ManifestError

    with pytest.raises(ManifestError, match="differs from the manifest"):
        Runtime(nano_export[0], backend=Other())
