"""ALIKED's dense network (`extract_dense_map`: encoder, feature aggregation, score head) run by
OpenVINO on the CPU (`features.runtime: openvino`), outputs equal to torch's to 1e-5
(tests/test_openvino_dense.py); the keypoint head and the descriptor head stay in torch. Alone
it is 1.6x faster than torch on two cores at 480x300; in a whole run, beside the back end, it
slows the stages around it (480x300: 10 % fewer frames/s) and gains at 960x600 (15 % more), for
0.4-1.1 GB more memory (docs/experiments.md), so torch is the default.

OpenVINO converts the torch module itself (its deformable convolutions included, which the ONNX
exporter refuses), with the image size left open; the conversion takes a few seconds, so the
converted model is kept, one per model, weights file and OpenVINO version, in
`$FORESTSLAM_CACHE/openvino` (default `~/.cache/forestslam/openvino`) and read back in well under
a second.
"""

from __future__ import annotations

import hashlib
import logging
import os
import re
from pathlib import Path
from typing import Any

import numpy as np

from frontend.io import atomic_path

log = logging.getLogger(__name__)

CACHE_ENV_VAR = "FORESTSLAM_CACHE"


def openvino_available() -> bool:
    try:
        import openvino  # noqa: F401
    except ImportError:
        return False
    return True


def cache_dir() -> Path:
    root = os.environ.get(CACHE_ENV_VAR)
    return (Path(root) if root else Path("~/.cache/forestslam").expanduser()) / "openvino"


def _file_digest(path: str | os.PathLike) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()[:16]


def _dense_module(model):
    """The module OpenVINO converts: image -> (feature map, score map)."""
    import torch

    class DenseMap(torch.nn.Module):
        def __init__(self, m) -> None:
            super().__init__()
            self.m = m

        def forward(self, x):
            return self.m.extract_dense_map(x)

    return DenseMap(model).eval()


class OpenVinoDenseMap:
    """`extract_dense_map` of a torch ALIKED model through OpenVINO, for any batch and image size
    (B x 3 x H x W float32 in [0, 1]); returns (feature map B x C x H x W as a channels-last torch
    tensor, score map B x H x W numpy), like the torch model's. The feature map is OpenVINO's
    output buffer, valid until the next call."""

    def __init__(self, model, name: str, weights: str | os.PathLike, threads: int) -> None:
        import openvino as ov

        self._ov = ov
        version = re.sub(r"[^A-Za-z0-9.]+", "_", ov.__version__)    # e.g. 2026.4.1-22982-...-releases/2026/4
        key = f"{name}-w{_file_digest(weights)}-ov{version}"
        xml = cache_dir() / key / "model.xml"
        if not xml.is_file():
            self._convert(model, key, xml)
        core = ov.Core()
        ppp = ov.preprocess.PrePostProcessor(core.read_model(str(xml)))
        # the feature map leaves as B x H x W x C: a channels-last tensor, as the descriptor head wants
        ppp.output(0).model().set_layout(ov.Layout("NCHW"))
        ppp.output(0).tensor().set_layout(ov.Layout("NHWC"))
        # f32 named: on CPUs with bf16 units (AVX512_BF16, AMX) OpenVINO computes in bf16 unless told,
        # and the score map left torch's by up to 0.033 (keypoints moved, other matches)
        compiled = core.compile_model(ppp.build(), "CPU", {
            "PERFORMANCE_HINT": "LATENCY", "INFERENCE_NUM_THREADS": int(threads), "INFERENCE_PRECISION_HINT": "f32"})
        self._request = compiled.create_infer_request()

    def _convert(self, model, key: str, xml: Path) -> None:
        """Trace the torch module once with a small image; sizes stay dynamic (the padding to a
        multiple of 32 and the deformable convolutions' offset bound follow the input's shape)."""
        import torch

        log.info("converting %s for OpenVINO (once; kept in %s)", key, xml.parent)
        ov = self._ov
        with torch.inference_mode(False), torch.no_grad():
            ir = ov.convert_model(_dense_module(model), example_input=torch.zeros(1, 3, 64, 96),
                                  input=[ov.PartialShape([-1, 3, -1, -1])])
        try:
            with atomic_path(xml.parent, suffix="") as tmp:
                tmp.mkdir()
                ov.save_model(ir, str(tmp / xml.name), compress_to_fp16=False)
        except OSError:
            if not xml.is_file():      # unless another process has just written the same model
                raise

    def __call__(self, images: np.ndarray):
        import torch

        req = self._request
        req.infer({0: np.ascontiguousarray(images, dtype=np.float32)})
        feature_nhwc = torch.from_numpy(req.get_output_tensor(0).data)
        score = np.array(req.get_output_tensor(1).data)[:, 0]
        return feature_nhwc.permute(0, 3, 1, 2), score
