"""LeRobot datasets -> training samples (the v3.0 writer: data/writer.py; the batch order: data/batches.py).

Two on-disk layouts are read (both are what huggingface/lerobot writes; we share no code with it):

    v3.0 (lerobot >= 0.4)                         v2.1 (lerobot 0.3.x)
    meta/info.json      features, fps, paths      meta/info.json      same idea, per-episode paths
    meta/stats.json     dataset-wide stats        meta/stats.json     (or only episodes_stats.jsonl)
    meta/tasks.parquet  a pandas frame: index =   meta/tasks.jsonl    {"task_index", "task"} per line
                        the text, column task_index
    meta/episodes/chunk-000/file-000.parquet      meta/episodes.jsonl {"episode_index", "tasks", "length"}
        one row per episode: length, tasks, data/chunk_index, data/file_index,
        dataset_from_index, dataset_to_index, videos/{key}/{chunk_index,file_index,from_timestamp}
    data/chunk-000/file-000.parquet  many episodes data/chunk-000/episode_000000.parquet  one episode
    videos/{key}/chunk-000/file-000.mp4           videos/chunk-000/{key}/episode_000000.mp4

A data parquet has one row per frame: every feature of info.json (vectors as fixed-size lists, camera
images of dtype "image" as {bytes: PNG, path} structs) plus timestamp, frame_index, episode_index,
index (global frame number) and task_index. Cameras of dtype "video" live in the MP4 files instead;
decoding them needs PyAV (`pip install -e .[video]`). Images in parquet need only pyarrow + pillow.

One sample (LeRobot conventions, what policy.py consumes after torch's default collate):
    "observation.images.image", "observation.images.image2": (3, H, W) float32 in [0, 1]
    "observation.state": (8,) float32           "task": str, the instruction from the task table
    "action": (chunk_size, 7) float32, the actions of frames t .. t+chunk_size-1
    "action_is_pad": (chunk_size,) bool, True past the episode end (that action repeats the last one)
    "episode_index", "frame_index", "task_index", "index", "timestamp" and any other per-frame
    scalar column (e.g. "skill" from sim/demos.py) as 0-d tensors.

    ds = LeRobotDataset("path/to/dataset", state_dim=8, action_dim=7)   # or a hub repo id
    train, val = ds.split(val_fraction=0.1, seed=0)                     # by episode
    loader = torch.utils.data.DataLoader(train, batch_size=32, shuffle=True, num_workers=4)
    policy.set_normalization(ds.stats)

Checked against lerobot itself (scripts kept outside the repo): lerobot 0.3.2's own v2.1 output and
lerobot 0.4.4's own v3.0 output read here sample-for-sample equal to lerobot's __getitem__ (images,
state, 50-action chunk, padding, task), and lerobot 0.4.4 reads dataset_writer.write_dataset's output the same
way.

Speed: all numeric columns are read once into numpy; the PNG bytes of image columns are read once
into pyarrow buffers (RAM: the size of the PNGs, shared copy-on-write with forked DataLoader workers)
and only the requested frame's images are decoded.
"""

from __future__ import annotations

import copy
import hashlib
import io
import json
import os
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import torch
from PIL import Image

import fileio

CORRUPT = "the dataset is corrupt; re-download or re-write it"  # the hint of a corrupt file's DatasetError

# Columns every LeRobot frame table carries besides the features; the writer makes them itself.
INDEX_COLUMNS = ("timestamp", "frame_index", "episode_index", "index", "task_index")
INDEX_FEATURES = {
    k: {"dtype": "float32" if k == "timestamp" else "int64", "shape": [1], "names": None}
    for k in INDEX_COLUMNS
}
REQUIRED = ("observation.state", "action", "episode_index", "frame_index", "task_index")
IMAGE_TYPE = pa.struct([("bytes", pa.binary()), ("path", pa.string())])  # HF datasets' Image()


class DatasetError(ValueError):
    """A dataset that cannot be used as asked; the message says what to change."""


