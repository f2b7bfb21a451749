"""What an MCAP file holds, read without decoding its messages: channels, counts, log times.

:func:`survey` reads the header, the summary (schemas, channels, statistics, metadata records)
and every channel's message log times. With a summary whose chunks have message indexes the log
times come from those indexes (no chunk is decompressed); otherwise (a file written without
summary or indexes) the file is scanned once. The log times, in file order, also give the count
of messages logged earlier than a message before them (out of log-time order).

A file the reader cannot read (no MCAP magic at its start, or at its end: truncated; a record
cut short, a chunk that does not decompress, a bad CRC, a summary that does not parse) is
refused with :class:`~lt3d.errors.InputError` naming the file.
"""

from __future__ import annotations

import io
import struct
import zlib
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, BinaryIO

import numpy as np

from lt3d.errors import InputError
from lt3d.mcap.decode import kind_of, schema_name
from lt3d.typing import NDArrayI64

_MESSAGE_INDEX = 0x07
#: The 8 bytes an MCAP file starts and ends with.
MAGIC = b"\x89MCAP0\r\n"


@dataclass
class ChannelInfo:
    """One channel of a file."""

    id: int
    topic: str
    schema: str  # normalised name ('' without schema)
    schema_encoding: str
    message_encoding: str
    kind: str | None  # pointcloud / image / calibration / tf / boxes, None when not read
    count: int = 0
    metadata: dict[str, str] = field(default_factory=dict)


@dataclass(frozen=True)
class ChunkMessages:
    """One chunk of an indexed file and its messages, from its message indexes.

    Attributes:
        start: the chunk record's offset in the file.
        length: the chunk record's length (opcode and length prefix included).
        compression: ``zstd``, ``lz4`` or ``""``.
        uncompressed_size: bytes of its records once decompressed.
        channel: (M,) channel id of each message, in record order (by offset).
        log_time: (M,) log time of each message.
        offset: (M,) offset of each message record in the decompressed records.
    """

    start: int
    length: int
    compression: str
    uncompressed_size: int
    channel: NDArrayI64
    log_time: NDArrayI64
    offset: NDArrayI64


@dataclass
class Survey:
    """The survey of one file (module docstring).

    ``chunks``: with message indexes (``indexed``), every chunk holding messages, in file order,
    with its messages' channels, log times and offsets (what the ingestion's pass reads by); empty
    for a scanned file.
    """

    path: Path
    profile: str
    library: str
    channels: dict[int, ChannelInfo]
    metadata: dict[str, dict[str, str]]
    log_times: dict[int, NDArrayI64]  # channel id -> sorted log times
    out_of_order: int
    indexed: bool  # log times from message indexes (else a scan)
    chunks: list[ChunkMessages] = field(default_factory=list)
    #: channel id -> its Channel and Schema records (what the decoders take).
    records: dict[int, tuple[Any, Any]] = field(default_factory=dict)
    #: the footer's summary CRC and the data end's data-section CRC (0: not written).
    crcs: dict[str, int] = field(default_factory=dict)

    @property
    def start_ns(self) -> int | None:
        """First log time (None for a file without messages)."""
        firsts = [int(t[0]) for t in self.log_times.values() if len(t)]
        return min(firsts) if firsts else None

    @property
    def end_ns(self) -> int | None:
        """Last log time."""
        lasts = [int(t[-1]) for t in self.log_times.values() if len(t)]
        return max(lasts) if lasts else None

    def by_topic(self, topic: str) -> ChannelInfo | None:
        """The channel of a topic (the one with most messages if several share it)."""
        found = [c for c in self.channels.values() if c.topic == topic]
        return max(found, key=lambda c: c.count) if found else None

    def topics_of(self, kind: str) -> list[str]:
        """Topics of a kind, sorted."""
        return sorted({c.topic for c in self.channels.values() if c.kind == kind})

    def times_of(self, topic: str) -> NDArrayI64:
        """Sorted log times of every channel on a topic."""
        parts = [self.log_times.get(c.id, np.zeros(0, dtype=np.int64))
                 for c in self.channels.values() if c.topic == topic]
        if not parts:
            return np.zeros(0, dtype=np.int64)
        return np.sort(np.concatenate(parts), kind="stable")


