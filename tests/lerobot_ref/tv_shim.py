"""Import this before lerobot/transformers in the scratch lerobot venv.

PyPI's torchvision wheel is a CUDA build whose C++ ops fail to register beside the CPU torch
("operator torchvision::nms does not exist" at import). SmolVLA never calls a torchvision op, so
declaring the two op schemas torchvision's Python side looks up at import time is enough.
"""

import torch

_LIB = torch.library.Library("torchvision", "DEF")  # kept alive for the process lifetime
for _schema in (
    "nms(Tensor dets, Tensor scores, float iou_threshold) -> Tensor",
    "qnms(Tensor dets, Tensor scores, float iou_threshold) -> Tensor",
):
    try:
        _LIB.define(_schema)
    except RuntimeError:  # already registered (e.g. a working torchvision)
        pass
