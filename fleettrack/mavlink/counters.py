"""What a `Codec` counts: every frame it does not return, exactly once, by reason."""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields


@dataclass(slots=True)
class CodecCounters:
    """What `Codec.decode` saw. Every frame that is not returned is counted exactly once."""

    received: int = 0  # datagrams passed to decode() (or chunks to feed())
    decoded: int = 0  # messages returned
    bad_frame: int = 0  # bytes that are no MAVLink frame (no start marker, unknown incompat flags)
    truncated: int = 0  # frame cut short by the end of the datagram
    bad_crc: int = 0  # checksum mismatch (or a payload pymavlink cannot unpack)
    unknown_msgid: int = 0  # message id not in the dialect
    bad_signature: int = 0  # signing on: signature does not verify (wrong key, tampering)
    unsigned: int = 0  # signing on: packet not signed
    replayed: int = 0  # signing on: timestamp not newer than the stream's last, or stale
    foreign_system: int = 0  # sender not in allowed_systems
    bad_value: int = 0  # NaN/inf or out-of-range values in a field the project consumes

    @property
    def malformed(self) -> int:
        """Frames that could not be parsed."""
        return self.bad_frame + self.truncated + self.bad_crc + self.unknown_msgid

    @property
    def rejected(self) -> int:
        """Well-formed frames refused by policy (signing, sender, values)."""
        return (
            self.bad_signature
            + self.unsigned
            + self.replayed
            + self.foreign_system
            + self.bad_value
        )

    @property
    def dropped(self) -> int:
        return self.malformed + self.rejected

    def as_dict(self) -> dict[str, int]:
        return asdict(self)


COUNTER_NAMES = frozenset(f.name for f in fields(CodecCounters)) - {"received", "decoded"}
