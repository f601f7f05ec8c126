"""Storage backends of the store: the few byte-level operations :class:`~.store.Store` is
built on, for a local folder and for fsspec object storage.

In the style of zarr-python's ``zarr.abc.store.Store``: keys are ``/``-separated paths relative
to the store root (``""`` is the root itself), values are bytes, and each backend says how it
keeps its promises:

=========================  ==============================  ===================================
operation                  :class:`LocalBackend`           :class:`FsspecBackend`
=========================  ==============================  ===================================
``set`` (atomic)           temporary file + ``os.replace``  one PUT per object
``set_if_not_exists``      temporary file + ``os.link``     conditional PUT (s3: If-None-Match)
``copy`` (of a part)       hard link (else a copy)         server-side copy
folder commit              staging folder renamed into      written in place, then a record
                           place                            ``<key>.complete.json`` beside it
run lock                   ``flock`` on ``.lock``           ``lock.json``, created if absent
=========================  ==============================  ===================================

A backend knows nothing of units, datasets or runs: that is the :class:`~.store.Store`'s
business, written once on top of this interface.
"""
from __future__ import annotations

import abc
import contextlib
import datetime as _dt
import io
import json
import os
import shutil
import socket
import sys
import tempfile
import uuid
from dataclasses import dataclass
from pathlib import Path
from typing import Any, BinaryIO, Iterator, Mapping

__all__ = ["StorageBackend", "LocalBackend", "FsspecBackend", "Staging", "open_backend",
           "StoreError", "atomic_write_bytes", "is_url", "LOCK_OBJECT", "COMPLETE", "TMP_PREFIX"]

TMP_PREFIX = ".tmp-"             # local folders: every temporary name starts with it
COMPLETE = ".complete.json"      # object stores: the record of a complete folder, beside it
LOCK_OBJECT = "lock.json"        # object stores: the run lock (created only if absent)
# protocols whose fsspec backend implements pipe_file(mode="create") as a server-side
# conditional PUT (s3fs: If-None-Match: *), i.e. an atomic create-if-absent
_EXCLUSIVE_CREATE = {"s3", "s3a"}


class StoreError(RuntimeError):
    """The store cannot be read or written (permissions, full disk, foreign content)."""


def is_url(root: Any) -> bool:
    """True for an fsspec URL (``s3://…``); ``file://`` URLs and plain paths are local."""
    return isinstance(root, str) and "://" in root and not root.startswith("file://")


