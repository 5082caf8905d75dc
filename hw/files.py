"""How every command and sink writes a file the user named: the one output discipline.

Nothing else in tofcell opens an output path by hand (the MCAP log's own rotation in
``app/sinks/mcaplog.py`` keeps its files itself). The rules:

1. **An output is never one of the command's inputs.** :func:`check_not_input`
   compares the resolved paths and the (device, inode) pairs, so that a symlink, a
   hard link, ``./x`` or ``replay://x`` cannot smuggle an input in as the output.
2. **A regular file is replaced only by a complete new one.** :func:`open_output`
   writes into a temporary file in the same folder (``.NAME.XXXXXXXX.tmp``); on
   :meth:`Output.commit` it is flushed, synced to disk (``fsync``), renamed over the
   target and the folder is synced too. On any error, and on
   :meth:`Output.discard`, the temporary file is removed and an existing file stays
   exactly as it was (a full disk included).
3. **A symlink stays a symlink.** Its final target is replaced as in 2 (the temporary
   file in the target's folder); a dangling link gets its target created.
4. **A special file is written in place, never renamed over.** A character device
   (``/dev/null``, ``/dev/full``, a terminal) and a FIFO (which must have a reader: it
   is opened without blocking) are opened for writing as they are: what the user asked
   for. A descriptor's name (``/dev/stdout``, ``/dev/stderr``, ``/dev/fd/N``,
   ``/proc/self/fd/N``), which may name a pipe, a terminal or the file the shell
   redirected to, is written through a duplicate of that descriptor, so that its
   bytes and the process' own writes to it stay in order. A regular file anywhere
   else (``/dev/shm`` included) follows rule 2. A block device, a socket or a folder
   is refused.
6. **A stream that never completes is appended to.** :func:`open_append` (a live
   run's results, which may last for months) writes each line into the file at once;
   an existing file keeps everything it held (a cut last line is ended first), so
   nothing of an earlier run is lost and nothing is hidden in a temporary file.
5. **Every failure is one line.** :class:`OutputError` (a :class:`TofcellError`)
   names the file and the cause (``strerror``), and says when an existing file was
   left as it was.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import io
import os
import secrets
import stat
from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path
from types import TracebackType
from typing import IO, Any, Self

from tofcell.hw.errors import ConfigError, TofcellError

#: names of this process' open descriptors: written through a duplicate of the
#: descriptor, never renamed over (``/dev/stdout`` -> ``/proc/self/fd/1`` -> whatever
#: stdout is)
_FD_NAMES = {"/dev/stdin": 0, "/dev/stdout": 1, "/dev/stderr": 2}
_FD_FOLDERS = ("/dev/fd/", "/proc/self/fd/")
#: the suffix of the temporary files of rule 2
TMP_SUFFIX = ".tmp"


class OutputError(TofcellError):
    """An output file could not be written. The message names the file and the cause."""


def _why(e: OSError) -> str:
    return e.strerror or str(e)


def same_file(a: str | os.PathLike[str], b: str | os.PathLike[str]) -> bool:
    """Whether ``a`` and ``b`` name one file: the same resolved path, or (for two
    existing files) the same (device, inode): a symlink or a hard link included."""
    try:
        if os.path.realpath(a) == os.path.realpath(b):
            return True
    except (OSError, ValueError):  # a symlink loop, a NUL byte: no file, not the same
        return False
    try:
        sa, sb = os.stat(a), os.stat(b)
    except (OSError, ValueError):  # one of them does not exist (yet)
        return False
    return (sa.st_dev, sa.st_ino) == (sb.st_dev, sb.st_ino)


#: the input files of one option: a path, several (a folder's files), or None
InputPaths = str | os.PathLike[str] | None | tuple[str | os.PathLike[str], ...]


def check_not_input(option: str, value: str, inputs: Mapping[str, InputPaths]) -> None:
    """Refuse an output that is one of the command's inputs (``inputs``: option as the
    user gave it -> its path or paths; ``None`` or an empty path is skipped), which
    writing it would destroy.

    Raises:
        ConfigError: naming the output option and the input it is the same file as.
    """
    for other, given in inputs.items():
        paths = given if isinstance(given, tuple) else (given,)
        for path in paths:
            if path is None or not os.fspath(path):
                continue
            if same_file(value, path):
                raise ConfigError(f"{option} {value}: is the same file as {other} {path}")


def descriptor_of(path: str | os.PathLike[str]) -> int | None:
    """The descriptor ``path`` names (``/dev/stdout`` 1, ``/dev/fd/5`` 5, ...), or None."""
    a = os.path.abspath(path)
    if a in _FD_NAMES:
        return _FD_NAMES[a]
    for folder in (*_FD_FOLDERS, f"/proc/{os.getpid()}/fd/"):
        if a.startswith(folder) and a[len(folder) :].isdigit():
            return int(a[len(folder) :])
    return None


def classify_output(path: str | os.PathLike[str]) -> tuple[Path, bool]:
    """Where the bytes for ``path`` go and how: ``(target, in_place)``.

    ``target`` is the path itself, or for a symlink its final target; ``in_place``
    says it is written as it is (rule 4), else replaced atomically (rules 2, 3).

    Raises:
        OutputError: a folder, a block device, a socket, a symlink loop, a path that
            cannot be looked at.
    """
    p = Path(path)
    try:
        st = os.stat(p)  # follows symlinks
    except FileNotFoundError:
        if p.is_symlink():  # dangling: create its target, the link stays
            return Path(os.path.realpath(p)), False
        return p, False
    except OSError as e:  # a symlink loop (ELOOP), a path through a file (ENOTDIR)
        raise OutputError(f"{p}: cannot write: {_why(e)}") from None
    mode = st.st_mode
    if stat.S_ISDIR(mode):
        raise OutputError(f"{p}: is a folder, not a file")
    if stat.S_ISCHR(mode) or stat.S_ISFIFO(mode):
        return p, True
    if stat.S_ISREG(mode):
        if descriptor_of(p) is not None:  # /dev/stdout redirected to a file: as stdout
            return p, True
        return Path(os.path.realpath(p)), False
    kind = "a block device" if stat.S_ISBLK(mode) else "a socket or other special file"
    raise OutputError(f"{p}: is {kind}: tofcell writes no output there")


def check_output(option: str, value: str) -> None:
    """Before any work: ``value`` can be written as an output (see the module
    docstring): an existing folder holds it and a temporary file can be created
    there (atomic replace), or it is a special file written in place (a character
    device is opened and closed again; a FIFO is not, which would end its reader's
    input).

    Raises:
        ConfigError: naming the option and the value, and why not.
    """
    if not value.strip():
        raise ConfigError(f"{option} {value!r}: empty")
    try:
        target, in_place = classify_output(value)
    except OutputError as e:
        raise ConfigError(f"{option} {e}") from None
    if in_place:
        if stat.S_ISFIFO(os.stat(target).st_mode):
            return
        try:
            fd = os.open(target, os.O_WRONLY | os.O_NONBLOCK | os.O_CLOEXEC)
        except OSError as e:
            raise ConfigError(f"{option} {value}: not writable ({_why(e)})") from None
        os.close(fd)
        return
    folder = target.parent
    if not folder.exists():
        raise ConfigError(f"{option} {value}: folder {folder} does not exist")
    if not folder.is_dir():
        raise ConfigError(f"{option} {value}: {folder} is not a folder")
    if target.exists():
        try:
            with target.open("ab"):  # append mode: the content stays as it is
                pass
        except OSError as e:
            raise ConfigError(f"{option} {value}: not writable ({_why(e)})") from None
    # writability by trying, not os.access (root on a read-only mount, ACLs)
    try:
        out = open_output(target)
    except OutputError as e:
        raise ConfigError(f"{option} {value}: folder {folder} is not writable ({e})") from None
    out.discard()


class Output:
    """One output being written; made by :func:`open_output`.

    Write to :attr:`file` (binary; :attr:`text` for UTF-8 text), then
    :meth:`commit` (the file is complete: it replaces the old one) or
    :meth:`discard` (the old file stays). As a context manager: commit on a normal
    exit, discard on an exception, and an ``OSError`` raised inside turns into an
    :class:`OutputError` naming the file.
    """

    def __init__(self, path: Path, target: Path, in_place: bool, raw: IO[bytes], tmp: Path | None):
        #: the path as the user named it, the file the bytes go to
        self.path, self.target = path, target
        self.in_place = in_place
        self.file = raw
        self._tmp = tmp
        self._text: io.TextIOWrapper | None = None
        self._existed = tmp is not None and target.exists()
        self.done = False

    @property
    def text(self) -> io.TextIOWrapper:
        """A UTF-8 text view of :attr:`file` (flushed into it on commit)."""
        if self._text is None:
            self._text = io.TextIOWrapper(self.file, encoding="utf-8", newline="\n")
        return self._text

    def error(self, e: OSError, doing: str = "cannot write") -> OutputError:
        """The one-line error for ``e``, after discarding what was written."""
        self.discard()
        kept = ": the existing file is as it was" if self._existed else ""
        return OutputError(f"{self.path}: {doing}: {_why(e)}{kept}")

    def write(self, data: bytes) -> None:
        """Write ``data``; an ``OSError`` becomes an :class:`OutputError` (discarded)."""
        try:
            self.file.write(data)
        except OSError as e:
            raise self.error(e) from None

    def flush(self) -> None:
        """Push what was written to the file (an in-place output's reader sees it)."""
        try:
            if self._text is not None:
                self._text.flush()
            self.file.flush()
        except OSError as e:
            raise self.error(e) from None

    def commit(self) -> None:
        """Complete the output: flush, fsync, rename over the target, fsync the folder
        (in place: flush). On failure :class:`OutputError`, the old file unchanged."""
        if self.done:
            return
        try:
            if self._text is not None:
                self._text.flush()
            self.file.flush()
            if self._tmp is not None:
                os.fsync(self.file.fileno())  # the data on disk before the name points at it
            self.file.close()
            if self._tmp is not None:
                os.replace(self._tmp, self.target)
                self._tmp = None
                fsync_folder(self.target.parent)
        except OSError as e:
            raise self.error(e, "cannot complete") from None
        self.done = True

    def discard(self) -> None:
        """Drop what was written: the temporary file goes, an old file stays as it was."""
        if self.done:
            return
        self.done = True
        with contextlib.suppress(OSError, ValueError):
            self.file.close()  # may flush the rest of a buffer into a special file
        if self._tmp is not None:
            with contextlib.suppress(OSError):
                self._tmp.unlink()
            self._tmp = None

    def __enter__(self) -> Self:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        if exc is None:
            self.commit()
            return
        self.discard()
        if isinstance(exc, OSError) and not isinstance(exc, TofcellError):
            raise self.error(exc) from None


def open_output(path: str | os.PathLike[str]) -> Output:
    """Open ``path`` for writing under the rules of the module docstring.

    Raises:
        OutputError: the path cannot be written (a folder, no folder, no room for the
            temporary file, a FIFO without a reader, ...).
    """
    p = Path(path)
    target, in_place = classify_output(p)
    if in_place:
        try:
            fd = _open_in_place(p)
        except OSError as e:
            why = "no process reads the FIFO" if e.errno == errno.ENXIO else _why(e)
            raise OutputError(f"{p}: cannot write: {why}") from None
        flags = fcntl.fcntl(fd, fcntl.F_GETFL)
        fcntl.fcntl(fd, fcntl.F_SETFL, flags & ~os.O_NONBLOCK)  # block as a file does
        return Output(p, target, True, io.BufferedWriter(_InPlace(fd)), None)
    folder = target.parent
    tmp = folder / f".{target.name}.{secrets.token_hex(4)}{TMP_SUFFIX}"
    try:
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_CLOEXEC, 0o666)
    except OSError as e:
        raise OutputError(f"{p}: cannot write in {folder}: {_why(e)}") from None
    with contextlib.suppress(OSError):  # the new file keeps the old one's permissions
        os.fchmod(fd, os.stat(target).st_mode & 0o7777)
    return Output(p, target, False, os.fdopen(fd, "wb"), tmp)


