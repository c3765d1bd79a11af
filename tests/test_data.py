"""data/lerobot_dataset.py: both LeRobot layouts read back the same frames, chunks pad at episode ends, errors
say what to change. Every dataset here is a few tiny episodes the test writes itself (16x16 images)."""

import json
import pickle
import sys
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from data import batches  # noqa: E402
from data import lerobot_dataset as data  # noqa: E402
from data import writer as dataset_writer  # noqa: E402
from data.lerobot_dataset import DatasetError, LeRobotDataset, split_episodes  # noqa: E402
from data.writer import write_dataset  # noqa: E402
from conftest import require  # noqa: E402

CAMS = ("observation.images.image", "observation.images.image2")


def make_episodes(
    lengths=(12, 5, 9), tasks=("pick up the bowl", "open the drawer", "pick up the bowl"), seed=0
):
    rng = np.random.default_rng(seed)
    return [
        {
            "task": task,
            CAMS[0]: rng.integers(0, 256, (T, 16, 16, 3), dtype=np.uint8),
            CAMS[1]: rng.integers(0, 256, (T, 16, 16, 3), dtype=np.uint8),
            "observation.state": rng.normal(size=(T, 8)).astype(np.float32),
            "action": rng.uniform(-1, 1, size=(T, 7)).astype(np.float32),
            "skill": rng.integers(0, 4, T),
        }
        for T, task in zip(lengths, tasks)
    ]


def write_v21(root: Path, episodes, fps=20) -> Path:
    """The v2.1 layout lerobot 0.3.x writes: one parquet per episode, jsonl metadata, vectors as
    fixed-size lists, per-episode stats only (no stats.json), so the reader must compute stats."""
    tasks, total, feats = {}, 0, {}
    (root / "meta").mkdir(parents=True)
    ep_lines, stat_lines = [], []
    for e, ep in enumerate(episodes):
        T = len(ep["action"])
        tasks.setdefault(ep["task"], len(tasks))
        cols = {}
        for k, v in ep.items():
            if k == "task":
                continue
            if v.ndim == 4:
                cols[k] = pa.array(
                    [
                        {"bytes": dataset_writer._png_bytes(f), "path": f"frame_{i:06d}.png"}
                        for i, f in enumerate(v)
                    ],
                    type=data.IMAGE_TYPE,
                )
                feats[k] = {
                    "dtype": "image",
                    "shape": list(v.shape[1:]),
                    "names": ["height", "width", "channel"],
                }
            elif v.ndim == 2:
                cols[k] = pa.FixedSizeListArray.from_arrays(pa.array(v.reshape(-1)), v.shape[1])
                feats[k] = {"dtype": "float32", "shape": [v.shape[1]], "names": None}
            else:
                cols[k] = pa.array(v.astype(np.int64))
                feats[k] = {"dtype": "int64", "shape": [1], "names": None}
        cols.update(
            timestamp=pa.array((np.arange(T) / fps).astype(np.float32)),
            frame_index=pa.array(np.arange(T)),
            episode_index=pa.array(np.full(T, e)),
            index=pa.array(np.arange(total, total + T)),
            task_index=pa.array(np.full(T, tasks[ep["task"]])),
        )
        (root / "data" / "chunk-000").mkdir(parents=True, exist_ok=True)
        pq.write_table(pa.table(cols), root / f"data/chunk-000/episode_{e:06d}.parquet")
        ep_lines.append({"episode_index": e, "tasks": [ep["task"]], "length": T})
        stat_lines.append({"episode_index": e, "stats": {"action": data.compute_stats(ep["action"])}})
        total += T
    feats.update(
        {
            k: {"dtype": "float32" if k == "timestamp" else "int64", "shape": [1], "names": None}
            for k in data.INDEX_COLUMNS
        }
    )
    info = {
        "codebase_version": "v2.1",
        "robot_type": None,
        "total_episodes": len(episodes),
        "total_frames": total,
        "total_tasks": len(tasks),
        "total_videos": 0,
        "total_chunks": 1,
        "chunks_size": 1000,
        "fps": fps,
        "splits": {"train": f"0:{len(episodes)}"},
        "data_path": "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet",
        "video_path": None,
        "features": feats,
    }
    (root / "meta" / "info.json").write_text(json.dumps(info))
    (root / "meta" / "episodes.jsonl").write_text("".join(json.dumps(r) + "\n" for r in ep_lines))
    (root / "meta" / "episodes_stats.jsonl").write_text("".join(json.dumps(r) + "\n" for r in stat_lines))
    (root / "meta" / "tasks.jsonl").write_text(
        "".join(json.dumps({"task_index": i, "task": t}) + "\n" for t, i in tasks.items())
    )
    return root