def atomic_write_bytes(path: Path, data: bytes, *, durable: bool = False) -> None:
    """Write ``data`` to ``path`` so that readers see the old file or the new one, never half.

    ``durable``: flush the data to the disk before the rename (a commit point that must
    survive a power cut, e.g. ``current.json``)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.parent / f"{TMP_PREFIX}{uuid.uuid4().hex}-{path.name}"
    try:
        with open(tmp, "wb") as f:
            f.write(data)
            if durable:
                f.flush()
                os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


@dataclass(frozen=True)
class Staging:
    """A folder being written: its files go under ``prefix``; nothing under ``key`` counts as
    complete until :meth:`StorageBackend.commit_folder`."""

    key: str      # where the folder will be, once committed
    prefix: str   # where its files are written meanwhile (== key where writes go in place)


def _lock_record(exclusive_create: bool) -> dict[str, Any]:
    return {"token": uuid.uuid4().hex, "host": socket.gethostname(), "pid": os.getpid(),
            "since": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
            "argv": sys.argv, "exclusive_create": exclusive_create}


class StorageBackend(abc.ABC):
    """The byte-level operations of a store, on keys relative to its root.

    Attributes
    ----------
    root : Path or str
        The resolved local folder, or the URL of an object store.
    location : str
        What to show a user: the folder or the URL.
    storage_options : dict
        fsspec options of an object store (empty for a local folder).
    fs : fsspec filesystem or None
    is_local : bool
        Deprecated: a Store must not need to know. Kept for callers not yet ported.
    lock_object : str or None
        The key of the run-lock record, or None where the lock is an ``flock`` (it goes with
        the process and leaves nothing to break).
    """

    root: Path | str
    location: str
    storage_options: dict[str, Any]
    fs: Any
    is_local: bool
    lock_object: str | None

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self.location!r})"

    # -- names ----------------------------------------------------------------------------
    @abc.abstractmethod
    def url(self, key: str = "") -> str:
        """The local path or URL of ``key`` as a string (messages, other tools)."""

    @abc.abstractmethod
    def locate(self, key: str = "") -> Path | str:
        """The native handle of ``key``: a ``Path`` in a local folder, the URL otherwise."""

    @abc.abstractmethod
    def fs_path(self, key: str = "") -> str:
        """The path of ``key`` on :attr:`arrow_filesystem` (no protocol)."""

    @abc.abstractmethod
    def owns(self, name: str | bytes | os.PathLike) -> bool:
        """Does a file name (an ``OSError.filename``) lie inside this store?"""

    # -- reading --------------------------------------------------------------------------
    @abc.abstractmethod
    def get(self, key: str) -> bytes:
        """The bytes of one file; FileNotFoundError if it is missing."""

    @abc.abstractmethod
    def open(self, key: str) -> BinaryIO:
        """A readable, seekable binary file of ``key`` (an object store fetches it whole)."""

    @abc.abstractmethod
    def exists(self, key: str) -> bool:
        """Is there a file or a folder at ``key``?"""

    @abc.abstractmethod
    def is_file(self, key: str) -> bool:
        """Is there a file (not a folder) at ``key``?"""

    @abc.abstractmethod
    def list_dir(self, key: str = "") -> list[str]:
        """Names of the entries directly in folder ``key`` (sorted; empty if there is none)."""

    @abc.abstractmethod
    def list_prefix(self, key: str = "") -> list[str]:
        """Keys of every file below folder ``key``, at any depth (sorted)."""

    @abc.abstractmethod
    def size(self, key: str) -> int:
        """Bytes in the files below ``key`` (0 if there is nothing)."""

    # -- writing --------------------------------------------------------------------------
    @abc.abstractmethod
    def set(self, key: str, data: bytes, *, durable: bool = False) -> None:
        """Write one file atomically: readers see the old bytes or the new, never half.
        ``durable``: on stable storage before it becomes visible (a commit point)."""

    def set_many(self, items: Mapping[str, bytes]) -> None:
        """Write several files, each atomically (not all together)."""
        for key, data in items.items():
            self.set(key, data)

    @abc.abstractmethod
    def set_if_not_exists(self, key: str, data: bytes) -> None:
        """Create ``key`` with ``data`` only if it is absent; FileExistsError otherwise."""

    @abc.abstractmethod
    def copy(self, src: str, dst: str) -> None:
        """Make ``dst`` a file with the bytes of the file ``src`` without passing them through
        this process where the backend can (a hard link; a server-side copy). Used to fill a
        staged dataset version with content-addressed parts, which are never modified, so
        sharing their storage is safe. FileNotFoundError if ``src`` is missing."""

    @abc.abstractmethod
    def delete(self, key: str) -> None:
        """Delete a file, or a folder with everything in it (missing: nothing to do)."""

    # -- folders that appear whole (dataset versions) -------------------------------------
    @abc.abstractmethod
    def stage_folder(self, key: str) -> Staging:
        """Start writing the folder ``key``: write its files under the returned ``prefix``."""

    @abc.abstractmethod
    def commit_folder(self, staging: Staging, record: dict[str, Any]) -> None:
        """Make a staged folder complete. ``record`` (JSON) is kept where the backend keeps a
        record of the folder (see :meth:`folder_record`)."""

    @abc.abstractmethod
    def abort_folder(self, staging: Staging) -> None:
        """Give up a staged folder (after an error); what cannot be removed stays incomplete."""

    @abc.abstractmethod
    def folder_record(self, key: str) -> dict[str, Any] | None:
        """None unless ``key`` is a complete folder; else its record: at least ``files`` (the
        names directly in it), and ``rows`` where the backend keeps the commit's record."""

    def has_folder(self, key: str) -> bool:
        """Is ``key`` a complete folder?"""
        return self.folder_record(key) is not None

    @abc.abstractmethod
    def list_folders(self, key: str) -> list[str]:
        """Names of the folders in ``key``, complete or left half-written, never a staging
        folder (sorted)."""

    @abc.abstractmethod
    def delete_folder(self, key: str) -> None:
        """Delete a folder so that an interruption leaves nothing that looks complete."""

    # -- local folders for code that wants one ---------------------------------------------
    @abc.abstractmethod
    def writing_dir(self, key: str) -> contextlib.AbstractContextManager[Path]:
        """A local folder whose files are under ``key`` once the block exits normally."""

    @abc.abstractmethod
    def reading_dir(self, key: str, names: list[str]) -> contextlib.AbstractContextManager[Path]:
        """A local folder holding the files ``names`` of folder ``key`` during the block."""

    # -- other libraries ------------------------------------------------------------------
    @property
    @abc.abstractmethod
    def arrow_filesystem(self):
        """A ``pyarrow.fs.FileSystem`` on which :meth:`fs_path` names the keys."""

    @abc.abstractmethod
    def zarr_store(self, key: str, read_only: bool):
        """A ``zarr.abc.store.Store`` rooted at folder ``key``."""

    # -- housekeeping ---------------------------------------------------------------------
    @abc.abstractmethod
    def check_writable(self) -> None:
        """Fail early with StoreError, and the reason, if the store cannot be written."""

    @abc.abstractmethod
    def clean_temporaries(self) -> int:
        """Remove what killed writers left under temporary names; return how many."""

    # -- the run lock ---------------------------------------------------------------------
    @property
    @abc.abstractmethod
    def exclusive_create(self) -> bool:
        """Is :meth:`set_if_not_exists` atomic (no check-then-write race)?"""

    @abc.abstractmethod
    def lock(self, error: type[Exception] = StoreError) -> contextlib.AbstractContextManager[dict | None]:
        """Hold the run lock of the store for the block; ``error`` if another run holds it."""

    def lock_holder(self) -> dict[str, Any] | None:
        """What the lock record says about the run holding the store (None: unlocked, or
        a lock that leaves no record)."""
        if self.lock_object is None:
            return None
        try:
            return json.loads(self.get(self.lock_object))
        except FileNotFoundError:
            return None

    def break_lock(self) -> dict[str, Any] | None:
        """Remove a stale lock record (its run died); return what it said."""
        holder = self.lock_holder()
        if self.lock_object is not None:
            self.delete(self.lock_object)
        return holder

    @abc.abstractmethod
    def no_lock_message(self) -> str:
        """What ``lock-holder`` / ``break-lock`` say when there is no lock record."""


