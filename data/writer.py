"""Write episodes as a LeRobot v3.0 dataset (what sim/demos.py records and the tests build), read by
data/lerobot_dataset.py.

    write_dataset(root, episodes, fps=20)   # episodes: [{"task": str, key: (T, ...) array, ...}, ...]

The layout is the one data/lerobot_dataset.py's docstring describes; lerobot 0.4.4 reads its output the same
way as data.LeRobotDataset does. Stats are accumulated per episode, so no frame table is held whole.
"""

from __future__ import annotations

import io
import json
import os
import shutil
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
from PIL import Image

from data.lerobot_dataset import IMAGE_TYPE, INDEX_COLUMNS, INDEX_FEATURES, DatasetError


def _png_bytes(frame: np.ndarray) -> bytes:
    buf = io.BytesIO()
    Image.fromarray(frame).save(buf, format="PNG", compress_level=1)  # level 1: 5x faster, ~20% larger
    return buf.getvalue()


def _feature(arr: np.ndarray) -> dict:
    """info.json feature of a per-frame array (T, ...): a camera if uint8 (T, H, W, 3), else numeric."""
    if arr.dtype == np.uint8 and arr.ndim == 4 and arr.shape[-1] == 3:
        return {"dtype": "image", "shape": list(arr.shape[1:]), "names": ["height", "width", "channel"]}
    if arr.ndim not in (1, 2) or arr.dtype.kind not in "biuf":
        raise DatasetError(
            f"per-frame arrays must be (T,) or (T, d) numbers or (T, H, W, 3) uint8, got "
            f"{arr.dtype} {arr.shape}"
        )
    dtype = {"b": "bool", "i": "int64", "u": "int64", "f": "float32"}[arr.dtype.kind]
    return {"dtype": dtype, "shape": [1] if arr.ndim == 1 else [arr.shape[1]], "names": None}


def _arrow(arr: np.ndarray, ft: dict) -> pa.Array:
    if ft["dtype"] == "image":  # PIL lets go of the GIL while it compresses: one thread per core
        with ThreadPoolExecutor(
            len(os.sched_getaffinity(0))
        ) as pool:  # (the recipe's 80k frames: 7.7 min on one)
            return pa.array([{"bytes": b, "path": None} for b in pool.map(_png_bytes, arr)], type=IMAGE_TYPE)
    if arr.ndim == 2:  # (T, d) -> fixed_size_list<d>, what `datasets` makes of lerobot's (d,) features
        return pa.FixedSizeListArray.from_arrays(pa.array(arr.reshape(-1).astype(ft["dtype"])), arr.shape[1])
    return pa.array(arr.astype(ft["dtype"]))


def _hf_feature(ft: dict) -> dict:
    """The `datasets` library's feature description, stored in the parquet schema so it decodes PNGs."""
    if ft["dtype"] == "image":
        return {"_type": "Image"}
    value = {"dtype": ft["dtype"], "_type": "Value"}
    return value if ft["shape"] == [1] else {"feature": value, "length": ft["shape"][0], "_type": "Sequence"}


class _Moments:
    """Running count/sum/sum-of-squares/min/max per channel, so stats never need all frames at once."""

    def __init__(self):
        self.n, self.s, self.ss, self.lo, self.hi = 0, 0.0, 0.0, np.inf, -np.inf

    def add(self, x: np.ndarray, image: bool):  # x: (T, d) numbers or (T, H, W, 3) uint8
        if image:  # one row per pixel, in [0, 1]; every 4th pixel each way: 16x cheaper, nearly the same
            x = x[:, ::4, ::4].reshape(-1, 3) / 255
        x = x.reshape(len(x), -1).astype(np.float64)
        self.n += len(x)
        self.s, self.ss = self.s + x.sum(0), self.ss + (x * x).sum(0)
        self.lo, self.hi = np.minimum(self.lo, x.min(0)), np.maximum(self.hi, x.max(0))

    def stats(self, image: bool) -> dict:
        mean = self.s / self.n
        out = {
            "mean": mean,
            "std": np.sqrt(np.maximum(self.ss / self.n - mean**2, 0)),
            "min": self.lo,
            "max": self.hi,
        }
        shape = (3, 1, 1) if image else (-1,)  # lerobot keeps image stats per channel as (3, 1, 1)
        return {**{k: np.asarray(v).reshape(shape).tolist() for k, v in out.items()}, "count": [int(self.n)]}


