"""Execution providers: choosing one, clear errors, and the bundled model on each of them."""

from __future__ import annotations

import json

import numpy as np
import pytest
from pydantic import ValidationError

from tests.fixtures.models import scene_frames
from uniad.runtime.orchestrator import Runtime
from uniad.runtime.providers import (
    PROVIDERS,
    ProviderError,
    available_providers,
    check_precision,
    resolve_provider,
    session_providers,
)
from uniad.service.settings import Settings
from uniad.wire import rle_decode

HAVE_OPENVINO = "openvino" in available_providers()
needs_openvino = pytest.mark.skipif(not HAVE_OPENVINO, reason="no OpenVINO provider here")


def test_auto_picks_openvino_where_installed_and_cpu_is_always_there():
    assert "cpu" in available_providers()
    assert resolve_provider("auto") == resolve_provider(None)
    assert resolve_provider("auto") == ("openvino" if HAVE_OPENVINO else "cpu")
    assert resolve_provider(" CPU ") == "cpu"


def test_unknown_or_missing_providers_and_precisions_say_what_to_do():
    with pytest.raises(ProviderError, match="choose one of auto, cpu, openvino"):
        resolve_provider("cuda")
    with pytest.raises(ProviderError, match="bf16 needs the openvino provider"):
        check_precision("cpu", "bf16")
    with pytest.raises(ProviderError, match="unknown precision"):
        check_precision("openvino", "fp8")
    with pytest.raises(ProviderError, match="choose one of auto"):
        Runtime(provider="tensorrt")
    if not HAVE_OPENVINO:
        with pytest.raises(ProviderError, match="onnxruntime-openvino"):
            resolve_provider("openvino")


def test_session_providers_pass_threads_and_precision_to_openvino():
    assert session_providers("cpu", 2) == ["CPUExecutionProvider"]
    (ep, opts), fallback = session_providers("openvino", 3)
    assert ep == PROVIDERS["openvino"] and fallback == "CPUExecutionProvider"
    assert opts == {"device_type": "CPU", "num_of_threads": "3", "precision": "FP32"}
    (_, opts), _ = session_providers("openvino", None, "bf16")
    assert "num_of_threads" not in opts and "precision" not in opts
    assert json.loads(opts["load_config"]) == {"CPU": {"INFERENCE_PRECISION_HINT": "bf16"}}


def test_settings_validate_provider_and_precision(monkeypatch):
    monkeypatch.setenv("UNIAD_PROVIDER", "CPU")
    monkeypatch.setenv("UNIAD_PRECISION", "bf16")
    s = Settings()
    assert (s.provider, s.precision) == ("cpu", "bf16")
    with pytest.raises(ValidationError, match="unknown provider"):
        Settings(provider="gpu")
    with pytest.raises(ValidationError, match="unknown precision"):
        Settings(precision="int4")


def test_overlap_follows_the_provider_unless_asked():
    cpu = Runtime(provider="cpu", threads=1)
    assert cpu.overlap and cpu.backend.provider == "cpu"
    assert Runtime(provider="cpu", threads=1, overlap=False).overlap is False
    if HAVE_OPENVINO:
        ov = Runtime(provider="openvino", threads=1)
        assert not ov.overlap and (ov.backend.provider, ov.backend.precision) == (
            "openvino",
            "auto",
        )


def _run(rt: Runtime, frames, calib) -> list[dict]:
    state, out = rt.new_state(calib), []
    for f in frames:
        state, res = rt.step(state, f)
        out.append(res)
    return out


