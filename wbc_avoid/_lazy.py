"""A data attribute filled on first read: the pattern of the knot and cost datas' deferred buffers."""

from __future__ import annotations


class LazyAttribute:
    """Attribute stored in ``_<name>``; a read first calls the owner's method ``sync`` (which completes
    any pending fill and returns quickly when there is none); a write stores the value as is."""

    def __init__(self, sync: str, doc: str | None = None) -> None:
        self.sync = sync
        self.__doc__ = doc

    def __set_name__(self, owner, name: str) -> None:
        self.slot = "_" + name

    def __get__(self, obj, objtype=None):
        if obj is None:
            return self
        getattr(obj, self.sync)()
        return getattr(obj, self.slot)

    def __set__(self, obj, value) -> None:
        setattr(obj, self.slot, value)
