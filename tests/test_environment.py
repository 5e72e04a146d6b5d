"""The pinned environment works: a broken torch/torchvision pair or a missing GL stack fails loudly here."""

from __future__ import annotations

import numpy as np
import torch


def test_torchvision_resnet50_and_vgg19_bn_build_and_run_forward():
    import torchvision

    torch.manual_seed(0)
    x = torch.randn(1, 3, 64, 64)
    with torch.no_grad():
        r = torchvision.models.resnet50(weights=None).eval()(x)
        v = torchvision.models.vgg19_bn(weights=None).eval()(x)
    assert r.shape == (1, 1000) and v.shape == (1, 1000)
    assert torch.isfinite(r).all() and torch.isfinite(v).all()


def test_torchvision_ops_load_beside_this_torch():
    # PyPI's torchvision beside a mismatched torch fails here with "operator torchvision::nms does not exist"
    from torchvision.ops import nms

    keep = nms(torch.tensor([[0, 0, 10, 10], [1, 1, 10, 10.0]]), torch.tensor([0.9, 0.8]), 0.5)
    assert keep.tolist() == [0]


def test_opencv_numpy_and_pyrender_versions_are_the_pinned_ones():
    import cv2
    import pyrender

    assert cv2.__version__.startswith("5.1")
    assert int(np.__version__.split(".")[0]) == 2
    assert pyrender.__version__ == "0.1.45"
