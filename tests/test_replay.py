"""The replay store (``kernel_rl.run.replay``): what a checkpoint holds of it reads back exactly,
wherever the run directory went, or is refused naming the file; a kill's leftovers are never
trusted; a memmap write fault is an ``OSError`` with its errno."""

import errno
import shutil

import pytest
import torch
from tensordict import TensorDict

from kernel_rl.run.replay import REPLAY_DIR, ReplayStore


def rows(n: int, start: int = 0) -> TensorDict:
    k = torch.arange(start, start + n, dtype=torch.float32)
    return TensorDict(
        {"observation": k[:, None].expand(n, 3).clone(), "action": -k[:, None],
         "next": {"reward": k[:, None] / 7, "done": (k[:, None] % 3) == 0}},
        batch_size=[n],
    )  # fmt: skip


def store(run_dir, memmap=True, capacity=64) -> ReplayStore:
    return ReplayStore(capacity, 4, "cpu", run_dir, memmap=memmap)


def stored(s: ReplayStore) -> TensorDict:
    return s.rows(torch.arange(len(s)))


@pytest.mark.parametrize("memmap", [False, True])
def test_a_saved_store_loads_back_the_same_rows_and_cursor(tmp_path, memmap):
    a = store(tmp_path / "a", memmap)
    a.extend(rows(10))
    state = a.state_dict()
    a.extend(rows(5, 10))  # after the checkpoint: not counted
    b = store(tmp_path / "a" if memmap else tmp_path / "b", memmap)
    b.load_state_dict(state, tmp_path / "a")
    assert len(b) == 10 and (stored(b) == rows(10)).all()
    b.extend(rows(3, 100))  # the writer goes on at the checkpoint's cursor
    assert (stored(b)[10:] == rows(3, 100)).all()


@pytest.mark.parametrize("metadata", ["ahead", "absent"])
def test_a_memmap_store_reopens_at_the_checkpoints_count_whatever_torchrls_metadata_says(
    tmp_path, metadata
):
    """The files' own metadata (TorchRL's ``dumps``) may count more rows than the checkpoint (a
    kill between the next checkpoint's ``dumps`` and its file) or be absent (files written
    before the store dumped): the resume holds the checkpoint's rows, and sampling and the
    writer go on from there as after an uninterrupted load."""
    a = store(tmp_path)
    a.extend(rows(10))
    state = a.state_dict()
    a.extend(rows(5, 10))
    a.buffer.storage.dumps(tmp_path / REPLAY_DIR)  # the next checkpoint's, killed before its file
    if metadata == "absent":
        (tmp_path / REPLAY_DIR / "storage_metadata.json").unlink()
    b = store(tmp_path)
    b.load_state_dict(state, tmp_path)
    assert len(b) == 10 and (stored(b) == rows(10)).all()
    b.extend(rows(3, 100))
    assert len(b) == 13 and (stored(b)[10:] == rows(3, 100)).all()


def test_a_killed_stores_leftover_files_are_rewritten_not_refused(tmp_path):
    """Killed after its files were made and before a checkpoint counted a row: a resume (or a
    fresh start in the same directory) writes over them."""
    a = store(tmp_path)
    empty = a.state_dict()
    a.extend(rows(10))
    for b in (store(tmp_path), store(tmp_path)):
        b.load_state_dict(empty, tmp_path)
        b.extend(rows(4, 50))
        assert len(b) == 4 and (stored(b) == rows(4, 50)).all()


def test_a_moved_run_directory_resumes_its_store(tmp_path):
    a = store(tmp_path / "run_a")
    a.extend(rows(12))
    state = a.state_dict()
    assert state["dir"] == REPLAY_DIR  # relative to the run directory
    shutil.move(tmp_path / "run_a", tmp_path / "run_b")
    b = store(tmp_path / "run_b")
    b.load_state_dict(state, tmp_path / "run_b")
    assert (stored(b) == rows(12)).all()
    c = store(tmp_path / "run_c")  # another run resuming it: the files copied into its own
    c.load_state_dict(state, tmp_path / "run_b")
    assert (stored(c) == rows(12)).all() and (
        tmp_path / "run_c" / REPLAY_DIR / "meta.json"
    ).is_file()


