import os
import stat
from pathlib import Path

import pytest

from crop_verify.errors import InputError
from crop_verify.io import READ_CHUNK, atomic_write_json, atomic_write_text, read_bytes


def test_atomic_write_replaces_the_file_whole_with_the_usual_permissions(tmp_path):
    path = tmp_path / "sub" / "a.txt"
    atomic_write_text(path, "one")
    atomic_write_text(path, "two")
    assert path.read_text() == "two"
    mask = os.umask(0)
    os.umask(mask)
    assert stat.S_IMODE(path.stat().st_mode) == 0o666 & ~mask
    assert [p.name for p in path.parent.iterdir()] == ["a.txt"]


def test_a_failed_write_leaves_the_old_file_and_no_temporary(tmp_path):
    path = tmp_path / "a.json"
    atomic_write_json(path, {"x": 1})
    with pytest.raises(TypeError):
        atomic_write_json(path, {"x": object()})
    assert path.read_text() == '{\n "x": 1\n}\n'
    assert [p.name for p in tmp_path.iterdir()] == ["a.json"]


def test_deeply_nested_json_is_one_line(tmp_path):
    from crop_verify.properties import PropertyError, load_properties

    path = tmp_path / "deep.json"
    path.write_text("[" * 200_000 + "]" * 200_000)
    with pytest.raises(PropertyError) as err:
        load_properties(path)
    assert str(err.value) == f"{path}: JSON nested too deeply to read"


@pytest.mark.slow
def test_a_locked_folder_refuses_a_second_holder_and_frees_with_the_first(tmp_path):
    import subprocess
    import sys

    from crop_verify.io import InUseError, locked_dir

    folder = tmp_path / "run"
    with locked_dir(folder, "training run") as held:
        assert held == folder and folder.is_dir() and list(folder.iterdir()) == []  # no lock file left in it
        with pytest.raises(InUseError, match=f"{folder} is in use by another training run"), \
                locked_dir(folder, "training run"):
            pass
        other = subprocess.run([sys.executable, "-c", "import sys; from crop_verify.io import locked_dir\n"
                                f"with locked_dir({str(folder)!r}, 'x'): pass"], capture_output=True, text=True)
        assert other.returncode != 0 and "InUseError" in other.stderr  # another process too
    with locked_dir(folder, "training run"):
        pass


def test_stale_temporaries_are_removed_and_nothing_else(tmp_path):
    from crop_verify.io import remove_stale_tmp

    keep = [tmp_path / "a.json", tmp_path / "notes.tmp", tmp_path / ".hidden"]
    stale = [tmp_path / ".a.json.x7k2.tmp", tmp_path / ".metrics.csv.abc.tmp"]
    for path in keep + stale:
        path.write_text("x")
    assert sorted(remove_stale_tmp(tmp_path)) == sorted(stale)
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(p.name for p in keep)
    assert remove_stale_tmp(tmp_path / "missing") == []


def test_a_small_file_reads_under_an_address_space_limit_below_the_size_cap(tmp_path):
    """Reading allocates what the file holds, not the cap: a 2 GiB cap under 1 GiB of spare address space."""
    resource = pytest.importorskip("resource")
    status = Path("/proc/self/status")
    if not status.exists():
        pytest.skip("needs /proc to size the limit")
    mapped = next(int(line.split()[1]) * 1024 for line in status.read_text().splitlines()
                  if line.startswith("VmSize:"))
    path = tmp_path / "small.bin"
    path.write_bytes(b"x" * (3 * READ_CHUNK // 2))
    soft, hard = resource.getrlimit(resource.RLIMIT_AS)
    cap = mapped + (1 << 30) if hard == resource.RLIM_INFINITY else min(mapped + (1 << 30), hard)
    resource.setrlimit(resource.RLIMIT_AS, (cap, hard))
    try:
        data = read_bytes(path, InputError, limit=2 << 30)
    finally:
        resource.setrlimit(resource.RLIMIT_AS, (soft, hard))
    assert data == path.read_bytes()
    with pytest.raises(InputError, match="more than"):
        read_bytes(path, InputError, limit=READ_CHUNK)
