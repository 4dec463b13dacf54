"""Dataset storage: Parquet shards + ``manifest.json``; atomic writes; verified loads.

A dataset directory holds

- ``shard-XXXXX.parquet``: one row per sample (consecutive stable indices): ``index``, ``p``
  (the parameters, i.e. the initial state), ``z`` (the trajectory vector, paper layout; NaN when
  no solve converged), ``cost``, ``tf``, ``goal``, ``label`` (the system's expert label; -1 when
  failed; on load recomputed from ``z`` with the system's current ``expert_labels``, so a dataset
  made before a system redefined its classes trains on the new ones; other labelings are computed
  from ``z`` by ``System.labels``; datasets of older versions also hold ``direction``, ``cusp``),
  ``status``, ``converged``, where the best solution came from
  (``start``: the cold start index or -1; ``source_phase``: 0 cold, then the phase (manifest
  ``phases``) whose warm solve found it; ``source_neighbour``: the sample whose solution it was
  warm-started from, or -1), warm re-solve counts and, for every cold
  start, its IPOPT status, iterations and cost. Deterministic: same seed, same bytes.
- ``timing-XXXXX.parquet``: per sample the wall time of every cold start and of its warm
  re-solves (kept apart so that the shards above are byte-identical across runs).
- ``manifest.json``: system name and spec, OCP settings and their hash, versions, seed, split,
  counts, per-file sha256, wall time. Written last: a directory with a manifest is complete.
"""

from __future__ import annotations

import hashlib
import json
import os
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from optimal_control.errors import TrajmoeError
from optimal_control.files import atomic_write_bytes, atomic_write_json  # noqa: F401 (old path)

FORMAT = "trajmoe-dataset"
FORMAT_VERSION = 1
MANIFEST = "manifest.json"


class DatasetError(TrajmoeError):
    """A dataset directory is missing, incomplete, corrupted or does not match its system."""


def sha256_file(path: str) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


