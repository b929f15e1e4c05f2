"""Reading a flight's .rrd back as a test sees it: static values, per-frame rows, the blueprint's views."""
from __future__ import annotations

from collections import defaultdict
from pathlib import Path

import rerun as rr


def frames_by_entity(path: str | Path) -> dict[str, set[int]]:
    """entity -> the frames it has data on (static data left out)."""
    out: dict[str, set[int]] = defaultdict(set)
    for chunk in rr.chunk.RrdReader(str(path)).stream().to_chunks():
        if chunk.is_static:
            continue
        batch = chunk.to_record_batch()
        out[chunk.entity_path.lstrip("/")] |= set(batch.column("frame").to_pylist())
    return out


def read_rrd(path: str | Path) -> tuple[dict[str, dict], dict[str, list[dict]]]:
    """(static: entity -> {component column: value}, temporal: entity -> rows sorted by frame).

    A row is {"frame", "sim_time" (ns), "<Archetype>:<component>": value, ...} of one log call.
    """
    static: dict[str, dict] = defaultdict(dict)
    temporal: dict[str, list[dict]] = defaultdict(list)
    for chunk in rr.chunk.RrdReader(str(path)).stream().to_chunks():
        batch = chunk.to_record_batch()
        cols = {n: batch.column(n).to_pylist() for n in batch.schema.names if ":" in n or n == "frame"}
        if "sim_time" in batch.schema.names:                   # ns: timedelta would round to microseconds
            cols["sim_time"] = batch.column("sim_time").cast("int64").to_pylist()
        rows = [{k: v[i] for k, v in cols.items()} for i in range(batch.num_rows)]
        entity = chunk.entity_path.lstrip("/")
        if chunk.is_static:
            for r in rows:
                static[entity].update({k: v for k, v in r.items() if v is not None})
        else:
            temporal[entity].extend(rows)
    for rows in temporal.values():
        rows.sort(key=lambda r: r["frame"])
    return static, temporal


def blueprint_views(path: str | Path) -> list[tuple[str, str, str]]:
    """(class, origin, name) of every view in the file's default blueprint."""
    reader = rr.chunk.RrdReader(str(path))
    stores = reader.blueprints()
    assert stores, f"{path} has no blueprint"
    views = []
    for chunk in reader.stream(store=stores[0]).to_chunks():
        batch = chunk.to_record_batch()
        if "ViewBlueprint:class_identifier" not in batch.schema.names:
            continue
        for cls, origin, name in zip(*(batch.column(f"ViewBlueprint:{c}").to_pylist()
                                       for c in ("class_identifier", "space_origin", "display_name"))):
            views.append((cls[0], origin[0].lstrip("/"), (name or [""])[0]))
    return views
