"""Files in a session folder: written by temporary file and rename, never through a link;
read only when they are regular files, with a bound on every line.

Every file motorid writes into a session folder (``session.json``, ``models.json``,
``models.mat``, ``report.md``, the PNGs, a rewritten ``recording.rrd``, ``--save``'s file)
lands by :func:`atomic_write` or :func:`replacing`: the content goes to a new temporary file
in the same folder (created exclusively, so nothing planted there is opened), is flushed,
and is renamed over the target. A reader sees the old file or the new one, never half of
either; a process killed half-way leaves the old file and at most a ``.<name>.*.tmp``
(removed on every way out that Python sees, Ctrl+C and SIGTERM included). A target that is
a symbolic link, a folder or anything but a regular file is refused with
:class:`FileRefusedError`, before anything is written: a link planted in a session folder
does not redirect a write to the file it points at.

Readers open with :func:`open_regular`: ``O_NONBLOCK`` so that opening a FIFO does not wait
for a writer, then ``fstat`` on the open file, so a link to ``/dev/zero`` or a FIFO is
refused whatever the path looked like a moment before. :func:`read_regular` bounds the
size and :func:`check_line_lengths` the length of each line, so an odd file is one line of
error instead of a hang or a ``MemoryError``.
"""

from __future__ import annotations

import contextlib
import os
import stat
from collections.abc import Iterator
from pathlib import Path
from typing import BinaryIO

__all__ = ["FileRefusedError", "atomic_write", "replacing", "check_target", "check_writable",
           "claim", "create_new",
           "open_regular", "read_regular", "read_text_lines", "check_line_lengths", "kind_of"]


class FileRefusedError(OSError):
    """A file motorid will not write or read as it is; the message names it and the fix."""


def kind_of(mode: int) -> str:
    """What a file of this ``st_mode`` is, in words (``a folder``, ``a FIFO`` …)."""
    for test, name in ((stat.S_ISDIR, "a folder"), (stat.S_ISFIFO, "a FIFO"),
                       (stat.S_ISCHR, "a character device"), (stat.S_ISBLK, "a block device"),
                       (stat.S_ISSOCK, "a socket"), (stat.S_ISLNK, "a symbolic link"),
                       (stat.S_ISREG, "a regular file")):
        if test(mode):
            return name
    return "not a regular file"


def check_target(path: str | Path) -> Path:
    """Refuse to write ``path`` if it is a symbolic link, a folder or not a regular file.

    A missing file is fine (it will be created); its folder must exist.

    Raises
    ------
    FileRefusedError
        The message names the path, what it is, and what to do.
    """
    path = Path(path)
    try:
        st = os.lstat(path)
    except FileNotFoundError:
        if not path.parent.is_dir():
            raise FileRefusedError(f"{path}: there is no folder {str(path.parent)!r}; "
                                   "create it first or give another path") from None
        return path
    except OSError as e:
        raise FileRefusedError(f"{path} cannot be written: {e.strerror or e}") from None
    if stat.S_ISLNK(st.st_mode):
        raise FileRefusedError(f"{path} is a symbolic link; motorid does not write through "
                               "links: remove it (or replace it by a regular file) and try "
                               "again")
    if not stat.S_ISREG(st.st_mode):
        raise FileRefusedError(f"{path} is {kind_of(st.st_mode)}, not a regular file; remove "
                               "it or write somewhere else")
    return path


def check_writable(path: str | Path) -> Path:
    """:func:`check_target`, and a temporary file can be created beside ``path`` (it is
    removed at once): a write there will not fail for want of a folder or a permission.

    Raises
    ------
    FileRefusedError
        As :func:`check_target`, or the folder does not take new files.
    """
    path = check_target(path)
    tmp, fd = _new_temp(path)
    os.close(fd)
    _unlink_quietly(tmp)
    return path


def _new_temp(path: Path) -> tuple[Path, int]:
    """A new, empty temporary file beside ``path``: created exclusively, never a link."""
    flags = os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_NOFOLLOW", 0) | getattr(
        os, "O_CLOEXEC", 0)
    for attempt in range(100):
        tmp = path.with_name(f".{path.name}.{os.getpid()}-{attempt}.tmp")
        try:
            fd = os.open(tmp, flags, 0o666)
        except FileExistsError:
            continue
        except OSError as e:
            raise FileRefusedError(f"{path} cannot be written: {e.strerror or e} (in "
                                   f"{str(path.parent)!r})") from None
        return tmp, fd
    raise FileRefusedError(f"{path} cannot be written: 100 temporary files named "
                           f".{path.name}.*.tmp are in the way; remove them")