# ---------------------------------------------------------------------------------------------
class LocalBackend(StorageBackend):
    """A folder: atomic files by temporary name + ``os.replace``, folders by renaming a
    staging folder into place, the run lock an ``flock`` on ``<root>/.lock``."""

    is_local = True
    lock_object = None
    fs = None

    def __init__(self, root: str | Path):
        root = str(root)[len("file://"):] if str(root).startswith("file://") else root
        self.root = Path(root).expanduser().resolve()
        self.storage_options = {}
        self.location = str(self.root)

    def _path(self, key: str) -> Path:
        return self.root / key if key else self.root

    # names
    def url(self, key: str = "") -> str:
        return str(self._path(key))

    def locate(self, key: str = "") -> Path:
        return self._path(key)

    def fs_path(self, key: str = "") -> str:
        return f"{self.root}/{key}".rstrip("/") if key else str(self.root)

    def owns(self, name) -> bool:
        root, n = str(self.root), os.fsdecode(name)
        return (os.path.abspath(n).startswith(root + os.sep)
                or str(Path(n).resolve()).startswith(root + os.sep))

    # reading
    def get(self, key: str) -> bytes:
        return self._path(key).read_bytes()

    def open(self, key: str) -> BinaryIO:
        return open(self._path(key), "rb")

    def exists(self, key: str) -> bool:
        return self._path(key).exists()

    def is_file(self, key: str) -> bool:
        return self._path(key).is_file()

    def list_dir(self, key: str = "") -> list[str]:
        d = self._path(key)
        return sorted(p.name for p in d.iterdir()) if d.is_dir() else []

    def list_prefix(self, key: str = "") -> list[str]:
        d = self._path(key)
        if not d.is_dir():
            return []
        return sorted(p.relative_to(self.root).as_posix() for p in d.rglob("*") if p.is_file())

    def size(self, key: str) -> int:
        p = self._path(key)
        if p.is_file():
            return p.stat().st_size
        return sum(f.stat().st_size for f in p.rglob("*") if f.is_file()) if p.is_dir() else 0

    # writing
    def set(self, key: str, data: bytes, *, durable: bool = False) -> None:
        atomic_write_bytes(self._path(key), data, durable=durable)

    def set_if_not_exists(self, key: str, data: bytes) -> None:
        path = self._path(key)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.parent / f"{TMP_PREFIX}{uuid.uuid4().hex}-{path.name}"
        tmp.write_bytes(data)
        try:
            os.link(tmp, path)  # a hard link fails if the name exists: an atomic create, whole
        except FileExistsError:
            raise
        except OSError:  # no hard links on this filesystem: exclusive create, then the bytes
            fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666)
            with os.fdopen(fd, "wb") as f:
                f.write(data)
        finally:
            tmp.unlink(missing_ok=True)

    def copy(self, src: str, dst: str) -> None:
        s, d = self._path(src), self._path(dst)
        d.parent.mkdir(parents=True, exist_ok=True)
        try:  # a hard link: no bytes copied (the destination is in a staging folder: no rename needed)
            os.link(s, d)
        except FileNotFoundError:
            raise
        except OSError:  # no hard links here (another filesystem, FAT, some FUSE mounts)
            atomic_write_bytes(d, s.read_bytes())

    def delete(self, key: str) -> None:
        p = self._path(key)
        if p.is_dir():
            shutil.rmtree(p)
        else:
            p.unlink(missing_ok=True)

    # folders
    def stage_folder(self, key: str) -> Staging:
        final = self._path(key)
        tmp = final.parent / f"{TMP_PREFIX}{uuid.uuid4().hex}"
        tmp.mkdir(parents=True)
        return Staging(key, tmp.relative_to(self.root).as_posix())

    def commit_folder(self, staging: Staging, record: dict[str, Any]) -> None:
        # the folder is its own record: nothing is written beside it
        os.replace(self._path(staging.prefix), self._path(staging.key))

    def abort_folder(self, staging: Staging) -> None:
        shutil.rmtree(self._path(staging.prefix), ignore_errors=True)

    def folder_record(self, key: str) -> dict[str, Any] | None:
        d = self._path(key)
        return {"files": sorted(p.name for p in d.iterdir())} if d.is_dir() else None

    def has_folder(self, key: str) -> bool:
        return self._path(key).exists()  # a folder exists only whole (renamed into place)

    def list_folders(self, key: str) -> list[str]:
        d = self._path(key)
        if not d.is_dir():
            return []
        return sorted(p.name for p in d.iterdir() if p.is_dir() and not p.name.startswith(TMP_PREFIX))

    def delete_folder(self, key: str) -> None:
        self.delete(key)

    @contextlib.contextmanager
    def writing_dir(self, key: str) -> Iterator[Path]:
        d = self._path(key)
        d.mkdir(parents=True, exist_ok=True)
        yield d

    @contextlib.contextmanager
    def reading_dir(self, key: str, names: list[str]) -> Iterator[Path]:
        yield self._path(key)

    # other libraries
    @property
    def arrow_filesystem(self):
        from pyarrow.fs import LocalFileSystem

        return LocalFileSystem()

    def zarr_store(self, key: str, read_only: bool):
        from zarr.storage import LocalStore

        return LocalStore(self._path(key), read_only=read_only)

    # housekeeping
    def check_writable(self) -> None:
        try:
            self.root.mkdir(parents=True, exist_ok=True)
            probe = self.root / f"{TMP_PREFIX}probe-{uuid.uuid4().hex}"
            probe.write_bytes(b"ok")
            probe.unlink()
        except OSError as exc:
            raise StoreError(f"cannot write to the store {self.root}: {exc.strerror}. "
                             "Check the path, its permissions and free disk space.") from None

    def clean_temporaries(self) -> int:
        n = 0
        for p in self.root.rglob(f"{TMP_PREFIX}*"):
            if p.is_dir():
                shutil.rmtree(p, ignore_errors=True)
            else:
                p.unlink(missing_ok=True)
            n += 1
        return n

    # the run lock
    @property
    def exclusive_create(self) -> bool:
        return True

    @contextlib.contextmanager
    def lock(self, error: type[Exception] = StoreError) -> Iterator[None]:
        """An ``flock`` on ``<root>/.lock``: it goes with the process (nothing to break)."""
        import fcntl

        self.root.mkdir(parents=True, exist_ok=True)
        f = open(self.root / ".lock", "a+")
        try:
            fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            f.close()
            raise error(f"another graspforge run is using {self.root}; wait for it to finish "
                        "(or, if it died, rerun: the lock goes with the process)") from None
        try:
            yield None
        finally:
            fcntl.flock(f, fcntl.LOCK_UN)
            f.close()

    def no_lock_message(self) -> str:
        return "a local store is locked with flock: the lock goes with the process; nothing to do"


