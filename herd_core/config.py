"""JSON round trip shared by the run configs (``TransferConfig``, ``ExpertConfig``)."""

from __future__ import annotations

import dataclasses
from typing import Any, ClassVar, Self


class JsonConfig:
    """Mixin for frozen dataclass configs stored as ``config.json`` in a run folder.

    A setting added after runs were made is absent from their files; such a run used the
    behaviour from before the setting, which is its default unless :attr:`ABSENT` names
    another value (a setting whose default for new runs fixes the old behaviour).
    """

    ABSENT: ClassVar[dict[str, Any]] = {}

    def to_json(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)  # type: ignore[arg-type]
        return {k: list(v) if isinstance(v, tuple) else v for k, v in d.items()}

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> Self:
        names = {f.name for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
        unknown = set(d) - names
        if unknown:
            raise ValueError(f"unknown {cls.__name__} fields: {', '.join(sorted(unknown))}")
        return cls(**{**cls.ABSENT, **d})

    @classmethod
    def defaults(cls) -> dict[str, Any]:
        """The fields that have a default, in :meth:`to_json`'s form."""
        out = {}
        for f in dataclasses.fields(cls):  # type: ignore[arg-type]
            if f.default is not dataclasses.MISSING:
                value = f.default
            elif f.default_factory is not dataclasses.MISSING:
                value = f.default_factory()
            else:
                continue
            out[f.name] = list(value) if isinstance(value, tuple) else value
        return out

    def replace(self, **changes: Any) -> Self:
        return dataclasses.replace(self, **changes)  # type: ignore[type-var]

    @classmethod
    def changed_settings(cls, saved: dict[str, Any], asked: dict[str, Any],
                         may_change: tuple[str, ...]) -> list[str]:
        """The settings of ``asked`` that differ from a run's ``saved`` config.json, except
        ``may_change``. A setting added after the run started is absent from its file; the
        run used its old behaviour (the default, or :attr:`ABSENT`'s value)."""
        defaults = {**cls.defaults(), **cls.ABSENT}
        return [k for k in asked if k not in may_change
                and saved.get(k, defaults.get(k)) != asked[k]]
