"""A tar.gz whose bytes depend only on its members' names and contents.

Members are written in sorted order, each directory once before its contents, with a fixed mtime (0), owner
(uid = gid = 0, no user or group name) and mode (0644 files, 0755 directories); the gzip header carries mtime 0
and no file name. Two calls with the same members give the same bytes, on any machine, at any time.
"""

from __future__ import annotations

import gzip
import io
import os
import tarfile
from collections.abc import Mapping
from pathlib import PurePosixPath

from towkite.artifacts import write_bytes_atomic

__all__ = ["FILE_MODE", "DIR_MODE", "targz_bytes", "write_targz", "read_targz"]

#: Permissions of every file and every directory in the archive.
FILE_MODE, DIR_MODE = 0o644, 0o755
#: gzip level (the bytes depend on it, so it is fixed).
_GZIP_LEVEL = 9


def _check_name(name: str) -> str:
    path = PurePosixPath(name)
    if path.is_absolute() or ".." in path.parts or not path.parts or str(path) != name:
        raise ValueError(f"archive member {name!r} must be a relative POSIX path without '..' or '.' parts "
                         "(e.g. 'bundle/src/ekf.c')")
    return name


def _info(name: str, size: int, directory: bool) -> tarfile.TarInfo:
    info = tarfile.TarInfo(name)
    info.size = 0 if directory else size
    info.type = tarfile.DIRTYPE if directory else tarfile.REGTYPE
    info.mode = DIR_MODE if directory else FILE_MODE
    info.mtime = 0
    info.uid = info.gid = 0
    info.uname = info.gname = ""
    return info


def targz_bytes(members: Mapping[str, bytes]) -> bytes:
    """The archive of ``members`` (relative POSIX path → content), deterministic byte for byte.

    Parameters
    ----------
    members : mapping
        File path inside the archive → its bytes. Directories are added for every parent path.

    Returns
    -------
    bytes
        The gzip-compressed POSIX (ustar) tar archive.
    """
    names = {_check_name(n) for n in members}
    dirs = {str(p) for n in names for p in PurePosixPath(n).parents if str(p) != "."}
    clash = sorted(names & dirs)
    if clash:
        raise ValueError(f"archive members {clash} are both a file and a directory; rename one")
    raw = io.BytesIO()
    with tarfile.open(fileobj=raw, mode="w", format=tarfile.USTAR_FORMAT) as tar:
        for name in sorted(names | dirs):
            if name in dirs:
                tar.addfile(_info(name, 0, True))
            else:
                data = bytes(members[name])
                tar.addfile(_info(name, len(data), False), io.BytesIO(data))
    out = io.BytesIO()
    with gzip.GzipFile(filename="", mode="wb", fileobj=out, compresslevel=_GZIP_LEVEL, mtime=0) as gz:
        gz.write(raw.getvalue())
    return out.getvalue()


def write_targz(members: Mapping[str, bytes], path: str | os.PathLike) -> None:
    """Write :func:`targz_bytes` of ``members`` to ``path`` atomically."""
    write_bytes_atomic(targz_bytes(members), path)


def read_targz(path: str | os.PathLike) -> dict[str, bytes]:
    """The regular files of a tar.gz: path inside the archive → content (directories left out)."""
    with tarfile.open(path, mode="r:gz") as tar:
        return {m.name: tar.extractfile(m).read() for m in tar.getmembers() if m.isfile()}
