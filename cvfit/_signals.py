"""SIGINT and SIGTERM for the ``cvfit`` command.

A signal stops the process at once: the temporary files registered (:func:`register`,
:func:`temporary`) are removed, one line goes to stderr and the process exits 130 (SIGINT) or 143
(SIGTERM) without the interpreter's teardown. A KeyboardInterrupt raised wherever the main thread happens to be (an
import, a JAX callback, a garbage-collector hook) is swallowed or crashes the process instead.
Inside :func:`graceful` — a block with child processes to close — the signal raises
KeyboardInterrupt so that the block's ``finally`` runs. :func:`atomic` is every output's write.
"""

import contextlib
import os
import shutil
import signal
import sys
import tempfile
import threading
from pathlib import Path

_CODES = {signal.SIGINT: ("SIGINT", 130), signal.SIGTERM: ("SIGTERM", 143)}
_temporary: list[str] = []
_graceful = [0]
_installed = [False]
got = ["SIGINT", 130]


def install() -> None:
    for sig in _CODES:
        signal.signal(sig, _handler)
    _installed[0] = True


def installed() -> bool:
    """Whether :func:`install` ran: the ``cvfit`` command, not the CLI called in-process."""
    return _installed[0]


def _handler(signum, frame):
    got[:] = _CODES[signum]
    if _graceful[0]:
        raise KeyboardInterrupt
    stop()


def stop() -> None:
    """Remove the temporary files, print the one line and exit 130 or 143."""
    for path in reversed(_temporary):
        with contextlib.suppress(OSError):
            if os.path.isdir(path):
                shutil.rmtree(path, ignore_errors=True)
            else:
                os.unlink(path)
    with contextlib.suppress(OSError, ValueError):  # a closed pipe; stdout's buffer is dropped, not half a result
        if sys.stderr.isatty():
            sys.stderr.write("\x1b[?25h\n")  # a progress bar hides the cursor
        sys.stderr.write(f"error: interrupted ({got[0]})\n")
        sys.stderr.flush()
    os._exit(got[1])


def register(path: str) -> None:
    """``path`` (a file or a directory) is removed if a signal stops the process."""
    _temporary.append(path)


def unregister(path: str) -> None:
    if path in _temporary:
        _temporary.remove(path)


@contextlib.contextmanager
def temporary(path: str):
    """:func:`register` ``path`` for the block."""
    register(path)
    try:
        yield path
    finally:
        unregister(path)


class deferred:
    """SIGINT and SIGTERM held while the block runs; :meth:`deliver` then acts on one that came."""

    def __enter__(self):
        self.got, self.old = None, {}
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                self.old[sig] = signal.signal(sig, self._hold)
        return self

    def _hold(self, signum, frame):
        self.got = (signum, frame)

    def __exit__(self, *exc):
        for sig, h in self.old.items():
            signal.signal(sig, h)
        return False

    def deliver(self):
        if self.got is not None:
            h = self.old.get(self.got[0])
            if callable(h):
                h(*self.got)
            raise KeyboardInterrupt


@contextlib.contextmanager
def graceful():
    """Inside the block a signal raises KeyboardInterrupt (the caller cleans up, then calls :func:`stop`)."""
    _graceful[0] += 1
    try:
        yield
    finally:
        _graceful[0] -= 1


@contextlib.contextmanager
def atomic(path):
    """A temporary file beside ``path`` for the block to write (same suffix), renamed onto ``path``
    when the block ends and removed when it raises or a signal stops the process: a file at
    ``path`` is always complete."""
    path = Path(path)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp" + path.suffix)
    os.close(fd)
    with temporary(tmp):
        try:
            yield tmp
            umask = os.umask(0)
            os.umask(umask)
            os.chmod(tmp, 0o666 & ~umask)  # mkstemp makes 0600; give the file the usual permissions
            os.replace(tmp, path)
        except BaseException:
            Path(tmp).unlink(missing_ok=True)
            raise
