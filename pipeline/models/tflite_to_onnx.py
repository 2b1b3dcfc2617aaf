"""A small TFLite → ONNX converter for float image models (no TensorFlow needed).

Why our own: the default person-segmentation model (MediaPipe Selfie
Segmentation) uses MediaPipe's custom op ``Convolution2DTransposeBias`` that
neither tflite2onnx nor tf2onnx converts, and we want H and W dynamic so depth
frames can be fed at native resolution (320×240) instead of being squashed to
the 256×256 the model was exported for.

How: the flatbuffer is read with the PyPI ``tflite`` package; every operator is
translated by one ``_convert_<op>`` function registered in :data:`CONVERTERS`.
Activations are kept NCHW inside the ONNX graph (ONNX's native layout) and
transposed once at the graph's input and output, so the model's external
interface stays NHWC exactly like the TFLite one. Constant ``DEQUANTIZE``
(float16 weights) is folded into float32 initializers at conversion time.
ONNX tensor names are the TFLite tensor names (internal ones hold NCHW data).

Dynamic-shape care: SAME padding becomes ``auto_pad=SAME_UPPER`` (TF's rule:
the odd pixel goes after), whole-image AVERAGE_POOL_2D becomes
GlobalAveragePool, and RESIZE_BILINEAR with a constant size becomes a Resize
with the constant *scale* (size ÷ the static input size), so a graph exported
for 256×256 runs at any H, W that are multiples of the total stride.
"""

from __future__ import annotations

import struct
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any
from pathlib import Path

import numpy as np
import onnx
import tflite
from onnx import TensorProto, helper, numpy_helper

from rig.errors import RigError

ONNX_OPSET = 17
#: Bump whenever the emitted graph changes, so cached conversions are rebuilt.
CONVERTER_VERSION = 1
#: IR version 9 is read by every onnxruntime since 1.15.
ONNX_IR_VERSION = 9

_BUILTIN_NAMES: dict[int, str] = {
    value: name for name, value in vars(tflite.BuiltinOperator).items() if not name.startswith("_")
}
_NUMPY_DTYPES: dict[int, np.dtype] = {
    tflite.TensorType.FLOAT32: np.dtype("<f4"),
    tflite.TensorType.FLOAT16: np.dtype("<f2"),
    tflite.TensorType.INT32: np.dtype("<i4"),
    tflite.TensorType.INT64: np.dtype("<i8"),
    tflite.TensorType.UINT8: np.dtype("u1"),
    tflite.TensorType.INT8: np.dtype("i1"),
}
_NHWC_TO_NCHW = [0, 3, 1, 2]
_NCHW_TO_NHWC = [0, 2, 3, 1]


@dataclass(frozen=True)
class ConversionOptions:
    """What the caller may choose about the emitted graph."""

    #: Make batch, height and width symbolic (channels stay fixed).
    dynamic_spatial: bool = True
    opset: int = ONNX_OPSET


@dataclass
class _Tensor:
    """One TFLite tensor as the converter sees it."""

    index: int
    name: str
    shape: tuple[int, ...]
    dtype: np.dtype
    constant: np.ndarray | None  # NHWC-ordered data for constants, else None


@dataclass
class _Op:
    """One TFLite operator: resolved type name, tensor ids and raw options."""

    index: int
    type_name: str  # builtin name, or "CUSTOM:<code>"
    inputs: list[int]
    outputs: list[int]
    raw: tflite.Operator


