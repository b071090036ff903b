"""How each face (Python, the CLI, HTTP) spells the parameters that its error messages name.

The library's checks are shared by every face, but a hint is only useful in the caller's own
words: ``pass --force`` on the command line, ``force=True`` in Python, ``force=true`` over HTTP.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class Spelling:
    force: str
    max_metres: str
    every: str
    top_k: str
    rerank: str


PYTHON = Spelling(force="force=True", max_metres="max_metres", every="every", top_k="top_k",
                  rerank="rerank")
CLI = Spelling(force="--force", max_metres="--max-metres", every="--every", top_k="--top-k",
               rerank="--rerank")
HTTP = Spelling(force="force=true", max_metres="max_metres", every="every", top_k="top_k",
                rerank="rerank")