def _keep_mode(tmp: Path, path: Path) -> None:
    """Give the new file the permissions of the one it replaces."""
    with contextlib.suppress(OSError):
        os.chmod(tmp, stat.S_IMODE(os.lstat(path).st_mode))


def _unlink_quietly(path: Path) -> None:
    with contextlib.suppress(OSError):
        os.unlink(path)


@contextlib.contextmanager
def replacing(path: str | Path, *, durable: bool = True) -> Iterator[Path]:
    """Write a file through another writer (``savefig``, ``savemat``, Rerun): yields the
    path of an empty temporary file beside ``path``; when the block ends without an
    exception it is renamed over ``path`` (and flushed to disk first with ``durable``).

    On any exception (Ctrl+C and SIGTERM included) the temporary file is removed and
    ``path`` is left as it was.

    Raises
    ------
    FileRefusedError
        ``path`` is a link, a folder or not a regular file, or its folder is not writable.
    """
    path = check_target(path)
    tmp, fd = _new_temp(path)
    os.close(fd)
    try:
        yield tmp
        if durable:
            _fsync_path(tmp)
        check_target(path)  # a link planted meanwhile is refused too
        _keep_mode(tmp, path)
        os.replace(tmp, path)
        if durable:
            _fsync_folder(path.parent)
    except BaseException:
        _unlink_quietly(tmp)
        raise


def atomic_write(path: str | Path, data: bytes | str, *, durable: bool = True) -> Path:
    """Write ``data`` to ``path`` by a temporary file in the same folder and a rename.

    Parameters
    ----------
    path : path
        The file to write; refused if it is a link, a folder or not a regular file.
    data : bytes or str
        The content (text is written as UTF-8).
    durable : bool
        ``fsync`` the file before the rename, so it survives a power cut too (a killed
        process loses nothing either way).

    Raises
    ------
    FileRefusedError
        The target is refused or cannot be written; the message names it.
    """
    path = check_target(path)
    raw = data.encode("utf-8") if isinstance(data, str) else bytes(data)
    tmp, fd = _new_temp(path)
    try:
        try:
            view = memoryview(raw)
            while view:
                view = view[os.write(fd, view):]
            if durable:
                os.fsync(fd)
        finally:
            os.close(fd)
        _keep_mode(tmp, path)
        os.replace(tmp, path)
        if durable:
            _fsync_folder(path.parent)
    except BaseException as e:
        _unlink_quietly(tmp)
        if isinstance(e, OSError) and not isinstance(e, FileRefusedError):
            raise FileRefusedError(f"{path} cannot be written: {e.strerror or e}") from None
        raise
    return path


def _fsync_path(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY | getattr(os, "O_CLOEXEC", 0))
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _fsync_folder(folder: Path) -> None:
    """Make a rename in ``folder`` durable (where the platform allows it)."""
    with contextlib.suppress(OSError):
        fd = os.open(folder, os.O_RDONLY | getattr(os, "O_CLOEXEC", 0))
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


def create_new(path: str | Path) -> int:
    """Create ``path`` for writing, exclusively and never through a link; returns the fd.

    For a file that is appended to while a run goes on (``samples.csv``), in a folder made
    for it.

    Raises
    ------
    FileRefusedError
        Something already is at ``path``, or it cannot be created.
    """
    flags = os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_NOFOLLOW", 0) | getattr(
        os, "O_CLOEXEC", 0)
    try:
        return os.open(path, flags, 0o666)
    except FileExistsError:
        raise FileRefusedError(f"{path} already exists; motorid creates it in a new session "
                               "folder only") from None
    except OSError as e:
        raise FileRefusedError(f"{path} cannot be created: {e.strerror or e}") from None


def claim(path: str | Path) -> Path:
    """Make ``path`` a new empty regular file of ours (or check the one there), for a writer
    that streams into a path it opens itself (Rerun's ``FileSink``): what it then opens is
    that file, not a link planted there.

    Raises
    ------
    FileRefusedError
        ``path`` is a link, a folder or not a regular file, or cannot be created.
    """
    path = Path(path)
    if os.path.lexists(path):
        return check_target(path)
    os.close(create_new(path))
    return path