def test_a_missing_or_damaged_store_is_refused_naming_it(tmp_path):
    a = store(tmp_path / "run")
    a.extend(rows(8))
    first = a.state_dict()
    a.extend(rows(8, 8))
    state = a.state_dict()  # two blocks of digests
    assert [(b["start"], b["stop"]) for b in state["blocks"]] == [(0, 8), (8, 16)]
    assert first["blocks"] == state["blocks"][:1]
    reward = tmp_path / "run" / REPLAY_DIR / "next" / "reward.memmap"
    data = bytearray(reward.read_bytes())
    data[4 * 11] ^= 0x04  # one bit of row 11's reward
    reward.write_bytes(bytes(data))
    with pytest.raises(ValueError, match=r"next/reward\.memmap: rows 8-16 do not match"):
        store(tmp_path / "run").load_state_dict(state, tmp_path / "run")
    store(tmp_path / "run").load_state_dict(first, tmp_path / "run")  # the rows before: intact
    shutil.rmtree(tmp_path / "run" / REPLAY_DIR)
    with pytest.raises(ValueError, match=r"replay store .*replay is missing \(.* 16 transitions"):
        store(tmp_path / "run").load_state_dict(state, tmp_path / "run")


def test_a_store_moves_between_memory_and_files(tmp_path):
    mem = store(tmp_path / "m", memmap=False)
    mem.extend(rows(9))
    disk = store(tmp_path / "d")
    disk.load_state_dict(mem.state_dict(), tmp_path / "m")
    assert (stored(disk) == rows(9)).all()
    back = store(tmp_path / "b", memmap=False)
    back.load_state_dict(disk.state_dict(), tmp_path / "d")
    assert (stored(back) == rows(9)).all()
    with pytest.raises(ValueError, match="buffer_size=32"):  # a memmap store keeps its size
        store(tmp_path / "e", capacity=32).load_state_dict(disk.state_dict(), tmp_path / "d")


def test_a_file_where_the_store_goes_is_refused_up_front(tmp_path):
    (tmp_path / REPLAY_DIR).write_text("not a directory")
    with pytest.raises(NotADirectoryError) as err:
        store(tmp_path)
    assert err.value.errno == errno.ENOTDIR and err.value.filename.endswith(REPLAY_DIR)


def test_a_memmap_write_fault_is_an_os_error_with_its_errno(tmp_path, monkeypatch):
    s = store(tmp_path)
    message = (
        f"unable to write to file <{tmp_path}/replay/action.memmap>: No space left on device (28)"
    )

    def full(data):
        raise RuntimeError(message)

    monkeypatch.setattr(s.buffer, "extend", full)
    with pytest.raises(OSError) as err:
        s.extend(rows(2))
    assert err.value.errno == errno.ENOSPC and err.value.filename.endswith("action.memmap")


def test_a_memmap_stores_files_get_their_disk_blocks_when_made(tmp_path, monkeypatch):
    """Sparse files would meet a full disk at a write into the mapping (SIGBUS, the process
    killed); reserved up front, a full disk is an ENOSPC at the store's creation."""
    s = store(tmp_path, capacity=4096)
    s.extend(rows(3))
    action = tmp_path / REPLAY_DIR / "action.memmap"
    assert action.stat().st_size == 4096 * 4 and action.stat().st_blocks * 512 >= 4096 * 4

    def full(fd, offset, length):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr("os.posix_fallocate", full)
    with pytest.raises(OSError) as err:
        store(tmp_path / "other").extend(rows(3))
    assert err.value.errno == errno.ENOSPC and err.value.filename.endswith(".memmap")


def test_a_store_saved_before_digests_and_relative_paths_still_loads(tmp_path):
    """Checkpoints before 2026-12-25 held the store's absolute path and no digests."""
    a = store(tmp_path / "run")
    a.extend(rows(6))
    state = {k: v for k, v in a.state_dict().items() if k != "blocks"}
    state["dir"] = str(tmp_path / "elsewhere" / REPLAY_DIR)  # where the run once was
    b = store(tmp_path / "run")
    b.load_state_dict(state, tmp_path / "run")
    assert (stored(b) == rows(6)).all()
