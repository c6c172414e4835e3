"""export.torch_backend: the eager side of the bench, in fp32 and under bf16 autocast."""

from __future__ import annotations

import numpy as np
import pytest

from uniad.export.torch_backend import TorchBackend

#: bf16 keeps 8 bits of mantissa (relative step 2 ** -8 = 0.4 %); a few layers compound it.
#: Measured on the bundled nano, example inputs: mean |bf16 - fp32| / mean |fp32| 1.6 % (BEV),
#: 0.4 % (plan); single values move more where a sampling location or a top-k choice moves
#: (BEV max 1.2 of 3.3), so the bar is on the mean (the fixture's model here stays within it).
BF16_MEAN_RTOL = 0.05


@pytest.fixture(scope="module")
def fp32(nano_export) -> TorchBackend:
    return TorchBackend.from_checkpoint(nano_export[1])


@pytest.mark.parametrize("graph", ["bev_encoder", "planner"])
def test_bf16_autocast_gives_the_graph_contract_close_to_fp32(fp32, graph: str) -> None:
    from uniad.model.config import nano
    from uniad.model.graphs import example_inputs

    spec = fp32.specs[graph]
    args = example_inputs(nano(), graph, seed=1)
    feeds = {n: a.numpy() for (n, _, _), a in zip(spec["inputs"], args, strict=True)}
    ref = fp32.run(graph, feeds)
    bf16 = fp32.with_precision("bf16")
    assert bf16.precision == "bf16"
    assert all(bf16.graphs[k] is m for k, m in fp32.graphs.items())  # shared weights, no copy
    got = bf16.run(graph, feeds)
    assert list(got) == list(ref)
    moved = 0.0
    for name, r in ref.items():
        g = got[name]
        # float32 arrays as the ONNX graph returns them, not bf16 tensors
        assert g.shape == r.shape and g.dtype == r.dtype, name
        assert np.all(np.isfinite(g)), name
        if r.dtype == np.float32:
            diff = float(np.abs(g.astype(np.float64) - r).mean())
            assert diff <= BF16_MEAN_RTOL * float(np.abs(r).mean()), (name, diff)
            moved = max(moved, diff)
    assert moved > 1e-6, "the bf16 backend returned the fp32 results: autocast did not apply"
    # the fp32 backend is untouched by its bf16 sibling
    again = fp32.run(graph, feeds)
    for name, r in ref.items():
        np.testing.assert_array_equal(again[name], r)


def test_unknown_precision_is_refused(fp32) -> None:
    with pytest.raises(ValueError, match="precision 'int8'"):
        fp32.with_precision("int8")
