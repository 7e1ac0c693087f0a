"""The shipped default detector (FCOS on a ResNet-18 FPN), apart from the backends that run it.

- `model`: its config, network and checkpoint files (`build_detector_model`, `save_detector_checkpoint`,
  `load_detector_checkpoint`, `retune_checkpoint`); the committed weights are `dqi/assets/default_detector.pt`.
- `scenes`, `augmentation`, `training`: the synthetic scenes it learns from and `dqi train-detector`.
- `evaluation`: its tables under bad conditions and the drift test's rule, scored by `dqi.detectors.metrics`.

- `export`, `runtime`: its network as ONNX (fp32 or int8) and the torch-free detector that runs it
  (`DefaultOnnxDetector`; `create_detector("default-fast")` is the committed int8 export).

The torch backend that runs it is `dqi.detectors.torchvision_backend.DefaultDetector` (`create_detector("default")`).
"""