@pytest.fixture(scope="module")
def episodes():
    return make_episodes()


@pytest.fixture(scope="module")
def v30(tmp_path_factory, episodes):
    return write_dataset(
        tmp_path_factory.mktemp("v30") / "ds",
        episodes,
        fps=20,
        extra_info={"skill_names": ["reach", "grasp", "lift", "place"]},
    )


def test_writer_layout_matches_lerobot_v30(v30):
    info = json.loads((v30 / "meta/info.json").read_text())
    assert info["codebase_version"] == "v3.0" and info["fps"] == 20
    assert (info["total_episodes"], info["total_frames"], info["total_tasks"]) == (3, 26, 2)
    assert info["data_path"] == "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
    assert info["features"][CAMS[0]] == {
        "dtype": "image",
        "shape": [16, 16, 3],
        "names": ["height", "width", "channel"],
    }
    assert info["features"]["observation.state"]["shape"] == [8] and info["skill_names"][1] == "grasp"
    frames = pq.read_table(v30 / "data/chunk-000/file-000.parquet")
    assert frames.schema.field(CAMS[0]).type == data.IMAGE_TYPE
    assert frames.column(CAMS[0])[0]["bytes"].as_py()[:8] == b"\x89PNG\r\n\x1a\n"
    assert set(data.INDEX_COLUMNS) <= set(frames.column_names)
    eps = pq.read_table(v30 / "meta/episodes/chunk-000/file-000.parquet").to_pylist()
    assert [(r["dataset_from_index"], r["dataset_to_index"], r["length"]) for r in eps] == [
        (0, 12, 12),
        (12, 17, 5),
        (17, 26, 9),
    ]
    assert eps[1]["tasks"] == ["open the drawer"] and eps[2]["data/file_index"] == 0
    tasks = pq.read_table(v30 / "meta/tasks.parquet")
    assert tasks.column("task").to_pylist() == ["pick up the bowl", "open the drawer"]
    assert json.loads(tasks.schema.metadata[b"pandas"])["index_columns"] == [
        "task"
    ]  # pandas: text is the index


def test_sample_shapes_and_values(v30, episodes):
    ds = LeRobotDataset(v30, state_dim=8, action_dim=7)
    assert len(ds) == 26 and ds.episode_ids == [0, 1, 2]
    s = ds[12 + 2]  # episode 1, frame 2
    assert s[CAMS[0]].shape == (3, 16, 16) and s[CAMS[0]].dtype == torch.float32
    np.testing.assert_array_equal(
        (s[CAMS[1]].permute(1, 2, 0) * 255).round().byte().numpy(), episodes[1][CAMS[1]][2]
    )
    np.testing.assert_array_equal(s["observation.state"].numpy(), episodes[1]["observation.state"][2])
    assert s["task"] == "open the drawer" and int(s["episode_index"]) == 1 and int(s["frame_index"]) == 2
    assert int(s["skill"]) == episodes[1]["skill"][2] and s["skill"].dtype == torch.int64


def test_resized_frames_give_the_policy_exactly_the_same_images(v30, monkeypatch):
    from data.batches import ResizedFrames
    from policy import resize_with_pad

    ds = LeRobotDataset(v30, state_dim=8, action_dim=7)
    for size in (8, 16):  # a downscale (as 256 -> 64 in training) and the camera's own size
        cached = ResizedFrames(ds, lambda im: resize_with_pad(im, size))
        first = [cached[i] for i in range(len(ds))]
        decodes = []
        monkeypatch.setattr(ds, "_png_frame", lambda *a: decodes.append(a))
        again = [cached[i] for i in range(len(ds))]  # from memory: no PNG decoded
        monkeypatch.undo()
        assert decodes == [] and len(again) == len(ds) and first[0][CAMS[0]].shape == (3, size, size)
        for i in (0, 13, 25):
            raw = ds[i]
            for (
                k
            ) in CAMS:  # the policy's resize of a cached frame == its resize of the decoded one, bit for bit
                want = resize_with_pad(raw[k][None], size)
                assert resize_with_pad(first[i][k][None], size).equal(want) and resize_with_pad(
                    again[i][k][None], size
                ).equal(want)
            assert again[i]["action"].equal(raw["action"]) and again[i]["task"] == raw["task"]