# ----------------------------------------------------------------------------------- where it lives
def resolve_dataset(source: str | os.PathLike, revision: str | None = None) -> Path:
    """A local dataset folder, or a hub repo id ("HuggingFaceVLA/libero") fetched with snapshot_download."""
    path, text = Path(source).expanduser(), str(source)
    if path.exists() or os.path.isabs(text) or text.startswith((".", "~")) or text.count("/") != 1:
        if not (path / "meta" / "info.json").exists():
            raise DatasetError(
                f"{path} is not a LeRobot dataset folder (no meta/info.json); "
                "pass the folder that contains meta/ and data/, or a hub repo id"
            )
        return path
    from huggingface_hub import snapshot_download  # imported here: only hub ids need it

    try:
        return Path(snapshot_download(repo_id=str(source), repo_type="dataset", revision=revision))
    except Exception as e:  # offline, unknown repo, no permission: all end the same way, loudly
        raise DatasetError(
            f"no local folder {text!r}, and could not fetch the dataset {text!r} from the Hugging Face hub "
            f"({type(e).__name__}: {e}). On a machine with internet run `huggingface-cli download {text} "
            "--repo-type dataset --local-dir DIR`, copy DIR here and pass its path instead"
        ) from e


# ------------------------------------------------------------------------------------ small helpers
def read_parquet(path: Path, columns=None) -> pa.Table:
    """The file's columns by row group (pq.read_table holds its buffers beside the result: 12.3 GB RSS at the
    peak for cpu-long-state-l10's 5.5 GB, 6.5 by row group); a truncated or corrupt file is a DatasetError
    naming it."""
    try:
        f = pq.ParquetFile(path)
        groups = range(f.metadata.num_row_groups)
        return (
            pa.concat_tables([f.read_row_group(i, columns=columns) for i in groups])
            if groups
            else f.read(columns)
        )
    except (pa.ArrowException, OSError) as e:
        raise DatasetError(
            f"{path} is not a readable parquet file ({type(e).__name__}: {e}): it is truncated or "
            "corrupt; re-download or re-write the dataset"
        ) from e


def _column_to_numpy(col: pa.ChunkedArray) -> np.ndarray:
    """A frame column -> (N,) or (N, d) numpy; lists may be list<> (v3) or fixed_size_list<> (v2.1)."""
    arr = col.combine_chunks()
    if (
        pa.types.is_list(arr.type)
        or pa.types.is_large_list(arr.type)
        or pa.types.is_fixed_size_list(arr.type)
    ):
        return arr.flatten().to_numpy(zero_copy_only=False).reshape(len(arr), -1)  # (N, d)
    return arr.to_numpy(zero_copy_only=False)  # (N,)


def _read_tasks(root: Path) -> dict[int, str]:
    """task_index -> instruction text, from tasks.parquet (v3.0) or tasks.jsonl (v2.1)."""
    if (root / "meta" / "tasks.parquet").exists():
        t = read_parquet(root / "meta" / "tasks.parquet")
        text = "task" if "task" in t.column_names else "__index_level_0__"  # the pandas index column
        return dict(zip(t.column("task_index").to_pylist(), t.column(text).to_pylist()))
    if (root / "meta" / "tasks.jsonl").exists():
        rows = [json.loads(line) for line in (root / "meta" / "tasks.jsonl").read_text().splitlines() if line]
        return {r["task_index"]: r["task"] for r in rows}
    raise DatasetError(f"{root}/meta has neither tasks.parquet (v3.0) nor tasks.jsonl (v2.1)")


def _decode_png(data: bytes | None, path: str | None, root: Path) -> torch.Tensor:
    """PNG bytes (or, rarely, a path relative to the dataset) -> (3, H, W) float in [0, 1]."""
    img = Image.open(io.BytesIO(data) if data is not None else root / path).convert("RGB")
    return _to_chw_float(np.asarray(img))


def _to_chw_float(hwc: np.ndarray) -> torch.Tensor:
    """(H, W, 3) uint8 -> (3, H, W) float32 in [0, 1]. In numpy: torch's threaded kernels on a permuted
    view were 20x slower here on a busy 2-core machine (a loader with num_workers=0 runs in the trainer)."""
    chw = np.ascontiguousarray(hwc.transpose(2, 0, 1), dtype=np.float32)  # (3, H, W)
    return torch.from_numpy(np.divide(chw, 255, out=chw))  # divide, not * 1/255: bit-equal to lerobot


def compute_stats(x: np.ndarray) -> dict[str, list]:
    """stats.json entry of one feature: mean/std/min/max over frames (axis 0) and the frame count."""
    x = x.astype(np.float64).reshape(len(x), -1)  # (N, d)
    return {
        "mean": x.mean(0).tolist(),
        "std": x.std(0).tolist(),
        "min": x.min(0).tolist(),
        "max": x.max(0).tolist(),
        "count": [len(x)],
    }


