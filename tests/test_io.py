import os
import stat

import pytest

from formation_marl.io import atomic_write, atomic_write_text


def test_atomic_write_gives_the_file_the_ordinary_mode(tmp_path):
    umask = os.umask(0o022)
    try:
        path = atomic_write_text(str(tmp_path / "a" / "scores.md"), "hello\n")
    finally:
        os.umask(umask)
    assert open(path).read() == "hello\n"
    assert stat.S_IMODE(os.stat(path).st_mode) == 0o644


def test_a_failed_writer_leaves_the_previous_file_and_no_temporary(tmp_path):
    path = tmp_path / "model.pt"
    path.write_bytes(b"old")

    def broken(temporary):
        with open(temporary, "wb") as stream:
            stream.write(b"partial")
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        atomic_write(str(path), broken)
    assert path.read_bytes() == b"old"
    assert os.listdir(tmp_path) == ["model.pt"]
