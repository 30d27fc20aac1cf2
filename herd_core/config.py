"""JSON round trip shared by the run configs (``TransferConfig``, ``ExpertConfig``)."""

from __future__ import annotations

import dataclasses
from typing import Any, Self


class JsonConfig:
    """Mixin for frozen dataclass configs stored as ``config.json`` in a run folder."""

    def to_json(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)  # type: ignore[arg-type]
        return {k: list(v) if isinstance(v, tuple) else v for k, v in d.items()}

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> Self:
        names = {f.name for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
        unknown = set(d) - names
        if unknown:
            raise ValueError(f"unknown {cls.__name__} fields: {', '.join(sorted(unknown))}")
        return cls(**d)

    def replace(self, **changes: Any) -> Self:
        return dataclasses.replace(self, **changes)  # type: ignore[type-var]
