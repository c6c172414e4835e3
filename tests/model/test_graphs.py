"""Every task graph wrapper: spec names / shapes / dtypes, ONNX export (opset 17), onnxruntime parity."""

from __future__ import annotations

import numpy as np
import onnxruntime as ort
import pytest
import torch

from tests.fixtures.onnx_export import export_checked
from uniad.graph_spec import GRAPHS, graph_specs
from uniad.model.config import nano
from uniad.model.graphs import build_graph, build_graphs, example_inputs, rig_ego2img
from uniad.model.uniad import build_uniad

pytestmark = pytest.mark.usefixtures("one_torch_thread")


DTYPES = {"float32": torch.float32, "int64": torch.int64}


@pytest.fixture(scope="module")
def nano_graphs():
    cfg = nano()
    torch.manual_seed(0)
    model = build_uniad(cfg).eval()
    return cfg, build_graphs(model), graph_specs(cfg.to_dict())


def test_build_graphs_covers_the_spec_in_order(nano_graphs):
    _, graphs, _ = nano_graphs
    assert tuple(graphs) == GRAPHS
    with pytest.raises(ValueError, match="unknown graph"):
        build_graph(build_uniad(nano()), "lidar")


def test_graphs_share_the_model_parameters():
    model = build_uniad(nano())
    graphs = build_graphs(model)
    ours = {id(p) for g in graphs.values() for p in g.parameters()}
    model_params = {id(p) for p in model.parameters()}
    assert ours <= model_params
    # every parameter that inference uses is in some graph (losses hold only buffers)
    training_only = {id(p) for p in model.track_head.past_traj_reg_branches.parameters()}
    missing = model_params - ours - training_only
    names = [n for n, p in model.named_parameters() if id(p) in missing]
    assert not names or all(_unused_at_inference(n) for n in names), names[:10]


def _unused_at_inference(name: str) -> bool:
    # MapFormer's per-block auxiliary heads only feed the training losses
    return name.startswith(
        ("seg_head.reg_branches2", "seg_head.cls_thing_branches", "seg_head.cls_stuff_branches")
    )


def test_example_inputs_are_realistic():
    cfg = nano()
    e2i = example_inputs(cfg, "bev_encoder")[1]
    assert torch.allclose(e2i[0], torch.from_numpy(rig_ego2img(cfg.image_size_hw)))
    # the front camera sees a point 10 m ahead inside the image
    p = e2i[0, 0] @ torch.tensor([10.0, 0.0, 1.0, 1.0])
    u, v = float(p[0] / p[2]), float(p[1] / p[2])
    hi, wi = cfg.image_size_hw
    assert p[2] > 0 and 0 < u < wi and 0 < v < hi
    mask = example_inputs(cfg, "track")[3]
    assert 0 < float(mask.sum()) < mask.numel()
    with pytest.raises(ValueError, match="unknown graph"):
        example_inputs(cfg, "radar")


@pytest.mark.parametrize("graph", GRAPHS)
def test_graph_outputs_match_spec_and_onnxruntime(nano_graphs, graph):
    cfg, graphs, spec = nano_graphs
    module = graphs[graph]
    inputs = example_inputs(cfg, graph)
    in_spec, out_spec = spec[graph]["inputs"], spec[graph]["outputs"]
    for x, (name, shape, dtype) in zip(inputs, in_spec, strict=True):
        assert tuple(x.shape) == shape and x.dtype == DTYPES[dtype], name
    with torch.no_grad():
        outputs = module(*inputs)
    assert isinstance(outputs, tuple) and len(outputs) == len(out_spec)
    for y, (name, shape, dtype) in zip(outputs, out_spec, strict=True):
        assert tuple(y.shape) == shape, f"{graph}.{name}: {tuple(y.shape)} != {shape}"
        assert y.dtype == DTYPES[dtype], f"{graph}.{name}: {y.dtype}"
        assert torch.isfinite(y).all(), f"{graph}.{name} is not finite"

    proto, data = export_checked(
        module, inputs, [n for n, _, _ in in_spec], [n for n, _, _ in out_spec]
    )
    assert {op.domain for op in proto.opset_import} <= {"", "ai.onnx"}
    assert [o.name for o in proto.graph.output] == [n for n, _, _ in out_spec]
    assert not module.training  # the export restored the eval mode of the wrapper

    opts = ort.SessionOptions()
    opts.intra_op_num_threads = 1
    sess = ort.InferenceSession(data, opts, providers=["CPUExecutionProvider"])
    feed_names = {i.name for i in sess.get_inputs()}
    feed = {n: x.numpy() for (n, _, _), x in zip(in_spec, inputs, strict=True) if n in feed_names}
    got = sess.run([n for n, _, _ in out_spec], feed)
    with torch.no_grad():
        ref = module(*inputs)  # again: the export must not have changed the module's mode
    for (name, _, _), a, b in zip(out_spec, got, ref, strict=True):
        np.testing.assert_allclose(a, b.numpy(), atol=1e-4, rtol=1e-4, err_msg=f"{graph}.{name}")