@dataclass
class _GraphBuilder:
    """Accumulates ONNX nodes/initializers and the constants known so far."""

    tensors: dict[int, _Tensor]
    nodes: list[onnx.NodeProto] = field(default_factory=list)
    initializers: list[onnx.TensorProto] = field(default_factory=list)
    _unique: int = 0

    def name(self, tensor_id: int) -> str:
        return self.tensors[tensor_id].name

    def constant(self, tensor_id: int) -> np.ndarray | None:
        return self.tensors[tensor_id].constant

    def fresh(self, hint: str) -> str:
        """A new internal tensor name that cannot clash with TFLite names."""
        self._unique += 1
        return f"__{hint}_{self._unique}"

    def add_initializer(self, hint: str, array: np.ndarray) -> str:
        name = self.fresh(hint)
        self.initializers.append(numpy_helper.from_array(np.ascontiguousarray(array), name))
        return name

    def add_node(self, op_type: str, inputs: list[str], outputs: list[str], **attrs: object) -> None:
        self.nodes.append(helper.make_node(op_type, inputs, outputs, name=outputs[0], **attrs))

    def activation_input(self, op: _Op, position: int) -> str:
        """Name of an operand in the graph's internal layout (constants are re-laid out)."""
        tensor_id = op.inputs[position]
        value = self.constant(tensor_id)
        if value is None:
            return self.name(tensor_id)
        if value.ndim == 4:
            value = value.transpose(_NHWC_TO_NCHW)
        elif value.ndim == 1 and value.size > 1:
            value = value.reshape(1, -1, 1, 1)  # per-channel vector broadcasts over C
        elif value.ndim not in (0, 1):
            raise RigError(
                f"tflite operator #{op.index} {op.type_name}: constant operand "
                f"'{self.name(tensor_id)}' of rank {value.ndim} has no NCHW equivalent"
            )
        return self.add_initializer(f"{self.name(tensor_id)}_nchw", value.astype(np.float32))


Converter = Callable[[_GraphBuilder, _Op], None]
CONVERTERS: dict[str, Converter] = {}


def _converts(*type_names: str) -> Callable[[Converter], Converter]:
    """Register a function as the converter of the named TFLite op types."""

    def register(function: Converter) -> Converter:
        for type_name in type_names:
            CONVERTERS[type_name] = function
        return function

    return register


# ---------------------------------------------------------------- reading ---


def _read_model(data: bytes, source: str) -> tflite.Model:
    if len(data) < 8 or data[4:8] != b"TFL3":
        raise RigError(f"{source}: not a TFLite flatbuffer (missing 'TFL3' identifier at byte offset 4)")
    model = tflite.Model.GetRootAsModel(data, 0)
    if model.SubgraphsLength() != 1:
        raise RigError(f"{source}: {model.SubgraphsLength()} subgraphs; only single-subgraph models are supported")
    return model


def _op_type_name(model: tflite.Model, operator: tflite.Operator) -> str:
    code = model.OperatorCodes(operator.OpcodeIndex())
    builtin = max(code.BuiltinCode(), code.DeprecatedBuiltinCode())  # schema v3a keeps both fields
    name = _BUILTIN_NAMES.get(builtin, f"BUILTIN_{builtin}")
    if name == "CUSTOM":
        return f"CUSTOM:{code.CustomCode().decode()}"
    return name


def _read_tensors(model: tflite.Model, graph: tflite.SubGraph, source: str) -> dict[int, _Tensor]:
    tensors: dict[int, _Tensor] = {}
    used_names: set[str] = set()
    for index in range(graph.TensorsLength()):
        raw = graph.Tensors(index)
        if raw.Type() not in _NUMPY_DTYPES:
            raise RigError(f"{source}: tensor #{index} has unsupported element type {raw.Type()}")
        dtype = _NUMPY_DTYPES[raw.Type()]
        shape = tuple(int(d) for d in raw.ShapeAsNumpy()) if raw.ShapeLength() else ()
        name = raw.Name().decode() or f"tensor_{index}"
        if name in used_names:
            name = f"{name}__{index}"
        used_names.add(name)
        constant = None
        buffer = model.Buffers(raw.Buffer())
        if buffer is not None and buffer.DataLength() > 0:
            constant = np.frombuffer(buffer.DataAsNumpy().tobytes(), dtype=dtype).reshape(shape)
        elif buffer is not None and buffer.Offset() > 1:
            raise RigError(f"{source}: tensor '{name}' keeps its data outside the flatbuffer (>2 GB models unsupported)")
        tensors[index] = _Tensor(index, name, shape, dtype, constant)
    return tensors


