"""The files of a real dataset, checked and hashed once: image headers, whole-file structure, sha256.

The real loaders (:mod:`apr_small.data.real`) call :func:`scan_files` on every image they will
read when the dataset is built, so that a file that is not an image, a truncated PNG or a
depth map of the wrong type is refused then, naming the file, and never in the middle of an
epoch. The same pass gives each file's sha256, which names the dataset's content in a run's
description (``files_sha256``: an edited image is another run) and finds a test image that is
a byte copy of a training one (:func:`apr_small.data.splits.warn_repeats`).

Reading every byte of a dataset is the cost, so a file's result is cached under
``home_dir()/file_digests/`` by its path, size and modification time (nanoseconds): an
unchanged file is hashed once, a file whose size or time changed is read again.

What is checked (our choices, without decoding the pixels):

* PNG: the signature, then every chunk: its length inside the file, its CRC, IHDR first and
  IEND last (a file cut short has no IEND). IHDR gives the size, the bit depth and the
  channels (grey 1, grey + alpha 2, RGB and palette 3, RGBA 4);
* JPEG: the start-of-image marker, the segments up to a start-of-frame (size, bits,
  channels), and the end-of-image marker at the end of the file (trailing zero bytes allowed).

Anything else is "not a PNG or JPEG image".
"""

from __future__ import annotations

import hashlib
import json
import struct
import zlib
from dataclasses import asdict, dataclass
from pathlib import Path

__all__ = ["FileInfo", "scan_file", "scan_files", "files_digest"]

_PNG = b"\x89PNG\r\n\x1a\n"
_PNG_CHANNELS = {0: 1, 2: 3, 3: 3, 4: 2, 6: 4}
_CACHE_VERSION = 1


@dataclass(frozen=True)
class FileInfo:
    """What :func:`scan_file` found: the file's ``sha256`` (hex) and ``size``; for an image its
    ``kind`` (``"png"`` or ``"jpeg"``), ``height``, ``width``, ``channels`` and ``bits`` per sample;
    ``problem``: why it is not a usable image (``None`` when it is one)."""

    sha256: str
    size: int
    kind: str | None = None
    height: int | None = None
    width: int | None = None
    channels: int | None = None
    bits: int | None = None
    problem: str | None = None


def _png(data: bytes) -> dict:
    pos, first, header = len(_PNG), True, None
    while True:
        if pos + 8 > len(data):
            return dict(header or {}, problem="it is truncated: the file ends before its IEND chunk")
        length, ctype = struct.unpack(">I4s", data[pos:pos + 8])
        end = pos + 8 + length + 4
        if end > len(data):
            return dict(header or {}, problem=f"it is truncated: chunk {ctype.decode('latin-1')!r} at byte {pos} "
                                              f"runs past the end of the file ({len(data)} bytes)")
        body = data[pos + 8:pos + 8 + length]
        if zlib.crc32(ctype + body) != struct.unpack(">I", data[end - 4:end])[0]:
            return dict(header or {}, problem=f"chunk {ctype.decode('latin-1')!r} at byte {pos} fails its CRC "
                                              "(the bytes are corrupt)")
        if first:
            if ctype != b"IHDR" or length != 13:
                return {"problem": "its first chunk is not IHDR"}
            w, h, bits, colour = struct.unpack(">IIBB", body[:10])
            if colour not in _PNG_CHANNELS:
                return {"problem": f"IHDR has an invalid colour type {colour}"}
            header = {"height": h, "width": w, "bits": bits, "channels": _PNG_CHANNELS[colour]}
            first = False
        if ctype == b"IEND":
            return header
        pos = end


_SOF = {0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF}


