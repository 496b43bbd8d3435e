"""Authentication of command frames in the manner of AUTOSAR SecOC (key, freshness, MAC).

Pure code: no bus I/O and no clock. ``bus_tools.can.codec`` applies it to every DBC message
whose attribute ``SecOCReservedBytes`` is non-zero (today: ECU_COMMAND, 12 bytes).

Frame layout (ECU_COMMAND, 32 bytes; n = SecOCReservedBytes = 12, a = 32 - n = 20)::

    bytes 0..1     E2E CRC16 (profile 5), little-endian -- over bytes 2..31 + data id,
                   computed LAST, after the SecOC trailer is filled
    byte  2        E2E alive counter
    bytes 3..19    application signals (the DBC signals)
    bytes 20..23   truncated freshness value: low 32 bits of the 64-bit freshness, little-endian
    bytes 24..31   MAC: HMAC-SHA256 truncated to its first 8 bytes (64 bits)

The trailer is raw bytes outside the DBC signals (the DBC declares it with the attribute
``SecOCReservedBytes`` and documents it in the message comment), so ``cantools decode``
decodes a candump of a run as before. The MAC is computed over

    data id (2 bytes, little-endian; DBC attribute ``E2EDataID``)
    || bytes 2..a-1 of the frame (alive counter + application payload)
    || the complete 64-bit freshness value (8 bytes, little-endian)

so the CRC bytes are the only bytes not authenticated (they are computed from the others).
A receiver therefore rejects, in this order: a bad CRC (``bad_crc``), a repeated counter,
a freshness value that is not strictly newer than the latest accepted one or too far ahead
(``stale_freshness``), a MAC that does not verify (``bad_mac``). A node that knows the DBC and
the CRC but not the key cannot forge a command; a replayed authentic frame is stale.

Freshness: the sender keeps a 64-bit counter per message, starting at 1 and +1 per frame sent.
The receiver keeps the latest accepted full value L (0 at start) and reconstructs the full
value F from the 32 transmitted bits as AUTOSAR does (F = the value > L whose low 32 bits are
the received ones); it accepts only L < F <= L + ``acceptance_window`` (default 2^16, i.e.
65 s of lost frames at 1 kHz), and only a frame that passes every check moves L. A rejected
frame changes nothing. Limitation (no freshness value manager, no persistent state): both
counters restart with each run, so a frame recorded during the first ``acceptance_window``
frames of an earlier run *with the same key* could be replayed at the start of a new run,
before the ECU's first frame. Use a fresh key per run (e.g. a random key file) to rule it out.

Keys (``SecocConfig.from_sources``), first match wins:

1. ``key_file`` (CLI ``--secoc-key-file PATH``): a file holding the key either as hex digits
   (whitespace and an optional ``0x`` ignored; at least 32 hex digits) or as raw bytes (at least
   16 bytes, e.g. ``head -c 32 /dev/urandom > key``). A file that looks like text but is not hex
   is refused rather than used as a passphrase.
2. the environment variable ``MOOSE_HIL_SECOC_KEY``: hex digits (at least 32). Set but empty is
   an error, not "no key".
3. otherwise ``DEVELOPMENT_KEY``.

!!! ``DEVELOPMENT_KEY`` IS PUBLIC (it is in this file). IT IS FOR THE EMULATION ONLY: it makes
!!! SecOC work out of the box between the two nodes, it protects against nothing but accidents.
!!! Anything beyond a local emulation must give a key by file or environment; the run summary
!!! says which (``"secoc": "development key" | "key file" | "environment" | "off"``).

SecOC is switched off only explicitly: ``SecocConfig.from_sources(enabled=False)``,
``SecocConfig.disabled()`` or ``secoc=False`` to ``Packer`` / ``Parser``. Then the packer leaves the
trailer at its padding (0xFF) and the parser ignores it.

Cost: HMAC-SHA256 from precomputed inner/outer ``hashlib`` states (RFC 2104, equal to
``hmac.new(key, msg, 'sha256')``), about 2 us per frame instead of about 4 us for ``hmac.new``.
"""

from __future__ import annotations

import hashlib
import hmac
import os
import string
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path

from bus_tools.errors import MooseHilError

SECOC_KEY_ENV_VAR = "MOOSE_HIL_SECOC_KEY"
SECOC_RESERVED_BYTES_ATTRIBUTE = "SecOCReservedBytes"

FRESHNESS_BITS = 64
FRESHNESS_MAX = (1 << FRESHNESS_BITS) - 1
FRESHNESS_TX_BYTES = 4  # truncated freshness value on the bus: low 32 bits
FRESHNESS_TX_MODULO = 1 << (8 * FRESHNESS_TX_BYTES)
MAC_BYTES = 8  # truncated MAC on the bus: 64 bits
TRAILER_BYTES = FRESHNESS_TX_BYTES + MAC_BYTES
DEFAULT_ACCEPTANCE_WINDOW = 1 << 16
MIN_KEY_BYTES = 16
MAX_KEY_FILE_BYTES = 4096