# -- numpy dict <-> Parquet ---------------------------------------------------------------------
def arrays_to_parquet_bytes(cols: dict[str, np.ndarray]) -> bytes:
    """1-D columns as they are, 2-D columns as fixed-size lists; object arrays as strings."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    fields = {}
    for name, a in cols.items():
        a = np.asarray(a)
        if a.ndim == 1:
            fields[name] = pa.array(a.tolist() if a.dtype == object else a,
                                    type=pa.string() if a.dtype == object else None)
        elif a.ndim == 2:
            width = a.shape[1]
            if a.dtype == object:
                flat = pa.array([str(v) for v in a.ravel()], type=pa.string())
            else:
                flat = pa.array(np.ascontiguousarray(a).ravel())
            fields[name] = pa.FixedSizeListArray.from_arrays(flat, width)
        else:
            raise ValueError(f"column {name!r} has {a.ndim} dimensions")
    table = pa.table(fields)
    sink = pa.BufferOutputStream()
    pq.write_table(table, sink, compression="zstd", write_statistics=False)
    return sink.getvalue().to_pybytes()


def parquet_to_arrays(path: str, columns: list[str] | None = None) -> dict[str, np.ndarray]:
    import pyarrow as pa
    import pyarrow.parquet as pq

    table = pq.read_table(path, columns=columns)
    out = {}
    for name in table.column_names:
        col = table.column(name).combine_chunks()
        if pa.types.is_fixed_size_list(col.type):
            width = col.type.list_size
            flat = col.flatten()
            if pa.types.is_string(flat.type):
                vals = np.array(flat.to_pylist(), dtype=object)
            else:
                vals = flat.to_numpy(zero_copy_only=False)
            out[name] = vals.reshape(len(col), width)
        elif pa.types.is_string(col.type):
            out[name] = np.array(col.to_pylist(), dtype=object)
        else:
            out[name] = col.to_numpy(zero_copy_only=False)
    return out


def write_arrays(path: str, cols: dict[str, np.ndarray]) -> str:
    """Write a shard atomically; returns its sha256."""
    data = arrays_to_parquet_bytes(cols)
    atomic_write_bytes(path, data)
    return hashlib.sha256(data).hexdigest()


# -- the loaded dataset -----------------------------------------------------------------------
@dataclass
class Dataset:
    """A loaded dataset. ``P`` (n, d) parameters, ``Z`` (n, m) trajectory vectors (NaN rows where
    nothing converged), ``converged`` (n,) mask, ``meta`` a dict of per-sample arrays (``index``,
    ``cost``, ``tf``, ``goal``, ``label``, ``status``, ``start``,
    ``source_phase``, ``source_neighbour``, ``n_warm``, ``warm_failed``, ``start_status``
    (n, n_starts), ``start_iterations``, ``start_cost``, ``start_time``, ``warm_time``), the
    ``system``, the ``manifest`` dict and ``manifest_hash`` (identifies the content).
    ``relabelled``: how many stored labels differ from the system's current ``expert_labels``
    (``meta["label"]`` holds the current ones)."""

    directory: str
    P: np.ndarray
    Z: np.ndarray
    converged: np.ndarray
    meta: dict[str, np.ndarray]
    system: Any
    manifest: dict
    manifest_hash: str
    relabelled: int = 0
    _extra: dict = field(default_factory=dict, repr=False)

    def __len__(self) -> int:
        return len(self.P)

    def __getattr__(self, name):  # meta columns as attributes: ds.cost, ds.label, ...
        meta = self.__dict__.get("meta")
        if meta is not None and name in meta:
            return meta[name]
        raise AttributeError(name)

    @property
    def cost(self) -> np.ndarray:
        return self.meta["cost"]

    @property
    def labels(self) -> np.ndarray:
        return self.meta["label"]

    def training_arrays(self) -> tuple[np.ndarray, np.ndarray]:
        """(P, Z) of the converged samples only (failed solves are never used for training)."""
        return self.P[self.converged], self.Z[self.converged]

    def info(self) -> dict:
        return summarize(self)


def content_hash(manifest: dict) -> str:
    """Hash of what defines a dataset's content (not its wall time or host)."""
    key = {k: manifest.get(k) for k in ("system", "settings_hash", "split", "n", "seed",
                                         "generator")}
    key["shards"] = [s["sha256"] for s in manifest.get("shards", [])]
    return hashlib.sha256(json.dumps(key, sort_keys=True).encode()).hexdigest()[:16]


PARTS = {"ocp": "OCP settings", "dynamics": "planning model", "mjcf": "MJCF model"}


def changed_parts(recorded: dict, system) -> list[str]:
    """What of ``system`` differs from the one ``recorded`` (a manifest or run.json) was made
    with: names from ``PARTS``. Records written before the parts were stored know only the OCP
    settings (their ``settings_hash``); only those are compared."""
    now = system.settings_parts()
    parts = recorded.get("settings_parts")
    if not isinstance(parts, dict):
        return [] if recorded.get("settings_hash") == now["ocp"] else [PARTS["ocp"]]
    return [PARTS.get(k, k) for k in sorted(parts) if parts[k] != now.get(k)]


def check_same_system(what: str, recorded: dict, system) -> None:
    """One-line DatasetError naming what changed when ``system`` is not the recorded one."""
    changed = changed_parts(recorded, system)
    if changed:
        noun = "settings" if PARTS["ocp"] in changed else "dynamics"
        raise DatasetError(f"{what} was generated with other {noun} of system {system.name!r} "
                           f"({', '.join(changed)} changed); regenerate it or use --out "
                           "elsewhere")