def write_dataset(
    root,
    episodes,
    fps: int = 20,
    *,
    robot_type: str | None = None,
    extra_info: dict | None = None,
    overwrite: bool = False,
) -> Path:
    """Write episodes as a LeRobot v3.0 dataset (images as PNG in parquet, one data file) and return root.

    episodes: an iterable (a generator is fine: one episode is held at a time) of dicts with
      "task": the instruction text, and per-frame numpy arrays of one length T > 0:
      uint8 (T, H, W, 3) -> a camera; (T, d) numbers -> a vector; (T,) numbers -> a scalar column.
      The first episode fixes the keys and shapes. timestamp/frame_index/episode_index/index/task_index
      are made here. extra_info: fields added to meta/info.json (e.g. {"skill_names": [...]}).

    Example:
        write_dataset("runs/demos", [{
            "task": "put the bowl on the plate",
            "observation.images.image": agentview,     # (T, 256, 256, 3) uint8, already rotated 180 deg
            "observation.images.image2": wrist,        # (T, 256, 256, 3) uint8
            "observation.state": state,                # (T, 8) float
            "action": action,                          # (T, 7) float
            "skill": skill,                            # (T,) int, index into skill_names
        }], fps=20, extra_info={"skill_names": ["reach", "grasp", "lift"]})
    """
    root, extra_info = Path(root), dict(extra_info or {})
    clash = set(extra_info) & {
        "codebase_version",
        "fps",
        "features",
        "total_frames",
        "total_episodes",
        "data_path",
    }
    if clash:
        raise DatasetError(f"extra_info may not replace the standard info.json fields {sorted(clash)}")
    if root.exists() and any(root.iterdir()):
        if not overwrite:
            raise DatasetError(f"{root} exists and is not empty; pass overwrite=True or another folder")
        shutil.rmtree(root)
    (root / "meta" / "episodes" / "chunk-000").mkdir(parents=True)
    (root / "data" / "chunk-000").mkdir(parents=True)
    features, writer, tasks, ep_rows, moments, total = None, None, {}, [], {}, 0
    for e, ep in enumerate(episodes):
        ep = dict(ep)
        task = ep.pop("task", None)
        if not isinstance(task, str):
            raise DatasetError(f"episode {e} needs a 'task' string (the instruction), got {task!r}")
        arrays = {k: np.asarray(v) for k, v in ep.items()}
        lengths = {k: len(v) for k, v in arrays.items()}
        if not arrays or len(set(lengths.values())) != 1 or 0 in lengths.values():
            raise DatasetError(f"episode {e}: per-frame arrays need one common length T > 0, got {lengths}")
        reserved = set(arrays) & set(INDEX_COLUMNS)
        if reserved:
            raise DatasetError(f"episode {e}: {sorted(reserved)} are written by write_dataset; drop them")
        T = next(iter(lengths.values()))
        ep_feats = {k: _feature(v) for k, v in arrays.items()}
        if features is None:
            features = ep_feats
        elif ep_feats != features:
            raise DatasetError(f"episode {e} has features {ep_feats}, unlike episode 0's {features}")
        tasks.setdefault(task, len(tasks))
        arrays.update(
            timestamp=np.arange(T) / fps,
            frame_index=np.arange(T),
            episode_index=np.full(T, e),
            index=np.arange(total, total + T),
            task_index=np.full(T, tasks[task]),
        )
        all_feats = {**features, **INDEX_FEATURES}
        table = pa.table({k: _arrow(arrays[k], ft) for k, ft in all_feats.items()})
        if writer is None:
            hf = {"info": {"features": {k: _hf_feature(ft) for k, ft in all_feats.items()}}}
            schema = table.schema.with_metadata({"huggingface": json.dumps(hf)})
            writer = pq.ParquetWriter(root / "data" / "chunk-000" / "file-000.parquet", schema)
        writer.write_table(table.cast(writer.schema))
        # Per-episode stats go into the episodes table (as lerobot keeps them); running sums give stats.json.
        row = {
            "episode_index": e,
            "tasks": [task],
            "length": T,
            "data/chunk_index": 0,
            "data/file_index": 0,
            "dataset_from_index": total,
            "dataset_to_index": total + T,
            "meta/episodes/chunk_index": 0,
            "meta/episodes/file_index": 0,
        }
        for k, ft in all_feats.items():
            image, m = ft["dtype"] == "image", _Moments()
            m.add(arrays[k], image)
            moments.setdefault(k, _Moments()).add(arrays[k], image)
            row.update({f"stats/{k}/{s}": v for s, v in m.stats(image).items()})
        ep_rows.append(row)
        total += T
    if writer is None:
        raise DatasetError(f"no episodes given for {root}; a dataset needs at least one")
    writer.close()

    pq.write_table(
        pa.Table.from_pylist(ep_rows), root / "meta" / "episodes" / "chunk-000" / "file-000.parquet"
    )
    # tasks.parquet is a pandas frame indexed by the task text; the pandas metadata keeps that index.
    pandas_meta = {
        "index_columns": ["task"],
        "column_indexes": [],
        "pandas_version": "2.2.3",
        "columns": [
            {
                "name": "task_index",
                "field_name": "task_index",
                "pandas_type": "int64",
                "numpy_type": "int64",
                "metadata": None,
            },
            {
                "name": "task",
                "field_name": "task",
                "pandas_type": "unicode",
                "numpy_type": "object",
                "metadata": None,
            },
        ],
    }
    task_table = pa.table({"task_index": pa.array(list(tasks.values()), pa.int64()), "task": list(tasks)})
    pq.write_table(
        task_table.replace_schema_metadata({"pandas": json.dumps(pandas_meta)}),
        root / "meta" / "tasks.parquet",
    )
    stats = {k: m.stats(all_feats[k]["dtype"] == "image") for k, m in moments.items()}
    (root / "meta" / "stats.json").write_text(json.dumps(stats, indent=4))
    info = {
        "codebase_version": "v3.0",
        "robot_type": robot_type,
        "total_episodes": len(ep_rows),
        "total_frames": total,
        "total_tasks": len(tasks),
        "chunks_size": 1000,
        "data_files_size_in_mb": 100,
        "video_files_size_in_mb": 200,
        "fps": fps,
        "splits": {"train": f"0:{len(ep_rows)}"},
        "data_path": "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet",
        "video_path": None,
        "features": all_feats,
        **extra_info,
    }
    (root / "meta" / "info.json").write_text(json.dumps(info, indent=4))
    return root