def test_chunk_pads_at_episode_end_by_repeating_last_action(v30, episodes):
    ds = LeRobotDataset(v30, chunk_size=6)
    a = episodes[0]["action"]  # 12 frames
    s = ds[3]  # frames 3..8: all inside the episode
    assert s["action"].shape == (6, 7) and not s["action_is_pad"].any()
    np.testing.assert_array_equal(s["action"].numpy(), a[3:9])
    s = ds[9]  # frames 9, 10, 11 real, then 3 pads
    assert s["action_is_pad"].tolist() == [False] * 3 + [True] * 3
    np.testing.assert_array_equal(s["action"].numpy(), np.concatenate([a[9:12], a[[11, 11, 11]]]))
    last = LeRobotDataset(v30)[11]  # default chunk 50 from the last frame: 1 real + 49 pads, never episode 1
    assert last["action"].shape == (50, 7) and last["action_is_pad"].sum() == 49
    assert torch.equal(last["action"][-1], torch.from_numpy(a[11]))


def test_v21_and_v30_read_back_identically(tmp_path, v30, episodes):
    a, b = LeRobotDataset(v30), LeRobotDataset(write_v21(tmp_path / "v21", episodes))
    assert len(a) == len(b) and a.tasks == b.tasks
    for i in range(len(a)):
        sa, sb = a[i], b[i]
        assert sa.keys() == sb.keys()
        for k in sa:
            assert sa[k] == sb[k] if k == "task" else torch.equal(sa[k], sb[k]), (i, k)
    # v2.1 has no stats.json: state/action stats come from the data and agree with the writer's.
    for key in ("observation.state", "action"):
        for stat in ("mean", "std", "min", "max"):
            np.testing.assert_allclose(a.stats[key][stat], b.stats[key][stat], rtol=1e-5, atol=1e-6)


def test_stats_match_numpy(v30, episodes):
    stats = LeRobotDataset(v30).stats
    state = np.concatenate([e["observation.state"] for e in episodes]).astype(np.float64)
    np.testing.assert_allclose(stats["observation.state"]["mean"], state.mean(0), rtol=1e-6, atol=1e-9)
    np.testing.assert_allclose(stats["observation.state"]["std"], state.std(0), rtol=1e-5)
    assert stats["action"]["count"] == [26] and np.array(stats[CAMS[0]]["mean"]).shape == (3, 1, 1)
    json.dumps(stats)  # plain JSON, so it can be saved inside every checkpoint


def test_episode_split_is_deterministic_and_disjoint(tmp_path):
    train, val = split_episodes(range(20), val_fraction=0.2, seed=3)
    assert (train, val) == split_episodes(range(20), val_fraction=0.2, seed=3)
    assert len(val) == 4 and not set(train) & set(val) and sorted(train + val) == list(range(20))
    assert split_episodes(range(20), 0.2, seed=4) != (train, val)
    ds = LeRobotDataset(write_dataset(tmp_path / "ds", make_episodes((3,) * 6, ("t",) * 6)))
    tr, va = ds.split(val_fraction=0.34, seed=0)
    rows_tr = {int(tr[i]["episode_index"]) for i in range(len(tr))}
    rows_va = {int(va[i]["episode_index"]) for i in range(len(va))}
    assert rows_tr == set(tr.episode_ids) and rows_va == set(va.episode_ids) and not rows_tr & rows_va
    assert len(tr) + len(va) == len(ds) == 18 and ds.split(val_fraction=0.0)[1] is None


