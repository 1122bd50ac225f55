"""ALIKED's dense network through OpenVINO (features.runtime): the same maps, keypoints and
matches as torch, the converted model kept and reused, and clear errors where it cannot run."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from frontend.config import FeaturesConfig
from frontend.features import FeatureFrontendError, create_frontend
from frontend.features import openvino_dense
from frontend.features.lightglue import _images_to_tensor
from forestslam.testing.textures import shifted_crops, textured_rgb

pytest.importorskip("openvino")
torch.set_num_threads(1)


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    root = tmp_path_factory.mktemp("cache")
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv(openvino_dense.CACHE_ENV_VAR, str(root))
        yield root


@pytest.fixture(scope="module")
def pair(cache):
    ref = create_frontend(FeaturesConfig(name="aliked+lightglue", device="cpu", runtime="torch"))
    ov = create_frontend(FeaturesConfig(name="aliked+lightglue", device="cpu", runtime="openvino"))
    assert not ref.uses_openvino and ov.uses_openvino
    assert ov._dense is None, "OpenVINO is loaded at the first extraction, not before"
    return ref, ov


def test_dense_maps_equal_torch_at_any_size(pair):
    # one converted model serves every size: the padding to a multiple of 32 and the deformable
    # convolutions' offset bound (max(h, w) / 4 of each block's input) follow the input
    ref, ov = pair
    for w, h, batch in ((240, 150, 1), (333, 250, 1), (480, 300, 2)):
        x = _images_to_tensor([textured_rgb(seed=b, w=w, h=h) for b in range(batch)], "cpu")
        with torch.inference_mode():
            fmap, smap = ref._aliked.extract_dense_map(x.contiguous(memory_format=torch.channels_last))
        f_ov, s_ov = ov.dense_map(x)
        assert f_ov.shape == fmap.shape and s_ov.shape == (batch, h, w)
        np.testing.assert_allclose(s_ov, smap[:, 0].numpy(), atol=1e-5)
        np.testing.assert_allclose(f_ov.numpy(), fmap.numpy(), atol=1e-5)


def test_keypoints_and_matches_equal_torch(pair):
    ref, ov = pair
    a, b = shifted_crops()
    r0, r1 = ref.extract(a), ref.extract(b)
    o0, o1 = ov.extract(a), ov.extract(b)
    assert len(o0) == len(r0) > 50 and len(o1) == len(r1) > 50
    assert np.abs(o0.keypoints_uv - r0.keypoints_uv).max() < 0.5
    assert np.abs(o1.keypoints_uv - r1.keypoints_uv).max() < 0.5
    np.testing.assert_allclose(o0.descriptors, r0.descriptors, atol=1e-4)
    m_ref, m_ov = ref.match(r0, r1), ov.match(o0, o1)
    assert len(m_ref) > 50
    np.testing.assert_array_equal(m_ov.idx0, m_ref.idx0)
    np.testing.assert_array_equal(m_ov.idx1, m_ref.idx1)


def test_the_converted_model_is_kept_and_read_back(pair, cache, monkeypatch):
    pair[1].extract(textured_rgb(w=96, h=64))          # converts, unless an earlier test did
    kept = list(cache.glob("openvino/*/model.xml"))
    assert len(kept) == 1 and kept[0].with_suffix(".bin").stat().st_size > 1e6
    assert not list(cache.glob("openvino/.*")), "no temporary folder is left behind"

    def convert_again(*args, **kwargs):
        raise AssertionError("the kept model should have been read, not converted again")

    monkeypatch.setattr(openvino_dense.OpenVinoDenseMap, "_convert", convert_again)
    again = create_frontend(FeaturesConfig(name="aliked+lightglue", device="cpu", runtime="openvino"))
    again.extract(textured_rgb(w=96, h=64))
    assert again._dense is not None


def test_torch_by_default_and_errors_are_clear(cache, monkeypatch):
    assert not create_frontend(FeaturesConfig(name="aliked+lightglue", device="cpu")).uses_openvino
    monkeypatch.setattr(openvino_dense, "openvino_available", lambda: False)
    with pytest.raises(FeatureFrontendError, match="needs the openvino package"):
        create_frontend(FeaturesConfig(name="aliked+lightglue", device="cpu", runtime="openvino"))
    with pytest.raises(ValueError, match="runtime"):
        FeaturesConfig(runtime="auto")