# ---------------------------------------------------------------------------------------------
class _RemoteRoot(str):
    """The URL of an object-store root: a ``str`` (so ``str(store.root)`` is the URL), but
    ``root / "x"`` fails loudly instead of building a local path by mistake."""

    def __truediv__(self, other):
        raise TypeError(f"the store {self} is on object storage: use the Store methods "
                        "(exists, read_json, read_bytes, write_bytes, list, url), not store.root / …")


class FsspecBackend(StorageBackend):
    """Object storage through fsspec (``s3://``, ``gs://``, ``memory://``…): one PUT of one
    object is atomic, there is no rename, so a folder is written in place and then recorded
    complete by ``<key>.complete.json``; the run lock is ``lock.json``, created if absent."""

    is_local = False
    lock_object = LOCK_OBJECT

    def __init__(self, url: str, storage_options: dict[str, Any] | None = None):
        from fsspec.core import url_to_fs

        url = str(url).rstrip("/")
        # no listings cache: other processes (the workers, another run) write the store,
        # and s3fs answers cat_file/exists from a cached listing of the parent folder
        self.storage_options = {"use_listings_cache": False, **(storage_options or {})}
        self.fs, base = url_to_fs(url, **self.storage_options)
        self._base = base.rstrip("/")
        self.root = _RemoteRoot(url)
        self.location = str(self.root)

    def _p(self, key: str) -> str:
        return f"{self._base}/{key}".rstrip("/") if key else self._base

    def _fresh(self, key: str = "") -> None:
        # fsspec caches listings per process; another process (a worker) may have written since
        with contextlib.suppress(Exception):
            self.fs.invalidate_cache(self._p(key))

    # names
    def url(self, key: str = "") -> str:
        return f"{self.root}/{key}" if key else str(self.root)

    def locate(self, key: str = "") -> str:
        return self.url(key)

    def fs_path(self, key: str = "") -> str:
        return self._p(key)

    def owns(self, name) -> bool:
        # fsspec names objects by bucket path, with or without the protocol
        base = self.url().split("://", 1)[-1].rstrip("/") + "/"
        return os.fsdecode(name).split("://", 1)[-1].startswith(base)

    # reading
    def get(self, key: str) -> bytes:
        return self.fs.cat_file(self._p(key))

    def open(self, key: str) -> BinaryIO:
        return io.BytesIO(self.get(key))  # one GET, not a ranged read per seek

    def exists(self, key: str) -> bool:
        self._fresh(key)
        return bool(self.fs.exists(self._p(key)))

    def is_file(self, key: str) -> bool:
        self._fresh(key)
        return bool(self.fs.isfile(self._p(key)))

    def list_dir(self, key: str = "") -> list[str]:
        self._fresh(key)
        p = self._p(key)
        try:
            return sorted(e.rstrip("/").rsplit("/", 1)[-1] for e in self.fs.ls(p, detail=False)
                          if e.rstrip("/") != p)
        except FileNotFoundError:
            return []

    def list_prefix(self, key: str = "") -> list[str]:
        self._fresh(key)
        p = self._p(key)
        try:
            found = self.fs.find(p)
        except FileNotFoundError:
            return []
        n = len(self._base) + 1
        return sorted(f[n:] for f in found if f.startswith(p + "/"))

    def size(self, key: str) -> int:
        self._fresh(key)
        try:
            return int(self.fs.du(self._p(key)))
        except FileNotFoundError:
            return 0

    # writing
    def set(self, key: str, data: bytes, *, durable: bool = False) -> None:
        self.fs.pipe_file(self._p(key), data)  # one PUT: atomic, durable once it returns

    def set_many(self, items: Mapping[str, bytes]) -> None:
        self.fs.pipe({self._p(k): v for k, v in items.items()})

    def set_if_not_exists(self, key: str, data: bytes) -> None:
        self.fs.pipe_file(self._p(key), data, mode="create")

    def copy(self, src: str, dst: str) -> None:
        # s3fs/gcsfs: a server-side copy (one request, no bytes through this process)
        self.fs.copy(self._p(src), self._p(dst))

    def delete(self, key: str) -> None:
        self._fresh(key)
        with contextlib.suppress(FileNotFoundError):
            self.fs.rm(self._p(key), recursive=True)
        self._fresh(key)

    # folders
    def stage_folder(self, key: str) -> Staging:
        return Staging(key, key)  # no rename: files go in place, the record comes last

    def commit_folder(self, staging: Staging, record: dict[str, Any]) -> None:
        self.set(staging.key + COMPLETE, json.dumps(record, sort_keys=True).encode())

    def abort_folder(self, staging: Staging) -> None:
        pass  # half-written in place: the rerun writes it again (same bytes) or gc removes it

    def folder_record(self, key: str) -> dict[str, Any] | None:
        try:
            return json.loads(self.get(key + COMPLETE))
        except FileNotFoundError:
            return None

    def list_folders(self, key: str) -> list[str]:
        return sorted({e[: -len(COMPLETE)] if e.endswith(COMPLETE) else e for e in self.list_dir(key)})

    def delete_folder(self, key: str) -> None:
        self.delete(key + COMPLETE)  # first: the folder stops counting as complete
        self.delete(key)

    @contextlib.contextmanager
    def writing_dir(self, key: str) -> Iterator[Path]:
        with tempfile.TemporaryDirectory(prefix="graspforge-") as tmp:
            yield Path(tmp)
            self.set_many({f"{key}/{p.relative_to(tmp).as_posix()}": p.read_bytes()
                           for p in sorted(Path(tmp).rglob("*")) if p.is_file()})

    @contextlib.contextmanager
    def reading_dir(self, key: str, names: list[str]) -> Iterator[Path]:
        with tempfile.TemporaryDirectory(prefix="graspforge-") as tmp:
            for name in names:
                Path(tmp, name).write_bytes(self.get(f"{key}/{name}"))
            yield Path(tmp)

    # other libraries
    @property
    def arrow_filesystem(self):
        from pyarrow.fs import FSSpecHandler, PyFileSystem

        return PyFileSystem(FSSpecHandler(self.fs))

    def zarr_store(self, key: str, read_only: bool):
        from zarr.storage import FsspecStore

        return FsspecStore.from_url(self.url(key), storage_options=self.storage_options or None,
                                    read_only=read_only)

    # housekeeping
    def check_writable(self) -> None:
        key = f"{TMP_PREFIX}probe-{uuid.uuid4().hex}"
        try:
            self.fs.pipe_file(self._p(key), b"ok")
            self.fs.rm(self._p(key))
        except Exception as exc:  # botocore, aiohttp, permission errors: all say why
            raise StoreError(f"cannot write to the store {self.root}: {type(exc).__name__}: {exc}. "
                             "Check the URL (bucket and prefix), the credentials and the endpoint "
                             "in the environment (e.g. AWS_ACCESS_KEY_ID, AWS_SECRET_ACCESS_KEY, "
                             "AWS_ENDPOINT_URL_S3 or FSSPEC_S3_ENDPOINT_URL).") from None

    def clean_temporaries(self) -> int:
        return 0  # nothing is written under a temporary name

    # the run lock
    @property
    def exclusive_create(self) -> bool:
        protocols = self.fs.protocol if isinstance(self.fs.protocol, (tuple, list)) else (self.fs.protocol,)
        return bool(set(protocols) & _EXCLUSIVE_CREATE)

    @contextlib.contextmanager
    def lock(self, error: type[Exception] = StoreError) -> Iterator[dict[str, Any]]:
        """``lock.json`` (run token, host, pid, time, command) created only if absent, removed
        at the end if it is still ours.

        Where the backend does a conditional PUT (s3fs: ``If-None-Match: *``; AWS S3, MinIO and
        other servers that honour it) two runs cannot both create it. Elsewhere fsspec checks
        then writes, which leaves a race between runs started at the same moment. The lock
        does not expire: a run that is killed hard (SIGKILL, a lost node) leaves it, and the
        next run fails naming the holder until someone removes it
        (``python -m graspforge.pipeline.store break-lock URL``). Schedulers must serialise
        runs themselves too (flock on the host, SLURM ``--dependency=singleton``, a
        Kubernetes CronJob with ``concurrencyPolicy: Forbid``).
        """
        me = _lock_record(self.exclusive_create)
        try:
            self.set_if_not_exists(LOCK_OBJECT, json.dumps(me, indent=1).encode())
        except FileExistsError:
            h = self.lock_holder() or {}
            raise error(
                f"another graspforge run holds the store {self.root}: {self.url(LOCK_OBJECT)} names "
                f"host {h.get('host', '?')} pid {h.get('pid', '?')} since {h.get('since', '?')} "
                f"({' '.join(map(str, h.get('argv') or [])) or 'unknown command'}). Wait for it to "
                f"finish; if that run is dead (killed, node lost), remove the stale lock with "
                f"`python -m graspforge.pipeline.store break-lock {self.root}` and rerun "
                "(the rerun resumes from the unit cache)") from None
        try:
            yield me
        finally:
            with contextlib.suppress(Exception):  # remove it only if it is still ours
                if (self.lock_holder() or {}).get("token") == me["token"]:
                    self.delete(LOCK_OBJECT)

    def no_lock_message(self) -> str:
        return f"{self.url(LOCK_OBJECT)}: no lock"


def open_backend(root: str | Path | StorageBackend,
                 storage_options: dict[str, Any] | None = None) -> StorageBackend:
    """The backend of a store root: an fsspec URL, else a local folder (``file://`` too)."""
    if isinstance(root, StorageBackend):
        return root
    if is_url(str(root)) and not isinstance(root, Path):
        return FsspecBackend(str(root), storage_options)
    return LocalBackend(root)
