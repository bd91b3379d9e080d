"""``.npz`` archives read without ``numpy.load``, which would try to unpickle a file that is not a
zip: a damaged, truncated or pickled archive is an ``IcilError`` naming the file and the field."""

from __future__ import annotations

import math
import zipfile
from collections.abc import Sequence
from pathlib import Path
from typing import NoReturn

import numpy as np

from icil.errors import IcilError, one_line

_NPZ_MAGIC = b"PK\x03\x04"  # what numpy.load takes as an .npz (zip) archive
_NPY_HEADERS = {(1, 0): np.lib.format.read_array_header_1_0, (2, 0): np.lib.format.read_array_header_2_0}


def read_npz(file: Path, names: Sequence[str]) -> dict[str, np.ndarray]:
    """The arrays ``names`` of an ``.npz`` archive, read without numpy.load (which would try to
    unpickle a file that is not a zip): an empty, text, pickled, truncated or corrupted file is an
    IcilError naming the file and the field."""
    try:
        with file.open("rb") as stream:
            head = stream.read(len(_NPZ_MAGIC))
    except OSError as error:
        raise IcilError(f"{file}: cannot read the file ({one_line(error.strerror)})") from None
    if not head:
        _damaged(file, "the file is empty, 0 bytes")
    if head != _NPZ_MAGIC:
        kind = "a single .npy array" if head == b"\x93NUM" else "not a zip archive"
        _damaged(file, f"{kind}: it starts with {head!r}")
    try:
        with zipfile.ZipFile(file) as archive:
            members = {info.filename: info for info in archive.infolist()}
            arrays = {}
            for name in names:
                if f"{name}.npy" not in members:
                    raise IcilError(f"{file}: field '{name}' is missing")
                arrays[name] = _read_member(archive, members[f"{name}.npy"], file, name)
            return arrays
    except IcilError:
        raise
    except Exception as error:  # zipfile, zlib and numpy.lib.format raise many types for damaged bytes
        _damaged(file, f"{type(error).__name__}: {one_line(error)}")


def _read_member(archive: zipfile.ZipFile, info: zipfile.ZipInfo, file: Path, name: str) -> np.ndarray:
    with archive.open(info) as member:
        version = np.lib.format.read_magic(member)
        if version not in _NPY_HEADERS:
            _damaged(file, f"field '{name}' is a .npy of unsupported version {version}")
        shape, fortran_order, dtype = _NPY_HEADERS[version](member)
        if dtype.hasobject:
            _damaged(file, f"field '{name}' holds Python objects (pickled data, which icil never loads)")
        expected = math.prod(shape) * dtype.itemsize
        available = info.file_size - member.tell()
        if expected != available:
            _damaged(file, f"field '{name}' declares shape {shape} of {dtype} but holds {available} bytes")
        data = member.read(available)  # reading to the end checks the archive's CRC
    return np.frombuffer(data, dtype=dtype).reshape(shape, order="F" if fortran_order else "C")


def _damaged(file: Path, reason: str) -> NoReturn:
    raise IcilError(f"{file}: not a readable .npz archive ({reason}); re-create it with 'icil collect'")
