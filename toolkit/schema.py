"""The keys of semmap's JSON documents that other code reads: what each writer promises to write.

:data:`DOCUMENTS` names, per document (a replay's ``run.json``, a benchmark's envelope, an
evaluation, ...), the JSON pointers readers may rely on; ``*`` stands for any list index or key,
and a pointer ending in ``?`` may be absent (a CUDA figure on a machine without a GPU, an input
that was not given). ``semmap report`` reads nothing else (:func:`check_read`), and the test suite
checks both sides: every pointer the report reads is declared here, and every declared pointer
that is not optional is in what the writers write. Renaming a key is then a failing test, not a
blank table.
"""

from __future__ import annotations

import os
from functools import cache

__all__ = ["DOCUMENTS", "SchemaError", "check_read", "declared", "missing_pointers"]


class SchemaError(KeyError):
    """Code read a pointer that the schema of its document does not declare (a bug, not bad input)."""


DOCUMENTS: dict[str, tuple[str, ...]] = {}


def _tokens(pointer: str) -> tuple[str, ...]:
    return tuple(pointer.strip("/").split("/")) if pointer not in ("", "/") else ()


@cache
def _patterns(doc: str) -> tuple[tuple[tuple[str, ...], bool], ...]:
    return tuple((_tokens(p.rstrip("?")), p.endswith("?")) for p in DOCUMENTS.get(doc, ()))


def declared(doc: str, pointer: str) -> bool:
    """Whether ``pointer`` (or a pointer it lies under) is declared for document ``doc``."""
    toks = _tokens(pointer)
    return any(
        len(pat) <= len(toks) and all(p in ("*", t) for p, t in zip(pat, toks, strict=False)) for pat, _ in _patterns(doc)
    )


def check_read(doc: str, pointer: str) -> None:
    """Refuse a read of an undeclared pointer (:class:`SchemaError`)."""
    log = os.environ.get("SEMMAP_SCHEMA_LOG")
    if log:
        with open(log, "a") as fh:
            fh.write(f"{doc}\t{pointer}\n")
        return
    if not declared(doc, pointer):
        raise SchemaError(f"{doc}: {pointer!r} is read but not declared in toolkit.schema.DOCUMENTS")


def missing_pointers(doc: str, data: object) -> list[str]:
    """The declared, not optional pointers of ``doc`` that ``data`` lacks (``*`` must match at least one)."""

    def has(node: object, toks: tuple[str, ...]) -> bool:
        if not toks:
            return True
        head, rest = toks[0], toks[1:]
        if isinstance(node, dict):
            kids = list(node.values()) if head == "*" else ([node[head]] if head in node else [])
        elif isinstance(node, list):
            kids = list(node) if head == "*" else [node[int(head)]] if head.isdigit() and int(head) < len(node) else []
        else:
            return False
        return any(has(k, rest) for k in kids) if head == "*" else bool(kids) and has(kids[0], rest)

    return ["/" + "/".join(pat) for pat, optional in _patterns(doc) if not optional and not has(data, pat)]
