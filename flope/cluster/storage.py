"""Where a cluster render writes: a local folder or an fsspec URI (``s3://``, ``gs://``,
``file://``, ``memory://``, any protocol fsspec knows and has its package for).

A URI is validated before anything runs (:func:`parse_output`: a one-line error for an unknown
protocol or a missing package). Files go up one at a time, each whole or not at all: a plain
PUT on an object store, a temporary name renamed into place on a file system (``file://``).
A view's part file goes up after its images, so a part on the store means its view is there.
"""

from __future__ import annotations

import posixpath
import uuid
from dataclasses import dataclass
from pathlib import Path

from .._optional import require
from ..errors import FlopeError, FormatError

PARTS = "synth/000000/.parts"


def is_uri(out: str | Path) -> bool:
    """Whether ``out`` names a URI (``protocol://...``) rather than a local path."""
    return isinstance(out, str) and "://" in out


@dataclass
class RemoteOutput:
    """A dataset folder on an fsspec file system: ``uri`` as given, ``fs`` and ``base`` (its path there)."""

    uri: str
    protocol: str
    base: str

    @property
    def fs(self):
        fsspec = require("fsspec", "ray")
        return fsspec.filesystem(self.protocol)

    def path(self, rel: str) -> str:
        return posixpath.join(self.base, rel)

    def sizes(self) -> dict[str, int]:
        """``{path relative to the dataset: size in bytes}`` of every file under it."""
        fs = self.fs
        if not fs.exists(self.base):
            return {}
        found = fs.find(self.base, detail=True)
        strip = fs._strip_protocol(self.base).rstrip("/") + "/"
        out = {}
        for p, info in found.items():
            p = fs._strip_protocol(p)
            if info.get("type", "file") == "file" and p.startswith(strip):
                out[p[len(strip):]] = int(info.get("size") or 0)
        return out

    def upload(self, local: Path, rel: str) -> None:
        """Put the local file ``local`` at ``rel``: whole or not at all."""
        fs = self.fs
        dest = self.path(rel)
        if self.protocol in ("file", "local"):
            parent = posixpath.dirname(dest)
            fs.makedirs(parent, exist_ok=True)
            tmp = posixpath.join(parent, f".{posixpath.basename(dest)}.{uuid.uuid4().hex[:8]}.up")
            try:
                fs.put_file(str(local), tmp)
                fs.mv(tmp, dest)
            finally:
                if fs.exists(tmp):
                    fs.rm(tmp)
        else:
            fs.put_file(str(local), dest)

    def download(self, rel: str, local: Path) -> None:
        local.parent.mkdir(parents=True, exist_ok=True)
        self.fs.get_file(self.path(rel), str(local))


def parse_output(out: str | Path) -> Path | RemoteOutput:
    """A local :class:`Path`, or a :class:`RemoteOutput` for a URI whose protocol fsspec knows and
    whose package is installed; else a one-line :class:`FlopeError` naming the URI."""
    if not is_uri(out):
        return Path(out)
    fsspec = require("fsspec", "ray")
    from fsspec.core import split_protocol

    protocol, path = split_protocol(out)
    if not protocol or not path or not path.strip("/"):
        raise FormatError(out, "<uri>", "expected protocol://bucket/folder with a folder after the protocol")
    try:
        cls = fsspec.get_filesystem_class(protocol)
    except ValueError:
        raise FlopeError(f"{out}: unknown storage protocol {protocol!r} (not one fsspec knows, such as s3, gs, "
                         "az, file or memory)") from None
    except ImportError as e:
        raise FlopeError(f"{out}: the {protocol}:// protocol needs a package that is not installed "
                         f"({' '.join(str(e).split())})") from None
    base = cls._strip_protocol(out)
    if protocol in ("file", "local"):
        base = str(Path(base).resolve())
    return RemoteOutput(out, protocol, base.rstrip("/"))
