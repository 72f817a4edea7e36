"""Decoder counters shared by the MAVLink and the CAN codec."""

from __future__ import annotations

from dataclasses import asdict, dataclass


@dataclass
class CodecCounters:
    """What a decoder saw; every bad frame is counted in exactly one ``bad`` field.

    Attributes
    ----------
    frames_ok : int
        Frames decoded and returned.
    bad_crc : int
        Candidate frames whose checksum failed (MAVLink; a resync after garbage may count a
        false start inside the garbage too).
    truncated : int
        Frames cut short (a datagram ending inside a frame; a CAN frame with a short DLC).
    bad_length : int
        Payload longer than the message allows, or a CAN DLC that is not the DBC's.
    bad_header : int
        Unsupported MAVLink header (unknown incompatibility flags, MAVLink 1 frames).
    garbage_bytes : int
        Bytes skipped while looking for a frame start (MAVLink only).
    unknown_id : int
        Message id not in the dialect / DBC.
    wrong_system : int
        From a system other than the expected peer, or targeted at another system.
    unsigned_refused : int
        Unsigned frames refused because signing is on.
    bad_signature : int
        Signed with another key (or corrupted signature).
    replayed : int
        Signature timestamp not newer than the last one of the same stream (or too old).
    out_of_range : int
        Decoded value outside the SI range of the wire table (or malformed content).
    incomplete : int
        CAN sensor frames whose parts never all arrived (dropped on reassembly).
    """

    frames_ok: int = 0
    bad_crc: int = 0
    truncated: int = 0
    bad_length: int = 0
    bad_header: int = 0
    garbage_bytes: int = 0
    unknown_id: int = 0
    wrong_system: int = 0
    unsigned_refused: int = 0
    bad_signature: int = 0
    replayed: int = 0
    out_of_range: int = 0
    incomplete: int = 0

    @property
    def dropped(self) -> int:
        """Frames dropped for any reason (garbage bytes not included)."""
        return (
            self.bad_crc
            + self.truncated
            + self.bad_length
            + self.bad_header
            + self.unknown_id
            + self.wrong_system
            + self.unsigned_refused
            + self.bad_signature
            + self.replayed
            + self.out_of_range
            + self.incomplete
        )

    def as_dict(self) -> dict[str, int]:
        """Plain dict of every counter (for telemetry and JSON summaries)."""
        return asdict(self)

    def snapshot(self) -> CodecCounters:
        """A copy that no longer changes."""
        return CodecCounters(**asdict(self))
