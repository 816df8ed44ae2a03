"""motorid.safefile: writes by temporary file and rename, never through links; readers of
regular files only, with bounded lines."""

from __future__ import annotations

import os
import signal
import threading

import pytest

from motorid import interrupts
from motorid.safefile import (
    FileRefusedError,
    atomic_write,
    check_line_lengths,
    check_target,
    claim,
    create_new,
    open_regular,
    read_regular,
    read_text_lines,
    replacing,
)


def _entries(folder) -> list[str]:
    return sorted(os.listdir(folder))


def test_atomic_write_replaces_the_file_and_keeps_its_permissions(tmp_path):
    path = tmp_path / "a.json"
    path.write_text("old")
    os.chmod(path, 0o640)
    atomic_write(path, "new")
    assert path.read_text() == "new"
    assert os.stat(path).st_mode & 0o777 == 0o640
    assert _entries(tmp_path) == ["a.json"]


@pytest.mark.parametrize("make, words", [
    (lambda p, t: p.symlink_to(t), "is a symbolic link"),
    (lambda p, t: p.mkdir(), "is a folder"),
    (lambda p, t: os.mkfifo(p), "is a FIFO"),
])
def test_a_link_a_folder_or_a_fifo_is_refused_before_anything_is_written(tmp_path, make, words):
    target = tmp_path / "target.txt"
    target.write_text("keep")
    path = tmp_path / "out"
    make(path, target)
    before = _entries(tmp_path)
    for write in (lambda: atomic_write(path, "x"), lambda: replacing(path).__enter__()):
        with pytest.raises(FileRefusedError, match=words) as info:
            write()
        assert str(path) in str(info.value)
    assert target.read_text() == "keep"
    assert _entries(tmp_path) == before


def test_a_link_to_a_missing_file_is_refused_too(tmp_path):
    path = tmp_path / "dangling"
    path.symlink_to(tmp_path / "nowhere")
    with pytest.raises(FileRefusedError, match="symbolic link"):
        atomic_write(path, "x")
    assert not (tmp_path / "nowhere").exists()


def test_a_missing_folder_names_it(tmp_path):
    with pytest.raises(FileRefusedError, match="there is no folder"):
        check_target(tmp_path / "no" / "x.json")


def test_replacing_lands_only_on_success_and_cleans_up_on_every_way_out(tmp_path):
    path = tmp_path / "plot.png"
    path.write_bytes(b"old")
    with replacing(path) as tmp:
        assert tmp.parent == tmp_path and tmp.name.startswith(".plot.png.")
        tmp.write_bytes(b"new")
    assert path.read_bytes() == b"new"
    for exc in (ValueError("boom"), KeyboardInterrupt(), interrupts.Terminated(signal.SIGTERM)):
        with pytest.raises(type(exc)), replacing(path) as tmp:
            tmp.write_bytes(b"half")
            raise exc
        assert path.read_bytes() == b"new"
        assert _entries(tmp_path) == ["plot.png"]


def test_a_link_planted_while_writing_is_refused(tmp_path):
    path = tmp_path / "report.md"
    victim = tmp_path / "victim"
    victim.write_text("keep")
    with pytest.raises(FileRefusedError, match="symbolic link"), replacing(path) as tmp:
        tmp.write_text("report")
        path.symlink_to(victim)
    assert victim.read_text() == "keep"
    assert _entries(tmp_path) == ["report.md", "victim"]


def test_create_new_never_opens_what_is_there(tmp_path):
    path = tmp_path / "samples.csv"
    path.symlink_to(tmp_path / "elsewhere")
    with pytest.raises(FileRefusedError, match="already exists"):
        create_new(path)
    assert not (tmp_path / "elsewhere").exists()


def test_open_regular_does_not_wait_for_a_fifo_writer(tmp_path):
    fifo = tmp_path / "fifo"
    os.mkfifo(fifo)
    done = threading.Event()

    def attempt():
        with pytest.raises(FileRefusedError, match="not a regular file \\(a FIFO\\)"):
            open_regular(fifo)
        done.set()

    t = threading.Thread(target=attempt)
    t.start()
    t.join(timeout=10)
    if not done.is_set():  # pragma: no cover - the bug: open() waits for a writer
        with open(fifo, "wb"):
            pass
        t.join()
    assert done.is_set()


def test_open_regular_follows_a_link_but_checks_what_it_opened(tmp_path):
    (tmp_path / "real.csv").write_text("a\n")
    (tmp_path / "link.csv").symlink_to(tmp_path / "real.csv")
    with open_regular(tmp_path / "link.csv") as f:
        assert f.read() == b"a\n"
    (tmp_path / "zero.csv").symlink_to("/dev/zero")
    with pytest.raises(FileRefusedError, match="a character device"):
        open_regular(tmp_path / "zero.csv")
    with pytest.raises(FileNotFoundError):
        open_regular(tmp_path / "missing.csv")


def test_read_regular_bounds_the_size(tmp_path):
    path = tmp_path / "big.json"
    path.write_bytes(b"x" * 1001)
    assert read_regular(path, 1001) == b"x" * 1001
    with pytest.raises(FileRefusedError, match="1,001 bytes, more than the 1,000"):
        read_regular(path, 1000)


def test_line_lengths_are_checked_across_chunks():
    assert check_line_lengths(b"ab\ncd", 4, 1, "f") == 2
    assert check_line_lengths(b"e\n", 4, 2, "f", carry=2) == 0
    with pytest.raises(FileRefusedError, match="f: line 2 is longer than 4 bytes"):
        check_line_lengths(b"ab\ncdefg\n", 4, 1, "f")
    with pytest.raises(FileRefusedError, match="f: line 7 is longer than 4 bytes"):
        check_line_lengths(b"efg", 4, 7, "f", carry=2)  # a line still open


def test_read_text_lines_names_a_line_that_is_not_utf8(tmp_path):
    path = tmp_path / "d.csv"
    path.write_bytes(b"u,y\n1,2\n3,\xe94\n")
    with pytest.raises(FileRefusedError, match=r"d.csv: line 3 is not UTF-8 text \(byte 0xe9 "
                                               r"at column 3\)"):
        read_text_lines(path, 100)
    path.write_bytes(b"u,y\r\n1,2\r\n3,4")
    assert read_text_lines(path, 100, chunk_size=3) == ["u,y\r\n", "1,2\r\n", "3,4"]


def test_claim_makes_the_streamed_file_ours_before_a_writer_opens_it(tmp_path):
    path = claim(tmp_path / "recording.rrd")
    assert path.is_file() and not path.is_symlink() and path.stat().st_size == 0
    assert claim(path) == path  # one already there is checked, not replaced
    (tmp_path / "planted.rrd").symlink_to(tmp_path / "victim")
    with pytest.raises(FileRefusedError, match="symbolic link"):
        claim(tmp_path / "planted.rrd")
    assert not (tmp_path / "victim").exists()