def _read_ops(model: tflite.Model, graph: tflite.SubGraph) -> list[_Op]:
    ops = []
    for index in range(graph.OperatorsLength()):
        raw = graph.Operators(index)
        ops.append(
            _Op(
                index=index,
                type_name=_op_type_name(model, raw),
                inputs=[int(i) for i in raw.InputsAsNumpy()] if raw.InputsLength() else [],
                outputs=[int(i) for i in raw.OutputsAsNumpy()] if raw.OutputsLength() else [],
                raw=raw,
            )
        )
    return ops


def _options(op: _Op, options_class: type) -> object:
    table = op.raw.BuiltinOptions()
    if table is None:
        raise RigError(f"tflite operator #{op.index} {op.type_name}: missing builtin options")
    options = options_class()
    options.Init(table.Bytes, table.Pos)
    return options


# ------------------------------------------------------------- op helpers ---


def _check_float_activation(op: _Op, builder: _GraphBuilder) -> None:
    for tensor_id in op.inputs[:1] + op.outputs:
        if builder.tensors[tensor_id].dtype != np.float32:
            raise RigError(
                f"tflite operator #{op.index} {op.type_name}: tensor '{builder.name(tensor_id)}' is "
                f"{builder.tensors[tensor_id].dtype}; only float32 activations are supported"
            )


def _require_constant(builder: _GraphBuilder, op: _Op, position: int, what: str) -> np.ndarray:
    value = builder.constant(op.inputs[position])
    if value is None:
        raise RigError(
            f"tflite operator #{op.index} {op.type_name}: {what} '{builder.name(op.inputs[position])}' "
            "must be a constant"
        )
    return value.astype(np.float32)


def _auto_pad(op: _Op, padding: int) -> str:
    if padding == tflite.Padding.SAME:
        return "SAME_UPPER"  # TF puts the odd padding pixel after, as SAME_UPPER does
    if padding == tflite.Padding.VALID:
        return "VALID"
    raise RigError(f"tflite operator #{op.index} {op.type_name}: unknown padding {padding}")


def _emit_fused_activation(builder: _GraphBuilder, op: _Op, activation: int, raw_output: str) -> None:
    """Apply TFLite's fused activation from ``raw_output`` into the op's named output."""
    output = builder.name(op.outputs[0])
    if activation == tflite.ActivationFunctionType.RELU:
        builder.add_node("Relu", [raw_output], [output])
    elif activation == tflite.ActivationFunctionType.RELU6:
        low = builder.add_initializer("zero", np.array(0.0, np.float32))
        high = builder.add_initializer("six", np.array(6.0, np.float32))
        builder.add_node("Clip", [raw_output, low, high], [output])
    else:
        raise RigError(f"tflite operator #{op.index} {op.type_name}: unsupported fused activation {activation}")


def _output_for_activation(builder: _GraphBuilder, op: _Op, activation: int) -> str:
    """Where the op itself writes: its output directly unless an activation follows."""
    if activation == tflite.ActivationFunctionType.NONE:
        return builder.name(op.outputs[0])
    return builder.fresh(f"{builder.name(op.outputs[0])}_preact")


def _finish_activation(builder: _GraphBuilder, op: _Op, activation: int, raw_output: str) -> None:
    if activation != tflite.ActivationFunctionType.NONE:
        _emit_fused_activation(builder, op, activation, raw_output)


# ------------------------------------------------------------- converters ---


@_converts("DEQUANTIZE")
def _convert_dequantize(builder: _GraphBuilder, op: _Op) -> None:
    """float16 weights → float32, folded now so the ONNX graph holds plain constants."""
    source = builder.tensors[op.inputs[0]]
    if source.constant is None or source.dtype != np.float16:
        raise RigError(
            f"tflite operator #{op.index} DEQUANTIZE: only constant float16 inputs are supported "
            f"(got {'variable' if source.constant is None else source.dtype} '{source.name}')"
        )
    builder.tensors[op.outputs[0]].constant = source.constant.astype(np.float32)


