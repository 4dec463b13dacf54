"""The on-disk format of a fitted estimator: one directory, written atomically.

A model directory holds:

- ``model.json``: format name and version, estimator kind, hyper-parameters, architecture,
  learned scalar attributes, training history, package versions, the caller's ``metadata``, and
  an index of the arrays (name, dtype, shape, byte offset) with the size and SHA-256 of
  ``weights.bin``;
- ``weights.bin``: the arrays' raw little-endian bytes, back to back. Unlike ``.npz`` (a zip
  that stamps the current time) the bytes depend only on the model.

The directory is first written under a temporary name beside the target and then renamed, so a
crash never leaves a half-written model under the target name.
"""

from __future__ import annotations

import hashlib
import json
import os
import platform
import shutil
import tempfile
from importlib import metadata as importlib_metadata
from pathlib import Path
from typing import Any

import numpy as np

from moe.errors import ModelFileError

FORMAT = "trajmoe.moe"
FORMAT_VERSION = 1
DOCUMENT = "model.json"
WEIGHTS = "weights.bin"


def package_versions() -> dict[str, str]:
    """Versions of Python and the packages that shape a trained model."""
    # its own, not optimal_control.files.package_versions: moe imports no other trajmoe package
    versions = {"python": platform.python_version()}
    for dist in ("numpy", "torch", "scikit-learn", "trajmoe"):
        try:
            versions[dist] = importlib_metadata.version(dist)
        except importlib_metadata.PackageNotFoundError:
            versions[dist] = "not installed"
    return versions


def write_model(
    directory: str | os.PathLike,
    document: dict[str, Any],
    arrays: dict[str, np.ndarray],
    *,
    overwrite: bool,
) -> Path:
    """Write ``document`` (JSON-serialisable) and ``arrays`` as a model directory.

    Args:
        directory: Target directory.
        document: Everything but the arrays; format fields and the array index are added.
        arrays: Named arrays to store in ``weights.bin``.
        overwrite: Replace an existing model directory at ``directory``.

    Returns:
        The target path.

    Raises:
        ModelFileError: ``directory`` exists and ``overwrite`` is false, or it exists and is not
            a model directory (it is never deleted then).
    """
    target = Path(directory)
    if target.exists():
        if not overwrite:
            raise ModelFileError(
                f"{target} already exists; pass overwrite=True to replace it or choose another path"
            )
        if not (target / DOCUMENT).is_file():
            raise ModelFileError(
                f"{target} exists and is not a saved model (no {DOCUMENT}); refusing to replace it"
            )
    target.parent.mkdir(parents=True, exist_ok=True)
    index, blob = [], bytearray()
    for name, array in arrays.items():
        data = np.ascontiguousarray(array)
        data = data.astype(data.dtype.newbyteorder("<"), copy=False)
        index.append(
            {"name": name, "dtype": data.dtype.str, "shape": list(data.shape), "offset": len(blob)}
        )
        blob += data.tobytes()
    full = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        **document,
        "weights": {
            "file": WEIGHTS,
            "bytes": len(blob),
            "sha256": hashlib.sha256(blob).hexdigest(),
            "arrays": index,
        },
    }
    # the whole directory renamed at once; its own code, as moe imports no other trajmoe package
    tmp = Path(tempfile.mkdtemp(prefix=f".{target.name}.", suffix=".tmp", dir=target.parent))
    try:
        _write_synced(tmp / WEIGHTS, bytes(blob))
        _write_synced(tmp / DOCUMENT, (json.dumps(full, indent=1) + "\n").encode())
        if target.exists():
            old = target.with_name(f".{target.name}.old")
            shutil.rmtree(old, ignore_errors=True)
            os.rename(target, old)
            os.rename(tmp, target)
            shutil.rmtree(old)
        else:
            os.rename(tmp, target)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return target


def _write_synced(path: Path, data: bytes) -> None:
    with open(path, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())


def read_document(directory: str | os.PathLike) -> dict[str, Any]:
    """Read and check ``model.json`` of a model directory (not the weights).

    Raises:
        ModelFileError: Missing, not valid JSON, another format or another format version.
    """
    doc_path = Path(directory) / DOCUMENT
    if not doc_path.is_file():
        raise ModelFileError(f"no saved model at {directory}: {doc_path} does not exist")
    try:
        document = json.loads(doc_path.read_text())
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ModelFileError(f"{doc_path} is corrupted (not valid JSON: {exc})") from None
    if not isinstance(document, dict) or document.get("format") != FORMAT:
        raise ModelFileError(f"{doc_path} is not a {FORMAT} model file")
    version = document.get("format_version")
    if version != FORMAT_VERSION:
        raise ModelFileError(
            f"{doc_path} has format version {version!r}; this moe package reads version "
            f"{FORMAT_VERSION}. Re-train, or load it with the trajmoe version that wrote it"
        )
    return document


def read_model(directory: str | os.PathLike) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
    """Read and verify a model directory written by :func:`write_model`.

    Returns:
        The JSON document and the arrays by name.

    Raises:
        ModelFileError: As :func:`read_document`, or a missing weights file, or one whose size
            or checksum does not match the document.
    """
    root = Path(directory)
    doc_path = root / DOCUMENT
    document = read_document(root)
    try:
        spec = document["weights"]
        expected_bytes, expected_sha, index = spec["bytes"], spec["sha256"], spec["arrays"]
    except (KeyError, TypeError):
        raise ModelFileError(f"{doc_path} is corrupted (incomplete 'weights' entry)") from None
    weights_path = root / WEIGHTS
    if not weights_path.is_file():
        raise ModelFileError(f"{weights_path} is missing; the model directory is incomplete")
    blob = weights_path.read_bytes()
    if len(blob) != expected_bytes:
        raise ModelFileError(
            f"{weights_path} is truncated or altered: {len(blob)} bytes, "
            f"{DOCUMENT} expects {expected_bytes}"
        )
    if hashlib.sha256(blob).hexdigest() != expected_sha:
        raise ModelFileError(
            f"{weights_path} is corrupted: its SHA-256 does not match the one in {DOCUMENT}"
        )
    try:
        arrays = {}
        for entry in index:
            dtype = np.dtype(entry["dtype"])
            count = int(np.prod(entry["shape"], dtype=np.int64))
            flat = np.frombuffer(blob, dtype=dtype, count=count, offset=entry["offset"])
            arrays[entry["name"]] = flat.reshape(entry["shape"]).copy()
    except (KeyError, TypeError, ValueError) as exc:
        raise ModelFileError(f"{doc_path} has an invalid array index ({exc})") from None
    return document, arrays