def open_regular(path: str | Path) -> BinaryIO:
    """Open ``path`` for reading (binary) if it is a regular file (links are followed).

    Opening does not block on a FIFO, and the check is made on the open file, so what is
    read is what was checked.

    Raises
    ------
    FileNotFoundError
        No such file.
    FileRefusedError
        Not a regular file (a FIFO, a device, a folder, a socket), or unreadable.
    """
    flags = os.O_RDONLY | getattr(os, "O_NONBLOCK", 0) | getattr(os, "O_CLOEXEC", 0)
    try:
        fd = os.open(path, flags)
    except FileNotFoundError:
        raise
    except IsADirectoryError:
        raise FileRefusedError(f"{path} is a folder, not a regular file") from None
    except OSError as e:
        raise FileRefusedError(f"{path} cannot be read: {e.strerror or e}") from None
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):
            raise FileRefusedError(f"{path} is not a regular file ({kind_of(st.st_mode)}); "
                                   "motorid reads only regular files")
        if hasattr(os, "set_blocking"):
            os.set_blocking(fd, True)
        return os.fdopen(fd, "rb")
    except BaseException:
        os.close(fd)
        raise


def read_regular(path: str | Path, limit: int) -> bytes:
    """The whole content of a regular file of at most ``limit`` bytes.

    Raises
    ------
    FileNotFoundError
        No such file.
    FileRefusedError
        Not a regular file, unreadable, or larger than ``limit``.
    """
    with open_regular(path) as f:
        size = os.fstat(f.fileno()).st_size
        if size > limit:
            raise FileRefusedError(f"{path} is {size:,} bytes, more than the {limit:,} that "
                                   "such a file can hold; it is not a motorid file")
        data = f.read(limit + 1)
    if len(data) > limit:  # grew while being read
        raise FileRefusedError(f"{path} is larger than {limit:,} bytes; it is not a motorid "
                               "file")
    return data


def check_line_lengths(chunk: bytes, max_line: int, first_line: int, path: str | Path,
                       carry: int = 0) -> int:
    """Raise if a line of ``chunk`` is longer than ``max_line`` bytes; return the length of
    its unfinished last line (pass it as ``carry`` with the next chunk).

    ``first_line`` is the 1-based number of the chunk's first line (for the message).

    Raises
    ------
    FileRefusedError
        The message names the file and the line.
    """
    import numpy as np

    ends = np.flatnonzero(np.frombuffer(chunk, dtype=np.uint8) == 0x0A)
    starts = np.r_[-1, ends[:-1]] if len(ends) else np.zeros(0, dtype=np.int64)
    lengths = ends - starts - 1
    if len(lengths):
        lengths[0] += carry
        bad = np.flatnonzero(lengths > max_line)
        if len(bad):
            raise FileRefusedError(f"{path}: line {first_line + int(bad[0])} is longer than "
                                   f"{max_line:,} bytes; not a CSV of numbers")
        tail = len(chunk) - int(ends[-1]) - 1
    else:
        tail = carry + len(chunk)
    if tail > max_line:
        raise FileRefusedError(f"{path}: line {first_line + len(ends)} is longer than "
                               f"{max_line:,} bytes; not a CSV of numbers")
    return tail



def read_text_lines(path: str | Path, max_line: int, chunk_size: int = 16 << 20) -> list[str]:
    """The lines of a UTF-8 text file that must be a regular file with no line longer than
    ``max_line`` bytes (line ends kept).

    Raises
    ------
    FileNotFoundError
        No such file.
    FileRefusedError
        Not a regular file, a line too long, or a line that is not UTF-8 (the message names
        the file, the line and the byte).
    """
    lines: list[str] = []
    with open_regular(path) as f:
        carry, line_no, rest = 0, 1, b""
        while True:
            chunk = f.read(chunk_size)
            if not chunk:
                break
            carry = check_line_lengths(chunk, max_line, line_no, path, carry)
            data = rest + chunk
            end = data.rfind(b"\n")
            body, rest = (data[:end + 1], data[end + 1:]) if end >= 0 else (b"", data)
            for raw in body.splitlines(keepends=True):
                lines.append(_decode(raw, path, line_no))
                line_no += 1
        if rest:
            lines.append(_decode(rest, path, line_no))
    return lines


def _decode(raw: bytes, path: str | Path, line_no: int) -> str:
    try:
        return raw.decode("utf-8")
    except UnicodeDecodeError as e:
        raise FileRefusedError(f"{path}: line {line_no} is not UTF-8 text (byte "
                               f"0x{raw[e.start]:02x} at column {e.start + 1}); save the file "
                               "as UTF-8") from None