SOURCE_DEVELOPMENT = "development key"
SOURCE_KEY_FILE = "key file"
SOURCE_ENVIRONMENT = "environment"
SOURCE_OFF = "off"

# FOR THE EMULATION ONLY -- public, documented, protects against nothing. See the module doc.
DEVELOPMENT_KEY = b"moose-hil SecOC development key, EMULATION ONLY, NOT SECRET"

_HEX_DIGITS = frozenset(string.hexdigits)
_TEXT_BYTES = frozenset(string.printable.encode("ascii"))


class SecocError(MooseHilError):
    """A SecOC key that is missing, unreadable, malformed or too short (names its source)."""


def _key_expectation(source: str) -> str:
    expected = f"expected at least {2 * MIN_KEY_BYTES} hex digits ({MIN_KEY_BYTES} bytes)"
    if source.startswith("key file"):
        expected += f" or at least {MIN_KEY_BYTES} raw bytes"
    return expected


def parse_hex_key(text: str, source: str) -> bytes:
    """The key written as hex in ``text``; ``source`` names where it came from, for errors."""
    digits = "".join(text.split())
    if digits[:2].lower() == "0x":
        digits = digits[2:]
    if not digits:
        raise SecocError(f"SecOC key from {source} is empty; {_key_expectation(source)}")
    if not set(digits) <= _HEX_DIGITS:
        bad = next(ch for ch in digits if ch not in _HEX_DIGITS)
        raise SecocError(f"SecOC key from {source} is not hex (character {bad!r}); "
                         f"{_key_expectation(source)}")
    if len(digits) % 2:
        raise SecocError(f"SecOC key from {source} has an odd number of hex digits "
                         f"({len(digits)}); {_key_expectation(source)}")
    key = bytes.fromhex(digits)
    _check_length(key, source)
    return key


def _check_length(key: bytes, source: str) -> None:
    if len(key) < MIN_KEY_BYTES:
        raise SecocError(f"SecOC key from {source} is too short ({len(key)} bytes); "
                         f"{_key_expectation(source)}")


def load_key_file(path: str | os.PathLike[str]) -> bytes:
    """The key in a key file: hex digits, or raw bytes (see the module doc)."""
    path = Path(path)
    source = f"key file {path}"
    try:
        size = path.stat().st_size
        if size > MAX_KEY_FILE_BYTES:
            raise SecocError(f"SecOC {source} is {size} bytes, too large for a key "
                             f"(at most {MAX_KEY_FILE_BYTES}); {_key_expectation(source)}")
        content = path.read_bytes()
    except SecocError:
        raise
    except IsADirectoryError:
        raise SecocError(f"SecOC {source}: is a directory; {_key_expectation(source)}") from None
    except OSError as exc:
        raise SecocError(f"SecOC {source}: cannot read it ({exc.strerror or exc}); "
                         f"{_key_expectation(source)}") from None
    stripped = bytes(content).strip()
    if stripped and set(stripped) <= _TEXT_BYTES:  # text: must be hex
        return parse_hex_key(stripped.decode("ascii"), source)
    _check_length(content, source)
    return bytes(content)


class _HmacSha256:
    """HMAC-SHA256 (RFC 2104) with the key's inner and outer states precomputed."""

    __slots__ = ("_inner", "_outer")

    def __init__(self, key: bytes) -> None:
        if len(key) > 64:
            key = hashlib.sha256(key).digest()
        key = key.ljust(64, b"\0")
        self._inner = hashlib.sha256(bytes(b ^ 0x36 for b in key))
        self._outer = hashlib.sha256(bytes(b ^ 0x5C for b in key))

    def digest(self, message: bytes) -> bytes:
        inner = self._inner.copy()
        inner.update(message)
        outer = self._outer.copy()
        outer.update(inner.digest())
        return outer.digest()