def test_dataloader_with_workers(v30):
    ds = LeRobotDataset(v30, chunk_size=10)
    again = pickle.loads(pickle.dumps(ds))  # spawn-started workers receive the dataset pickled
    assert torch.equal(again[5]["action"], ds[5]["action"])
    loader = torch.utils.data.DataLoader(
        ds, batch_size=8, shuffle=True, num_workers=2, generator=torch.Generator().manual_seed(0)
    )
    batches = list(loader)
    assert sum(len(b["task"]) for b in batches) == 26
    b = batches[0]
    assert b[CAMS[0]].shape == (8, 3, 16, 16) and b["observation.state"].shape == (8, 8)
    assert b["action"].shape == (8, 10, 7) and b["action_is_pad"].dtype == torch.bool
    assert isinstance(b["task"], list) and isinstance(b["task"][0], str)
    # by value: every frame exactly once, each batch row the frame its index names (collation keeps rows)
    assert sorted(int(i) for b in batches for i in b["index"]) == list(range(26))
    for b in batches:
        for row, i in enumerate(b["index"].tolist()):
            want = ds[i]
            assert b["task"][row] == want["task"]
            for key in (CAMS[0], CAMS[1], "observation.state", "action", "action_is_pad"):
                assert torch.equal(b[key][row], want[key]), (i, key)


def test_missing_key_wrong_width_and_empty_are_clear_errors(tmp_path, episodes):
    no_state = [{k: v for k, v in e.items() if k != "observation.state"} for e in episodes]
    with pytest.raises(DatasetError, match=r"lacks \['observation.state'\]"):
        LeRobotDataset(write_dataset(tmp_path / "a", no_state))
    with pytest.raises(
        DatasetError, match=r"reads cameras \['observation.images.wrist'\].*have no dataset camera"
    ):
        LeRobotDataset(write_dataset(tmp_path / "b", episodes), image_keys=["observation.images.wrist"])
    with pytest.raises(DatasetError, match="observation.state .* is 8 wide but the policy expects 9"):
        LeRobotDataset(tmp_path / "b", state_dim=9)
    with pytest.raises(DatasetError, match="action .* is 7 wide but the policy expects 6"):
        LeRobotDataset(tmp_path / "b", action_dim=6)
    path = tmp_path / "b/data/chunk-000/file-000.parquet"
    pq.write_table(pq.read_table(path).slice(0, 0), path)  # keep the schema, drop every frame
    with pytest.raises(DatasetError, match="empty"):
        LeRobotDataset(tmp_path / "b")
    path.unlink()
    with pytest.raises(DatasetError, match="empty: no data"):
        LeRobotDataset(tmp_path / "b")
    with pytest.raises(DatasetError, match="no episodes given"):
        write_dataset(tmp_path / "c", [])
    with pytest.raises(DatasetError, match="not a LeRobot dataset folder"):
        LeRobotDataset(tmp_path / "nothing-here")
    with pytest.raises(DatasetError, match="exists and is not empty"):
        write_dataset(tmp_path / "b", episodes)
    with pytest.raises(DatasetError, match="common length"):
        write_dataset(tmp_path / "d", [{**episodes[0], "action": episodes[0]["action"][:-1]}])


def test_offline_hub_id_is_a_clear_error(tmp_path, monkeypatch):
    import huggingface_hub.constants as hf

    monkeypatch.setattr(hf, "HF_HUB_OFFLINE", True)  # as HF_HUB_OFFLINE=1 does
    monkeypatch.setattr(hf, "HF_HUB_CACHE", str(tmp_path / "hub"))  # and nothing cached
    with pytest.raises(
        DatasetError,
        match="dataset 'someone/libero-missing' from the Hugging Face hub.*huggingface-cli download",
    ):
        LeRobotDataset("someone/libero-missing")


def encode_mp4(path: Path, frames: np.ndarray, fps=20):
    import av

    path.parent.mkdir(parents=True, exist_ok=True)
    with av.open(str(path), "w") as out:
        stream = out.add_stream("libx264", rate=fps, options={"crf": "0", "g": "4"})  # keyframe every 4
        stream.width, stream.height, stream.pix_fmt = frames.shape[2], frames.shape[1], "yuv444p"
        for frame in frames:
            out.mux(stream.encode(av.VideoFrame.from_ndarray(frame, format="rgb24")))
        out.mux(stream.encode())


