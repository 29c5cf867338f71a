"""The experimenter PIN that guards the app's destructive actions (abort a session, overwrite
policy-zero, replace a questionnaire): set once per data directory, stored as a salted scrypt hash
in `<data_dir>/app-pin.json`, never in clear.

    set_pin(data_dir, "4711")
    check_pin(data_dir, "4711")   # True
"""

from __future__ import annotations

import hashlib
import hmac
import json
import os
import secrets
from datetime import UTC, datetime
from pathlib import Path

from tahsc.files import atomic_write

PIN_FILE = "app-pin.json"
FORMAT = "tahsc-app-pin/1"
MIN_LENGTH, MAX_LENGTH = 4, 64
# scrypt cost: 2**14 x 8 x 1 needs 16 MiB and ~50 ms, so guessing a 4-digit PIN offline takes
# minutes, not microseconds; online guessing is bounded by the page.
SCRYPT_N, SCRYPT_R, SCRYPT_P, DKLEN = 2**14, 8, 1, 32


class PinError(ValueError):
    """A PIN that cannot be set (too short, mismatched, already set) or a PIN file that is broken."""


def pin_path(data_dir: str | os.PathLike[str]) -> Path:
    return Path(data_dir) / PIN_FILE


def pin_is_set(data_dir: str | os.PathLike[str]) -> bool:
    return pin_path(data_dir).is_file()


def _derive(pin: str, salt: bytes, n: int, r: int, p: int, dklen: int) -> bytes:
    return hashlib.scrypt(pin.encode("utf-8"), salt=salt, n=n, r=r, p=p, dklen=dklen, maxmem=128 * r * n * p + 2**20)


def validate_pin(pin: object) -> str:
    if not isinstance(pin, str) or not (MIN_LENGTH <= len(pin) <= MAX_LENGTH) or pin != pin.strip():
        raise PinError(f"the PIN must be {MIN_LENGTH} to {MAX_LENGTH} characters, without leading or trailing spaces")
    return pin


def set_pin(data_dir: str | os.PathLike[str], pin: str, *, old_pin: str | None = None) -> Path:
    """Store the PIN's salted scrypt hash (file mode 0600, written atomically). Changing an
    existing PIN needs the old one."""
    validate_pin(pin)
    path = pin_path(data_dir)
    if path.exists() and not check_pin(data_dir, old_pin or ""):
        raise PinError("a PIN is already set for this data directory; give the current PIN to change it")
    salt = secrets.token_bytes(16)
    record = {
        "format": FORMAT,
        "kdf": "scrypt",
        "n": SCRYPT_N,
        "r": SCRYPT_R,
        "p": SCRYPT_P,
        "salt": salt.hex(),
        "hash": _derive(pin, salt, SCRYPT_N, SCRYPT_R, SCRYPT_P, DKLEN).hex(),
        "set_at": datetime.now(UTC).isoformat(),
    }
    atomic_write(path, json.dumps(record, indent=2).encode(), mode=0o600)
    return path


def check_pin(data_dir: str | os.PathLike[str], pin: str | None) -> bool:
    """True if `pin` is the data directory's PIN (constant-time comparison). False when no PIN
    is set: a destructive action then cannot run until one is."""
    path = pin_path(data_dir)
    if not pin or not path.is_file():
        return False
    try:
        record = json.loads(path.read_text())
        if record.get("format") != FORMAT or record.get("kdf") != "scrypt":
            raise PinError(f"{path} is not a {FORMAT} file")
        expected = bytes.fromhex(record["hash"])
        actual = _derive(
            pin, bytes.fromhex(record["salt"]), int(record["n"]), int(record["r"]), int(record["p"]), len(expected)
        )
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise PinError(
            f"the PIN file {path} is unreadable ({e}); restore it from a backup, or "
            "delete it to set a new PIN at the next start"
        ) from None
    return hmac.compare_digest(actual, expected)


__all__ = ["PIN_FILE", "PinError", "check_pin", "pin_is_set", "pin_path", "set_pin", "validate_pin"]
