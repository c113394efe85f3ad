"""The CAN protocol on the host: DBC lookup, batch decoding, reassembly, bus budget."""

from .batch import BatchDecoder, Frames
from .dbc import Address, Decoded, Protocol, default_protocol
from .reassembly import LinkStats, Reassembled, StreamReassembler, reassemble_raw, reassemble_state

__all__ = [
    "Address", "BatchDecoder", "Decoded", "Frames", "LinkStats", "Protocol", "Reassembled",
    "StreamReassembler", "default_protocol", "reassemble_raw", "reassemble_state",
]
