"""The embedded detector's backbone on ONNX Runtime: the folded EfficientNet-Lite0 written as an ONNX
graph here (no exporter), from the same tensors as the torch module.

Why: on this project's 2-core CPUs ONNX Runtime runs the Lite0 feature maps 2.5-3x faster than torch
(its depthwise convolutions and fused conv + clip); the torch module stays the reference (a test
compares the two) and the path for CUDA or an install without the ``[onnx]`` extra.

Two graphs, both with a dynamic batch and input size, uint8 BGR NHWC in (normalised in the graph,
as :meth:`EmbeddedDetector._forward` does), the four maps (strides 4, 8, 16, 32) out:

* ``plain``: TF "same" padding by ``auto_pad = SAME_UPPER`` (extra pixel bottom / right, as TF);
* ``replicate``: each k > 1 convolution preceded by an edge pad then a zero pad whose amounts are
  inputs (computed per call from the input size and the crop's replicate sides, see
  :func:`pad_inputs`): the masked crop's sides that lie inside the frame continue the flat fill.
"""

from __future__ import annotations

import math
import threading

import numpy as np

from companion.perception.effnet_lite import FEATURE_BLOCKS, EfficientNetLite0

OPSET = 17


def _conv_specs(net: EfficientNetLite0, last_block: int):
    """(name, conv module, relu6 after) in graph order, up to block ``last_block``.  Expects
    BatchNorm already folded (convs have a bias)."""
    layers = [("stem", net._conv_stem, True)]
    for i, b in enumerate(net._blocks[: last_block + 1]):
        if b.has_expand:
            layers.append((f"b{i}e", b._expand_conv, True))
        layers.append((f"b{i}d", b._depthwise_conv, True))
        layers.append((f"b{i}p", b._project_conv, False))
    return layers


def pad_inputs(net_layers, h: int, w: int, replicate) -> dict[str, np.ndarray]:
    """The replicate graph's pad inputs for an (h, w) input: per k > 1 conv, ``{name}_e`` (edge) and
    ``{name}_z`` (zeros), ONNX order [n0, c0, top, left, n1, c1, bottom, right]."""
    rl, rr, rt, rb = (bool(v) for v in (replicate or (False,) * 4))
    out = {}
    for name, k, s in net_layers:
        if s == 1:
            top = bottom = left = right = k // 2
        else:
            ph = max((math.ceil(h / s) - 1) * s + k - h, 0)
            pw = max((math.ceil(w / s) - 1) * s + k - w, 0)
            top, bottom, left, right = ph // 2, ph - ph // 2, pw // 2, pw - pw // 2
        e = [0, 0, top if rt else 0, left if rl else 0, 0, 0, bottom if rb else 0, right if rr else 0]
        z = [0, 0, top - e[2], left - e[3], 0, 0, bottom - e[6], right - e[7]]
        out[f"{name}_e"] = np.array(e, np.int64)
        out[f"{name}_z"] = np.array(z, np.int64)
        h, w = math.ceil(h / s), math.ceil(w / s)
    return out


