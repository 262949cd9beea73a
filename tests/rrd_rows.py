"""Reading a saved .rrd back for the tests: rows per entity, in log order."""

from __future__ import annotations

from collections import defaultdict
from pathlib import Path

import pyarrow as pa
from rerun.chunk import RrdReader

ROW_ID = "rerun.controls.RowId"


def read_rows(path: Path) -> dict[str, list[dict]]:
    """entity path → rows (component → value, timelines as int64, ``static``), in log order."""
    rows: dict[str, list[dict]] = defaultdict(list)
    for chunk in RrdReader(path).stream().to_chunks():
        rb = chunk.to_record_batch()
        cols = {}
        for name, col in zip(rb.schema.names, rb.columns, strict=True):
            if pa.types.is_duration(col.type) or pa.types.is_timestamp(col.type):
                col = col.cast(pa.int64())
            cols[name] = col.to_pylist()
        for i in range(rb.num_rows):
            rows[chunk.entity_path].append({k: v[i] for k, v in cols.items()} | {"static": chunk.is_static})
    for entity_rows in rows.values():
        entity_rows.sort(key=lambda r: r[ROW_ID])  # row ids (TUIDs) sort in creation order
    return rows


def with_component(rows: list[dict], component: str) -> list[dict]:
    """The rows that hold ``component``."""
    return [r for r in rows if r.get(component) is not None]