def _emit_conv(builder: _GraphBuilder, op: _Op, options: Any, weights: np.ndarray, prefix: str, group: int = 1) -> None:
    """One ONNX Conv (plus its fused activation) from ONNX-ordered weights and TFLite conv options."""
    inputs = [builder.name(op.inputs[0]), builder.add_initializer(f"{prefix}_w", weights)]
    if len(op.inputs) > 2 and op.inputs[2] >= 0:
        inputs.append(builder.add_initializer(f"{prefix}_b", _require_constant(builder, op, 2, "bias")))
    activation = options.FusedActivationFunction()
    output = _output_for_activation(builder, op, activation)
    attributes: dict[str, Any] = {"group": group} if group != 1 else {}
    builder.add_node(
        "Conv",
        inputs,
        [output],
        kernel_shape=list(weights.shape[2:]),
        strides=[options.StrideH(), options.StrideW()],
        dilations=[options.DilationHFactor(), options.DilationWFactor()],
        auto_pad=_auto_pad(op, options.Padding()),
        **attributes,
    )
    _finish_activation(builder, op, activation, output)


@_converts("CONV_2D")
def _convert_conv_2d(builder: _GraphBuilder, op: _Op) -> None:
    """TFLite weights are [O, kH, kW, I]; ONNX wants [O, I, kH, kW]."""
    _check_float_activation(op, builder)
    options = _options(op, tflite.Conv2DOptions)
    weights = _require_constant(builder, op, 1, "weights").transpose(0, 3, 1, 2)
    _emit_conv(builder, op, options, weights, "conv")


@_converts("DEPTHWISE_CONV_2D")
def _convert_depthwise_conv_2d(builder: _GraphBuilder, op: _Op) -> None:
    """TFLite weights are [1, kH, kW, C·M]; ONNX grouped conv wants [C·M, 1, kH, kW], group=C."""
    _check_float_activation(op, builder)
    options = _options(op, tflite.DepthwiseConv2DOptions)
    in_channels = builder.tensors[op.inputs[0]].shape[3]
    weights = _require_constant(builder, op, 1, "weights").transpose(3, 0, 1, 2)
    _emit_conv(builder, op, options, weights, "dwconv", group=int(in_channels))


@_converts("CUSTOM:Convolution2DTransposeBias")
def _convert_transpose_conv_bias(builder: _GraphBuilder, op: _Op) -> None:
    """MediaPipe's transposed conv with bias: inputs (x, weights [O,kH,kW,I], bias [O]).

    Its custom options are a raw ``TfLiteTransposeConvParams`` struct:
    int32 padding (TfLitePadding: 1 SAME, 2 VALID), stride_w, stride_h. The
    kernel is applied unflipped (out[y·s + ky] += x[y]·w[ky]), exactly as
    ONNX ConvTranspose does, so the weights only need [I, O, kH, kW] order.
    SAME matches ONNX SAME_UPPER whenever the input size divides by the stride.
    """
    _check_float_activation(op, builder)
    raw_options = op.raw.CustomOptionsAsNumpy().tobytes() if op.raw.CustomOptionsLength() else b""
    if len(raw_options) != 12:
        raise RigError(
            f"tflite operator #{op.index} {op.type_name}: custom options are {len(raw_options)} bytes, "
            "expected 12 (padding, stride_w, stride_h)"
        )
    padding, stride_w, stride_h = struct.unpack("<3i", raw_options)
    auto_pad = {1: "SAME_UPPER", 2: "VALID"}.get(padding)
    if auto_pad is None:
        raise RigError(f"tflite operator #{op.index} {op.type_name}: unknown padding {padding} in custom options")
    weights = _require_constant(builder, op, 1, "weights").transpose(3, 0, 1, 2)
    bias = _require_constant(builder, op, 2, "bias")
    builder.add_node(
        "ConvTranspose",
        [builder.name(op.inputs[0]), builder.add_initializer("deconv_w", weights), builder.add_initializer("deconv_b", bias)],
        [builder.name(op.outputs[0])],
        kernel_shape=list(weights.shape[2:]),
        strides=[stride_h, stride_w],
        auto_pad=auto_pad,
    )