@needs_openvino
def test_bundled_model_gives_the_same_results_on_cpu_and_openvino(small_world):
    """The trained model, not a random one, on the small world's first scene (OpenVINO fp32
    vs onnxruntime's CPU kernels; a wrong int64 selection key made every detection differ
    once). The BEV agrees within 1e-3 on every frame. The track graph picks its detection
    queries from BEV heatmap peaks, and a near tie between two peaks can go either way in
    the last bit (run 12, frame 3 of this scene: BEV equal to 6e-6, but one query elsewhere
    moved every candidate through the decoder's self-attention, most by mm, a few by metres,
    and the stream carries that on). Until the track graph's candidates first differ by more
    than 1 cm (float noise moves a few by millimetres) the results agree exactly (track
    ids; boxes and plans within 1e-3 m + 1e-4 relative; forecasts, which reach ~50 m, within
    1 cm (run 16, frame 3: agent boxes 0.3 mm apart, one forecast 5.1 mm at 38 m); the same
    occupancy), for at least the first three frames; after it, the same ids, boxes within
    5 cm, plans within 1 cm, forecasts within 1 m."""
    frames, calib = scene_frames(small_world, 6)
    ra = Runtime(provider="cpu", threads=1, overlap=False)
    rb = Runtime(provider="openvino", threads=1, precision="fp32", overlap=False)
    sa, sb = ra.new_state(calib), rb.new_state(calib)
    exact, n_exact, n_tracks = True, 0, 0
    for f in frames:
        ta: dict = {}
        tb: dict = {}
        sa, a = ra.step(sa, f, trace=ta)
        sb, b = rb.step(sb, f, trace=tb)
        np.testing.assert_allclose(
            ta["bev_encoder"]["outputs"]["bev"], tb["bev_encoder"]["outputs"]["bev"], atol=1e-3
        )
        ca, cb = ta["track"]["outputs"]["box_code"][0], tb["track"]["outputs"]["box_code"][0]
        # float noise moves a few candidates by up to ~2 mm (run 13, frame 0: one by 1.2 mm,
        # the median by 8e-6 m); a flipped peak moves some by metres
        exact = exact and bool(np.abs(ca - cb).max() <= 1e-2)
        n_exact += exact
        n_tracks += len(a["tracks"])
        assert [t["id"] for t in a["tracks"]] == [t["id"] for t in b["tracks"]]
        box_tol = dict(rtol=1e-4, atol=1e-3) if exact else dict(rtol=0.0, atol=0.05)
        for x, y in zip(a["tracks"], b["tracks"], strict=True):
            assert np.allclose(x["center"], y["center"], **box_tol)
        for x, y in zip(a["forecasts"], b["forecasts"], strict=True):
            mx = np.asarray([m["trajectory"] for m in x["modes"]])
            my = np.asarray([m["trajectory"] for m in y["modes"]])
            if exact:
                assert np.abs(mx - my).max() <= 1e-2
            else:
                assert np.abs(mx - my).max() < 1.0
        plan_tol = 1e-3 if exact else 1e-2
        assert np.allclose(a["plan"]["trajectory"], b["plan"]["trajectory"], atol=plan_tol)
        if exact:  # a cell whose logit sits at the threshold may flip with the float noise
            oa = rle_decode(a["occupancy"]["data"], a["occupancy"]["shape"])
            ob = rle_decode(b["occupancy"]["data"], b["occupancy"]["shape"])
            assert (oa != ob).sum() <= max(2, int(OCC_FLIP_SHARE * oa.size)), (oa != ob).sum()
    assert n_exact >= 3 and n_tracks > 0  # not vacuous


@needs_openvino
def test_bf16_takes_effect_and_stays_near_fp32_on_the_trained_model(small_world):
    """Every graph in bf16: the hint reaches OpenVINO (the numbers change), the results stay
    well-formed and finite, and the trained nano's tracks and plans stay near fp32's. Before
    the BEV encoder ranked and counted its visible queries in integers, bf16 gathered them to
    the wrong cells and moved the tracks a median 6-7 m (docs/BENCHMARKS.md); now
    ~0.2-0.4 m, as little as one grey level of image noise moves them."""
    from uniad.runtime.providers import cpu_has_amx_bf16

    frames, calib = scene_frames(small_world, 8)
    a = _run(Runtime(provider="openvino", threads=1, precision="fp32"), frames, calib)
    b = _run(Runtime(provider="openvino", threads=1, precision="bf16"), frames, calib)
    assert b[0]["model"] == a[0]["model"]
    pa = np.asarray([r["plan"]["trajectory"] for r in a])
    pb = np.asarray([r["plan"]["trajectory"] for r in b])
    assert pa.shape == pb.shape and np.isfinite(pb).all()
    if not cpu_has_amx_bf16():
        # OpenVINO keeps fp32 arithmetic for the bf16 hint on CPUs without AMX (AMD EPYC
        # with AVX-512 BF16: plans equal to the last bit)
        pytest.skip("bf16 takes effect in OpenVINO where the CPU has AMX bf16")
    assert np.abs(pa - pb).max() > 1e-4  # bf16 arithmetic, not fp32 under another name
    near = []
    for ra, rb in zip(a, b, strict=True):
        ca = np.asarray([t["center"][:2] for t in ra["tracks"]]).reshape(-1, 2)
        for t in rb["tracks"]:
            if len(ca):
                near.append(np.linalg.norm(ca - np.asarray(t["center"][:2]), axis=1).min())
    assert len(near) > 20  # not vacuous
    assert np.median(near) < 1.0, np.median(near)
    assert np.abs(pa - pb).max() < 0.5


#: share of occupancy cells that may flip between providers while their candidates agree
OCC_FLIP_SHARE = 1e-4

GRAPHS7 = ("bev_encoder", "track", "track_update", "map", "motion", "occ", "planner")