def reader_error(path: Path, exc: BaseException) -> InputError:
    """A reader failure as an error naming the file (truncated or corrupt)."""
    text = f"{type(exc).__name__}: {exc}" if str(exc) else type(exc).__name__
    return InputError(f"cannot read the MCAP file (truncated or corrupt?): {text}"[:500],
                      file=str(path))


def _read_errors() -> tuple[type[BaseException], ...]:
    """What the mcap reader raises on a damaged file.

    Its McapError (CRC failures are ValueErrors), and the errors of the decompressors and of
    reading bytes that are not there.
    """
    from mcap.exceptions import McapError

    errors: list[type[BaseException]] = [McapError, ValueError, EOFError, struct.error,
                                         IndexError, OSError]
    try:
        import zstandard

        errors.append(zstandard.ZstdError)
    except ImportError:  # pragma: no cover - a dependency of mcap
        pass
    errors.append(RuntimeError)  # lz4.frame's decompression errors
    return tuple(errors)


@contextmanager
def open_file(path: Path) -> Iterator[BinaryIO]:
    """``path`` opened for reading, once its MCAP magic is checked at both ends.

    A reader failure inside the block (:func:`_read_errors`) becomes an InputError naming the
    file.

    Raises:
        InputError: not openable, not MCAP, truncated, or a read failure in the block.
    """
    try:
        f: BinaryIO = path.open("rb")
    except OSError as exc:
        raise InputError(f"cannot open the MCAP file: {exc.strerror or exc}",
                         file=str(path)) from None
    with f:
        head = f.read(len(MAGIC))
        f.seek(max(0, path.stat().st_size - len(MAGIC)))
        tail = f.read(len(MAGIC))
        f.seek(0)
        if head != MAGIC:
            raise InputError(f"not an MCAP file: it starts with {head!r}, not the MCAP magic",
                             file=str(path))
        if tail != MAGIC:
            raise InputError("truncated MCAP file: it does not end with the MCAP magic (a "
                             "recording cut short, or a partial copy)", file=str(path))
        errors = _read_errors()
        try:
            yield f
        except InputError:
            raise
        except errors as exc:
            raise reader_error(path, exc) from None


@contextmanager
def open_reader(path: Path, *, validate_crcs: bool = True) -> Iterator[Any]:
    """An mcap reader on ``path``; a reader failure inside the block becomes an InputError."""
    from mcap.reader import make_reader

    with open_file(path) as f:
        yield make_reader(f, validate_crcs=validate_crcs)


def survey(path: str | Path) -> Survey:
    """Survey one file (module docstring).

    Raises:
        InputError: the file cannot be read (naming it).
    """
    path = Path(path)
    with open_reader(path) as reader:
        header = reader.get_header()
        summary = reader.get_summary()
        f = reader._stream  # the reader's own file object
        channels: dict[int, ChannelInfo] = {}
        metadata: dict[str, dict[str, str]] = {}
        log_times: dict[int, NDArrayI64] = {}
        indexed = False
        ooo = 0
        chunks: list[ChunkMessages] = []
        records: dict[int, tuple[Any, Any]] = {}
        if summary is not None:
            for cid, ch in summary.channels.items():
                schema = summary.schemas.get(ch.schema_id) if ch.schema_id else None
                channels[cid] = _channel_info(ch, schema)
                records[cid] = (ch, schema)
            for rec in reader.iter_metadata():
                metadata[rec.name] = dict(rec.metadata)
            if summary.chunk_indexes and all(
                ci.message_index_length > 0 or not ci.message_index_offsets
                for ci in summary.chunk_indexes
            ) and any(ci.message_index_offsets for ci in summary.chunk_indexes):
                log_times, ooo, chunks = _indexed_times(f, summary)
                stats = summary.statistics
                # Every message indexed (the statistics say how many there are): else scanned.
                indexed = stats is None or stats.message_count == sum(
                    len(t) for t in log_times.values())
        if not indexed:
            chunks = []
            log_times, ooo, scanned, scanned_meta, scanned_records = _scan(path)
            for cid, info in scanned.items():
                channels.setdefault(cid, info)
            for cid, rec in scanned_records.items():
                records.setdefault(cid, rec)
            for name, meta in scanned_meta.items():
                metadata.setdefault(name, meta)
        for cid, times in log_times.items():
            if cid in channels:
                channels[cid].count = len(times)
        crcs = _crcs(f, path.stat().st_size)
    return Survey(path, header.profile, header.library, channels, metadata, log_times, ooo,
                  indexed, chunks, records, crcs)


