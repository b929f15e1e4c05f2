"""Result files are written whole or not at all."""
from __future__ import annotations

import pytest

from models.files import write_text


def test_a_write_that_fails_midway_leaves_the_old_file_and_no_temporary(tmp_path):
    path = write_text(tmp_path / "results.md", "old\n")
    with pytest.raises(UnicodeEncodeError):
        write_text(path, "new\n" * 1000 + "\udc80")       # fails after the first bytes (path.write_text: half a file)
    assert path.read_text() == "old\n" and [p.name for p in tmp_path.iterdir()] == ["results.md"]
    assert write_text(path, "new\n").read_text() == "new\n"
