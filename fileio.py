"""File I/O that loses nothing: atomic checkpoint folders (one swap, a completeness marker written last,
recovery after a kill), files written in one rename, and JSON reads whose errors name the file.

A checkpoint folder X is complete when X/COMPLETE exists; it is written last, after every other file
is flushed to disk. A save goes:   write .X.tmp.* -> mark COMPLETE -> rename to X.incoming
                                   -> rename X to X.old -> rename X.incoming to X -> drop X.old
so at every moment at least one of X, X.incoming, X.old is complete: `newest_complete` finds it
(train.py --resume). `recover`, run first by every save, keeps it as X and removes the others and any
stale .X.tmp.* / .X.trash.* folders. A folder is dropped by renaming it to .X.trash.* first, so a kill
during the deletion never leaves a partial folder under a checkpoint's name.
"""

import json
import os
import shutil
import tempfile
import time
from pathlib import Path

MARKER = "COMPLETE"


def read_json(path, error: type = ValueError, hint: str = "re-save or re-download it") -> dict:
    """A JSON file; a missing one is a FileNotFoundError and a corrupt one an `error` naming the file and
    `hint`."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path} is missing")
    try:
        return json.loads(path.read_text())
    except (ValueError, OSError) as e:  # JSONDecodeError and UnicodeDecodeError are ValueErrors
        raise error(f"{path} is not valid JSON ({e}): it is truncated or corrupt; {hint}") from e


def write_text(path, text: str):
    """Write a file in one rename (a temp file beside it, then os.replace): a kill leaves the old file or
    the new one, never a torn one."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


def marker(folder: Path) -> dict | None:
    """The completeness marker ({"step", "written_ns"}) of a checkpoint folder, or None if incomplete.

    A folder saved before markers existed counts as complete (the old saves also renamed only
    finished folders into place) when it is not an .incoming/.old one and has its two files.
    """
    folder = Path(folder)
    try:
        return json.loads((folder / MARKER).read_text())
    except (OSError, ValueError):
        legacy = (
            not folder.name.endswith((".incoming", ".old"))
            and (folder / "config.json").is_file()
            and (folder / "model.safetensors").is_file()
            and not (folder / MARKER).exists()
        )
        return {"step": None, "written_ns": folder.stat().st_mtime_ns} if legacy else None


def candidates(out_dir: Path) -> list:
    out_dir = Path(out_dir)
    return [out_dir, out_dir.with_name(out_dir.name + ".incoming"), out_dir.with_name(out_dir.name + ".old")]


def newest_complete(out_dir: Path) -> Path | None:
    """The newest complete folder among out_dir, out_dir.incoming and out_dir.old (read-only)."""
    complete = [(m["written_ns"], str(p)) for p in candidates(out_dir) if (m := marker(p)) is not None]
    return Path(max(complete)[1]) if complete else None


def remove_stale(out_dir: Path):
    """Delete the temp and trash folders that killed saves left beside out_dir (old saves' too)."""
    out_dir = Path(out_dir)
    if out_dir.parent.is_dir():
        for stale in out_dir.parent.glob(f".{out_dir.name}.*"):
            if stale.name.startswith(
                tuple(f".{out_dir.name}.{kind}." for kind in ("tmp", "trash", "incoming"))
            ):
                shutil.rmtree(stale, ignore_errors=True)


def _drop(folder: Path, out_dir: Path):
    if folder.exists():
        trash = Path(tempfile.mkdtemp(prefix=f".{out_dir.name}.trash.", dir=folder.parent))
        os.replace(folder, trash / folder.name)
        shutil.rmtree(trash, ignore_errors=True)


def recover(out_dir: Path):
    """Leave out_dir the newest complete checkpoint among out_dir, .incoming and .old, and nothing else."""
    out_dir = Path(out_dir)
    remove_stale(out_dir)
    best = newest_complete(out_dir)
    if best is None:
        return
    if best != out_dir:
        _drop(out_dir, out_dir)  # older or incomplete; best stays complete under its own name meanwhile
        os.replace(best, out_dir)
    for p in candidates(out_dir)[1:]:
        _drop(p, out_dir)


def _fsync(path: Path):
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def swap_in(out_dir: Path, write, step=None):
    """write(tmp) fills a temp folder; it replaces out_dir in one swap, marked complete (see above)."""
    out_dir.parent.mkdir(parents=True, exist_ok=True)
    recover(out_dir)
    incoming, old = out_dir.with_name(out_dir.name + ".incoming"), out_dir.with_name(out_dir.name + ".old")
    tmp = Path(tempfile.mkdtemp(prefix=f".{out_dir.name}.tmp.", dir=out_dir.parent))
    try:
        write(tmp)
        for f in tmp.rglob("*"):  # on disk before the marker: a power cut cannot leave a marked partial
            if f.is_file():
                _fsync(f)
        (tmp / MARKER).write_text(json.dumps({"step": step, "written_ns": time.time_ns()}))
        _fsync(tmp / MARKER)
        os.replace(tmp, incoming)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    if out_dir.exists():
        os.replace(out_dir, old)
    os.replace(incoming, out_dir)
    _drop(old, out_dir)


LOCK = "run.lock"


def lock_folder(folder: Path, what: str = "run folder", flag: str = "--run-name"):
    """Own `folder` for this process's life: an exclusive flock on folder/run.lock, which holds our PID.

    The OS drops the lock when the process ends, however it ends (kill -9 too), so a lock left by a dead
    process never blocks the next owner; a live owner's lock refuses us with its PID. The file itself
    stays (deleting it would let a third process lock a new file while a second holds the old one).
    -> the open file; keep it referenced for as long as the folder is ours.
    """
    import fcntl

    f = open(Path(folder) / LOCK, "a+")
    try:
        fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        f.seek(0)
        owner = f.read().strip() or "unknown"
        f.close()
        raise SystemExit(
            f"{what} {folder} is in use by another process (PID {owner}, in {Path(folder) / LOCK}): "
            f"wait for it to end or stop it, or choose another folder ({flag})"
        ) from None
    f.seek(0)
    f.truncate()
    f.write(f"{os.getpid()}\n")
    f.flush()
    return f