def to_video(root: Path, episodes, fps=20) -> Path:
    """Turn an image dataset into a video one, in its own layout: v3.0 puts every episode of a camera in
    one MP4 with each episode's start time in the episodes table; v2.1 has one MP4 per episode."""
    info = json.loads((root / "meta/info.json").read_text())
    v3 = info["codebase_version"] == "v3.0"
    info["video_path"] = (
        "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
        if v3
        else "videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4"
    )
    for key in CAMS:
        info["features"][key]["dtype"] = "video"
        if v3:
            encode_mp4(
                root / info["video_path"].format(video_key=key, chunk_index=0, file_index=0),
                np.concatenate([e[key] for e in episodes]),
                fps,
            )
            eps = pq.read_table(root / "meta/episodes/chunk-000/file-000.parquet")
            starts = np.cumsum([0] + [len(e["action"]) for e in episodes[:-1]]) / fps
            for col, values in (
                ("chunk_index", [0] * len(episodes)),
                ("file_index", [0] * len(episodes)),
                ("from_timestamp", starts.tolist()),
            ):
                eps = eps.append_column(f"videos/{key}/{col}", pa.array(values))
            pq.write_table(eps, root / "meta/episodes/chunk-000/file-000.parquet")
        else:
            for e, ep in enumerate(episodes):
                encode_mp4(
                    root / info["video_path"].format(episode_chunk=0, video_key=key, episode_index=e),
                    ep[key],
                    fps,
                )
    for path in (root / "data").glob("*/*.parquet"):
        pq.write_table(pq.read_table(path).drop_columns(list(CAMS)), path)
    (root / "meta/info.json").write_text(json.dumps(info))
    return root


@pytest.mark.parametrize("layout", ["v3.0", "v2.1"])
def test_mp4_cameras(tmp_path, monkeypatch, layout):
    require("av", "video")
    # Flat-colour frames survive yuv conversion almost exactly, and each frame's colour is its global index.
    episodes = make_episodes(lengths=(7, 5))
    for e, ep in enumerate(episodes):
        for k in CAMS:
            ep[k] = np.repeat(
                ((np.arange(len(ep["action"])) + 7 * e) * 16 + (k == CAMS[1]) * 8).astype(np.uint8),
                16 * 16 * 3,
            ).reshape(-1, 16, 16, 3)
    write = write_dataset if layout == "v3.0" else write_v21
    ds = LeRobotDataset(to_video(write(tmp_path / "ds", episodes), episodes))
    for i in (0, 6, 7, 11, 3):  # both episodes, out of order (forces seeks)
        ep, t = (0, i) if i < 7 else (1, i - 7)
        for k in CAMS:
            got = ds[i][k]
            assert got.shape == (3, 16, 16) and got.dtype == torch.float32
            assert abs(got.mean().item() * 255 - episodes[ep][k][t].mean()) < 2, (i, k)
    monkeypatch.setitem(sys.modules, "av", None)  # as if PyAV were not installed
    with pytest.raises(DatasetError, match=r"MP4 video.*pip install -e \.\[video\]"):
        LeRobotDataset(tmp_path / "ds")


def test_suite_balanced_stream_draws_each_suite_about_equally(tmp_path):
    """train.py --balance-suites: 3 episodes of one suite, 1 of another -> the small suite's frames repeated
    3 times per epoch, so each suite fills about half of the batches; a dataset without sources is refused."""
    from test_alignment import write_tiny_demos

    sources = [f"libero_object_task0{i}_seed0" for i in range(3)] + ["libero_10_task00_seed0"]
    ds = data.LeRobotDataset(write_tiny_demos(tmp_path / "ds", episodes=4, sources=sources))
    pool = batches.suite_balanced_pool(ds)
    assert sorted(np.bincount(pool).tolist()) == [1] * 36 + [3] * 12  # 12 frames per episode
    stream = batches.BatchStream(len(ds), 8, seed=0, pool=pool)
    drawn = np.concatenate([stream.indices(b) for b in range(90)])  # 10 epochs of 72
    small = ds.column("episode_index")[drawn] == 3
    assert abs(small.mean() - 0.5) < 0.01
    assert batches.BatchStream(len(ds), 8, seed=0).indices(4) == batches.BatchStream(
        len(ds), 8, 0, pool=np.arange(48)
    ).indices(4)
    with pytest.raises(SystemExit, match="episode_sources"):
        batches.suite_balanced_pool(data.LeRobotDataset(write_tiny_demos(tmp_path / "bare")))
