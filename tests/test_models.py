"""The default segmentation model: build/cache behaviour and conversion faithfulness.

The reference is the original TFLite file run by ``ai_edge_litert``. LiteRT has
no kernel for MediaPipe's custom op ``Convolution2DTransposeBias`` (the graph's
second-to-last op), so the reference runs the TFLite graph *up to* that op
(the flatbuffer's operator list is truncated in place) and the custom op plus
the final LOGISTIC are computed here with numpy, following MediaPipe's
``transpose_conv_bias.cc`` loop. For 240×320 the TFLite constants that encode
the 256×256 geometry (RESIZE_BILINEAR sizes, whole-image AVERAGE_POOL_2D
windows) are patched in place and the input is resized with
``resize_tensor_input``.
"""

from __future__ import annotations

import shutil
import struct
from pathlib import Path

import numpy as np
import onnx
import onnxruntime as ort
import pytest
import tflite
from scipy.special import expit

from pipeline.models import registry, tflite_to_onnx
from pipeline.segmentation_model import ModelSpec, PersonSegmenter
from rig import cli
from rig.errors import RigError

TOLERANCE = 1e-3  # max abs difference in probability (and in the pre-deconv features)
#: The ONNX name of the (NCHW) features entering the transposed conv: the TFLite tensor's name.
_PRE_DECONV = "add_13__xeno_compat__1"

_BUILTIN_NAMES = {v: k for k, v in vars(tflite.BuiltinOperator).items() if not k.startswith("_")}


# ---------------------------------------------------------------- fixtures ---


@pytest.fixture(scope="session")
def built_model() -> Path:
    """The cached ONNX model (built by `rig models build`; built here if missing)."""
    return registry.build()


@pytest.fixture(scope="session")
def tflite_bytes(built_model: Path) -> bytes:
    data = registry.tflite_path().read_bytes()
    assert registry.sha256_of(registry.tflite_path()) == registry.SELFIE_SEGMENTATION.tflite_sha256
    return data


@pytest.fixture(scope="session")
def onnx_session(built_model: Path) -> ort.InferenceSession:
    """The converted model with one extra output: the NCHW features entering the deconv."""
    model = onnx.load(str(built_model))
    model.graph.output.append(onnx.helper.make_tensor_value_info(_PRE_DECONV, onnx.TensorProto.FLOAT, None))
    return ort.InferenceSession(model.SerializeToString(), providers=["CPUExecutionProvider"])


