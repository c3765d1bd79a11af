import os
import sys
from pathlib import Path

import pytest
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("HF_HUB_OFFLINE", "1")  # tests never reach the hub
torch.set_num_threads(2)


def require(module: str, extra: str):
    """Import an optional dependency for a test module: a skip that says what to install locally, a
    failure under CI=true (.ci/run installs every extra, so a missing one there is a broken install)."""
    import importlib

    try:
        return importlib.import_module(module)
    except ImportError as e:
        msg = f"{module} is not importable ({e}): pip install -e '.[{extra}]'"
        if os.environ.get("CI") == "true":
            pytest.fail(f"CI=true: {msg}", pytrace=False)
        pytest.skip(msg, allow_module_level=True)


def make_batch(B=2, size=64, seed=0, action_dim=7, state_dim=8, chunk=50):
    """A LeRobot-convention batch; the second sample's actions are padded after step 30."""
    g = torch.Generator().manual_seed(seed)
    is_pad = torch.zeros(B, chunk, dtype=torch.bool)
    if B > 1:
        is_pad[1, 30:] = True
    tasks = ["pick up the black bowl and place it on the plate", "open the drawer"]
    return {
        "observation.images.image": torch.rand(B, 3, size, size, generator=g),
        "observation.images.image2": torch.rand(B, 3, size, size, generator=g),
        "observation.state": torch.randn(B, state_dim, generator=g),
        "task": [tasks[i % 2] for i in range(B)],
        "action": torch.randn(B, chunk, action_dim, generator=g),
        "action_is_pad": is_pad,
    }


@pytest.fixture
def batch():
    return make_batch()


def colour_pixels(png, rgba, tol=3 / 255):
    """(count, (x, y) centroid) of a PNG's pixels within tol of a colour: figures checked by content."""
    import matplotlib.image
    import numpy as np

    img = matplotlib.image.imread(str(png))[..., :3]  # (H, W, 3) floats in [0, 1]
    hit = (np.abs(img - np.asarray(rgba)[:3]) <= tol).all(-1)
    ys, xs = np.nonzero(hit)
    return int(hit.sum()), ((float(xs.mean()), float(ys.mean())) if hit.any() else None)
