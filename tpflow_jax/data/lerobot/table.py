"""Parquet and JSON-lines access for LeRobot datasets (pyarrow): checked reads, typed columns, writes.

Every failure raises LeRobotDatasetError naming the file and the column.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from tpflow_jax.io import parse_json_object


class LeRobotDatasetError(ValueError):
    """A LeRobotDataset on disk is missing, malformed or inconsistent (the message names file and field)."""


def pyarrow():
    """The pyarrow module, or an error telling how to install the optional `lerobot` extra."""
    try:
        import pyarrow as pa
        import pyarrow.parquet  # noqa: F401
    except ImportError:
        raise LeRobotDatasetError("LeRobot datasets need pyarrow and av: pip install 'tpflow-jax[lerobot]'") from None
    return pa


def read_parquet(path: Path, columns: list[str] | None = None, what: str = "parquet file"):
    """The table at `path` (only `columns` when given); errors name a missing file or column."""
    pa = pyarrow()
    if not path.is_file():
        raise LeRobotDatasetError(f"{path}: {what} not found")
    try:
        schema = pa.parquet.read_schema(path)
        if columns is not None:
            missing = [c for c in columns if c not in schema.names]
            if missing:
                raise LeRobotDatasetError(f"{path}: {what} has no column(s) {missing}; it has {schema.names}")
        return pa.parquet.read_table(path, columns=columns)
    except (pa.ArrowException, OSError) as e:
        raise LeRobotDatasetError(f"{path}: unreadable {what} ({e})") from None


def scalars(table, name: str, path: Path, dtype) -> np.ndarray:
    """Column `name` as a 1-D array of `dtype` (no nulls allowed)."""
    col = table.column(name)
    if col.null_count:
        raise LeRobotDatasetError(f"{path}: column {name!r} has {col.null_count} missing value(s)")
    try:
        return np.asarray(col.to_numpy(), dtype=dtype)
    except (TypeError, ValueError) as e:
        raise LeRobotDatasetError(f"{path}: column {name!r} of type {col.type} is not {np.dtype(dtype)} ({e})") from None


def vectors(table, name: str, dim: int, path: Path) -> np.ndarray:
    """List column `name` with `dim` numbers per row as an (n, dim) float32 array."""
    pa = pyarrow()
    col = table.column(name).combine_chunks()
    if not (pa.types.is_list(col.type) or pa.types.is_large_list(col.type) or pa.types.is_fixed_size_list(col.type)):
        raise LeRobotDatasetError(f"{path}: column {name!r} has type {col.type}, expected a list of {dim} numbers")
    if col.null_count:
        raise LeRobotDatasetError(f"{path}: column {name!r} has {col.null_count} missing row(s)")
    sizes = pa.compute.list_value_length(col).to_numpy(zero_copy_only=False)
    bad = np.flatnonzero(sizes != dim)
    if bad.size:
        raise LeRobotDatasetError(f"{path}: column {name!r} row {bad[0]} has {sizes[bad[0]]} values, expected {dim} "
                                  "(the feature's shape in meta/info.json)")
    values = col.flatten()
    if values.null_count or not (pa.types.is_floating(values.type) or pa.types.is_integer(values.type)):
        raise LeRobotDatasetError(f"{path}: column {name!r} holds {values.type} values with {values.null_count} "
                                  "missing, expected numbers")
    return np.asarray(values.to_numpy(zero_copy_only=False), np.float32).reshape(len(col), dim)


def json_object(text: str, where: str) -> dict:
    """`text` parsed as one JSON object; errors name `where` (a file, or a file and line)."""
    return parse_json_object(text, where, LeRobotDatasetError)


def read_jsonl(path: Path, what: str) -> list[dict]:
    """The JSON objects of a JSON-lines file (one per non-empty line)."""
    if not path.is_file():
        raise LeRobotDatasetError(f"{path}: {what} not found")
    lines = path.read_text("utf-8").splitlines()
    return [json_object(line, f"{path}: line {i}") for i, line in enumerate(lines, 1) if line.strip()]


def write_parquet(path: Path, columns: dict, *, pandas_index: str | None = None) -> None:
    """Write {name: pyarrow array or list} as one parquet file (snappy), creating its directory.

    pandas_index: a column that pandas' `read_parquet` restores as the DataFrame index (how LeRobot
    keeps task strings in meta/tasks.parquet)."""
    pa = pyarrow()
    table = pa.table(columns)
    if pandas_index is not None:
        table = table.replace_schema_metadata({b"pandas": json.dumps(_pandas_metadata(table, pandas_index)).encode()})
    path.parent.mkdir(parents=True, exist_ok=True)
    pa.parquet.write_table(table, path, compression="snappy")


def _pandas_metadata(table, index: str) -> dict:
    def column(field) -> dict:
        kind = "unicode" if str(field.type) == "string" else str(field.type)
        numpy = "object" if kind == "unicode" else str(field.type)
        return {"name": field.name, "field_name": field.name, "pandas_type": kind, "numpy_type": numpy, "metadata": None}

    return {"index_columns": [index], "column_indexes": [], "columns": [column(f) for f in table.schema],
            "creator": {"library": "pyarrow", "version": pyarrow().__version__}, "pandas_version": "2.2.0"}
