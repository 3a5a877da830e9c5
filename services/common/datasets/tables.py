"""The dataset's parquet files: data rows, episodes metadata and tasks (``pyarrow`` imported here only).

``tasks.parquet`` carries pandas metadata that makes ``task`` the index, as LeRobot writes it with
pandas (its reader looks tasks up by index), without pandas being needed here.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from services.common.datasets import features as ft
from services.common.datasets.parts import Part

TASKS_PATH = "meta/tasks.parquet"
_TASKS_PANDAS_META = {
    "index_columns": ["task"],
    "column_indexes": [
        {
            "name": None,
            "field_name": None,
            "pandas_type": "unicode",
            "numpy_type": "object",
            "metadata": {"encoding": "UTF-8"},
        }
    ],
    "columns": [
        {
            "name": "task_index",
            "field_name": "task_index",
            "pandas_type": "int64",
            "numpy_type": "int64",
            "metadata": None,
        },
        {"name": "task", "field_name": "task", "pandas_type": "unicode", "numpy_type": "object", "metadata": None},
    ],
    "creator": {"library": "pyarrow", "version": "dexmode"},
    "pandas_version": "2.2.0",
}


def data_schema() -> Any:
    """The arrow schema of ``data/*.parquet``: fixed-size lists for vectors, scalars for the indices."""
    import pyarrow as pa

    fields = []
    for key, spec in ft.features().items():
        if spec["dtype"] == "video":
            continue
        value = pa.float32() if spec["dtype"] == "float32" else pa.int64()
        fields.append(pa.field(key, value if spec["shape"] == [1] else pa.list_(value, spec["shape"][0])))
    return pa.schema(fields)


def write_data(path: Path, base: Path | None, episodes: list[tuple[Part, dict[str, Any]]]) -> None:
    """Write a data file: the row groups of ``base`` (when given), then one row group per new episode."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    schema = data_schema()
    path.parent.mkdir(parents=True, exist_ok=True)
    with pq.ParquetWriter(path, schema, compression="snappy") as writer:
        if base is not None:
            existing = pq.ParquetFile(base)
            for i in range(existing.num_row_groups):
                writer.write_table(existing.read_row_group(i))
        for part, row in episodes:
            t = pq.read_table(part.path / "data.parquet")
            n, start = part.length, int(row["dataset_from_index"])
            t = t.append_column("episode_index", pa.array(np.full(n, row["episode_index"], np.int64)))
            t = t.append_column("index", pa.array(np.arange(start, start + n, dtype=np.int64)))
            t = t.append_column("task_index", pa.array(np.full(n, row["_task_index"], np.int64)))
            writer.write_table(t.select(schema.names).cast(schema), row_group_size=max(n, 1))


def read_episodes(root: Path) -> list[dict[str, Any]]:
    """Every episodes-metadata row of the dataset at ``root``, in episode order (none when there is none)."""
    import pyarrow.parquet as pq

    rows: list[dict[str, Any]] = []
    for path in sorted((root / "meta" / "episodes").glob("chunk-*/file-*.parquet")):
        rows += pq.read_table(path).to_pylist()
    rows.sort(key=lambda r: r["episode_index"])
    return rows


def write_episodes(staging: Path, rows: list[dict[str, Any]], first_new: int) -> list[str]:
    """Write the episodes-metadata files that hold episodes from ``first_new`` on; returns their paths."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    per_file = ft.EPISODES_PER_META_FILE
    staged = []
    for k in range(first_new // per_file, (len(rows) - 1) // per_file + 1):
        chunk, file = divmod(k, ft.CHUNKS_SIZE)
        batch = []
        for row in rows[k * per_file : (k + 1) * per_file]:
            clean = {c: v for c, v in row.items() if not c.startswith("_")}
            batch.append(_with_meta_location(clean, chunk, file))
        rel = ft.EPISODES_PATH.format(chunk_index=chunk, file_index=file)
        (staging / rel).parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(pa.Table.from_pylist(batch), staging / rel, compression="snappy")
        staged.append(rel)
    return staged


def _with_meta_location(row: dict[str, Any], chunk: int, file: int) -> dict[str, Any]:
    """The row with its own file's place, just before the source id and the statistics."""
    out = {k: v for k, v in row.items() if not k.startswith("meta/episodes/")}
    keys = list(out)
    at = keys.index(ft.SOURCE_ID_COLUMN)
    ordered = keys[:at] + ["meta/episodes/chunk_index", "meta/episodes/file_index"] + keys[at:]
    out |= {"meta/episodes/chunk_index": chunk, "meta/episodes/file_index": file}
    return {k: out[k] for k in ordered}


def read_tasks(root: Path) -> list[str]:
    """Task strings by task index (none when there is no dataset)."""
    import pyarrow.parquet as pq

    path = root / TASKS_PATH
    if not path.exists():
        return []
    t = pq.read_table(path)
    pairs = sorted(zip(t.column("task_index").to_pylist(), t.column("task").to_pylist(), strict=True))
    return [task for _, task in pairs]


def write_tasks(staging: Path, tasks: list[str]) -> str:
    import pyarrow as pa
    import pyarrow.parquet as pq

    schema = pa.schema([("task_index", pa.int64()), ("task", pa.string())])
    schema = schema.with_metadata({"pandas": json.dumps(_TASKS_PANDAS_META)})
    table = pa.table({"task_index": list(range(len(tasks))), "task": tasks}, schema=schema)
    (staging / TASKS_PATH).parent.mkdir(parents=True, exist_ok=True)
    pq.write_table(table, staging / TASKS_PATH, compression="snappy")
    return TASKS_PATH
