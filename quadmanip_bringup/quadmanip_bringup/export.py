"""Export bag topics to CSV or Parquet, one file per topic, for analysis in pandas and the like.

Columns: ``tick`` (the message's loop tick; for a message without one, e.g. ``WrenchStamped``, the tick
of its stamp on the run's grid), ``t`` (``header.stamp`` [s]; the log time if the message has no
header), ``log_time_ns`` (receive time in the bag), then every numeric field: a scalar as one column,
a fixed array as ``name_0 .. name_{k-1}`` (``chi_e_0..5``), a nested message with dotted names
(``wrench.force.x``). Strings and sequences of messages are left out. File name: the topic without
its leading '/' and with '/' replaced by '.', e.g. ``quadmanip.sim.ground_truth.csv``.
"""
from __future__ import annotations

import os
from pathlib import Path
from typing import Iterable

import numpy as np

from .bagdata import BagError, TopicData, load_run
from .bagfile import BagReader

FORMATS = {"csv": ".csv", "parquet": ".parquet"}
EXPORT_DIR = "export"


class ExportError(BagError):
    """An export that cannot be done: unknown format or topic, or an unwritable output."""


def columns(td: TopicData) -> dict[str, np.ndarray]:
    """The flat columns of one topic (see the module docstring)."""
    cols: dict[str, np.ndarray] = {"tick": td.tick, "t": td.t, "log_time_ns": td.log_time_ns}
    for name, arr in td.fields.items():
        if arr.ndim == 1:
            cols[name] = arr
        else:
            flat = arr.reshape(arr.shape[0], -1)
            for i in range(flat.shape[1]):
                cols[f"{name}_{i}"] = flat[:, i]
    return cols


def file_name(topic: str, fmt: str) -> str:
    return topic.strip("/").replace("/", ".") + FORMATS[fmt]


def _table(td: TopicData):  # -> pyarrow.Table
    import pyarrow as pa
    cols = columns(td)
    table = pa.table({k: pa.array(v) for k, v in cols.items()})
    return table.replace_schema_metadata({"topic": td.name, "type": td.type_name})


def export(bag_dir: str | os.PathLike[str], fmt: str = "csv", topics: Iterable[str] | None = None,
           out_dir: str | os.PathLike[str] | None = None) -> list[Path]:
    """Write one ``fmt`` file per topic of ``topics`` (default: every topic of the bag) to ``out_dir``
    (default ``bag_dir/export``); returns the paths. ExportError for an unknown format or topic."""
    if fmt not in FORMATS:
        raise ExportError(f"unknown export format {fmt!r}; use one of {', '.join(FORMATS)}")
    reader = BagReader(bag_dir)
    wanted = list(reader.topics) if topics is None else list(dict.fromkeys(topics))
    if not wanted:
        raise ExportError(f"no topic to export; the bag has: {', '.join(sorted(reader.topics))}")
    unknown = [t for t in wanted if t not in reader.topics]
    if unknown:
        raise ExportError(f"topic{'s' if len(unknown) > 1 else ''} {', '.join(unknown)} not in bag "
                          f"{reader.directory}; available: {', '.join(sorted(reader.topics))}")
    run = load_run(bag_dir, wanted, keep_messages=())
    out = Path(out_dir) if out_dir is not None else run.directory / EXPORT_DIR
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ExportError(f"cannot create the export directory {out}: {exc}") from None
    import pyarrow.csv as pcsv
    import pyarrow.parquet as pq
    paths = []
    for topic in wanted:
        table = _table(run[topic])
        path = out / file_name(topic, fmt)
        try:
            if fmt == "csv":
                pcsv.write_csv(table, path)
            else:
                pq.write_table(table, path, compression="zstd")
        except OSError as exc:
            raise ExportError(f"cannot write {path}: {exc}") from None
        paths.append(path)
    return paths


__all__ = ["ExportError", "FORMATS", "columns", "export", "file_name"]
