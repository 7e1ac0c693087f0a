"""`dqi export --run DIR --out model.onnx [--quantize]`: a trained network as ONNX, run later without torch.

The ONNX graph takes the arrays of `dqi.inference.preprocess` (inputs named by their keys, batch axis dynamic)
and returns "dqi" (B,). Its metadata_props hold what `dqi.inference.runtime.Predictor` needs to prepare
images the way the model was trained:

    dqi.preprocess           PreprocessConfig as JSON
    dqi.model_name           e.g. "spanet"
    dqi.preset               e.g. "small" ("" for baselines)
    dqi.model_config         the model config as JSON
    dqi.definition_version   dqi.DQI_DEFINITION_VERSION of the labels it learned
    dqi.version              dqi.__version__ that exported it
    dqi.inputs               JSON list of the graph's input names (inputs the network ignores are left out)
    dqi.quantized            "" or "int8-dynamic"
    dqi.target_mean          the training targets' mean and standard deviation (also in dqi.model_config);
    dqi.target_std           the graph already applies them: its output "dqi" is in DQI units

A hybrid (`dqi.models.hybrid`) has more: its graph takes "features" (B, F), the raw head features
(`dqi.head_features`: e.g. the detection summary), and in the "residual" way its output is "residual",
the network's part, to which the runtime adds the saliency line (`dqi.saliency_line`: its features, the
exact saliency term S and with detections O_all, their coefficients and intercept).
`dqi.runtime_computes` names and defines what the runtime must compute from the frame (and the
detector's boxes) itself: "exact saliency term S of eq. 1 ...".
"""

from __future__ import annotations

import json
import tempfile
import warnings
from pathlib import Path

import numpy as np

from dqi._util.arguments import add_out, add_run
from dqi._util.files import atomic_path
from dqi.errors import ConfigError, DataError
from dqi.inference.preprocess import PreprocessConfig, preprocess, stack
from dqi.version import DQI_DEFINITION_VERSION, __version__

__all__ = ["export_onnx", "input_names", "sample_image", "add_arguments", "run", "METADATA_KEYS"]

# the opsets of torch's TorchScript exporter (`dynamo=False`, below) that our models export with
MIN_OPSET, MAX_OPSET = 13, 20
METADATA_KEYS = ("dqi.preprocess", "dqi.model_name", "dqi.preset", "dqi.model_config", "dqi.definition_version",
                 "dqi.version", "dqi.inputs", "dqi.quantized", "dqi.target_mean", "dqi.target_std")


def input_names(config: PreprocessConfig) -> list[str]:
    """Names (= `preprocess` keys) of the network's possible inputs, in the ONNX graph's order."""
    names = ["pixels"]
    if config.n_superpixels > 0:
        names += ["sp_features", "sp_size", "sp_pos", "sp_mask"]
    return names