def build_graph(net: EfficientNetLite0, replicate: bool, out_blocks=FEATURE_BLOCKS):
    """The ONNX ModelProto of ``net.feature_maps`` (see the module docstring; ``out_blocks``: the
    blocks whose outputs it returns, in order) and the list of (name, kernel, stride) of its padded
    convolutions (replicate graph) / [] (plain)."""
    import onnx
    from onnx import TensorProto, helper, numpy_helper

    inits, nodes, inputs, padded = [], [], [], []

    def const(name, arr):
        inits.append(numpy_helper.from_array(np.ascontiguousarray(arr), name))
        return name

    x_in = helper.make_tensor_value_info("image", TensorProto.UINT8, ["n", "h", "w", 3])
    inputs.append(x_in)
    nodes += [helper.make_node("Cast", ["image"], ["xf"], to=TensorProto.FLOAT),
              helper.make_node("Transpose", ["xf"], ["xt"], perm=[0, 3, 1, 2]),
              helper.make_node("Mul", ["xt", const("inv127", np.array(1.0 / 127.5, np.float32))], ["xm"]),
              helper.make_node("Sub", ["xm", const("one", np.array(1.0, np.float32))], ["x0"])]
    lo, hi = const("zero6", np.array(0.0, np.float32)), const("six", np.array(6.0, np.float32))
    cur = "x0"
    outs = []
    block_in = {}
    for name, conv, relu in _conv_specs(net, max(out_blocks)):
        bi = int(name[1:-1]) if name.startswith("b") else None
        if bi is not None and name.endswith(("e", "d")) and bi not in block_in:
            block_in[bi] = cur
        k, s, g = conv.kernel_size[0], conv.stride[0], conv.groups
        wname = const(f"{name}_w", conv.weight.detach().cpu().numpy().astype(np.float32))
        bname = const(f"{name}_b", conv.bias.detach().cpu().numpy().astype(np.float32))
        attrs = dict(kernel_shape=[k, k], strides=[s, s], group=g)
        src = cur
        if k > 1 and replicate:
            padded.append((name, k, s))
            for kind, mode in (("e", "edge"), ("z", "constant")):
                pin = f"{name}_{kind}"
                inputs.append(helper.make_tensor_value_info(pin, TensorProto.INT64, [8]))
                nodes.append(helper.make_node("Pad", [src, pin], [f"{name}_pad{kind}"], mode=mode))
                src = f"{name}_pad{kind}"
            attrs["pads"] = [0, 0, 0, 0]
        elif k > 1:
            attrs["auto_pad"] = "SAME_UPPER"
        nodes.append(helper.make_node("Conv", [src, wname, bname], [f"{name}_c"], **attrs))
        cur = f"{name}_c"
        if relu:
            nodes.append(helper.make_node("Clip", [cur, lo, hi], [f"{name}_r"]))
            cur = f"{name}_r"
        if name.endswith("p"):
            b = net._blocks[bi]
            if b.skip:
                nodes.append(helper.make_node("Add", [cur, block_in[bi]], [f"b{bi}_out"]))
                cur = f"b{bi}_out"
            if bi in out_blocks:
                j = list(out_blocks).index(bi)
                nodes.append(helper.make_node("Identity", [cur], [f"f{j}"]))
                outs.append(helper.make_tensor_value_info(f"f{j}", TensorProto.FLOAT,
                                                          ["n", b._project_conv.out_channels, f"h{j}", f"w{j}"]))
    graph = helper.make_graph(nodes, "efficientnet_lite0_feature_maps", inputs, outs, inits)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", OPSET)],
                              producer_name="companion")
    model.ir_version = min(model.ir_version, 8)
    onnx.checker.check_model(model)
    return model, padded


class OrtBackbone:
    """``feature_maps(batch uint8 (B, h, w, 3) BGR, replicate)`` -> the float32 (B, C, h_s, w_s)
    outputs of ``out_blocks`` (default: the four maps), on ONNX Runtime's CPU provider with
    ``threads`` intra-op threads; ``with_replicate=False``: the plain graph only."""

    def __init__(self, net: EfficientNetLite0, threads: int = 1, out_blocks=FEATURE_BLOCKS,
                 with_replicate: bool = True):
        import onnxruntime as ort

        so = ort.SessionOptions()
        so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
        so.intra_op_num_threads = max(int(threads), 1) if threads else 0
        so.inter_op_num_threads = 1
        so.log_severity_level = 3
        self._sessions = {}
        self._padded = []
        for rep in (False, True) if with_replicate else (False,):
            model, padded = build_graph(net, rep, tuple(out_blocks))
            self._sessions[rep] = ort.InferenceSession(model.SerializeToString(), so,
                                                       providers=["CPUExecutionProvider"])
            if rep:
                self._padded = padded

    def feature_maps(self, batch: np.ndarray, replicate=None) -> list[np.ndarray]:
        batch = np.ascontiguousarray(batch)
        if replicate and any(replicate):
            feeds = pad_inputs(self._padded, batch.shape[1], batch.shape[2], replicate)
            feeds["image"] = batch
            return self._sessions[True].run(None, feeds)
        return self._sessions[False].run(None, {"image": batch})


_cache: dict = {}
_cache_lock = threading.Lock()


def shared_backbone(net: EfficientNetLite0, key) -> OrtBackbone:
    """One :class:`OrtBackbone` per ``key`` (weights file, threads) in the process: the sessions are
    thread-safe, and building them takes about a second."""
    with _cache_lock:
        if key not in _cache:
            _cache[key] = OrtBackbone(net, threads=key[1])
        return _cache[key]