def _channel_info(ch: Any, schema: Any) -> ChannelInfo:
    return ChannelInfo(
        ch.id, ch.topic, schema_name(schema), schema.encoding if schema else "",
        ch.message_encoding, kind_of(schema), 0, dict(ch.metadata),
    )


def _indexed_times(f: BinaryIO, summary: Any
                   ) -> tuple[dict[int, NDArrayI64], int, list[ChunkMessages]]:
    """Log times per channel from the message indexes, the out-of-order count, the chunks.

    The chunks: each chunk's messages (:class:`ChunkMessages`).
    """
    per_channel: dict[int, list[NDArrayI64]] = {}
    file_order: list[NDArrayI64] = []
    chunks: list[ChunkMessages] = []
    for ci in sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset):
        if not ci.message_index_offsets:
            continue
        f.seek(ci.chunk_start_offset + ci.chunk_length)
        buf = f.read(ci.message_index_length)
        if len(buf) != ci.message_index_length:
            raise EOFError("the file ends inside a message index")
        times: list[NDArrayI64] = []
        offsets: list[NDArrayI64] = []
        cids: list[NDArrayI64] = []
        pos = 0
        while pos + 9 <= len(buf):
            op = buf[pos]
            (length,) = struct.unpack_from("<Q", buf, pos + 1)
            body = pos + 9
            pos = body + length
            if pos > len(buf):
                raise EOFError("a message index record runs past its chunk's index")
            if op != _MESSAGE_INDEX:
                continue
            cid, nbytes = struct.unpack_from("<HI", buf, body)
            recs = np.frombuffer(buf, dtype="<u8", count=nbytes // 8, offset=body + 6)
            recs = recs.reshape(-1, 2).astype(np.int64)
            per_channel.setdefault(cid, []).append(recs[:, 0])
            times.append(recs[:, 0])
            offsets.append(recs[:, 1])
            cids.append(np.full(len(recs), cid, dtype=np.int64))
        if times:
            t = np.concatenate(times)
            o = np.concatenate(offsets)
            order = np.argsort(o, kind="stable")
            file_order.append(t[order])
            chunks.append(ChunkMessages(
                int(ci.chunk_start_offset), int(ci.chunk_length), str(ci.compression),
                int(ci.uncompressed_size), np.concatenate(cids)[order], t[order], o[order]))
    out = {cid: np.sort(np.concatenate(parts), kind="stable")
           for cid, parts in per_channel.items()}
    return out, _out_of_order(file_order), chunks


def _out_of_order(file_order: list[NDArrayI64]) -> int:
    if not file_order:
        return 0
    t = np.concatenate(file_order)
    if len(t) < 2:
        return 0
    running = np.maximum.accumulate(t)
    return int(np.count_nonzero(t[1:] < running[:-1]))


def _scan(path: Path) -> tuple[dict[int, NDArrayI64], int, dict[int, ChannelInfo],
                               dict[str, dict[str, str]], dict[int, tuple[Any, Any]]]:
    """Read every record once (a file without usable indexes)."""
    from mcap.records import Channel, Message, Metadata, Schema
    from mcap.stream_reader import StreamReader

    schemas: dict[int, Any] = {}
    channels: dict[int, ChannelInfo] = {}
    records: dict[int, tuple[Any, Any]] = {}
    metadata: dict[str, dict[str, str]] = {}
    times: dict[int, list[int]] = {}
    order: list[int] = []
    with path.open("rb") as f:
        stream = io.BufferedReader(f, buffer_size=1 << 20)
        for rec in StreamReader(stream, skip_magic=False, emit_chunks=False,
                                validate_crcs=True).records:
            if isinstance(rec, Schema):
                schemas[rec.id] = rec
            elif isinstance(rec, Channel):
                channels.setdefault(rec.id, _channel_info(rec, schemas.get(rec.schema_id)))
                records.setdefault(rec.id, (rec, schemas.get(rec.schema_id)))
            elif isinstance(rec, Message):
                times.setdefault(rec.channel_id, []).append(rec.log_time)
                order.append(rec.log_time)
            elif isinstance(rec, Metadata):
                metadata[rec.name] = dict(rec.metadata)
    out = {cid: np.sort(np.asarray(t, dtype=np.int64), kind="stable") for cid, t in times.items()}
    return out, _out_of_order([np.asarray(order, dtype=np.int64)]), channels, metadata, records


def _crcs(f: BinaryIO, size: int) -> dict[str, int]:
    """The footer's summary CRC and the data end record's data-section CRC, when present."""
    out: dict[str, int] = {}
    footer = size - len(MAGIC) - 29  # opcode, length, summary start, offset start, CRC
    if footer < len(MAGIC):
        return out
    f.seek(footer)
    buf = f.read(29)
    if len(buf) != 29 or buf[0] != 0x02:
        return out
    summary_start, _, summary_crc = struct.unpack_from("<QQI", buf, 9)
    out["summary_crc"] = summary_crc
    end = (summary_start or footer) - 13  # the data end record: opcode, length, CRC
    if end >= len(MAGIC):
        f.seek(end)
        rec = f.read(13)
        if len(rec) == 13 and rec[0] == 0x0F:
            out["data_section_crc"] = struct.unpack_from("<I", rec, 9)[0]
    return out


_CHUNK = 0x06
_MESSAGE = 0x05
_CHUNK_HEAD = struct.Struct("<BQQQQII")  # opcode, length, start, end, size, crc, compression len
_MESSAGE_HEAD = struct.Struct("<BQHIQQ")  # opcode, length, channel, sequence, log, publish


def read_chunk(f: BinaryIO, chunk: ChunkMessages) -> bytes:
    """The decompressed records of one chunk, their CRC checked (when the file has one).

    Raises:
        EOFError: the file ends inside the chunk.
        ValueError: not a chunk record there, a bad length, or a CRC mismatch.
        zstandard / lz4 errors: data that does not decompress.
    """
    f.seek(chunk.start)
    rec = f.read(chunk.length)
    if len(rec) != chunk.length:
        raise EOFError(f"the file ends inside the chunk at offset {chunk.start}")
    op, _, _, _, size, crc, clen = _CHUNK_HEAD.unpack_from(rec, 0)
    if op != _CHUNK:
        raise ValueError(f"expected a chunk record at offset {chunk.start}, got opcode {op:#x}")
    pos = _CHUNK_HEAD.size
    compression = rec[pos:pos + clen].decode()
    pos += clen
    (dlen,) = struct.unpack_from("<Q", rec, pos)
    pos += 8
    if pos + dlen > len(rec):
        raise ValueError(f"the chunk at offset {chunk.start} runs past its record")
    body = memoryview(rec)[pos:pos + dlen]
    if compression == "zstd":
        import zstandard

        data = zstandard.ZstdDecompressor().decompress(body, max_output_size=size)
    elif compression == "lz4":
        import lz4.frame  # type: ignore[import-untyped]

        data = lz4.frame.decompress(body)
    elif compression == "":
        data = bytes(body)
    else:
        raise ValueError(f"unsupported chunk compression {compression!r}")
    if len(data) != size:
        raise ValueError(f"the chunk at offset {chunk.start} holds {len(data)} bytes, its header "
                         f"says {size}")
    if crc and zlib.crc32(data) != crc:
        raise ValueError(f"crc validation failed in the chunk at offset {chunk.start}")
    return data


def message_at(data: bytes | memoryview, offset: int, channel: int, log_time: int
               ) -> tuple[int, bytes | memoryview]:
    """``(publish_time, payload)`` of the message record at ``offset`` of a chunk's records.

    The payload is a slice of ``data`` (a view of it when ``data`` is a memoryview).

    Raises:
        ValueError: no message record there, or not the one its index says.
    """
    if offset < 0 or offset + _MESSAGE_HEAD.size > len(data):
        raise ValueError(f"a message index points outside its chunk (offset {offset})")
    op, length, cid, _, log, publish = _MESSAGE_HEAD.unpack_from(data, offset)
    end = offset + 9 + length
    if op != _MESSAGE or cid != channel or log != log_time or end > len(data) or length < 22:
        raise ValueError(f"the message index does not match the chunk's records at offset "
                         f"{offset} (channel {channel}, log time {log_time})")
    return publish, data[offset + _MESSAGE_HEAD.size:end]