def read_manifest(directory: str) -> dict:
    path = os.path.join(directory, MANIFEST)
    if os.path.isfile(directory):
        raise DatasetError(f"{directory!r} is a file, not a dataset directory")
    if not os.path.isdir(directory):
        raise DatasetError(f"dataset directory {directory!r} does not exist")
    if os.path.exists(os.path.join(directory, "model.json")):
        raise DatasetError(f"{directory!r} is a model directory (model.json), not a dataset; "
                           "pass it as --model")
    if not os.path.exists(path):
        work = os.path.join(directory, ".work")
        hint = (" (generation is unfinished: rerun the same `trajmoe generate` command to resume)"
                if os.path.isdir(work) else "")
        raise DatasetError(f"{directory!r} is not a complete trajmoe dataset: no {MANIFEST}{hint}")
    try:
        with open(path, encoding="utf-8") as fh:
            manifest = json.load(fh)
    except (OSError, ValueError) as exc:
        raise DatasetError(f"{path}: unreadable manifest ({exc})") from None
    if not isinstance(manifest, dict) or manifest.get("format") != FORMAT:
        raise DatasetError(f"{path}: not a trajmoe dataset manifest")
    shards = manifest.get("shards")
    for key in ("system", "split", "n", "seed", "settings_hash", "shards"):
        if key not in manifest:
            raise DatasetError(f"{path}: corrupted manifest (no {key!r}); delete the directory "
                               "and rerun `trajmoe generate`")
    if not isinstance(shards, list) or not all(
            isinstance(s, dict) and {"file", "sha256", "rows"} <= set(s) for s in shards):
        raise DatasetError(f"{path}: corrupted manifest (bad 'shards'); delete the directory "
                           "and rerun `trajmoe generate`")
    if manifest.get("format_version", 0) > FORMAT_VERSION:
        raise DatasetError(f"{path}: format version {manifest.get('format_version')} is newer "
                           f"than this trajmoe understands ({FORMAT_VERSION}); upgrade trajmoe")
    return manifest


def load_dataset(directory: str, *, verify: bool = True, system=None) -> Dataset:
    """Load a dataset directory; checksums (and the system's OCP settings hash) verified.

    ``system``: a System to use instead of resolving ``manifest['system_spec']`` through the
    registry. The system must be the one the dataset was made with (``check_same_system``).
    """
    directory = os.fspath(directory)
    manifest = read_manifest(directory)
    if system is None:
        from optimal_control.registry import get_system

        try:
            system = get_system(manifest.get("system_spec", manifest["system"]))
        except TrajmoeError as exc:
            raise DatasetError(f"dataset {directory!r} needs system "
                               f"{manifest['system']!r}: {exc}") from None
    check_same_system(f"dataset {directory!r}", manifest, system)
    parts: dict[str, list] = {}
    expected_first = 0
    for entry in manifest["shards"]:
        for key in ("file", "timing_file"):
            fname = entry[key]
            path = os.path.join(directory, fname)
            if not os.path.exists(path):
                raise DatasetError(f"dataset {directory!r}: shard {fname} is missing")
            if verify:
                digest = sha256_file(path)
                want = entry["sha256" if key == "file" else "timing_sha256"]
                if digest != want:
                    raise DatasetError(
                        f"dataset {directory!r}: shard {fname} is corrupted (sha256 {digest[:12]}"
                        f"… != manifest {want[:12]}…); regenerate it (delete the directory and "
                        f"rerun `trajmoe generate`)"
                    )
            try:
                cols = parquet_to_arrays(path)
            except Exception as exc:
                raise DatasetError(f"dataset {directory!r}: shard {fname} is unreadable "
                                   f"({type(exc).__name__}: {exc})") from None
            rows = len(cols["index"])
            if rows != entry["rows"] or (rows and int(cols["index"][0]) != expected_first) or (
                rows and not np.array_equal(cols["index"],
                                            np.arange(expected_first, expected_first + rows))
            ):
                raise DatasetError(f"dataset {directory!r}: shard {fname} does not hold rows "
                                   f"{expected_first}..{expected_first + entry['rows'] - 1}")
            for name, a in cols.items():
                if key == "timing_file" and name == "index":
                    continue
                parts.setdefault(name, []).append(a)
        expected_first += entry["rows"]
    if expected_first != manifest["n"]:
        raise DatasetError(f"dataset {directory!r}: shards hold {expected_first} rows, the "
                           f"manifest says {manifest['n']}")
    cols = {k: np.concatenate(v) for k, v in parts.items()}
    P = cols.pop("p").astype(float)
    Z = cols.pop("z").astype(float)
    converged = cols["converged"].astype(bool)
    if P.shape[1] != system.nx or Z.shape[1] != system.trajectory_dim:
        raise DatasetError(f"dataset {directory!r}: array widths ({P.shape[1]}, {Z.shape[1]}) do "
                           f"not match system {system.name!r} ({system.nx}, "
                           f"{system.trajectory_dim})")
    labels = np.full(len(P), -1, dtype=np.int64)
    if converged.any():
        labels[converged] = system.classes(Z[converged])
    relabelled = int((labels != cols["label"]).sum())
    cols["label"] = labels
    return Dataset(directory, P, Z, converged, cols, system, manifest, content_hash(manifest),
                   relabelled)