def _jpeg(data: bytes) -> dict:
    pos, header = 2, None
    while header is None:
        if pos + 4 > len(data) or data[pos] != 0xFF:
            return {"problem": "it is truncated or corrupt: no start-of-frame marker before the image data"}
        marker = data[pos + 1]
        if marker == 0xFF:  # fill byte
            pos += 1
            continue
        if marker in (0x01, *range(0xD0, 0xD8)):  # markers without a length
            pos += 2
            continue
        length = struct.unpack(">H", data[pos + 2:pos + 4])[0]
        if marker in _SOF:
            if pos + 10 > len(data):
                return {"problem": "it is truncated inside its start-of-frame segment"}
            bits, h, w, channels = struct.unpack(">BHHB", data[pos + 4:pos + 10])
            header = {"height": h, "width": w, "bits": bits, "channels": channels}
        elif marker in (0xDA, 0xD9):  # image data or the end before any frame header
            return {"problem": "it has no start-of-frame segment"}
        pos += 2 + length
    if not data.rstrip(b"\x00").endswith(b"\xff\xd9"):
        return dict(header, problem="it is truncated: the file does not end with the JPEG end-of-image marker")
    return header


def scan_file(path: str | Path) -> FileInfo:
    """Read ``path`` once: its sha256 and, for a PNG or JPEG, its header and whole-file structure
    (see the module's rules). Not cached (:func:`scan_files` caches)."""
    data = Path(path).read_bytes()
    digest = hashlib.sha256(data).hexdigest()
    if data.startswith(_PNG):
        kind, found = "png", _png(data)
    elif data.startswith(b"\xff\xd8"):
        kind, found = "jpeg", _jpeg(data)
    else:
        kind, found = None, {"problem": "it is not a PNG or JPEG image" + (" (the file is empty)" if not data else "")}
    return FileInfo(sha256=digest, size=len(data), kind=kind, **found)


def _cache_path(folder: Path) -> Path:
    from ..config import home_dir

    key = hashlib.sha256(str(folder).encode()).hexdigest()[:16]
    return home_dir() / "file_digests" / f"{key}.json"


def _read_cache(path: Path, folder: Path) -> dict:
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError):
        return {}
    if not isinstance(data, dict) or data.get("version") != _CACHE_VERSION or data.get("folder") != str(folder):
        return {}
    files = data.get("files")
    return files if isinstance(files, dict) else {}


def scan_files(folder: str | Path, paths: list[Path]) -> list[FileInfo]:
    """:func:`scan_file` of each of ``paths`` (files under ``folder``), in order, cached by
    (path, size, mtime) in ``home_dir()/file_digests/`` per ``folder``: an unchanged file is
    not read again. A missing file raises ``FileNotFoundError``."""
    from ..io import atomic_write_text, file_lock

    folder = Path(folder).resolve()
    cache_file = _cache_path(folder)
    cached = _read_cache(cache_file, folder)
    out, new = [], {}
    for path in paths:
        path = Path(path)
        st = path.stat()
        rel = str(path.resolve().relative_to(folder)) if path.resolve().is_relative_to(folder) else str(path.resolve())
        entry = cached.get(rel)
        if isinstance(entry, list) and len(entry) == 3 and entry[:2] == [st.st_size, st.st_mtime_ns]:
            try:
                out.append(FileInfo(**entry[2]))
                continue
            except TypeError:
                pass
        info = scan_file(path)
        out.append(info)
        new[rel] = [st.st_size, st.st_mtime_ns, asdict(info)]
    if new:
        cache_file.parent.mkdir(parents=True, exist_ok=True)
        with file_lock(cache_file.with_name(cache_file.name + ".lock")):
            files = _read_cache(cache_file, folder)  # another process may have added entries
            files.update(new)
            atomic_write_text(cache_file, json.dumps({"version": _CACHE_VERSION, "folder": str(folder),
                                                      "files": files}, sort_keys=True))
    return out


def files_digest(folder: str | Path, paths: list[Path], infos: list[FileInfo]) -> str:
    """16 hex digits of sha256 over each file's path relative to ``folder`` and its content sha256:
    the identity of what a dataset reads."""
    folder = Path(folder)
    h = hashlib.sha256()
    for path, info in zip(paths, infos):
        rel = Path(path).relative_to(folder).as_posix() if Path(path).is_relative_to(folder) else str(path)
        h.update(f"{rel}\0{info.sha256}\n".encode())
    return h.hexdigest()[:16]
