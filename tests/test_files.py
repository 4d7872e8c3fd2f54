"""Files a restart reads back are replaced whole or not at all."""

import pytest

from services.common.files import atomic_path


def test_a_write_that_fails_leaves_the_old_file_and_no_temp_file(tmp_path):
    target = tmp_path / "state" / "model.pt"
    with atomic_path(target) as tmp:  # the folder is created
        tmp.write_bytes(b"old")
    with pytest.raises(RuntimeError), atomic_path(target) as tmp:
        tmp.write_bytes(b"half of the new")
        raise RuntimeError("killed mid-write")
    assert target.read_bytes() == b"old" and sorted(p.name for p in target.parent.iterdir()) == ["model.pt"]
    with atomic_path(target) as a, atomic_path(target) as b:  # two writers: each its own temp file
        assert a != b
        a.write_bytes(b"first")
        b.write_bytes(b"second")
    assert target.read_bytes() == b"first" and sorted(p.name for p in target.parent.iterdir()) == ["model.pt"]


def test_the_file_gets_its_mode_not_the_temp_files_0600(tmp_path):
    with atomic_path(tmp_path / "model.pt") as tmp:
        tmp.write_bytes(b"weights")
    assert (tmp_path / "model.pt").stat().st_mode & 0o777 == 0o644
    with atomic_path(tmp_path / "secret", mode=0o600) as tmp:
        tmp.write_bytes(b"token")
    assert (tmp_path / "secret").stat().st_mode & 0o777 == 0o600