def summarize(ds: Dataset) -> dict:
    """Counts, failures by status, class shares, tf statistics, wall time."""
    m = ds.manifest
    conv = ds.converged
    status = ds.meta["status"]
    failures: dict[str, int] = {}
    for s in status[~conv]:
        failures[str(s)] = failures.get(str(s), 0) + 1
    labels = ds.meta["label"][conv]
    n_classes = max(int(ds.system.n_experts), int(labels.max()) + 1 if len(labels) else 0)
    counts = np.bincount(labels, minlength=n_classes) if len(labels) else np.zeros(n_classes)
    tf = ds.meta["tf"][conv]
    starts = ds.meta["start_status"]
    tried = (starts != "not_tried").any(axis=1) if starts.size else np.zeros(len(ds), bool)
    n_start_ok = (starts == "Solve_Succeeded").sum(axis=1)[conv & tried]
    phases = m.get("phases", [])
    src = ds.meta["source_phase"][conv]
    from_sweep = int(sum(int((src == p).sum()) for p, kind in enumerate(phases)
                         if kind == "sweep"))
    from_fill = int(sum(int((src == p).sum()) for p, kind in enumerate(phases) if kind == "fill"))
    recheck = m.get("recheck")
    if recheck is not None:
        recheck = {**recheck, "classes": m["generator"].get("recheck", []),
                   "best_from_recheck": int((src == recheck["phase"]).sum())}
    return {
        "directory": ds.directory,
        "system": m["system"],
        "split": m["split"],
        "seed": m["seed"],
        "samples": int(len(ds)),
        "converged": int(conv.sum()),
        "converged_fraction": float(conv.mean()) if len(ds) else 0.0,
        "failures_by_status": failures,
        "class_counts": [int(c) for c in counts],
        "class_shares": [float(c / max(1, conv.sum())) for c in counts],
        "relabelled": ds.relabelled,
        "tf_mean": float(tf.mean()) if len(tf) else float("nan"),
        "tf_std": float(tf.std()) if len(tf) else float("nan"),
        "tf_min": float(tf.min()) if len(tf) else float("nan"),
        "tf_max": float(tf.max()) if len(tf) else float("nan"),
        "cost_mean": float(ds.meta["cost"][conv].mean()) if conv.any() else float("nan"),
        "best_from_sweep": from_sweep,
        "best_from_fill": from_fill,
        "cold_samples": m.get("counts", {}).get("cold_samples"),
        "cold_solves": m.get("counts", {}).get("cold_solves"),
        "warm_solves": m.get("counts", {}).get("warm_solves"),
        "nan_warnings": m.get("counts", {}).get("nan_warnings"),
        # None in manifests made before Inf warnings were counted
        "inf_warnings": m.get("counts", {}).get("inf_warnings"),
        "per_class": m.get("generator", {}).get("per_class"),
        "samples_with_one_best_start": int(_n_single_best(
            ds.meta["start_cost"][conv & tried], ds.meta["cost"][conv & tried])),
        "samples_cold_tried": int(tried.sum()),
        "mean_converged_starts": float(n_start_ok.mean()) if len(n_start_ok) else 0.0,
        "sweeps": m.get("sweeps", []),
        "recheck": recheck,
        "wall_time_s": m.get("wall_time_s"),
        "settings_hash": m["settings_hash"],
        "manifest_hash": ds.manifest_hash,
    }


def _n_single_best(start_cost: np.ndarray, cost: np.ndarray) -> int:
    if start_cost.size == 0:
        return 0
    near = np.abs(start_cost - cost[:, None]) <= 1e-5 * np.maximum(1.0, np.abs(cost[:, None]))
    return int((near.sum(axis=1) <= 1).sum())
