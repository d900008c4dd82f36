"""The per-user cache of parsed inputs (lkfmu/cache.py) against what a user's folder can hold:
foreign and damaged entries, values pickle cannot take, a cache folder that is a file, and
processes filling it at once."""

import os
import pickle
import subprocess
import sys
from pathlib import Path

import pytest

from lkfmu.cache import cached

ROOT = Path(__file__).parents[1]


@pytest.fixture
def cache(tmp_path, monkeypatch):
    monkeypatch.setenv("LKFMU_CACHE_DIR", str(tmp_path / "cache"))
    return tmp_path / "cache"


def _entry(cache: Path) -> Path:
    (entry,) = (cache / "parsed").glob("*.pickle")
    return entry


def test_an_entry_that_is_another_pickle_is_made_anew(cache):
    """A valid pickle of something else at the entry's path (another lkfmu's format, a file
    put there) is not handed out as the parsed value: it is made again and the entry replaced."""
    assert cached("parsed", b"source", lambda: {"parsed": 1}) == {"parsed": 1}
    entry = _entry(cache)
    entry.write_bytes(pickle.dumps(["not", "an", "entry"]))
    made = []
    assert cached("parsed", b"source", lambda: made.append(1) or {"parsed": 2}) == {"parsed": 2}
    assert made == [1]
    assert cached("parsed", b"source", lambda: made.append(1) or {"parsed": 3}) == {"parsed": 2}  # stored again
    assert made == [1]


@pytest.mark.parametrize("cut", [0, 1, 10, -1])
def test_a_truncated_entry_is_made_anew_and_written_whole(cache, cut):
    value = {"rows": list(range(1000))}
    cached("parsed", b"source", lambda: value)
    entry = _entry(cache)
    data = entry.read_bytes()
    entry.write_bytes(data[:cut] if cut >= 0 else data[:len(data) // 2])
    assert cached("parsed", b"source", lambda: {"made": True}) == {"made": True}
    assert cached("parsed", b"source", lambda: value) == {"made": True}  # the new entry, whole
    assert entry.stat().st_size > 0


def test_a_value_pickle_cannot_take_is_returned_and_leaves_nothing(cache):
    """A value that cannot be pickled (a local function in it) is still returned, each time
    made anew, and no partial file stays in the folder."""
    def local():
        return None

    for _ in range(2):
        value = cached("parsed", b"source", lambda: {"function": local})
        assert value["function"] is local
    assert list((cache / "parsed").iterdir()) == []


def test_a_cache_folder_that_is_a_file_caches_nothing(tmp_path, monkeypatch):
    (tmp_path / "file").write_text("mine")
    monkeypatch.setenv("LKFMU_CACHE_DIR", str(tmp_path / "file"))
    made = []
    for _ in range(2):
        assert cached("parsed", b"source", lambda: made.append(1) or 42) == 42
    assert made == [1, 1] and (tmp_path / "file").read_text() == "mine"


FILLER = """
import sys
from lkfmu.cache import cached
for k in range(200):
    value = cached("parsed", str(k % 7).encode(), lambda: {"k": k % 7, "payload": list(range(5000))})
    assert value == {"k": k % 7, "payload": list(range(5000))}, value
"""


def test_processes_filling_the_cache_at_once_each_get_their_values(cache):
    env = {**os.environ, "PYTHONPATH": str(ROOT), "LKFMU_CACHE_DIR": str(cache)}
    processes = [subprocess.Popen([sys.executable, "-c", FILLER], env=env, stderr=subprocess.PIPE, text=True)
                 for _ in range(3)]
    for process in processes:
        _, err = process.communicate(timeout=300)
        assert process.returncode == 0, err
    entries = sorted((cache / "parsed").iterdir())
    assert len(entries) == 7 and all(path.suffix == ".pickle" for path in entries)


def test_the_entries_of_a_tree_without_the_digest_stay_apart(cache):
    """An lkfmu of 21cd654 or before, sharing the folder, keeps the bare value under the
    digest's first 32 hex digits and hands out whatever that file holds: this tree neither
    reads nor writes that file."""
    import hashlib

    old = cache / "parsed" / f"{hashlib.sha256(b'source').hexdigest()[:32]}.pickle"
    old.parent.mkdir(parents=True)
    old.write_bytes(pickle.dumps({"older": True}))
    assert cached("parsed", b"source", lambda: {"newer": True}) == {"newer": True}
    assert pickle.loads(old.read_bytes()) == {"older": True}
    assert cached("parsed", b"source", lambda: {"made": True}) == {"newer": True}
