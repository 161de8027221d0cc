"""An E2E check of brakesense's output frames that shares no code with brakesense: the DBC read by
cantools, the CRC computed by crccheck (CRC-8/SAE-J1850), the data ID and counter as dbc/README.md
specifies them. Tests check what went over a bus with this, so a bug in brakesense's own E2E code
cannot hide itself."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import cantools
from crccheck.crc import Crc8SaeJ1850

DBC = Path(__file__).resolve().parent.parent / "brakesense" / "data" / "dbc" / "brakesense.dbc"
COUNTER_MODULO = 15  # 0..14, 15 is never sent (dbc/README.md)


@dataclass
class E2EReport:
    frames: int = 0
    crc_errors: int = 0
    counter_jumps: int = 0  # frames whose counter is not the previous frame's of that ID + 1
    counters: dict[int, list[int]] = field(default_factory=dict)  # per CAN ID, in order of arrival


class IndependentE2E:
    """Checks (CAN ID, payload) pairs in arrival order; ``ids`` maps the configured CAN IDs to
    message names."""

    def __init__(self, ids: dict[str, int]) -> None:
        db = cantools.database.load_file(str(DBC))
        self.messages = {cid: db.get_message_by_name(name) for name, cid in ids.items()}
        self.report = E2EReport()

    def check(self, can_id: int, data: bytes) -> tuple[bool, int]:
        """(E2E right: length, CRC and a counter in 0..14; alive counter) of one frame; updates the
        report. As dbc/README.md specifies: byte 0 the CRC over the data ID (low byte first) and
        bytes 1..7, the counter the low nibble of byte 1."""
        msg = self.messages[can_id]
        data_id = int(msg.dbc.attributes["BS_E2E_DataID"].value)
        crc = Crc8SaeJ1850.calc(bytes([data_id & 0xFF, data_id >> 8]) + bytes(data[1:]))
        counter = data[1] & 0xF if len(data) > 1 else -1
        ok = len(data) == msg.length and crc == data[0] and 0 <= counter < COUNTER_MODULO
        r = self.report
        seen = r.counters.setdefault(can_id, [])
        if seen and counter != (seen[-1] + 1) % COUNTER_MODULO:
            r.counter_jumps += 1
        seen.append(counter)
        r.frames += 1
        r.crc_errors += not ok
        return ok, counter