class _InPlace(io.RawIOBase):
    """A special file's descriptor as a stream whose :meth:`tell` counts the bytes
    written (a FIFO or a pipe cannot tell, and writers such as MCAP's ask)."""

    def __init__(self, fd: int) -> None:
        self._fd = fd
        self._pos = 0

    def writable(self) -> bool:
        return True

    def fileno(self) -> int:
        return self._fd

    def write(self, b: Any) -> int:
        n = os.write(self._fd, b)
        self._pos += n
        return n

    def tell(self) -> int:
        return self._pos

    def close(self) -> None:
        if not self.closed:
            try:
                os.close(self._fd)
            finally:
                super().close()


def _open_in_place(p: Path) -> int:
    """A descriptor to write ``p`` in place: a duplicate of the descriptor it names
    (``/dev/stdout``: the same open file, so its offset is shared with the process'
    own writes to stdout), else ``p`` opened without blocking (a FIFO without a reader
    fails at once, ``ENXIO``)."""
    fd = descriptor_of(p)
    if fd is not None:
        return os.dup(fd)
    return os.open(p, os.O_WRONLY | os.O_NONBLOCK | os.O_CLOEXEC)


def open_append(path: str | os.PathLike[str]) -> Output:
    """Open ``path`` to append to (rule 6): a stream of lines that never completes (a
    live run's results). A regular file (or a symlink's target) is created or opened
    with ``O_APPEND``; when it ends in a cut line, a newline is written first, so that
    every line after it is whole. A special file is written in place as by
    :func:`open_output`. :meth:`Output.commit` flushes and syncs; nothing is renamed.

    Raises:
        OutputError: the path cannot be written.
    """
    p = Path(path)
    target, in_place = classify_output(p)
    if in_place:
        return open_output(p)
    try:
        fd = os.open(target, os.O_RDWR | os.O_APPEND | os.O_CREAT | os.O_CLOEXEC, 0o666)
    except OSError as e:
        raise OutputError(f"{p}: cannot write: {_why(e)}") from None
    try:
        size = os.fstat(fd).st_size
        if size > 0 and os.pread(fd, 1, size - 1) != b"\n":
            os.write(fd, b"\n")  # an earlier run's cut last line stays, ended
    except OSError as e:
        os.close(fd)
        raise OutputError(f"{p}: cannot write: {_why(e)}") from None
    return Output(p, target, True, io.BufferedWriter(_InPlace(fd)), None)