@_converts("AVERAGE_POOL_2D")
def _convert_average_pool_2d(builder: _GraphBuilder, op: _Op) -> None:
    """A VALID pool over the whole (static) image is a global pool, which stays right at any H, W."""
    _check_float_activation(op, builder)
    options = _options(op, tflite.Pool2DOptions)
    in_shape = builder.tensors[op.inputs[0]].shape
    kernel = [options.FilterHeight(), options.FilterWidth()]
    activation = options.FusedActivationFunction()
    output = _output_for_activation(builder, op, activation)
    whole_image = options.Padding() == tflite.Padding.VALID and list(in_shape[1:3]) == kernel
    if whole_image:
        builder.add_node("GlobalAveragePool", [builder.name(op.inputs[0])], [output])
    else:
        # TFLite averages only the valid pixels under a SAME window: count_include_pad=0.
        builder.add_node(
            "AveragePool",
            [builder.name(op.inputs[0])],
            [output],
            kernel_shape=kernel,
            strides=[options.StrideH(), options.StrideW()],
            auto_pad=_auto_pad(op, options.Padding()),
            count_include_pad=0,
        )
    _finish_activation(builder, op, activation, output)


@_converts("RESIZE_BILINEAR")
def _convert_resize_bilinear(builder: _GraphBuilder, op: _Op) -> None:
    """Constant target size → constant scale, so the upsampling follows a dynamic input size."""
    _check_float_activation(op, builder)
    options = _options(op, tflite.ResizeBilinearOptions)
    size = builder.constant(op.inputs[1])
    in_shape = builder.tensors[op.inputs[0]].shape
    if size is None or len(in_shape) != 4 or min(in_shape[1:3]) <= 0:
        raise RigError(
            f"tflite operator #{op.index} RESIZE_BILINEAR: needs a constant size and a static input shape"
        )
    scales = np.array(
        [1.0, 1.0, size[0] / in_shape[1], size[1] / in_shape[2]], dtype=np.float32
    )
    if options.AlignCorners():
        mode = "align_corners"
    elif options.HalfPixelCenters():
        mode = "half_pixel"
    else:
        mode = "asymmetric"
    builder.add_node(
        "Resize",
        [builder.name(op.inputs[0]), "", builder.add_initializer("resize_scales", scales)],
        [builder.name(op.outputs[0])],
        mode="linear",
        coordinate_transformation_mode=mode,
    )


def _convert_binary(onnx_type: str, options_class: type) -> Converter:
    def convert(builder: _GraphBuilder, op: _Op) -> None:
        _check_float_activation(op, builder)
        activation = _options(op, options_class).FusedActivationFunction() if op.raw.BuiltinOptions() else 0
        output = _output_for_activation(builder, op, activation)
        builder.add_node(
            onnx_type, [builder.activation_input(op, 0), builder.activation_input(op, 1)], [output]
        )
        _finish_activation(builder, op, activation, output)

    convert.__doc__ = f"Elementwise {onnx_type} with broadcasting; NHWC constants are re-laid out to NCHW."
    return convert


CONVERTERS["ADD"] = _convert_binary("Add", tflite.AddOptions)
CONVERTERS["MUL"] = _convert_binary("Mul", tflite.MulOptions)
CONVERTERS["SUB"] = _convert_binary("Sub", tflite.SubOptions)


def _convert_unary(onnx_type: str) -> Converter:
    def convert(builder: _GraphBuilder, op: _Op) -> None:
        _check_float_activation(op, builder)
        builder.add_node(onnx_type, [builder.name(op.inputs[0])], [builder.name(op.outputs[0])])

    convert.__doc__ = f"Layout-agnostic elementwise {onnx_type}."
    return convert


CONVERTERS["RELU"] = _convert_unary("Relu")
CONVERTERS["LOGISTIC"] = _convert_unary("Sigmoid")
CONVERTERS["HARD_SWISH"] = _convert_unary("HardSwish")  # x·relu6(x+3)/6 in both
CONVERTERS["TANH"] = _convert_unary("Tanh")


