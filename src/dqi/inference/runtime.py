"""Torch-free DQI prediction from an exported ONNX model (onnxruntime + numpy + fast-slic/OpenCV).

    predictor = Predictor("model.onnx")
    dqi_values = predictor.predict([cv2.imread("frame.png")])          # (B,) float32
    dqi_values, seconds = predictor.predict_timed(frames)              # per-stage latency

The ONNX file's metadata (written by `dqi export`) gives the preprocessing settings, so images are
prepared exactly as in training. A run directory or .pt checkpoint is accepted too; then (and only
then) torch is imported.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

import dqi
from dqi.errors import DataError
from dqi.inference.preprocess import PreprocessConfig, preprocess, stack

__all__ = ["Predictor", "PredictorRecipe", "STAGES"]

# Keys of `predict_timed`'s seconds: preprocessing stages (see dqi.inference.preprocess) and the network.
STAGES = ("resize", "superpixels", "features", "network")

_REQUIRED = ("dqi.preprocess", "dqi.model_name", "dqi.definition_version", "dqi.inputs")


@dataclass(frozen=True)
class PredictorRecipe:
    """How to open a `Predictor`, hashable and cheap to ship: `dqi._util.parallel.per_process(recipe)` opens
    the model once per worker process instead of shipping it with every block."""

    path: str
    threads: int | None = None

    def __call__(self) -> Predictor:
        return Predictor(self.path, threads=self.threads)


class Predictor:
    """Predicts the DQI of BGR frames with an exported ONNX model (or, via torch, a checkpoint).

    Args:
        path: a .onnx file from `dqi export`, or a run directory / .pt checkpoint (needs torch).
        threads: onnxruntime intra-op threads (None: onnxruntime's default, all cores).

    Attributes:
        preprocess_config: PreprocessConfig read from the file.
        model_name, preset: as exported ("" preset for baselines).
        metadata: all metadata strings of the ONNX file (empty for checkpoints).

    Raises:
        DataError naming the file: missing, not ONNX, dqi metadata missing or not matching the
        graph's inputs, or labels of another DQI definition version.
    """

    def __init__(self, path: str | Path, *, threads: int | None = None) -> None:
        self.path = Path(path)
        if not self.path.exists():
            raise DataError("model file not found", self.path)
        self._torch_model = None
        self._session = None
        self.metadata: dict[str, str] = {}
        if self.path.is_dir() or self.path.suffix in (".pt", ".pth"):
            self._open_checkpoint()
        else:
            self._open_onnx(threads)

    def _open_onnx(self, threads: int | None) -> None:
        import onnxruntime as ort

        options = ort.SessionOptions()
        if threads is not None:
            options.intra_op_num_threads = int(threads)
        try:
            self._session = ort.InferenceSession(str(self.path), options, providers=["CPUExecutionProvider"])
        except Exception as error:  # onnxruntime raises its own exception types for bad files
            raise DataError(f"not a readable ONNX model: {error}", self.path) from error
        meta = dict(self._session.get_modelmeta().custom_metadata_map)
        missing = [key for key in _REQUIRED if key not in meta]
        if missing:
            raise DataError(f"ONNX model lacks dqi metadata {', '.join(missing)}: export it with `dqi export`",
                            self.path)
        if meta["dqi.definition_version"] != dqi.DQI_DEFINITION_VERSION:
            raise DataError(f"model learned DQI definition version {meta['dqi.definition_version']}, this dqi "
                            f"computes version {dqi.DQI_DEFINITION_VERSION}: re-train or use a matching dqi",
                            self.path)
        try:
            self.preprocess_config = PreprocessConfig.from_dict(json.loads(meta["dqi.preprocess"]))
            names = json.loads(meta["dqi.inputs"])
        except (ValueError, TypeError) as error:  # JSONDecodeError and ConfigError are ValueErrors
            raise DataError(f"bad dqi metadata: {error}", self.path) from error
        self.metadata = meta
        self.model_name = meta["dqi.model_name"]
        self.preset = meta.get("dqi.preset", "")
        self._names = names
        self._check_graph()

    def _check_graph(self) -> None:
        """The graph's inputs must be what the metadata's preprocessing makes."""
        config = self.preprocess_config
        size, n = config.image_size, config.n_superpixels
        expected = {"pixels": [config.channels, size, size]}
        if n > 0:
            expected.update(sp_features=[n, 6], sp_size=[n], sp_pos=[n, 2], sp_mask=[n])
        graph = {item.name: item.shape[1:] for item in self._session.get_inputs()}
        # inputs the network ignores (positions without position encoding, the mask of `official`) are not in the graph
        if "pixels" not in graph or not set(graph) <= set(expected) or set(self._names) != set(graph):
            raise DataError(f"ONNX inputs {sorted(graph)} do not match its dqi metadata (expects "
                            f"{sorted(expected)})", self.path)
        for name, dims in ((name, expected[name]) for name in graph):
            if any(isinstance(d, int) and d != e for d, e in zip(graph[name], dims)) or len(graph[name]) != len(dims):
                raise DataError(f"ONNX input {name} has shape {graph[name]}, its dqi metadata makes {dims}",
                                self.path)

    def _open_checkpoint(self) -> None:
        import torch

        from dqi.models.checkpoint import load_model

        self._torch = torch
        self._torch_model, _ = load_model(self.path)
        config = self._torch_model.config
        self.preprocess_config = config.preprocess
        self.model_name = config.name
        self.preset = config.preset or ""

    def prepare(self, images_bgr: list[np.ndarray], timings: dict[str, float] | None = None) -> dict[str, np.ndarray]:
        """The batched network inputs of BGR uint8 (H, W, 3) frames (see dqi.inference.preprocess)."""
        if len(images_bgr) == 0:
            raise DataError("no images to predict")
        samples = []
        for index, image in enumerate(images_bgr):
            if not isinstance(image, np.ndarray) or image.dtype != np.uint8 or image.ndim != 3 or image.shape[2] != 3:
                raise DataError(f"image {index}: expected uint8 BGR (H, W, 3), got shape "
                                f"{getattr(image, 'shape', None)} dtype {getattr(image, 'dtype', None)}")
            samples.append(preprocess(image, self.preprocess_config, timings, bgr=True))
        return stack(samples)

    def run_network(self, batch: dict[str, np.ndarray]) -> np.ndarray:
        """The network on prepared inputs: dict of (B, ...) arrays -> (B,) float32."""
        if self._session is not None:
            return self._session.run(["dqi"], {name: batch[name] for name in self._names})[0].astype(np.float32)
        torch = self._torch
        with torch.inference_mode():
            tensors = {key: torch.from_numpy(value) for key, value in batch.items()}
            return self._torch_model(tensors).float().numpy()

    def predict(self, images_bgr: list[np.ndarray]) -> np.ndarray:
        """Predicted DQI of each BGR uint8 (H, W, 3) frame, (B,) float32."""
        return self.run_network(self.prepare(images_bgr))

    def predict_timed(self, images_bgr: list[np.ndarray]) -> tuple[np.ndarray, dict[str, float]]:
        """Like `predict`, plus the seconds spent in each of `STAGES` for the whole batch."""
        timings = dict.fromkeys(STAGES, 0.0)
        batch = self.prepare(images_bgr, timings)
        start = time.perf_counter()
        out = self.run_network(batch)
        timings["network"] = time.perf_counter() - start
        return out, timings