@pytest.fixture
def cache_copy(tmp_path: Path, built_model: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """A private RIG_CACHE_DIR holding a copy of the built cache (no re-download)."""
    for name in ("selfie_segmentation.onnx", "selfie_segmentation.onnx.sha256", "selfie_segmentation.tflite"):
        shutil.copy2(built_model.parent / name, tmp_path / name)
    monkeypatch.setenv("RIG_CACHE_DIR", str(tmp_path))
    return tmp_path


# --------------------------------------------------------------- reference ---


def _op_name(model: tflite.Model, op: tflite.Operator) -> str:
    code = model.OperatorCodes(op.OpcodeIndex())
    return _BUILTIN_NAMES[max(code.BuiltinCode(), code.DeprecatedBuiltinCode())]


def _find_custom_op(model: tflite.Model) -> int:
    graph = model.Subgraphs(0)
    return next(i for i in range(graph.OperatorsLength()) if _op_name(model, graph.Operators(i)) == "CUSTOM")


def _patched_prefix_model(data: bytes, height: int, width: int) -> bytes:
    """The TFLite graph cut before the custom op, its 256×256 constants rescaled to height×width."""
    patched = bytearray(data)
    model = tflite.Model.GetRootAsModel(patched, 0)
    graph = model.Subgraphs(0)
    cut = _find_custom_op(model)
    deconv_input = graph.Operators(cut).Inputs(0)
    operators = graph._tab.Vector(graph._tab.Offset(10))  # SubGraph.operators
    struct.pack_into("<I", patched, operators - 4, cut)  # shorten the operator vector in place
    outputs = graph._tab.Vector(graph._tab.Offset(8))  # SubGraph.outputs
    struct.pack_into("<i", patched, outputs, deconv_input)
    scale_h, scale_w = height / 256, width / 256
    for index in range(cut):
        op = graph.Operators(index)
        name = _op_name(model, op)
        if name == "RESIZE_BILINEAR":
            buffer = model.Buffers(graph.Tensors(op.Inputs(1)).Buffer())
            start = buffer._tab.Vector(buffer._tab.Offset(4))
            size_h, size_w = struct.unpack_from("<2i", patched, start)
            struct.pack_into("<2i", patched, start, round(size_h * scale_h), round(size_w * scale_w))
        elif name == "AVERAGE_POOL_2D":
            table = op.BuiltinOptions()
            options = tflite.Pool2DOptions()
            options.Init(table.Bytes, table.Pos)
            for slot, scale in ((6, scale_w), (8, scale_h), (10, scale_w), (12, scale_h)):  # stride w/h, filter w/h
                position = options._tab.Pos + options._tab.Offset(slot)
                struct.pack_into("<i", patched, position, round(struct.unpack_from("<i", patched, position)[0] * scale))
    return bytes(patched)


def _deconv_weights(data: bytes) -> tuple[np.ndarray, np.ndarray, tuple[int, int, int]]:
    model = tflite.Model.GetRootAsModel(data, 0)
    graph = model.Subgraphs(0)
    op = graph.Operators(_find_custom_op(model))

    def constant_feeding(tensor_id: int) -> np.ndarray:
        # The custom op's weights come through DEQUANTIZE ops from float16 buffers.
        producer = next(
            graph.Operators(i) for i in range(graph.OperatorsLength()) if graph.Operators(i).Outputs(0) == tensor_id
        )
        raw = graph.Tensors(producer.Inputs(0))
        values = model.Buffers(raw.Buffer()).DataAsNumpy().tobytes()
        return np.frombuffer(values, "<f2").reshape(raw.ShapeAsNumpy()).astype(np.float32)

    options = struct.unpack("<3i", op.CustomOptionsAsNumpy().tobytes())
    return constant_feeding(op.Inputs(1)), constant_feeding(op.Inputs(2)), options


def _reference(data: bytes, image: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(pre-deconv NHWC features, person probability N×H×W×1) from LiteRT + the custom op in numpy."""
    from ai_edge_litert.interpreter import Interpreter

    height, width = image.shape[1:3]
    interpreter = Interpreter(model_content=_patched_prefix_model(data, height, width))
    interpreter.resize_tensor_input(interpreter.get_input_details()[0]["index"], list(image.shape))
    interpreter.allocate_tensors()
    interpreter.set_tensor(interpreter.get_input_details()[0]["index"], image)
    interpreter.invoke()
    features = interpreter.get_tensor(interpreter.get_output_details()[0]["index"])

    weights, bias, (padding, stride_w, stride_h) = _deconv_weights(data)
    out_channels, kernel_h, kernel_w, _ = weights.shape
    # With SAME padding, kernel == stride and even sizes, MediaPipe's padding is 0 and the
    # kernel taps never overlap: out[y*s+ky, x*s+kx, o] = bias[o] + Σ_c in[y, x, c]·w[o, ky, kx, c].
    assert (padding, stride_w, stride_h, kernel_h, kernel_w) == (1, 2, 2, 2, 2)
    n, h, w, _ = features.shape
    logits = np.einsum("nyxc,okjc->nykxjo", features, weights).reshape(n, h * 2, w * 2, out_channels) + bias
    return features, expit(logits)


def _compare(onnx_session: ort.InferenceSession, data: bytes, image: np.ndarray) -> np.ndarray:
    probability, features = onnx_session.run(None, {"input_1": image})
    ref_features, ref_probability = _reference(data, image)
    assert probability.shape == image.shape[:3] + (1,)
    np.testing.assert_allclose(features.transpose(0, 2, 3, 1), ref_features, atol=TOLERANCE, rtol=0)
    worst = float(np.abs(probability - ref_probability).max())
    assert worst <= TOLERANCE, f"probability differs from LiteRT by up to {worst:.2e}"
    return probability[0, ..., 0]


def _astronaut(height: int, width: int) -> np.ndarray:
    from skimage import data, transform

    return transform.resize(data.astronaut(), (height, width), anti_aliasing=True).astype(np.float32)[None]


# ------------------------------------------------------------ faithfulness ---


def test_conversion_matches_litert_on_photo_256(onnx_session, tflite_bytes) -> None:
    probability = _compare(onnx_session, tflite_bytes, _astronaut(256, 256))
    # Not just numerically equal: a person is found, and not everywhere.
    assert 0.3 < (probability > 0.5).mean() < 0.8


def test_conversion_matches_litert_on_photo_at_native_320x240(onnx_session, tflite_bytes) -> None:
    probability = _compare(onnx_session, tflite_bytes, _astronaut(240, 320))
    assert probability.shape == (240, 320)
    assert 0.3 < (probability > 0.5).mean() < 0.8


@pytest.mark.parametrize("height,width", [(256, 256), (240, 320)])
def test_conversion_matches_litert_on_random_input(onnx_session, tflite_bytes, height, width) -> None:
    image = np.random.default_rng(7).random((1, height, width, 3), dtype=np.float32)
    _compare(onnx_session, tflite_bytes, image)


def test_converted_graph_keeps_nhwc_interface_and_dynamic_size(built_model) -> None:
    model = onnx.load(str(built_model))
    (graph_input,), (graph_output,) = model.graph.input, model.graph.output
    input_dims = [d.dim_param or d.dim_value for d in graph_input.type.tensor_type.shape.dim]
    output_dims = [d.dim_param or d.dim_value for d in graph_output.type.tensor_type.shape.dim]
    assert input_dims == ["batch", "height", "width", 3]
    assert output_dims == ["batch", "height", "width", 1]
    op_types = {node.op_type for node in model.graph.node}
    assert {"ConvTranspose", "HardSwish", "GlobalAveragePool", "Resize", "Sigmoid"} <= op_types


# --------------------------------------------------------------- converter ---


def test_converter_names_an_unsupported_op(tflite_bytes) -> None:
    patched = bytearray(tflite_bytes)
    model = tflite.Model.GetRootAsModel(patched, 0)
    relu_code = next(
        i for i in range(model.OperatorCodesLength())
        if max(model.OperatorCodes(i).BuiltinCode(), model.OperatorCodes(i).DeprecatedBuiltinCode())
        == tflite.BuiltinOperator.RELU
    )  # fmt: skip
    table = model.OperatorCodes(relu_code)._tab
    for slot, fmt in ((4, "<b"), (10, "<i")):  # deprecated_builtin_code (int8), builtin_code (int32)
        if table.Offset(slot):
            struct.pack_into(fmt, patched, table.Pos + table.Offset(slot), tflite.BuiltinOperator.SQRT)
    with pytest.raises(RigError, match=r"unsupported tflite op SQRT \(operator #\d+\)"):
        tflite_to_onnx.convert(bytes(patched), source="patched.tflite")


def test_converter_rejects_non_tflite_bytes() -> None:
    with pytest.raises(RigError, match="notes.txt: not a TFLite flatbuffer"):
        tflite_to_onnx.convert(b"hello world, not a model", source="notes.txt")


# ---------------------------------------------------------------- registry ---


def test_build_is_idempotent(cache_copy: Path) -> None:
    model = cache_copy / "selfie_segmentation.onnx"
    before = (model.stat().st_mtime_ns, model.read_bytes())
    assert registry.build() == model
    assert (model.stat().st_mtime_ns, model.read_bytes()) == before


def test_force_rebuild_from_cached_tflite_is_reproducible(cache_copy: Path) -> None:
    model = cache_copy / "selfie_segmentation.onnx"
    digest = registry.sha256_of(model)
    model.write_bytes(b"stale")
    assert registry.build(force=True) == model
    assert registry.sha256_of(model) == digest
    assert registry.check()["sha256"] == digest


def test_build_redoes_a_conversion_by_an_older_converter(cache_copy: Path) -> None:
    model, sidecar = cache_copy / "selfie_segmentation.onnx", cache_copy / "selfie_segmentation.onnx.sha256"
    good = model.read_bytes()
    model.write_bytes(b"made by converter 0")
    sidecar.write_text(f"{registry.sha256_of(model)}  {model.name}\nconverter_version 0\n")
    registry.build()
    assert model.read_bytes() == good
    assert sidecar.read_text().splitlines()[1] == f"converter_version {tflite_to_onnx.CONVERTER_VERSION}"


def test_check_detects_a_corrupted_cache(cache_copy: Path) -> None:
    model = cache_copy / "selfie_segmentation.onnx"
    data = bytearray(model.read_bytes())
    data[len(data) // 2] ^= 0xFF
    model.write_bytes(bytes(data))
    with pytest.raises(RigError, match="does not match .*run `rig models build --force`"):
        registry.check()


def test_build_replaces_a_corrupted_cache(cache_copy: Path) -> None:
    model = cache_copy / "selfie_segmentation.onnx"
    good = model.read_bytes()
    model.write_bytes(good[:1000])
    registry.build()
    assert model.read_bytes() == good


def test_path_when_missing_is_a_one_line_error(tmp_path, monkeypatch, capsys) -> None:
    monkeypatch.setenv("RIG_CACHE_DIR", str(tmp_path / "empty"))
    with pytest.raises(RigError, match="run `rig models build`"):
        registry.default_model_path()
    assert cli.main(["models", "path"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "run `rig models build`" in err


def test_cli_check_reports_ok(cache_copy: Path, capsys) -> None:
    assert cli.main(["models", "check"]) == 0
    assert capsys.readouterr().out.startswith(f"ok {cache_copy / 'selfie_segmentation.onnx'} sha256=")


def test_cache_dir_follows_xdg(monkeypatch, tmp_path) -> None:
    monkeypatch.delenv("RIG_CACHE_DIR", raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    assert registry.cache_dir() == tmp_path / "lidar-rig" / "models"


# ----------------------------------------------------------------- runtime ---


def test_segmenter_pads_odd_sizes_and_crops_back(built_model) -> None:
    segmenter = PersonSegmenter(built_model)
    image = _astronaut(250, 330)[0]
    probability = segmenter.predict(image)
    assert probability.shape == (250, 330) and probability.dtype == np.float32
    assert 0.0 <= probability.min() and probability.max() <= 1.0
    assert 0.3 < (probability > 0.5).mean() < 0.8


def test_segmenter_batch_equals_single(built_model) -> None:
    segmenter = PersonSegmenter(built_model)
    images = np.concatenate([_astronaut(240, 320), np.random.default_rng(1).random((1, 240, 320, 3), np.float32)])
    batch = segmenter.predict_batch(images)
    single = np.stack([segmenter.predict(image) for image in images])
    np.testing.assert_allclose(batch, single, atol=1e-5)


def test_segmenter_rejects_bad_input(built_model) -> None:
    segmenter = PersonSegmenter(built_model)
    with pytest.raises(RigError, match="float32"):
        segmenter.predict(np.zeros((240, 320, 3), np.uint8))
    with pytest.raises(RigError, match="H×W×3"):
        segmenter.predict(np.zeros((240, 320), np.float32))


def test_segmenter_reports_an_unloadable_model(tmp_path) -> None:
    bad = tmp_path / "bad.onnx"
    bad.write_bytes(b"not onnx")
    with pytest.raises(RigError, match="bad.onnx: cannot load ONNX model"):
        PersonSegmenter(bad)


def test_model_spec_handles_nchw_logits_models(tmp_path) -> None:
    """Another model's conventions: NCHW input in [-1, 1], BGR, 2-class logits output."""
    from onnx import TensorProto, helper

    # logits[:, k] = mean over channels of w_k * x (w_0 = -1, w_1 = +1): "person" where the image is bright.
    weights = np.array([[[[-1 / 3]], [[-1 / 3]], [[-1 / 3]]], [[[1 / 3]], [[1 / 3]], [[1 / 3]]]], np.float32)
    graph = helper.make_graph(
        [helper.make_node("Conv", ["x", "w"], ["y"], kernel_shape=[1, 1])],
        "two_class",
        [helper.make_tensor_value_info("x", TensorProto.FLOAT, ["n", 3, "h", "w"])],
        [helper.make_tensor_value_info("y", TensorProto.FLOAT, ["n", 2, "h", "w"])],
        [onnx.numpy_helper.from_array(weights, "w")],
    )
    path = tmp_path / "two_class.onnx"
    onnx.save_model(helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)], ir_version=9), str(path))
    spec = ModelSpec(path=path, input_layout="NCHW", scale=2.0, offset=-1.0, bgr=True, output_layout="NCHW",
                     output_kind="logits", person_channel=1)  # fmt: skip
    rgb = np.random.default_rng(3).random((20, 28, 3), dtype=np.float32)
    mean = (rgb * 2 - 1).mean(axis=-1)
    expected = np.exp(mean) / (np.exp(mean) + np.exp(-mean))  # softmax over (−mean, +mean)
    np.testing.assert_allclose(PersonSegmenter(spec).predict(rgb), expected, atol=1e-5)