def write_bytes(path: str | os.PathLike[str], data: bytes) -> None:
    """Write ``data`` as the whole of ``path`` (see :func:`open_output`)."""
    with open_output(path) as out:
        out.write(data)


def write_all(items: Sequence[tuple[str | os.PathLike[str], bytes]]) -> None:
    """Write several outputs of one command as one: every one is opened and written
    (and flushed) before any is put in place, so that one that cannot be written (a
    FIFO without a reader, a full disk) leaves all of them as they were; only a
    failing rename between two commits could still part them."""
    outs: list[Output] = []
    try:
        for path, _ in items:
            outs.append(open_output(path))
        for out, (_, data) in zip(outs, items, strict=True):
            out.write(data)
            out.flush()
        for out in outs:
            out.commit()
    finally:
        for out in outs:
            out.discard()  # nothing for those committed


def write_text(path: str | os.PathLike[str], text: str) -> None:
    """Write ``text`` (UTF-8) as the whole of ``path``."""
    write_bytes(path, text.encode("utf-8"))


#: the most a text input (a configuration, a calibration, a scenario) may hold: a
#: device that never ends (``/dev/zero``, ``/dev/full``) must not fill the memory
MAX_TEXT_INPUT_BYTES = 256 * 2**20


def read_input(path: str | os.PathLike[str], what: str) -> bytes:
    """The bytes of a small input file the user named, at most
    :data:`MAX_TEXT_INPUT_BYTES` (a FIFO blocks until its writer comes, as any
    reader does).

    Raises:
        ConfigError: it cannot be read, or it is larger (or a device without end).
    """
    try:
        with open(path, "rb") as f:
            data = f.read(MAX_TEXT_INPUT_BYTES + 1)
    except OSError as e:
        raise ConfigError(f"{path}: cannot read {what} ({_why(e)})") from None
    if len(data) > MAX_TEXT_INPUT_BYTES:
        raise ConfigError(
            f"{path}: {what} is larger than {MAX_TEXT_INPUT_BYTES // 2**20} MiB (a device?)"
        )
    return data


def read_text(path: str | os.PathLike[str], what: str) -> str:
    """A text file the user named (a configuration, a scenario), as UTF-8; a file that
    cannot be read or is not UTF-8 text (a binary file) is one line naming it.

    Raises:
        ConfigError: ``"{path}: cannot read {what} (...)"`` or ``"...: not UTF-8 text"``.
    """
    data = read_input(path, what)
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as e:
        raise ConfigError(
            f"{path}: {what} is not UTF-8 text (byte {e.start}: {data[e.start]:#04x})"
        ) from None


def fsync_folder(folder: Path) -> None:
    """Make a rename in ``folder`` durable (where the platform allows it)."""
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def temporary_files(folder: Path, name: str) -> Iterator[Path]:
    """The temporary files :func:`open_output` left for ``name`` in ``folder`` (only
    a killed process leaves one)."""
    return folder.glob(f".{name}.*{TMP_SUFFIX}")