@_converts("RELU6")
def _convert_relu6(builder: _GraphBuilder, op: _Op) -> None:
    _emit_fused_activation(builder, op, tflite.ActivationFunctionType.RELU6, builder.name(op.inputs[0]))


# ------------------------------------------------------------- top level ---


def _graph_io(
    tensors: dict[int, _Tensor], tensor_id: int, options: ConversionOptions, role: str, source: str
) -> onnx.ValueInfoProto:
    tensor = tensors[tensor_id]
    if len(tensor.shape) != 4 or tensor.dtype != np.float32:
        raise RigError(f"{source}: graph {role} '{tensor.name}' must be float32 NHWC (got {tensor.dtype} {tensor.shape})")
    dims: list[int | str] = list(tensor.shape)
    if options.dynamic_spatial:
        dims[0:3] = ["batch", "height", "width"]
    return helper.make_tensor_value_info(tensor.name, TensorProto.FLOAT, dims)


def convert(tflite_bytes: bytes, *, source: str = "<tflite>", options: ConversionOptions | None = None) -> onnx.ModelProto:
    """Translate a single-subgraph float TFLite image model into an ONNX model.

    The ONNX model's inputs/outputs keep the TFLite names and NHWC layout.
    Raises :class:`RigError` naming the first operator it cannot translate.
    """
    options = options or ConversionOptions()
    model = _read_model(tflite_bytes, source)
    graph = model.Subgraphs(0)
    tensors = _read_tensors(model, graph, source)
    ops = _read_ops(model, graph)
    unsupported = sorted({op.type_name for op in ops} - CONVERTERS.keys())
    if unsupported:
        first = next(op for op in ops if op.type_name in unsupported)
        raise RigError(
            f"{source}: unsupported tflite op {first.type_name} (operator #{first.index}); "
            f"all unsupported: {', '.join(unsupported)}"
        )

    builder = _GraphBuilder(tensors)
    input_ids = [int(i) for i in graph.InputsAsNumpy()]
    output_ids = [int(i) for i in graph.OutputsAsNumpy()]
    inputs = [_graph_io(tensors, i, options, "input", source) for i in input_ids]
    outputs = [_graph_io(tensors, i, options, "output", source) for i in output_ids]

    # Graph inputs arrive NHWC under the TFLite name and outputs leave NHWC under
    # theirs; the NCHW tensors inside get private names.
    for tensor_id, value_info in zip(input_ids, inputs):
        tensors[tensor_id].name = f"{value_info.name}__nchw"
        builder.add_node("Transpose", [value_info.name], [tensors[tensor_id].name], perm=_NHWC_TO_NCHW)
    for tensor_id, value_info in zip(output_ids, outputs):
        tensors[tensor_id].name = f"{value_info.name}__nchw"
    for op in ops:
        CONVERTERS[op.type_name](builder, op)
    for tensor_id, value_info in zip(output_ids, outputs):
        builder.add_node("Transpose", [builder.name(tensor_id)], [value_info.name], perm=_NCHW_TO_NHWC)

    onnx_graph = helper.make_graph(builder.nodes, "converted_from_tflite", inputs, outputs, builder.initializers)
    onnx_model = helper.make_model(
        onnx_graph,
        opset_imports=[helper.make_opsetid("", options.opset)],
        producer_name="lidar-rig tflite_to_onnx",
        ir_version=ONNX_IR_VERSION,
    )
    onnx.checker.check_model(onnx_model)
    return onnx_model


def convert_file(tflite_path: Path, onnx_path: Path, options: ConversionOptions | None = None) -> onnx.ModelProto:
    """Convert ``tflite_path`` and write the ONNX model to ``onnx_path``."""
    try:
        data = Path(tflite_path).read_bytes()
    except OSError as exc:
        raise RigError(f"{tflite_path}: cannot read ({exc.strerror})") from None
    onnx_model = convert(data, source=str(tflite_path), options=options)
    onnx.save_model(onnx_model, str(onnx_path))
    return onnx_model
