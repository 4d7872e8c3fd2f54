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