def test_auto_precision_takes_the_exports_bf16_graphs_only_on_openvino_with_amx():
    from uniad.runtime.providers import graph_precisions

    m = {"runtime": {"graph_precision": {"occ": "bf16", "planner": "bf16"}}}
    auto = graph_precisions(m, "openvino", "auto", GRAPHS7, amx_bf16=True)
    assert [g for g, p in auto.items() if p == "bf16"] == ["occ", "planner"]
    assert set(auto.values()) == {"fp32", "bf16"} and list(auto) == list(GRAPHS7)
    # where the choice was not measured (no AMX, the CPU provider) or not made: fp32
    for args in (("openvino", True, {}), ("openvino", False, m), ("cpu", True, m)):
        prov, amx, man = args
        assert set(graph_precisions(man, prov, "auto", GRAPHS7, amx_bf16=amx).values()) == {"fp32"}
    # an explicit precision applies to every graph
    assert set(graph_precisions(m, "openvino", "fp32", GRAPHS7, amx_bf16=True).values()) == {"fp32"}
    assert set(graph_precisions(m, "openvino", "bf16", GRAPHS7, amx_bf16=False).values()) == {
        "bf16"
    }
    assert check_precision("cpu", None) == "auto" and check_precision("cpu", "AUTO") == "auto"
    for bad in ({"occ": "int8"}, {"lidar": "bf16"}, ["occ"]):
        with pytest.raises(ProviderError, match="graph_precision"):
            graph_precisions({"runtime": {"graph_precision": bad}}, "openvino", "auto", GRAPHS7)


def test_amx_flag_is_read_from_cpuinfo(tmp_path):
    from uniad.runtime.providers import cpu_has_amx_bf16

    f = tmp_path / "cpuinfo"
    f.write_text("processor\t: 0\nflags\t\t: fpu avx512f amx_bf16 amx_tile\n")
    assert cpu_has_amx_bf16(str(f))
    f.write_text("processor\t: 0\nflags\t\t: fpu avx512f avx512_bf16\n")
    assert not cpu_has_amx_bf16(str(f))
    assert not cpu_has_amx_bf16(str(tmp_path / "missing"))


@needs_openvino
def test_bundled_model_runs_occ_and_planner_in_bf16_by_default_with_fp32_results(small_world):
    """The bundled export names occ and planner for bf16 (measured: the held-out metrics
    within 1.2e-3, docs/RUNTIME.md): by default they run so where AMX is here, the rest fp32,
    and the results stay close to fp32's: the same tracks and forecasts (those graphs run
    fp32), plans within 5 cm, occupancy equal on >= 99 % of the cells (measured 99.7 %: cells
    on the edge of a threshold)."""
    from uniad.runtime.providers import cpu_has_amx_bf16

    rt = Runtime(provider="openvino", threads=1)
    bf = sorted(g for g, p in rt.backend.graph_precision.items() if p == "bf16")
    assert bf == (["occ", "planner"] if cpu_has_amx_bf16() else [])
    assert rt.summary()["runtime"]["graph_precision"] == rt.backend.graph_precision
    frames, calib = scene_frames(small_world, 4)
    a = _run(Runtime(provider="openvino", threads=1, precision="fp32"), frames, calib)
    b = _run(rt, frames, calib)
    assert sum(len(r["tracks"]) for r in a) > 0
    for ra, rb in zip(a, b, strict=True):
        assert ra["tracks"] == rb["tracks"] and ra["forecasts"] == rb["forecasts"]
        assert np.abs(np.subtract(ra["plan"]["trajectory"], rb["plan"]["trajectory"])).max() < 0.05
        oa, ob = ra["occupancy"], rb["occupancy"]
        ma, mb = rle_decode(oa["data"], oa["shape"]), rle_decode(ob["data"], ob["shape"])
        assert np.mean(ma == mb) >= 0.99


def test_auto_keeps_int8_and_simplified_exports_on_the_cpu_provider():
    from uniad.runtime.providers import default_provider

    assert default_provider({"precision": {"name": "int8"}}, "auto") == "cpu"
    assert default_provider({"simplified": True}, None) == "cpu"
    assert default_provider({"simplified": False}, "auto") == resolve_provider("auto")
    assert default_provider({"precision": {"name": "int8"}}, "cpu") == "cpu"
    if HAVE_OPENVINO:
        assert default_provider({"precision": {"name": "int8"}}, "openvino") == "openvino"
        with pytest.raises(ProviderError, match="use --provider cpu"):
            default_provider({"simplified": True}, "openvino")


def test_graph_precision_in_words():
    from uniad.runtime.providers import describe_graph_precision

    mixed = {"track": "fp32", "occ": "bf16", "planner": "bf16"}
    assert describe_graph_precision(mixed) == "occ, planner in bf16, the other graphs fp32"
    assert describe_graph_precision(dict.fromkeys(mixed, "fp32")) == "every graph fp32"
    assert describe_graph_precision(dict.fromkeys(mixed, "bf16")) == "every graph bf16"
    assert describe_graph_precision(None) == "every graph fp32"
