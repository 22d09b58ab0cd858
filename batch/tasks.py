"""What a worker is given and what it gives back: :class:`Task` and :class:`Record`.

Both are plain data (picklable, for worker pipes and Dask): a task carries its
asset's specification as a dict (:meth:`~distmap.batch.specs.AssetSpec.to_dict`), and
a record is the asset's sidecar, the JSON object written beside its grid file.
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping
from dataclasses import dataclass, replace
from enum import StrEnum

from distmap.batch.specs import _SPLIT, Status

__all__ = ["TaskKind", "Task", "Record"]


class TaskKind(StrEnum):
    """What a task does."""

    ASSET = "asset"  #: convert an asset whole, or plan its split
    PART = "part"  #: convert one index box of a split asset into a part file
    STITCH = "stitch"  #: join a split asset's parts, write its grid and sidecar


@dataclass(frozen=True)
class Task:
    """One unit of work for a worker.

    Attributes
    ----------
    kind : TaskKind
    spec : mapping
        The asset's :meth:`~distmap.batch.specs.AssetSpec.to_dict`.
    out_dir : str
    key : str
        The asset's key (:func:`~distmap.batch.keys.asset_key`).
    evaluate, thumbnails, split : bool
        As :func:`~distmap.batch.run.run_batch`.
    memory_limit : int, optional
        Bytes one worker may use.
    attempt : int
        Which try this is, from 1.
    timeout : float, optional
        Seconds the task may run.
    part, part_count, box, voxel_size, options, folder, file
        A part's box (index ``part`` of ``part_count``), the whole conversion's voxel
        size and options, the parts folder and this part's file in it.
    parts : mapping, optional
        A stitch task's plan, part records and part folder.
    elapsed : float
        Seconds it ran before it was stopped (set by an executor for a failure record).
    records : tuple of ConverterRecord
        The converters the caller registered (:func:`distmap.converters.registry.register`);
        a worker registers them before it runs the task.
    """

    kind: TaskKind
    spec: Mapping
    out_dir: str
    key: str
    evaluate: bool = False
    thumbnails: bool = True
    memory_limit: int | None = None
    attempt: int = 1
    timeout: float | None = None
    split: bool = True
    part: int | None = None
    part_count: int | None = None
    box: list | None = None
    voxel_size: float | None = None
    options: Mapping | None = None
    folder: str | None = None
    file: str | None = None
    parts: Mapping | None = None
    elapsed: float = 0.0
    records: tuple = ()

    def __post_init__(self):
        object.__setattr__(self, "kind", TaskKind(self.kind))

    @property
    def name(self) -> str:
        """The asset's name."""
        return self.spec["name"]

    def __getitem__(self, field: str):
        """``task["part"]``: the field (the spelling of tasks when they were dicts)."""
        return getattr(self, field)

    def replace(self, **changes) -> Task:
        """A copy with some fields changed."""
        return replace(self, **changes)


@dataclass(frozen=True, eq=False)
class Record(Mapping):
    """The sidecar of one asset, or the small record of one part, as a run passes it on.

    A read-only mapping over the JSON object, keys in the order they are written
    (``summary.json`` lists them so); the fields a run decides by are properties.

    Attributes
    ----------
    data : mapping
        The sidecar (see :func:`~distmap.batch.asset.run_asset`).
    """

    data: Mapping

    @classmethod
    def of(cls, value: Mapping) -> Record:
        """``value`` as a record (a record is returned as it is)."""
        return value if isinstance(value, Record) else cls(dict(value))

    def __getitem__(self, key: str):
        return self.data[key]

    def __iter__(self) -> Iterator[str]:
        return iter(self.data)

    def __len__(self) -> int:
        return len(self.data)

    def __repr__(self) -> str:
        return f"Record({self.get('name')!r}, status={self.get('status')!r})"

    @property
    def name(self) -> str:
        return self.data["name"]

    @property
    def status(self) -> str:
        """``converted``, ``up_to_date``, ``failed`` (:class:`~distmap.batch.specs.Status`) or ``split``."""
        return self.data["status"]

    @property
    def failed(self) -> bool:
        return self.status == Status.FAILED.value

    @property
    def planned_split(self) -> bool:
        """The first task of a split asset: its plan is ``self["split"]``, its parts are to run."""
        return self.status == _SPLIT

    @property
    def error(self) -> str | None:
        return self.data.get("error")

    @property
    def error_type(self) -> str | None:
        return self.data.get("error_type")

    @property
    def deterministic(self) -> bool:
        """The failure is the input's own and is the same on every try."""
        return bool(self.data.get("deterministic"))

    def updated(self, **fields) -> Record:
        """A copy with some keys set (new keys after the old ones)."""
        return Record({**self.data, **fields})