def libero_tasks(info: dict) -> dict:
    """{suite: [task ids]} of a sim/demos.py dataset, from info.json's episode_sources
    ("<suite>_taskNN_seedN"), {} for any other dataset: what a policy trained on it was trained on (train.py
    records it, eval_libero.py defaults to it)."""
    import re

    out = {}
    for source in info.get("episode_sources") or []:
        m = re.match(r"(\w+?)_task(\d+)_seed", str(source))
        if m:
            out.setdefault(m.group(1), set()).add(int(m.group(2)))
    return {suite: sorted(ids) for suite, ids in out.items()}


def split_episodes(episode_ids, val_fraction: float = 0.1, seed: int = 0) -> tuple[list[int], list[int]]:
    """Deterministic train/validation split of episode ids (never of frames: neighbouring frames of one
    episode are near-copies, so a frame split would leak). At least one val episode if val_fraction > 0."""
    ids = sorted({int(e) for e in episode_ids})
    n_val = round(len(ids) * val_fraction)
    n_val = min(max(n_val, 1 if val_fraction > 0 else 0), len(ids) - 1)  # train keeps at least one
    perm = np.random.default_rng(seed).permutation(ids).tolist()
    return sorted(perm[n_val:]), sorted(perm[:n_val])


# ------------------------------------------------------------------------------------------ reading
class LeRobotDataset(torch.utils.data.Dataset):
    """Frames of a LeRobot v3.0 / v2.1 dataset as training samples (see the module docstring).

    source: local folder or hub repo id. chunk_size: actions per sample (policy.config.chunk_size).
    image_keys: cameras to decode, by the policy's names (default: every image/video feature). rename_map:
    {dataset camera: policy camera} (lerobot's rename_map convention), for a dataset whose cameras are named
    otherwise; samples carry the policy's names. state_dim / action_dim: the widths the policy expects; None
    skips the check. episodes: keep only these episode ids.
    """

    def __init__(
        self,
        source,
        *,
        chunk_size: int = 50,
        image_keys=None,
        state_dim: int | None = None,
        action_dim: int | None = None,
        episodes=None,
        revision: str | None = None,
        rename_map=None,
    ):
        self.root = resolve_dataset(source, revision)
        self.info = fileio.read_json(self.root / "meta" / "info.json", DatasetError, CORRUPT)
        if not isinstance(self.info.get("fps"), (int, float)) or not self.info["fps"] > 0:
            raise DatasetError(
                f"{self.root}/meta/info.json has no valid fps (got {self.info.get('fps')!r}): a "
                f'LeRobot dataset records its frame rate there, e.g. "fps": 20'
            )
        self.fps, self.chunk_size = self.info["fps"], chunk_size
        features = self.info.get("features", {})
        cameras = [k for k, f in features.items() if f["dtype"] in ("image", "video")]
        self.rename_map = dict(rename_map or {})
        unknown = sorted(set(self.rename_map) - set(cameras))
        if unknown:
            raise DatasetError(
                f"the camera rename map names {unknown}, which dataset {self.root} does not have; "
                f"its cameras: {cameras}"
            )
        self.image_keys = tuple(
            [self.rename_map.get(k, k) for k in cameras] if image_keys is None else image_keys
        )
        source_of = {v: k for k, v in self.rename_map.items()}
        self._source = {k: source_of.get(k, k) for k in self.image_keys}  # policy camera -> dataset camera
        missing = [k for k in REQUIRED if k not in features]
        if missing:
            raise DatasetError(
                f"dataset {self.root} lacks {missing} (its features: {sorted(features)}); "
                "write the dataset with these keys"
            )
        absent = [k for k in self.image_keys if self._source[k] not in cameras]
        if absent:
            named = {k: v for k, v in self._source.items() if k != v}
            raise DatasetError(
                f"the policy reads cameras {list(self.image_keys)}, dataset {self.root} has "
                f"{cameras}" + (f" (renamed: {named})" if named else "") + f"; {absent} have no "
                f"dataset camera: map them with --rename-map=DATASET_KEY=POLICY_KEY,... (e.g. "
                f"--rename-map={cameras[0] if cameras else 'observation.images.top'}={absent[0]})"
            )
        self.tasks = _read_tasks(self.root)

        files = sorted((self.root / "data").glob("*/*.parquet"))  # chunk order, then file/episode order
        if not files:
            raise DatasetError(f"dataset {self.root} is empty: no data/*/*.parquet files")
        # Every numeric column, once, into numpy: state, action, indices and extras such as "skill".
        numeric = [k for k, f in features.items() if f["dtype"] not in ("image", "video", "string")]
        pngs = [self._source[k] for k in self.image_keys if features[self._source[k]]["dtype"] == "image"]
        table = pa.concat_tables([read_parquet(f, columns=numeric + pngs) for f in files])
        if table.num_rows == 0:
            raise DatasetError(f"dataset {self.root} is empty: its data files hold no frames")
        self.columns = {k: _column_to_numpy(table.column(k)) for k in numeric}
        for key, want in (("observation.state", state_dim), ("action", action_dim)):
            got = self.columns[key].reshape(table.num_rows, -1).shape[1]
            if want is not None and got != want:
                raise DatasetError(
                    f"{key} in {self.root} is {got} wide but the policy expects {want}; "
                    f"use a dataset with {want}-dim {key} or build the policy for {got}"
                )
        # PNG bytes stay in pyarrow buffers (no Python object per frame); one image is decoded per call.
        self._png = {
            k: [
                pa.chunked_array([c.field(f) for c in table.column(k).chunks], type=t)
                for f, t in (("bytes", pa.binary()), ("path", pa.string()))
            ]
            for k in pngs
        }
        self._videos = {
            s: self._video_index(s)
            for s in map(self._source.get, self.image_keys)
            if features[s]["dtype"] == "video"
        }
        self._containers, self._pid = {}, None  # open MP4 files, per worker process
        # Arrow's allocator keeps the buffers it freed (mimalloc): hand them back to the OS
        pa.default_memory_pool().release_unused()

        # Episode bounds per frame: the action chunk of frame t stops at its episode's last frame.
        ep = self.columns["episode_index"].astype(np.int64)  # (N,)
        starts = np.flatnonzero(np.r_[True, ep[1:] != ep[:-1]])
        if len(starts) != len(np.unique(ep)):
            raise DatasetError(
                f"frames of one episode are not contiguous in {self.root}/data; "
                "rewrite the dataset with each episode's frames in order"
            )
        ends = np.r_[starts[1:], len(ep)]
        self._end = np.repeat(ends, ends - starts)  # (N,) one past the frame's episode end
        self._rows = np.arange(len(ep))  # the frames this view serves
        self._stats = None
        if episodes is not None:
            self._rows = self._select(episodes)

    # --- episode views: train/val share the loaded columns, only the row list differs
    def column(self, key: str) -> np.ndarray:
        """A per-frame column for the frames this view serves, in sample order."""
        return self.columns[key][self._rows]

    @property
    def episode_ids(self) -> list[int]:
        return sorted(np.unique(self.columns["episode_index"][self._rows]).tolist())

    def _select(self, episodes) -> np.ndarray:
        rows = np.flatnonzero(
            np.isin(self.columns["episode_index"], np.asarray(list(episodes), dtype=np.int64))
        )
        if len(rows) == 0:
            raise DatasetError(f"none of the episodes {list(episodes)[:10]} is in {self.root}")
        return rows

    def select_episodes(self, episodes) -> "LeRobotDataset":
        view = copy.copy(self)
        view._rows = self._select(episodes)
        return view

    def split(self, val_fraction: float = 0.1, seed: int = 0):
        """(train, val) views split by episode; val is None when val_fraction gives no episode."""
        train_ids, val_ids = split_episodes(self.episode_ids, val_fraction, seed)
        return self.select_episodes(train_ids), (self.select_episodes(val_ids) if val_ids else None)

    @property
    def stats(self) -> dict:
        """Normalisation stats in stats.json form; state/action computed from the data when absent
        (v2.1 datasets may keep only episodes_stats.jsonl). Over the whole dataset, as lerobot does."""
        if self._stats is None:
            path = self.root / "meta" / "stats.json"
            self._stats = fileio.read_json(path, DatasetError, CORRUPT) if path.exists() else {}
            for key in ("observation.state", "action"):
                if "mean" not in self._stats.get(key, {}):
                    self._stats[key] = compute_stats(self.columns[key])
                if not all(
                    np.isfinite(np.asarray(self._stats[key][s], dtype=np.float64)).all()
                    for s in ("mean", "std")
                ):
                    raise DatasetError(
                        f"the {key} stats of {self.root} (meta/stats.json) hold NaN or inf: the data "
                        "has non-finite values; fix them and rewrite the stats, or delete "
                        "meta/stats.json to have them recomputed"
                    )
        return self._stats

    def fingerprint(self) -> str:
        """sha1 of the episode and task index of every frame: another dataset (or a rewritten one) differs."""
        cols = [self.columns[k].astype(np.int64).tobytes() for k in ("episode_index", "task_index")]
        return hashlib.sha1(b"".join(cols)).hexdigest()[:16]

    # --- samples
    def __len__(self) -> int:
        return len(self._rows)

    def __getitem__(self, i: int) -> dict:
        return self.sample(i, self.image_keys)

    def sample(self, i: int, image_keys) -> dict:
        """Sample i with these cameras only (ResizedFrames asks for none once it holds them)."""
        row = int(self._rows[i])
        end = int(self._end[row])
        idx = np.arange(row, row + self.chunk_size)  # (H,) frames t .. t+H-1
        pad = idx >= end  # (H,) past the episode's last frame
        idx = np.minimum(idx, end - 1)  # padding repeats the last action (as lerobot does)
        sample = {}
        for key, col in self.columns.items():  # scalar columns: indices, skill, ...; vectors: state
            sample[key] = torch.as_tensor(col[row].astype(np.float32) if col.dtype.kind == "f" else col[row])
        sample["action"] = torch.from_numpy(self.columns["action"][idx].astype(np.float32))  # (H, A)
        sample["action_is_pad"] = torch.from_numpy(pad)  # (H,)
        sample["task"] = self.tasks[int(self.columns["task_index"][row])]
        for key in image_keys:  # the policy's camera names; read from the dataset's (rename_map)
            src = self._source.get(key, key)
            sample[key] = self._video_frame(src, row) if src in self._videos else self._png_frame(src, row)
        return sample

    def _png_frame(self, key: str, row: int) -> torch.Tensor:
        data, path = self._png[key]
        return _decode_png(data[row].as_py(), path[row].as_py(), self.root)  # (3, H, W)

    # --- MP4 cameras (optional extra)
    def _video_index(self, key: str) -> dict[int, tuple[Path, float]]:
        """episode -> (mp4 file, time of the episode's first frame in that file)."""
        try:
            import av  # noqa: F401  PyAV: the `video` extra
        except ImportError as e:
            raise DatasetError(
                f"camera {key!r} of {self.root} is stored as MP4 video; decoding it needs "
                "PyAV: pip install -e .[video]   (or pip install av)"
            ) from e
        fmt = self.info["video_path"]
        if (self.root / "meta" / "episodes").exists():  # v3.0: episodes share files, with an offset
            cols = ["episode_index"] + [
                f"videos/{key}/{c}" for c in ("chunk_index", "file_index", "from_timestamp")
            ]
            files = sorted((self.root / "meta" / "episodes").glob("*/*.parquet"))
            rows = pa.concat_tables([read_parquet(f, columns=cols) for f in files]).to_pylist()
            return {
                r[cols[0]]: (
                    self.root / fmt.format(video_key=key, chunk_index=r[cols[1]], file_index=r[cols[2]]),
                    float(r[cols[3]]),
                )
                for r in rows
            }
        chunks = self.info.get("chunks_size", 1000)  # v2.1: one file per episode, starting at 0 s
        return {
            e: (self.root / fmt.format(episode_chunk=e // chunks, video_key=key, episode_index=e), 0.0)
            for e in np.unique(self.columns["episode_index"]).tolist()
        }

    def _video_frame(self, key: str, row: int) -> torch.Tensor:
        import av

        if self._pid != os.getpid():  # a forked worker must not share the parent's file handles
            self._containers, self._pid = {}, os.getpid()
        path, offset = self._videos[key][int(self.columns["episode_index"][row])]
        if path not in self._containers:
            self._containers[path] = av.open(str(path))
        container = self._containers[path]
        stream = container.streams.video[0]
        t = offset + float(self.columns["timestamp"][row])
        container.seek(int(t / stream.time_base), stream=stream, backward=True)  # keyframe at or before t
        for frame in container.decode(stream):  # decode forward to the frame shown at time t
            if frame.time is not None and frame.time >= t - 0.5 / self.fps:
                return _to_chw_float(frame.to_ndarray(format="rgb24"))  # (3, H, W)
        raise DatasetError(
            f"{path} has no frame at {t:.3f} s (frame {int(self.columns['frame_index'][row])}); "
            "the video is shorter than its parquet data: re-encode or re-download the dataset"
        )

    def __getstate__(self):  # picklable for spawn-started workers: open MP4 files are not
        state = self.__dict__.copy()
        state["_containers"], state["_pid"] = {}, None
        return state