@dataclass(frozen=True)
class SecocConfig:
    """Whether and with which key command frames are authenticated; one per node.

    ``key`` never appears in the repr. ``source`` is one of ``"development key"``, ``"key file"``,
    ``"environment"``, ``"off"`` (``summary`` gives it for the run summary's ``"secoc"``);
    ``origin`` names the file or variable. ``acceptance_window``: how far ahead of the latest
    accepted freshness value a received one may be (1 .. 2^31).
    """

    key: bytes = field(repr=False)
    source: str
    enabled: bool = True
    origin: str | None = None
    acceptance_window: int = DEFAULT_ACCEPTANCE_WINDOW
    _mac: _HmacSha256 | None = field(default=None, init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        if not 1 <= self.acceptance_window <= FRESHNESS_TX_MODULO // 2:
            raise SecocError(f"SecOC acceptance window must be in 1..{FRESHNESS_TX_MODULO // 2}, "
                             f"got {self.acceptance_window}")
        if self.enabled:
            _check_length(self.key, self.origin or self.source)
            object.__setattr__(self, "_mac", _HmacSha256(bytes(self.key)))

    # ------------------------------------------------------------ constructors

    @classmethod
    def development(cls) -> "SecocConfig":
        """SecOC with the public ``DEVELOPMENT_KEY`` -- FOR THE EMULATION ONLY."""
        return cls(key=DEVELOPMENT_KEY, source=SOURCE_DEVELOPMENT)

    @classmethod
    def disabled(cls) -> "SecocConfig":
        """No SecOC: the packer leaves the trailer at 0xFF, the parser ignores it."""
        return cls(key=b"", source=SOURCE_OFF, enabled=False)

    @classmethod
    def from_key_file(cls, path: str | os.PathLike[str]) -> "SecocConfig":
        return cls(key=load_key_file(path), source=SOURCE_KEY_FILE, origin=str(path))

    @classmethod
    def from_hex(cls, text: str, origin: str = f"${SECOC_KEY_ENV_VAR}") -> "SecocConfig":
        return cls(key=parse_hex_key(text, f"environment variable {origin}"),
                   source=SOURCE_ENVIRONMENT, origin=origin)

    @classmethod
    def from_sources(cls, key_file: str | os.PathLike[str] | None = None,
                     env: Mapping[str, str] | None = None,
                     enabled: bool = True) -> "SecocConfig":
        """The node's config: off only if ``enabled`` is False; else the key from ``key_file``,
        else from ``env[MOOSE_HIL_SECOC_KEY]`` (hex), else the development key.
        ``env`` defaults to ``os.environ``. Raises SecocError naming the source."""
        if not enabled:
            return cls.disabled()
        if key_file is not None:
            return cls.from_key_file(key_file)
        environ = os.environ if env is None else env
        if SECOC_KEY_ENV_VAR in environ:
            return cls.from_hex(environ[SECOC_KEY_ENV_VAR], f"${SECOC_KEY_ENV_VAR}")
        return cls.development()

    # ------------------------------------------------------------ use

    @property
    def summary(self) -> str:
        """``"development key"``, ``"key file"``, ``"environment"`` or ``"off"``."""
        return self.source

    @property
    def is_development_key(self) -> bool:
        return self.enabled and self.source == SOURCE_DEVELOPMENT

    def mac(self, data_id: int, authentic: bytes, freshness: int) -> bytes:
        """Truncated MAC (``MAC_BYTES``) over data id || authentic bytes || full freshness."""
        if self._mac is None:
            raise SecocError("SecOC is off: no MAC")
        message = (data_id.to_bytes(2, "little") + authentic
                   + freshness.to_bytes(8, "little"))
        return self._mac.digest(message)[:MAC_BYTES]

    def verify(self, data_id: int, authentic: bytes, freshness: int, mac: bytes) -> bool:
        """True if ``mac`` is the MAC of this data (constant-time comparison)."""
        return hmac.compare_digest(self.mac(data_id, authentic, freshness), mac)


def reconstruct_freshness(latest: int, truncated: int, window: int) -> int | None:
    """The full freshness value for received low bits ``truncated``, or None if it is not
    strictly newer than ``latest`` or more than ``window`` ahead (AUTOSAR construction: the
    smallest value > latest with these low bits)."""
    delta = (truncated - latest) % FRESHNESS_TX_MODULO
    if delta == 0 or delta > window:
        return None
    freshness = latest + delta
    return freshness if freshness <= FRESHNESS_MAX else None


def as_config(secoc: "SecocConfig | bool | None") -> SecocConfig:
    """``Packer`` / ``Parser`` argument -> config: None or True -> development key (EMULATION
    ONLY), False -> off, a SecocConfig as is."""
    if secoc is None or secoc is True:
        return SecocConfig.development()
    if secoc is False:
        return SecocConfig.disabled()
    if isinstance(secoc, SecocConfig):
        return secoc
    raise SecocError(f"secoc must be a SecocConfig, True, False or None, "
                     f"got {type(secoc).__name__}")


__all__ = [
    "DEFAULT_ACCEPTANCE_WINDOW",
    "DEVELOPMENT_KEY",
    "FRESHNESS_TX_BYTES",
    "MAC_BYTES",
    "MIN_KEY_BYTES",
    "SECOC_KEY_ENV_VAR",
    "SECOC_RESERVED_BYTES_ATTRIBUTE",
    "SOURCE_DEVELOPMENT",
    "SOURCE_ENVIRONMENT",
    "SOURCE_KEY_FILE",
    "SOURCE_OFF",
    "SecocConfig",
    "SecocError",
    "TRAILER_BYTES",
    "as_config",
    "load_key_file",
    "parse_hex_key",
    "reconstruct_freshness",
]
