"""Files next to the database (policies, checkpoints, exports): the project's one atomic write
and sha256, from the bottom layer (`tahsc.files`)."""

from __future__ import annotations

from tahsc.files import atomic_write, sha256_hex


__all__ = ["atomic_write", "sha256_hex"]