def sample_image(height: int = 375, width: int = 1242, seed: int = 0) -> np.ndarray:
    """A deterministic uint8 (H, W, 3) RGB test picture: smooth colour blobs, edges and mild noise."""
    import cv2

    rng = np.random.default_rng(seed)
    small = rng.integers(0, 256, (max(2, height // 40), max(2, width // 40), 3), dtype=np.uint8)
    image = cv2.resize(small, (width, height), interpolation=cv2.INTER_CUBIC).astype(np.int16)
    image[height // 2:, :, :] //= 2  # a horizon-like edge
    image += rng.integers(-8, 9, image.shape, dtype=np.int16)
    return np.clip(image, 0, 255).astype(np.uint8)


def sample_batch(config: PreprocessConfig, batch: int = 2, model_config=None) -> dict[str, np.ndarray]:
    """Inputs of `batch` different sample images, through the real preprocessing.

    A hybrid's `model_config` adds "features" (its head features about their training mean) and "line".
    """
    sample = stack([preprocess(sample_image(seed=i), config) for i in range(batch)])
    if getattr(model_config, "name", None) == "hybrid":
        rng = np.random.default_rng(0)
        if model_config.head_features:
            mean, std = np.asarray(model_config.feature_mean), np.asarray(model_config.feature_std)
            sample["features"] = (mean + std * rng.normal(size=(batch, len(mean)))).astype(np.float32)
        sample["line"] = rng.uniform(20, 80, (batch, len(model_config.line_features))).astype(np.float32)
    return sample


def _hybrid_metadata(config) -> dict[str, str]:
    """The hybrid's metadata (module docstring): its head features, saliency line and what the runtime computes."""
    from dqi.inference.features import FEATURES

    computes = dict.fromkeys((*config.head_features, *(config.line_features if config.saliency == "residual" else ())))
    metadata = {"dqi.head_features": json.dumps(list(config.head_features)),
                "dqi.runtime_computes": json.dumps({name: FEATURES[name] for name in computes})}
    if config.saliency == "residual":
        metadata["dqi.saliency_line"] = json.dumps({"features": list(config.line_features), "coef": list(config.coef),
                                                    "intercept": config.intercept})
    return metadata


def export_onnx(model, path: str | Path, *, quantize: bool = False, opset: int = 17,
                check: bool = True, target: str = "dqi") -> dict:
    """Write `model` (a dqi model in eval mode) as ONNX with its metadata; returns a summary.

    Args:
        model: a model of `dqi.models` (has `.config`).
        path: output .onnx file (written atomically).
        quantize: dynamic int8 quantisation of the weights (onnxruntime.quantization).
        opset: ONNX opset.
        check: run onnxruntime and torch on two sample images and report the largest difference.
        target: the label column the model learned (metadata `dqi.target`; the output is still named "dqi").

    Returns:
        {"path", "inputs", "max_abs_diff" (None without check), "quantized"}.
    """
    import onnx
    import torch

    path = Path(path)
    config = model.config
    hybrid = config.name == "hybrid"
    names = input_names(config.preprocess) + (["features"] if hybrid and config.head_features else [])
    sample = sample_batch(config.preprocess, model_config=config)
    tensors = tuple(torch.from_numpy(sample[name]) for name in names)
    # a hybrid's "residual" graph is its network alone: the runtime adds the line of S, computed beside it
    residual = hybrid and config.saliency == "residual"
    output = "residual" if residual else "dqi"

    def graph_output(module, batch):  # what the graph computes: a "residual" hybrid's network alone
        return module.residual(batch) if residual else module(batch)

    class _Positional(torch.nn.Module):  # ONNX wants positional inputs; the models take a dict
        def __init__(self, inner) -> None:
            super().__init__()
            self.inner = inner

        def forward(self, *args):
            return graph_output(self.inner, dict(zip(names, args)))

    # eval() on the wrapper too: the exporter restores the wrapper's mode afterwards, recursively.
    model = model.eval()
    wrapper = _Positional(model).eval()
    path.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=path.parent) as scratch:
        fp32 = Path(scratch) / "model.onnx"
        # The TorchScript exporter (dynamo=False): the torch.export-based one needs onnxscript, which is
        # not a dependency; it still works, but warns that it is deprecated and about traced shapes.
        with torch.no_grad(), warnings.catch_warnings():
            warnings.simplefilter("ignore", DeprecationWarning)
            warnings.simplefilter("ignore", torch.jit.TracerWarning)
            torch.onnx.export(wrapper, tensors, str(fp32), input_names=names, output_names=[output],
                              dynamic_axes={name: {0: "batch"} for name in [*names, output]},
                              opset_version=opset, dynamo=False)
        final = fp32
        if quantize:
            from onnxruntime.quantization import QuantType, quantize_dynamic

            final = Path(scratch) / "model.int8.onnx"
            # 7-bit weights (reduce_range): on x86 CPUs without VNNI (AVX2 only, e.g. this project's AMD EPYC
            # VM) onnxruntime's u8 x s8 kernel sums pairs of products in int16 and saturates with full 8-bit
            # weights: the output there was 0.088 off where the model's own scale is 0.16.
            quantize_dynamic(str(fp32), str(final), weight_type=QuantType.QInt8, per_channel=True, reduce_range=True)
        proto = onnx.load(str(final))
        # The exporter drops inputs the network ignores (sp_size and sp_pos without position encoding, sp_mask
        # when the padding is attended to, as in `official`).
        initializers = {item.name for item in proto.graph.initializer}
        graph_names = [item.name for item in proto.graph.input if item.name not in initializers]
        metadata = {
            "dqi.preprocess": json.dumps(config.preprocess.to_dict()),
            "dqi.model_name": config.name,
            "dqi.preset": config.preset or "",
            "dqi.model_config": json.dumps(config.to_dict()),
            "dqi.definition_version": DQI_DEFINITION_VERSION,
            "dqi.version": __version__,
            "dqi.inputs": json.dumps(graph_names),
            "dqi.quantized": "int8-dynamic" if quantize else "",
            # repr: the shortest string that reads back as the same float
            "dqi.target_mean": repr(float(getattr(config, "target_mean", 0.0))),
            "dqi.target_std": repr(float(getattr(config, "target_std", 1.0))),
            "dqi.target": target,
            **(_hybrid_metadata(config) if hybrid else {}),
        }
        del proto.metadata_props[:]
        for key, value in metadata.items():
            entry = proto.metadata_props.add()
            entry.key, entry.value = key, value
        onnx.checker.check_model(proto)
        with atomic_path(path) as temp:
            onnx.save(proto, str(temp))
    diff = None
    if check:
        import onnxruntime as ort

        session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
        onnx_out = session.run([output], {name: sample[name] for name in graph_names})[0]
        with torch.no_grad():
            torch_out = graph_output(model, {name: torch.from_numpy(value) for name, value in sample.items()}).numpy()
        diff = float(np.max(np.abs(onnx_out - torch_out)))
    return {"path": str(path), "inputs": graph_names, "max_abs_diff": diff, "quantized": quantize}


def add_arguments(parser) -> None:
    add_run(parser, help="trained model: a `dqi train` run folder (its best.pt) or a .pt checkpoint")
    add_out(parser, "FILE", "output .onnx file")
    parser.add_argument("--quantize", action="store_true", help="dynamic int8 quantisation (smaller, faster on CPU)")
    parser.add_argument("--opset", type=int, metavar="N", default=17, help=f"ONNX opset, {MIN_OPSET} to {MAX_OPSET}")


def export_linear(run_dir: str | Path, path: str | Path, *, opset: int = 17) -> dict:
    """The ONNX graph of a closed-form run (`dqi.inference.linear`), torch-free; returns a summary.

    Its metadata name the online features (`dqi.features`) and say what they are (`dqi.feature_definitions`:
    e.g. "exact saliency term S of eq. 1 ..."), so the runtime computes them before the graph.
    """
    import onnxruntime as ort

    from dqi.inference.features import FEATURES
    from dqi.inference.linear import load_linear, to_onnx

    model = load_linear(run_dir)
    metadata = {"dqi.features": json.dumps(list(model.features)), "dqi.model_name": model.name, "dqi.preset": "",
                "dqi.definition_version": DQI_DEFINITION_VERSION, "dqi.version": __version__,
                "dqi.inputs": json.dumps(["features"]), "dqi.target": model.target,
                "dqi.feature_definitions": json.dumps({name: FEATURES[name] for name in model.features})}
    data = to_onnx(model, metadata, opset=opset)
    sample = np.random.default_rng(0).uniform(0, 100, (4, len(model.features))).astype(np.float32)
    session = ort.InferenceSession(data, providers=["CPUExecutionProvider"])
    diff = float(np.abs(session.run(["dqi"], {"features": sample})[0] - model.predict(sample)).max())
    with atomic_path(path) as temp:
        Path(temp).write_bytes(data)
    return {"path": str(path), "inputs": ["features"], "max_abs_diff": diff, "quantized": False}


def run(args) -> int:
    from dqi._util.files import check_output
    from dqi.inference.linear import LINEAR_FILE

    if not str(args.out).endswith(".onnx"):
        raise ConfigError(f"--out must name a .onnx file, got {args.out}")
    if not MIN_OPSET <= args.opset <= MAX_OPSET:
        raise ConfigError(f"--opset {args.opset} is not supported: give {MIN_OPSET} to {MAX_OPSET}")
    check_output(args.out, "file")
    if (Path(args.run) / LINEAR_FILE).is_file():
        if args.quantize:
            raise ConfigError("--quantize is for networks; a closed-form model is a few numbers")
        summary = export_linear(args.run, args.out, opset=args.opset)
        print(f"wrote {summary['path']} (closed-form model; onnxruntime vs numpy max |diff| "
              f"{summary['max_abs_diff']:.2e})")
        return 0
    from dqi.models.checkpoint import load_model

    model, checkpoint = load_model(args.run)
    if not hasattr(model, "config"):
        raise DataError("checkpoint model has no config", args.run)
    target = (checkpoint.get("train_config") or {}).get("target", "dqi")
    summary = export_onnx(model, args.out, quantize=args.quantize, opset=args.opset, target=target)
    print(f"wrote {summary['path']} (model {model.config.name}, preset {model.config.preset}, "
          f"inputs {', '.join(summary['inputs'])}{', int8' if args.quantize else ''}); "
          f"onnxruntime vs torch max |diff| on two sample images: {summary['max_abs_diff']:.2e}")
    return 0
