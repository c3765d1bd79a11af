"""What train.py draws from a dataset: the resumable batch order and the frames decoded once.

BatchStream          batch b = stream positions [b B, (b+1) B) of epochs shuffled by seed + epoch: a pure
                     function of (seed, b), so a resumed run sees the batches the uninterrupted one would;
                     under DDP, rank r of W takes positions r, r + W, ... of the global batch of W B
suite_balanced_pool  the sample ids of one epoch in which every suite of a sim/demos.py mix weighs the same
ResizedFrames        each camera frame decoded once and kept at the policy's input size (exact)
"""

import numpy as np
import torch

from data.lerobot_dataset import LeRobotDataset


class ResizedFrames(torch.utils.data.Dataset):
    """A dataset whose camera frames are decoded once and kept as `resize(img)`, the policy's own input
    resize (train.py passes policy.resize_with_pad at the policy's size, which is the identity on its
    output: the samples the policy sees are exactly the same). Later epochs skip the PNG decode: ~half
    of a smolvla-tiny step on one CPU thread. Memory: one tensor of 4 * 3 * S^2 bytes per frame and
    camera (S = 64: 48 KB), allocated at the first sample (one block: 48 KB pieces between the freed
    256x256 decode buffers would fragment the heap), in this process: use it with num_workers=0."""

    def __init__(self, ds: LeRobotDataset, resize):
        self.ds, self.resize, self.frames = ds, resize, None
        self.have = torch.zeros(len(ds), dtype=torch.bool)  # (N,) frames already held

    def __len__(self) -> int:
        return len(self.ds)

    def __getitem__(self, i: int) -> dict:
        keys = self.ds.image_keys
        if self.have[i]:
            return {**self.ds.sample(i, ()), **dict(zip(keys, self.frames[i]))}
        sample = self.ds[i]
        images = torch.stack([self.resize(sample[k][None])[0] for k in keys])  # (cameras, 3, S, S)
        if self.frames is None:
            self.frames = torch.empty(len(self), *images.shape)  # (N, cameras, 3, S, S)
        self.frames[i], self.have[i] = images, True
        return {**sample, **dict(zip(keys, self.frames[i]))}


def suite_balanced_pool(ds) -> np.ndarray:
    """Sample ids of one epoch in which every suite weighs about the same: each frame repeated
    round(largest suite's frames / its suite's frames) times. Suites from sim/demos.py's episode_sources
    ("<suite>_taskNN_..."), so a mix of, say, 120 libero_object and 30 libero_10 demos trains half on each."""
    sources = ds.info.get("episode_sources")
    if not sources:
        raise SystemExit(
            f"{ds.root}: --balance-suites needs a sim/demos.py dataset (meta/info.json episode_sources)"
        )
    suite = np.array([sources[e].split("_task")[0] for e in ds.column("episode_index")])  # (frames,)
    _, of, counts = np.unique(suite, return_inverse=True, return_counts=True)  # of: (frames,) suite number
    repeats = np.rint(counts.max() / counts).astype(np.int64)[of]  # (frames,)
    return np.repeat(np.arange(len(suite)), repeats)


class BatchStream(torch.utils.data.Sampler):
    """An endless stream of batches, epoch e shuffled by seed + e; starts at batch `start`.

    Batch b holds stream positions [b*B, (b+1)*B): a pure function of (seed, b), so a resumed run
    sees exactly the batches the uninterrupted run would have. Under DDP each rank takes its slice.
    """

    def __init__(
        self,
        n: int,
        batch_size: int,
        seed: int,
        start: int = 0,
        rank: int = 0,
        world: int = 1,
        fixed: bool = False,
        pool=None,
    ):
        # pool: the sample ids one epoch visits (suite_balanced_pool repeats a smaller suite's); default each
        # once
        self.pool = np.arange(n) if pool is None else np.asarray(pool)
        self.n, self.B, self.seed, self.start, self.rank, self.world, self.fixed = (
            len(self.pool),
            batch_size,
            seed,
            start,
            rank,
            world,
            fixed,
        )

    def indices(self, b: int) -> list:
        b = 0 if self.fixed else b
        pos = np.arange(b * self.B * self.world, (b + 1) * self.B * self.world)
        epochs = {
            e: torch.randperm(self.n, generator=torch.Generator().manual_seed(self.seed + int(e))).numpy()
            for e in np.unique(pos // self.n)
        }
        out = [int(self.pool[epochs[p // self.n][p % self.n]]) for p in pos]
        return out[self.rank :: self.world]

    def __iter__(self):
        b = self.start
        while True:
            yield self.indices(b)
            b += 1
